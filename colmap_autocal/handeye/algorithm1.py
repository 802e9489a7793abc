"""Algorithm 1 of Heller, Havlena, Pajdla (PAMI 2016): the constraints of one motion for a batch of rotation cubes.

Per motion, the cone intersections of Sect. 5.2 are built for the cube's centre rotation with the bands
widened to eps_min + gamma_ij (Problem 4; gamma from :func:`geometry.widened_bands`, our derivation), the
constraints selected and pre-tested in 2D, with one addition for narrow fields of view: other bases than the
widest-aperture one.  algorithms.py puts the faces into Problem 5's LP; first_order.py and coupled.py use the
narrowest kept pyramid, dilated.py the cone around what the pyramids leave.
"""

from __future__ import annotations

import numpy as np

from colmap_autocal.handeye.first_order import pyramid_axis
from colmap_autocal.handeye.geometry import chirality_margin, cross3, dot3, widened_bands

CANDIDATE_FACTOR = 2  # pairs examined per motion: up to this times max_constraints


def select_constraints(
    r_a: np.ndarray, u_t: np.ndarray, v_t: np.ndarray, cross_map: np.ndarray, sigma: float, eps: float, psi: float,
    max_constraints: int,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None, tuple | None]:
    """Algorithm 1 for one motion and K cubes with centre rotations R_A (K, 3, 3); its bearings u_t, v_t (3, m)
    (components first) and cross_map (9, 3m) (geometry.cross_map).

    Returns (infeasible (K,), face normals (K, F, 3) or None, which faces to use (K, F), the narrowest kept
    pyramid's edges (K, 4, 3) (NaN: none; first_order.py), and a cone (axis (K, 3), cos rho (K,); -1: none) holding
    every direction the kept pyramids leave: the narrower of that pyramid's and the one around the 2D pre-test's
    interval in the base plane (base-plane angles in [low, high], within delta_j of it: cos rho = cos delta_j
    cos((high - low) / 2)); dilated.py).  With ``sigma`` 0 the bands and chirality margins leave out the turn
    of t_A (the turn of R_A u is in ``psi``): then everything holds for the true t_A (dilated.py).
    The base j has the widest aperture, or is an end of the fan of normals when that one has
    fewer than ``max_constraints`` partners (narrow fields of view); pairs (j, k) meeting Inequalities 2 and 3 are
    taken by increasing |c_j . c_k|; a pair counts when its pyramid lies robustly on the
    positive side of v_j - w_j over the whole cube (then the mirror pyramid is excluded
    by the chirality of j), up to ``max_constraints`` pairs.  A pair whose pyramid is
    robustly on the negative side of v_k - w_k proves infeasibility, and so does an empty
    intersection of the pyramids' projections onto the base plane (the 2D pre-test).
    """
    k_cubes, m = len(r_a), u_t.shape[1]
    none = (np.zeros(k_cubes, bool), None, np.zeros((k_cubes, 0), bool), None, None)
    if m < 2:
        return none
    c = (r_a.reshape(-1, 9) @ cross_map).reshape(k_cubes, 3, m)
    sin_phi = np.sqrt(np.einsum("kcm,kcm->km", c, c))  # |v x w| = sin angle(v, w)
    # Lemma 9's condition and a band narrower than the sphere; cos and sin of the half-width delta.
    usable, cos_d, sin_d = widened_bands(sin_phi, psi, sigma, eps)
    has_base = np.count_nonzero(usable, axis=1) >= 2
    if not np.any(has_base):
        return none
    ar = np.arange(k_cubes)
    inv = 1.0 / np.maximum(sin_phi, 1e-300)

    def pairs_with(j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit c_j (K, 3), cos angle(c_j, c_k) (K, m), and Inequalities 2 and 3 for base j:
        angle(c_j, c_k) in (d_j + d_k, pi - d_j - d_k), i.e. |c_j . c_k| < cos(d_j + d_k)."""
        cj_arr = c[ar, :, j] * inv[ar, j][:, None]
        cos = np.einsum("kcm,kc->km", c, cj_arr) * inv
        meet = usable & has_base[:, None]
        meet &= np.abs(cos) < cos_d[ar, j][:, None] * cos_d - sin_d[ar, j][:, None] * sin_d
        meet[ar, j] = False
        return cj_arr, cos, meet

    # The base of Sect. 5.3 has the widest aperture, but with a narrow field of view the normals
    # c span a narrow fan around t_A and that base often sits inside it, where no partner is
    # farther than half the fan: the two ends of the fan (the correspondence farthest from the
    # widest-aperture one, and the one farthest from that) are tried as bases too when the widest
    # one meets Inequalities 2-3 with fewer than max_constraints partners, and the base with the
    # most partners is kept.  Any base gives a valid relaxation.
    j = np.argmax(np.where(usable, sin_phi, -1.0), axis=1)  # the widest aperture: delta falls as sin phi grows
    cj_arr, cos, meet = pairs_with(j)
    count = np.count_nonzero(meet, axis=1)
    search = cos
    for _ in range(2):
        far = np.argmin(np.where(usable, np.abs(search), np.inf), axis=1)
        cj_far, cos_far, meet_far = pairs_with(far)
        count_far = np.count_nonzero(meet_far, axis=1)
        better = (count_far > count) & (count < max_constraints)
        j = np.where(better, far, j)
        cj_arr = np.where(better[:, None], cj_far, cj_arr)
        cos = np.where(better[:, None], cos_far, cos)
        meet = np.where(better[:, None], meet_far, meet)
        count = np.where(better, count_far, count)
        search = cos_far  # the next end is sought from the last one tried
    width = min(int(np.max(np.count_nonzero(meet, axis=1))), CANDIDATE_FACTOR * max_constraints)
    if width == 0:
        return none
    # Only the first candidates by |c_j . c_k| can be among the max_constraints pairs taken (fewer
    # candidates is still a valid relaxation); CANDIDATE_FACTOR bounds the work per cube.
    key = np.where(meet, np.abs(cos), np.inf)
    part = np.argpartition(key, width - 1, axis=1)[:, :width] if width < m else np.broadcast_to(np.arange(m), (k_cubes, m))
    order = np.take_along_axis(part, np.argsort(np.take_along_axis(key, part, axis=1), axis=1, kind="stable"), axis=1)
    flat = order + (ar * m)[:, None]
    take = lambda a: a.reshape(-1)[flat]  # noqa: E731  (K, m) -> (K, W); faster than take_along_axis
    meet = take(meet)
    # Components as separate (K, W) arrays from here: elementwise products beat matmul on 3-vectors.
    # Values of pairs that do not meet are replaced by harmless ones; their faces are masked below.
    cos, sk = np.where(meet, take(cos), 0.0), np.where(meet, take(sin_d), 0.0)
    sj = np.where(has_base, sin_d[ar, j], 0.0)[:, None]
    inv_k = take(inv)
    c_flat = c.reshape(-1)
    ck = tuple(c_flat[flat + (ar * 2 * m + a * m)[:, None]] * inv_k for a in range(3))
    w_k = np.einsum("kab,bkw->akw", r_a, u_t[:, order])
    bk = tuple(v_t[a][order] - w_k[a] for a in range(3))
    bj_arr = v_t[:, j].T - np.einsum("kab,bk->ka", r_a, u_t[:, j])
    bj = tuple(bj_arr[:, a, None] for a in range(3))
    cj = tuple(cj_arr[:, a, None] for a in range(3))
    mj = chirality_margin(sigma, psi, np.linalg.norm(bj_arr, axis=1))[:, None]
    mk = chirality_margin(sigma, psi, np.sqrt(dot3(bk, bk)))

    d = cross3(cj, ck)
    scale = np.where(dot3(d, bj) >= 0, 1.0, -1.0) / np.maximum(np.sqrt(dot3(d, d)), 1e-300)
    d = tuple(x * scale for x in d)
    one_minus = np.maximum(1.0 - cos * cos, 1e-300)
    edges = []
    # Edges l (unit) with c_j . l = s1 sin(d_j), c_k . l = s2 sin(d_k), on the side of d:
    # l1 (+,+), l2 (+,-), l3 (-,-), l4 (-,+).
    for s1, s2 in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        p, q = s1 * sj, s2 * sk
        a = (p - cos * q) / one_minus
        bb = (q - cos * p) / one_minus
        lam = np.sqrt(np.maximum(0.0, 1.0 - (a * p + bb * q)))
        edges.append(tuple(a * cj[x] + bb * ck[x] + lam * d[x] for x in range(3)))

    ok_j = meet & (np.minimum.reduce([dot3(edge, bj) for edge in edges]) > mj)
    infeasible = np.any(ok_j & (np.maximum.reduce([dot3(edge, bk) for edge in edges]) < -mk), axis=1)
    keep = ok_j & (np.cumsum(ok_j, axis=1) <= max_constraints)

    # 2D pre-test in the base plane.
    e1 = tuple(x / np.maximum(np.linalg.norm(bj_arr, axis=1), 1e-300)[:, None] for x in bj)
    e2 = cross3(cj, e1)
    angles = [np.arctan2(dot3(edge, e2), dot3(edge, e1)) for edge in edges]
    low = np.max(np.where(keep, np.minimum.reduce(angles), -np.inf), axis=1)
    high = np.min(np.where(keep, np.maximum.reduce(angles), np.inf), axis=1)
    infeasible |= keep.any(axis=1) & (low > high)
    # What the pyramids leave of t_A's directions: base-plane angles in [low, high] and within delta_j of the
    # base plane, inside the circular cone around the middle direction with cos rho = cos delta_j cos((high-low)/2).
    region = keep.any(axis=1) & (low <= high)
    low, high = np.where(region, low, 0.0), np.where(region, high, 0.0)
    region_axis = (np.cos((low + high) / 2)[:, None] * np.concatenate(e1, axis=1)
                   + np.sin((low + high) / 2)[:, None] * np.concatenate(e2, axis=1))
    region_cos = np.where(region, cos_d[ar, j] * np.cos((high - low) / 2), -1.0)

    # Faces on the bands of k, (l4, l1) and (l2, l3), for every pair; those of the base once.
    inside = tuple(sum(edge[x] for edge in edges) for x in range(3))
    first = np.argmax(keep, axis=1)
    base = [tuple(edge[x][ar, first][:, None] for x in range(3)) for edge in edges]
    inside_base = tuple(x[ar, first][:, None] for x in inside)
    has = keep.any(axis=1)[:, None]
    faces = (
        (cross3(edges[3], edges[0]), inside, keep),
        (cross3(edges[1], edges[2]), inside, keep),
        (cross3(base[0], base[1]), inside_base, has),
        (cross3(base[2], base[3]), inside_base, has),
    )
    normals = np.empty((k_cubes, 2 * width + 2, 3))
    use, col = [], 0
    for n, towards, mask in faces:
        f = n[0].shape[1]
        norm = np.sqrt(dot3(n, n))
        scale = np.where(dot3(n, towards) >= 0, 1.0, -1.0) / np.maximum(norm, 1e-300)
        for x in range(3):
            normals[:, col : col + f, x] = n[x] * scale
        use.append(mask & (norm > 1e-12))
        col += f
    # The kept pyramid with the narrowest cone around its axis localizes s for first_order.py.
    stack = np.stack([np.stack(edge, axis=-1) for edge in edges], axis=2)  # (K, W, 4, 3)
    cones = pyramid_axis(stack)
    best = np.argmax(np.where(keep, cones[1], -np.inf), axis=1)
    located = np.where(has[:, :, None], stack[ar, best], np.nan)
    # For dilated.py, the narrower of that pyramid's cone and the region's.
    narrower = has[:, 0] & (cones[1][ar, best] > region_cos)
    region_axis = np.where(narrower[:, None], cones[0][ar, best], region_axis)
    region_cos = np.where(narrower, cones[1][ar, best], region_cos)
    return infeasible, normals, np.concatenate(use, axis=1), located, (region_axis, region_cos)


"""Chirality: signs, quasi-affine frame and the LP box on the plane at infinity (Sect. 2.3).

Sign conventions (Hartley 1998). With x_ij = (u, v, 1), P_i X_j = w_ij x_ij; the
signs of cameras and points are fixed so that every projective depth w_ij > 0.
Camera centres are the signed 4x4 minors of P (:func:`signed_centres`), which
satisfy a^T C(P) = det([P; a^T]) for every a, so C(s P H^-1) = s^3 det(H)^-1 H C(P)
and their sign is defined. If P_i = s_i P^_i H^-1 and X_j = t_j H X^_j with a
metric scene in front of its cameras (det K_i > 0), positive depths force all
s_i, t_j to one sign sigma, and the true plane pi = H^-T (0, 0, 0, 1) satisfies

    sigma X_j^T pi > 0,   sigma delta C_i^T pi > 0,   delta = sign(det H),

the chiral inequalities. delta is unknown, so both signs are tried; sigma is the
overall sign of pi, fixed by the normalization v_4 = 1 below.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from scipy.optimize import linprog

from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.bundle import orthonormal_complement
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction
from colmap_autocal.projective.signs import majority_signs, projective_depths

logger = logging.getLogger(__name__)

# A chiral LP whose best margin (on unit rows, |v|_inf <= 1) is below this is
# treated as infeasible: the inequalities then hold only up to rounding.
MARGIN_TOLERANCE = 1e-9
# Constraint generation of the chirality LPs (generated_rows): rows solved first and added a
# round; a violation below the tolerance counts as none (HiGHS' own feasibility tolerance is 1e-7).
FIRST_ROWS = 256
VIOLATION_TOLERANCE = 1e-9


@dataclass(frozen=True)
class QuasiAffineFrame:
    """The centred quasi-affine frame of a projective reconstruction.

    X_qa = H_qa @ X (points), so planes map as v = H_qa^-T pi and
    pi_inf = H_qa^T (v, 1) (Sect. 6.4: p_i = h_i^T v / h_4^T v with h_i the columns
    of H_qa).  ``inequalities @ (v1, v2, v3, 1) > 0`` is the chirality polytope
    (points and signed camera centres in the centred quasi-affine frame), and
    [box_lower, box_upper] its bounding box from the six LPs (8).

    Rows of ``inequalities`` are (y_k, 1): y_k the dehomogenized point or camera
    centre in the centred frame, whose centroid is the origin and RMS distance
    sqrt(3). The first ``num_cameras`` rows are the camera centres, the rest the
    points ``point_indices``. ``margin`` is the chiral LP's margin (unit rows).
    """

    H_qa: np.ndarray  # (4, 4)
    delta: int  # +1 or -1: the sign of the camera centres in the chiral inequalities
    inequalities: np.ndarray  # (k, 4) rows a with a @ (v, 1) > 0
    box_lower: np.ndarray  # (3,)
    box_upper: np.ndarray  # (3,)
    num_cameras: int = 0
    point_indices: np.ndarray | None = None  # (k - num_cameras,) indices into the reconstruction's points
    margin: float = 0.0

    def plane_in_frame(self, pi: np.ndarray) -> np.ndarray:
        """v (3,) of a plane pi (4,) of the projective frame: H_qa^-T pi normalized to (v, 1)."""
        w = np.linalg.solve(self.H_qa.T, pi)
        return w[:3] / w[3]

    def plane_in_projective_frame(self, v: np.ndarray) -> np.ndarray:
        """p (3,) of pi_inf = (p, 1) in the projective frame for v in this frame (Sect. 6.4)."""
        pi = self.H_qa.T @ np.append(v, 1.0)
        return pi[:3] / pi[3]

    def contains(self, v: np.ndarray, tolerance: float = 0.0) -> bool:
        """Whether v lies in the box and satisfies every chiral inequality (up to ``tolerance``)."""
        v = np.asarray(v, float)
        in_box = np.all(v >= self.box_lower - tolerance) and np.all(v <= self.box_upper + tolerance)
        return bool(in_box and np.all(self.inequalities @ np.append(v, 1.0) > -tolerance))


def signed_centres(cameras: np.ndarray) -> np.ndarray:
    """(m, 4) C with a^T C = det([P; a^T]): C_k = (-1)^(k+1) det(P without column k), k = 1..4."""
    columns = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    minors = np.stack([np.linalg.det(cameras[:, :, c]) for c in columns], axis=1)
    return minors * np.array([-1.0, 1.0, -1.0, 1.0])


def depth_signs(reconstruction: ProjectiveReconstruction) -> tuple[np.ndarray, np.ndarray]:
    """Signs s (m,), t (n,) with s_i t_j w_ij > 0 for every observation, s_0 = +1.

    By majority vote through the visibility graph (:func:`majority_signs`); any depth
    left negative means the reconstruction is not the image of a scene in front of its
    cameras.
    """
    image, point = reconstruction.obs_image, reconstruction.obs_point
    w = projective_depths(reconstruction.cameras, reconstruction.points, image, point)
    s, t = majority_signs(w, image, point, reconstruction.num_images, reconstruction.num_points)
    if np.any(s == 0) or np.any(t == 0):
        raise AutocalError(
            f"{int(np.sum(s == 0))} image(s) and {int(np.sum(t == 0))} point(s) are not connected to the first image "
            "by depths of one sign"
        )
    wrong = s[image] * t[point] * w <= 0
    if np.any(wrong):
        raise AutocalError(
            f"{int(wrong.sum())} of {len(w)} observations have a negative projective depth for every choice of "
            "signs: the reconstruction is corrupted (no quasi-affine frame exists)"
        )
    return s, t


def select_points(
    reconstruction: ProjectiveReconstruction, point_subset: None | str | int | np.ndarray
) -> np.ndarray:
    """Indices of the points whose chiral inequalities are used.

    "all": every point; None: none (camera centres only, Nister 2004); an int k:
    the k most stably tracked points (longest tracks, then lowest mean
    reprojection error); an index array: those points.
    """
    n = reconstruction.num_points
    if isinstance(point_subset, str):
        if point_subset != "all":
            raise ValueError(f"point_subset must be None, 'all', an int or an index array, not {point_subset!r}")
        return np.arange(n)
    if point_subset is None:
        return np.arange(0)
    if np.isscalar(point_subset):
        k = int(point_subset)
        if not 0 <= k <= n:
            raise ValueError(f"point_subset={k} but the reconstruction has {n} points")
        track = np.bincount(reconstruction.obs_point, minlength=n)
        error = np.bincount(
            reconstruction.obs_point, weights=np.sum(reconstruction.residuals() ** 2, axis=1), minlength=n
        ) / np.maximum(track, 1)
        return np.sort(np.lexsort((error, -track))[:k])
    indices = np.unique(np.asarray(point_subset, dtype=np.int64))
    if indices.size and (indices[0] < 0 or indices[-1] >= n):
        raise ValueError(f"point_subset indices must lie in 0..{n - 1}")
    return indices


def chiral_rows(
    reconstruction: ProjectiveReconstruction, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows of the chiral inequalities: signed centres s_i C_i (m, 4), points t_j X_j.

    The centres still lack the factor delta.
    """
    s, t = depth_signs(reconstruction)
    centres = s[:, None] * signed_centres(reconstruction.cameras)
    X = t[points, None] * reconstruction.points[points]
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    return centres, X


def generated_rows(solve: Callable[[np.ndarray], np.ndarray | None], violation: Callable[[np.ndarray], np.ndarray],
                   num_rows: int) -> np.ndarray:
    """The solution of an LP over ``num_rows`` inequalities, by constraint generation.

    ``solve(rows)`` solves the LP over a subset (indices) of the inequalities; ``violation(x)``
    gives (num_rows,) the amount by which x violates each.  ``solve`` returns None when the LP
    over a subset is unbounded (too few rows to bound it): it is then solved over all rows.  The LP is solved over FIRST_ROWS
    spread rows, then again with the (at most FIRST_ROWS) most violated added, until x violates
    none by more than VIOLATION_TOLERANCE: x then satisfies every inequality and optimizes the
    LP over a subset of them, so it optimizes the whole LP (Dantzig-Wolfe's cutting planes).  A
    chirality LP holds one inequality per point, nearly all redundant (the region is bounded by
    the few extreme points): on the 400-image orbit of bench/bench_scale.py, 32,000 rows.
    """
    active = np.unique(np.linspace(0, num_rows - 1, min(num_rows, FIRST_ROWS)).astype(np.int64))
    while True:
        x = solve(active)
        if x is None:
            active = np.arange(num_rows)
            continue
        excess = violation(x)
        excess[active] = 0.0
        violated = np.flatnonzero(excess > VIOLATION_TOLERANCE)
        if not len(violated):
            return x
        worst = violated[np.argsort(excess[violated])[::-1][:FIRST_ROWS]]
        active = np.union1d(active, worst)


def chiral_margin(rows: np.ndarray) -> tuple[float, np.ndarray]:
    """max tau s.t. rows @ v >= tau, |v|_inf <= 1 (HiGHS): the chiral LP of Hartley (1998).

    Returns (tau, v); tau > 0 iff the strict inequalities rows @ v > 0 are feasible.
    Solved by constraint generation (:func:`generated_rows`).
    """
    c = np.zeros(5)
    c[4] = -1.0
    bounds = [(-1.0, 1.0)] * 4 + [(None, 1.0)]

    def solve(active: np.ndarray) -> np.ndarray:
        A_ub = np.hstack([-rows[active], np.ones((len(active), 1))])
        res = linprog(c, A_ub=A_ub, b_ub=np.zeros(len(active)), bounds=bounds, method="highs")
        if res.status != 0:
            raise AutocalError(f"the chiral inequalities LP failed: {res.message}")
        return res.x

    x = generated_rows(solve, lambda x: x[4] - rows @ x[:4], len(rows))
    return float(x[4]), x[:4]


def quasi_affine_transform(v0: np.ndarray) -> np.ndarray:
    """H_q with last row v0 (a solution of the chiral inequalities), orthonormal other rows.

    The plane v0 goes to infinity, so every point and signed centre a gets a
    positive last coordinate v0^T a.
    """
    v0 = v0 / np.linalg.norm(v0)
    return np.vstack([orthonormal_complement(v0[None])[0].T, v0])


def affine_centring(rows_q: np.ndarray) -> np.ndarray:
    """H_a = [[s I, -s c], [0, 1]]: centroid c of the dehomogenized rows to 0, RMS distance sqrt(3).

    With the origin at the centroid of the constraint points, (v, v_4) . (y_k, 1) > 0
    summed over k gives v_4 > 0: the plane at infinity cannot pass through the
    origin (Sect. 2.3), and v = (v1, v2, v3, 1) is a valid parametrization.
    The scale only conditions the box.
    """
    y = rows_q[:, :3] / rows_q[:, 3:]
    c = y.mean(axis=0)
    spread = np.sqrt(np.mean(np.sum((y - c) ** 2, axis=1)))
    scale = np.sqrt(3.0) / spread
    H = np.eye(4)
    H[:3, :3] *= scale
    H[:3, 3] = -scale * c
    return H


def chirality_box(inequalities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The six LPs (8): min and max of v_i subject to inequalities @ (v, 1) >= 0.

    The six are independent, so they are solved as one block-diagonal LP in six
    copies of v whose objective is the sum of the six (one HiGHS call instead of
    six; the optimum of a separable LP is the optimum of each block), over the
    inequalities by constraint generation (:func:`generated_rows`: a row joins when one
    copy violates it).
    """
    k = len(inequalities)
    c = np.zeros(18)
    for i in range(3):
        c[6 * i + i] = 1.0  # copy 2i minimizes v_i
        c[6 * i + 3 + i] = -1.0  # copy 2i+1 maximizes v_i

    def solve(active: np.ndarray) -> np.ndarray | None:
        block = scipy.sparse.csr_matrix(-inequalities[active, :3])
        A_ub = scipy.sparse.block_diag([block] * 6, format="csr")
        res = linprog(c, A_ub=A_ub, b_ub=np.tile(inequalities[active, 3], 6), bounds=[(None, None)] * 18,
                      method="highs")
        if res.status == 3 and len(active) < k:
            return None  # the rows so far do not bound it: all of them next
        if res.status == 3:
            raise AutocalError(
                "the chirality bounds on the plane at infinity are unbounded: too few points and camera "
                "centres constrain it (use more points, or more views)"
            )
        if res.status != 0:
            raise AutocalError(f"the chirality bound LPs failed: {res.message} ({k} inequalities)")
        return res.x

    def violation(x: np.ndarray) -> np.ndarray:
        return np.max(-(x.reshape(6, 3) @ inequalities[:, :3].T + inequalities[:, 3]), axis=0)

    copies = generated_rows(solve, violation, k).reshape(6, 3)
    lower = np.array([copies[2 * i, i] for i in range(3)])
    upper = np.array([copies[2 * i + 1, i] for i in range(3)])
    return lower, upper


def quasi_affine_frame(
    reconstruction: ProjectiveReconstruction, delta: int, points: np.ndarray
) -> QuasiAffineFrame | None:
    """The centred quasi-affine frame for one delta, or None if its inequalities are infeasible."""
    centres, X = chiral_rows(reconstruction, points)
    rows = np.vstack([delta * centres, X])
    margin, v0 = chiral_margin(rows)
    if margin <= MARGIN_TOLERANCE:
        logger.info("chirality: delta = %+d is infeasible (margin %.3g)", delta, margin)
        return None
    H_q = quasi_affine_transform(v0)
    rows_q = rows @ H_q.T
    H_a = affine_centring(rows_q)
    H_qa = H_a @ H_q
    rows_qa = rows @ H_qa.T
    inequalities = rows_qa / rows_qa[:, 3:]
    lower, upper = chirality_box(inequalities)
    logger.info(
        "chirality: delta = %+d feasible (margin %.3g); box widths %s",
        delta, margin, np.array2string(upper - lower, precision=3),
    )
    return QuasiAffineFrame(
        H_qa=H_qa,
        delta=int(delta),
        inequalities=inequalities,
        box_lower=lower,
        box_upper=upper,
        num_cameras=len(centres),
        point_indices=points,
        margin=margin,
    )


def quasi_affine_frames(
    reconstruction: ProjectiveReconstruction,
    *,
    point_subset: None | str | int | np.ndarray = "all",
    delta: int | None = None,
) -> list[QuasiAffineFrame]:
    """Centred quasi-affine frames with their chirality boxes, one per feasible delta.

    The inequalities are those of every camera centre and of the points chosen by
    ``point_subset`` (see :func:`select_points`; "all" by default, None for the
    centres alone as the paper does for noisy data). With few views both deltas
    can be feasible: both frames are returned, delta = +1 first. ``delta`` (e.g.
    from :func:`input_frame_delta`) restricts the search to one sign. With the
    centres alone there is one frame (delta = +1): the other sign describes the
    same planes (pi and -pi).
    """
    points = select_points(reconstruction, point_subset)
    if delta is not None:
        deltas = (int(delta),)
    elif len(points) == 0:
        # Centres alone: the delta = -1 polytope is the negative of the +1 one, i.e.
        # the same projective planes; delta only means something relative to points.
        deltas = (1,)
    else:
        deltas = (1, -1)
    frames = [f for d in deltas if (f := quasi_affine_frame(reconstruction, d, points)) is not None]
    if not frames:
        raise AutocalError(
            "no quasi-affine frame exists: the chiral inequalities are infeasible for "
            + ("both signs of the camera centres" if delta is None else f"delta = {delta:+d}")
            + " (corrupted reconstruction or outliers)"
        )
    return frames


def input_frame_delta(reconstruction: ProjectiveReconstruction) -> int:
    """delta of a reconstruction whose input model is already quasi-affine (a COLMAP model).

    The input frame's plane at infinity (0, 0, 0, 1), mapped to the projective
    frame as pi = from_input^-T (0, 0, 0, 1), must satisfy the chiral inequalities
    of all points and centres; the sign of the centres' side is delta.
    """
    if not reconstruction.has_input_frame:
        raise AutocalError("the reconstruction has no input model frame to take delta from")
    pi = np.linalg.solve(reconstruction.from_input.T, np.array([0.0, 0.0, 0.0, 1.0]))
    centres, X = chiral_rows(reconstruction, np.arange(reconstruction.num_points))
    point_side = np.sign(X @ pi)
    centre_side = np.sign(centres @ pi)
    if not (np.all(point_side == point_side[0]) and np.all(centre_side == centre_side[0])) or point_side[0] == 0:
        raise AutocalError(
            "the input model's own frame is not quasi-affine (its points or camera centres lie on both sides of "
            "its plane at infinity)"
        )
    return int(point_side[0] * centre_side[0])

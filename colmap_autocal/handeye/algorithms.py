"""Algorithms 1 and 2 of Heller, Havlena, Pajdla (PAMI 2016): the feasibility test of one rotation cube.

For a cube D of half-side sigma around the rotation vector R_bar and the current best
residual eps_min, :meth:`FeasibilityProblem.test_batch` decides whether some rotation
of D can have a residual below eps_min (Algorithm 2):

* Algorithm 1 (``_select``): per motion, the cone intersections of Sect. 5.2 are
  built for R_bar with the bands widened to eps_min + gamma_ij (Problem 4; gamma
  from :func:`geometry.widened_bands`, our derivation), the constraints selected
  and pre-tested in 2D, with one addition for narrow fields of view: other bases
  than the widest-aperture one.
* The LP of Problem 5 (lp.py) over t' decides feasibility; a cube it keeps goes to the LP of
  coupled.py (ours: one rotation turn d for every motion, W = d t'^T lifted and bounded by its
  McCormick envelope and by cones around each motion's translation, bands closed at second order
  near the optimum), or, without it (coupled=False), to the first-order LP of first_order.py (ours: each motion its own
  perturbation; bands widened by second-order terms only, once a pyramid of Sect. 5.2 localizes a
  motion's t_A).  Then dilated.py's rows (Algorithm 1 again for the true t_A, without the turn of
  t_A in its bands, then that turn once per motion; ours, for coarse cubes; on the screening subset
  when there is one) and, on the cubes those keep, coupled.py's LP again with their cones (the
  common turn).  A feasible cube's t' is refined by Problem 6 (problem6.py) and gives a candidate.

The problem solved is Problem 1 restricted to weak chirality (geometry.py): every
correspondence has t_A . (v - R_A u) >= 0.  It is what selects one pyramid of
the two of Sect. 5.2; a pair whose pyramid cannot be told apart from its mirror
image over the whole cube gives no constraint.

Speed (bench/bench_handeye.py timing): the geometry of a batch of cubes is
vectorized over all correspondences of a motion (v x R_A u as one matrix product,
bands without trigonometry, components as separate arrays); an LP is skipped when a
known t' (the parent's, or any LP solution of the batch) satisfies all its rows,
which only ever proves feasibility.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import highspy
import numpy as np

from colmap_autocal.handeye.algorithm1 import select_constraints
from colmap_autocal.handeye.coupled import coupled_test
from colmap_autocal.handeye.dilated import dilated_test
from colmap_autocal.handeye.first_order import first_order_test
from colmap_autocal.handeye.geometry import (
    EpipolarTerms,
    cross_map,
    cube_rotation_radius,
    epipolar_terms,
    motion_axis_perturbation,
    residual_and_chirality,
    rotation_from_vector,
)
from colmap_autocal.handeye.lp import margin_lp_highs, solve_margin_lp
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.outcome import HINT_WIDTH, NodeOutcome
from colmap_autocal.handeye.problem6 import refine_translations

MAX_CONSTRAINTS = 20  # s of Algorithm 1 (the paper's value)
LP_TOLERANCE = 1e-9  # margin (normalized translation units) below which an LP counts as infeasible
REFINE_FACTOR = 2.0  # Problem 6 runs from starting points with a residual below this times eps_min
REFINE_PER_BATCH = 8  # and from at most this many per batch of cubes, the lowest residuals first
SCREEN_SIZE = 48  # correspondences per motion of the screening test (speed only: both tests are valid relaxations)


class FeasibilityProblem:
    """Problem 5 and 6 for the data of one calibration; picklable, sent once to each worker."""

    def __init__(
        self, data: HandEyeData, max_constraints: int = MAX_CONSTRAINTS, first_order: bool = True, screen: bool = True,
        coupled: bool = True, dilated: bool = True, common_turn: bool = False,
    ) -> None:
        order = np.argsort(data.motion, kind="stable")
        self.unit = float(np.median(np.linalg.norm(data.t_b, axis=1))) or 1.0
        self.rotation_b = np.asarray(data.rotation_b, float)
        self.t_b = np.asarray(data.t_b, float) / self.unit
        self.beta = np.asarray(data.beta_norm, float)
        self.u = np.asarray(data.u, float)[order]
        self.v = np.asarray(data.v, float)[order]
        self.motion = np.asarray(data.motion)[order]
        self.bounds = np.searchsorted(self.motion, np.arange(len(self.rotation_b) + 1))
        # Per motion, components first (3, m): the layout of the vectorized geometry.
        self._u_t = [np.ascontiguousarray(self.u[a:b].T) for a, b in zip(self.bounds[:-1], self.bounds[1:])]
        self._v_t = [np.ascontiguousarray(self.v[a:b].T) for a, b in zip(self.bounds[:-1], self.bounds[1:])]
        # c = v x R_A u is linear in the 9 entries of R_A: one (9, 3m) map per motion makes it a matrix product.
        self._cross_maps = [cross_map(u, v) for u, v in zip(self._u_t, self._v_t)]
        self.max_constraints = max_constraints
        self.first_order = first_order  # run first_order.py's LP on the cubes Problem 5 keeps
        # and coupled.py's on the cubes both keep; first_order False is Problem 5 alone, without either
        self.coupled = coupled and first_order
        self.dilated = dilated  # and dilated.py's rows (pyramids of the true t_A, turned once per motion)
        # and, on the cubes those keep, coupled.py's LP with their cones (off by default: design 5.5)
        self.common_turn = common_turn
        self.dilated_yield: dict[float, list[int]] = {}  # half-side -> [cubes tested, refuted] by dilated.py here
        self._highs: highspy.Highs | None = None
        # A motion with many correspondences is screened first by SCREEN_SIZE of them, spread over its list.
        sizes = np.diff(self.bounds)
        self.screen = None
        if screen and np.max(sizes, initial=0) > 2 * SCREEN_SIZE:
            pick = np.concatenate([np.arange(a, b, max(1, -(-(b - a) // SCREEN_SIZE)))
                                   for a, b in zip(self.bounds[:-1], self.bounds[1:])])
            subset = replace(data, u=self.u[pick], v=self.v[pick], motion=self.motion[pick])
            # The turned pyramids run on the screen only: on all correspondences they cost 2-3x as much and prune
            # about as many cubes (robot_arm at half-side 0.049: 194 of 200 against 196).
            self.screen = FeasibilityProblem(subset, max_constraints, first_order=False, screen=False, coupled=False,
                                             dilated=dilated, common_turn=common_turn)
            self.dilated = False

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_highs"] = None
        return state

    # -- residuals -------------------------------------------------------------------------

    def residuals(self, rotation_x: np.ndarray, t_prime: np.ndarray) -> tuple[float, bool]:
        """L-inf residual and weak chirality at (R_X, t'), t' in normalized units."""
        return residual_and_chirality(self.terms(rotation_x, t_prime))

    def terms(self, rotation_x: np.ndarray, t_prime: np.ndarray) -> EpipolarTerms:
        """:func:`geometry.epipolar_terms` of this problem's correspondences at (R_X, t')."""
        return epipolar_terms(rotation_x, t_prime, self.rotation_b, self.t_b, self.u, self.v, self.motion)

    # -- Problem 5 -------------------------------------------------------------------------

    def highs(self) -> highspy.Highs:
        """This process's HiGHS instance for the margin LPs, made at the first call (not pickled)."""
        if self._highs is None:
            self._highs = margin_lp_highs()
        return self._highs

    def motion_bearings(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Motion i's bearings u, v (3, m), components first, and its cross_map (9, 3m) (geometry.cross_map)."""
        return self._u_t[i], self._v_t[i], self._cross_maps[i]

    def test(self, center: np.ndarray, sigma: float, eps: float, hint: np.ndarray | None = None) -> NodeOutcome:
        """Algorithm 2 for one cube of half-side sigma around ``center`` at eps_min = eps."""
        hints = None if hint is None else np.asarray(hint, float)[None]
        return self.test_batch(np.asarray(center, float)[None], sigma, eps, hints)[0]

    def test_batch(
        self, centers: np.ndarray, sigma: float, eps: float, hints: np.ndarray | None = None
    ) -> list[NodeOutcome]:
        """Algorithm 2 for K cubes of half-side sigma at eps_min = eps, vectorized over the cubes.

        ``hints`` (K, 3) or (K, HINT_WIDTH) (outcome.hint_of), NaN for none: a t' per cube (the
        parent's solution), and a t' box for coupled.py.  Any t' that satisfies a cube's constraints
        proves its LP feasible, and the LP is then not solved: the cube's hint is tried first, then
        the solution of every LP solved in the batch (siblings and neighbours share most of their
        feasible sets).
        """
        raw = np.empty((len(centers), 0)) if hints is None else np.asarray(hints, float)
        hints = np.pad(raw, ((0, 0), (0, HINT_WIDTH - raw.shape[1])), constant_values=np.nan)
        if self.screen is not None and eps < np.pi / 2:
            # Cubes the subset's test rejects are rejected (fewer rows: a relaxation); the others get the full test.
            outcomes = self.screen.test_batch(centers, sigma, eps, hints)
            kept = np.flatnonzero([o.feasible for o in outcomes])
            if len(kept):
                full = self._test(centers[kept], sigma, eps, hints[kept])
                for k, outcome in zip(kept, full):
                    outcomes[k] = outcome
            return outcomes
        return self._test(centers, sigma, eps, hints)

    def _test(self, centers: np.ndarray, sigma: float, eps: float, hints: np.ndarray) -> list[NodeOutcome]:
        """:meth:`test_batch` on every correspondence."""
        k_cubes = len(centers)
        no_incumbent = eps >= np.pi / 2
        if cube_rotation_radius(sigma) + eps >= np.pi / 2 and not no_incumbent:
            return [NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)] * k_cubes  # every band is the sphere
        r_bar = rotation_from_vector(centers).reshape(k_cubes, 3, 3)
        g = r_bar[:, None] @ (self.rotation_b - np.eye(3))[None]  # (K, n, 3, 3)
        h = np.einsum("kij,nj->kni", r_bar, self.t_b)  # (K, n, 3)
        r_a = r_bar[:, None] @ self.rotation_b[None] @ r_bar.transpose(0, 2, 1)[:, None]  # (K, n, 3, 3)
        if no_incumbent:
            # Nothing can be pruned yet; every cube proposes a candidate from its centre.
            t_ls = self._least_squares_t(r_a, g, h)
            return self._candidates(r_a, g, h, np.arange(k_cubes), t_ls, [(0, False, 0.0, 0.0)] * k_cubes)

        psi = motion_axis_perturbation(self.beta, sigma)
        rejected = np.zeros(k_cubes, bool)
        pieces = []
        pyramids = np.full((k_cubes, len(self.rotation_b), 4, 3), np.nan)  # per motion, for first_order.py
        # Motions with small rotations have the tightest bands: they reject cubes first, and
        # cubes already proven infeasible skip the remaining motions.
        for i in np.argsort(self.beta, kind="stable"):
            alive = np.flatnonzero(~rejected)
            if len(alive) == 0:
                break
            infeasible, normals, use, located, _ = self._select(r_a[alive, i], i, sigma, eps, float(psi[i]))
            rejected[alive[infeasible]] = True
            if located is not None:
                pyramids[alive, i] = located
            if normals is not None:
                pieces.append((alive, normals @ g[alive, i], -(normals @ h[alive, i][..., None])[..., 0], use))
        # All rows of a cube side by side, unused ones masked: (K, F, 3), (K, F), (K, F).
        width = sum(piece[1].shape[1] for piece in pieces)
        rows, rhs, use = np.zeros((k_cubes, width, 3)), np.zeros((k_cubes, width)), np.zeros((k_cubes, width), bool)
        col = 0
        for alive, a, b, mask in pieces:
            f = a.shape[1]
            rows[alive, col : col + f], rhs[alive, col : col + f], use[alive, col : col + f] = a, b, mask
            col += f
        use &= ~rejected[:, None]
        counts = np.count_nonzero(use, axis=1)

        outcomes: list[NodeOutcome | None] = [None] * k_cubes
        for k in np.flatnonzero(rejected):
            outcomes[k] = NodeOutcome(False, math.inf, None, 0, False, 0.0, 0.0, True)
        for k in np.flatnonzero(~rejected & (counts == 0)):
            outcomes[k] = NodeOutcome(True, math.inf, None, 0, False, 0.0, 0.0, False)
        pending = np.flatnonzero(counts > 0)
        found = np.full((k_cubes, 3), np.nan)
        stats: dict[int, tuple] = {}

        def accept(idx: np.ndarray, t_prime: np.ndarray) -> np.ndarray:
            """Marks the cubes ``idx`` that t_prime ((3,) or (len(idx), 3)) satisfies; returns the others."""
            t_prime = np.broadcast_to(t_prime, (len(idx), 3))
            finite = np.all(np.isfinite(t_prime), axis=1)
            slack = np.einsum("kfj,kj->kf", rows[idx], np.where(finite[:, None], t_prime, 0.0)) - rhs[idx]
            ok = finite & np.all((slack >= 0) | ~use[idx], axis=1)
            for n in np.flatnonzero(ok):
                found[idx[n]] = t_prime[n]
                stats[int(idx[n])] = (int(counts[idx[n]]), False, 0.0, 0.0)
            return idx[~ok]

        if len(pending):
            pending = accept(pending, hints[pending, :3])
        while len(pending):
            k, pending = pending[0], pending[1:]
            start = time.thread_time()
            s, t_prime, own = solve_margin_lp(self.highs(), rows[k][use[k]], rhs[k][use[k]])
            seconds = time.thread_time() - start
            if s < -LP_TOLERANCE:
                outcomes[k] = NodeOutcome(False, math.inf, None, int(counts[k]), True, seconds, own, False)
            elif not math.isfinite(s):
                outcomes[k] = NodeOutcome(True, math.inf, None, int(counts[k]), True, seconds, own, False)
            else:
                found[k] = t_prime
                stats[int(k)] = (int(counts[k]), True, seconds, own)
                if len(pending):
                    pending = accept(pending, t_prime)
        for k in np.flatnonzero(~rejected & np.any(np.isfinite(pyramids[:, :, 0, 0]), axis=1)):
            if self.first_order and (outcomes[k] is None or outcomes[k].feasible):
                self._relaxations(k, r_a[k], g[k], h[k], pyramids[k], eps, sigma, rows[k][use[k]], rhs[k][use[k]],
                                  hints[k], outcomes, stats, found)
        if self.dilated:
            # After the first-order LPs: on small cubes they refute most of what Problem 5 keeps, and the turned
            # pyramids' yield gate then sees only what they leave.
            dilated_test(self, r_a, g, h, psi, pyramids, eps, sigma, rows, rhs, use, counts, outcomes, stats, found, LP_TOLERANCE)
        if stats:
            idx = np.array(sorted(stats))
            for k, outcome in zip(idx, self._candidates(r_a, g, h, idx, found[idx], [stats[k] for k in idx], eps)):
                outcomes[k] = outcome
        return outcomes

    def _relaxations(self, k, r_a, g, h, pyramids, eps, sigma, rows, rhs, hint, outcomes, stats, found) -> None:
        """coupled.py's LP (with the box of ``hint`` when it holds at eps), or first_order.py's without it, of cube k."""
        start = time.thread_time()
        w = np.einsum("kab,kb->ka", r_a[self.motion], self.u)
        args = (self.highs(), r_a, g, h, self.v, w, self.motion, pyramids, eps, sigma, rows, rhs)
        t_of = lambda: found[k] if np.all(np.isfinite(found[k])) else self._least_squares_t(r_a[None], g[None], h[None])[0]  # noqa: E731
        # coupled.py's LP first: on the timing task it rejected every cube first_order.py's did, and more.
        feasible, t_prime, lps, own, box = True, None, [0, 0], 0.0, None
        if self.coupled:
            known = hint[3:9] if np.all(np.isfinite(hint[3:])) and hint[9] >= eps else None
            feasible, t_prime, lps[1], own, box = coupled_test(*args, t_of(), LP_TOLERANCE, known)
            found[k] = t_prime if t_prime is not None and not np.all(np.isfinite(found[k])) else found[k]
        if feasible and not self.coupled:
            # After the coupled LP the first-order LP refuted no cube on the timing task, the planar case or
            # sample_scenes/robot_arm (the same cube counts, 6-25 % of the CPU): it runs only without it.
            feasible, t_prime, lps[0], own_first = first_order_test(*args, t_of(), LP_TOLERANCE, self.beta)
            own += own_first
        count, solved, lp_s, highs_s = stats.pop(int(k), (len(rows), False, 0.0, 0.0))
        lp_s, highs_s = lp_s + time.thread_time() - start, highs_s + own
        if not feasible:
            outcomes[k] = NodeOutcome(False, math.inf, None, count, solved, lp_s, highs_s, False, *lps)
            return
        found[k] = t_prime if t_prime is not None and not np.all(np.isfinite(found[k])) else found[k]
        if np.all(np.isfinite(found[k])):
            stats[int(k)] = (count, solved, lp_s, highs_s, *lps, None if box is None else np.r_[box, eps])

    def _least_squares_t(self, r_a: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
        """t' minimizing sum (c_hat . t_A)^2 at each centre rotation (linearized epipolar constraint)."""
        normal = np.zeros((len(r_a), 3, 3))
        rhs = np.zeros((len(r_a), 3))
        for i in range(len(self.rotation_b)):
            c, _ = self._motion_geometry(r_a[:, i], i)
            c_hat = (c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-300)).transpose(0, 2, 1)
            a = c_hat @ g[:, i]  # rows c^T G_i
            value = -(c_hat @ h[:, i][..., None])[..., 0]
            normal += a.transpose(0, 2, 1) @ a
            rhs += (a.transpose(0, 2, 1) @ value[..., None])[..., 0]
        return np.linalg.solve(normal + 1e-12 * np.eye(3), rhs[..., None])[..., 0]

    def _candidates(
        self,
        r_a: np.ndarray,
        g: np.ndarray,
        h: np.ndarray,
        idx: np.ndarray,
        t_lp: np.ndarray,
        stats: list,
        eps: float = math.inf,
    ) -> list[NodeOutcome]:
        """Feasible cubes ``idx`` with a starting t' each: Problem 6 from it; the better chiral one is the
        candidate.  ``stats`` holds (constraints, lp_solved, lp_seconds, highs_seconds) per cube.

        Problem 6 only serves the upper bound (Sect. 6), never the pruning: it is run where
        the starting point's residual is below REFINE_FACTOR * eps_min, as far-off
        centres of large cubes cannot beat eps_min and dominated the run time, and from
        the REFINE_PER_BATCH best starting points of the batch only: neighbouring centres
        of small cubes refine to nearly the same point, and the search's best point is
        polished by the L-inf descent at the end anyway.
        """
        res_lp, chi_lp = self._center_residual(r_a[idx], g[idx], h[idx], t_lp)
        res_lp = np.where(chi_lp, res_lp, math.inf)
        t_ref, res_ref = t_lp.copy(), np.full(len(idx), math.inf)
        near = np.flatnonzero(np.minimum(res_lp, np.pi / 2) < REFINE_FACTOR * eps)
        near = near[np.argsort(res_lp[near], kind="stable")[:REFINE_PER_BATCH]]
        if len(near):
            sub = idx[near]
            t_ref[near] = refine_translations(self.motion, self.bounds, g[sub], h[sub], self._unit_normals(r_a[sub]),
                                              t_lp[near])
            res_near, chi_near = self._center_residual(r_a[sub], g[sub], h[sub], t_ref[near])
            res_ref[near] = np.where(chi_near, res_near, math.inf)
        out = []
        for n, stat in enumerate(stats):
            if res_ref[n] <= res_lp[n] and math.isfinite(res_ref[n]):
                out.append(NodeOutcome(True, float(res_ref[n]), t_ref[n], *stat[:4], False, *stat[4:]))
            elif math.isfinite(res_lp[n]):
                out.append(NodeOutcome(True, float(res_lp[n]), t_lp[n], *stat[:4], False, *stat[4:]))
            else:
                out.append(NodeOutcome(True, math.inf, t_lp[n], *stat[:4], False, *stat[4:]))
        return out

    def _motion_geometry(self, r_a: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        """For motion i at K centre rotations R_A (K, 3, 3): epipolar normals c = v x w and w = R_A u, both (K, 3, m).

        Components first, so that w is one matrix product over all correspondences and
        the cross and dot products are elementwise on contiguous rows.
        """
        m = self._u_t[i].shape[1]
        w = (r_a.reshape(-1, 3) @ self._u_t[i]).reshape(len(r_a), 3, m)
        return (r_a.reshape(-1, 9) @ self._cross_maps[i]).reshape(len(r_a), 3, m), w

    def _unit_normals(self, r_a: np.ndarray) -> np.ndarray:
        """Unit epipolar normals c_hat of every correspondence at K centre rotations, (K, M, 3)."""
        c_hat = []
        for i in range(len(self.rotation_b)):
            c, _ = self._motion_geometry(r_a[:, i], i)
            c_hat.append(c / np.maximum(np.sqrt(np.einsum("kcm,kcm->km", c, c)), 1e-300)[:, None])
        return np.concatenate(c_hat, axis=2).transpose(0, 2, 1)

    def _center_residual(
        self, r_a: np.ndarray, g: np.ndarray, h: np.ndarray, t_prime: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """L-inf residual and weak chirality at the centre rotations, for K cubes (as epipolar_residuals)."""
        t_a = np.einsum("knij,kj->kni", g, t_prime) + h
        worst = np.zeros(len(t_a))
        chiral = np.ones(len(t_a), bool)
        for i in range(len(self.rotation_b)):
            c, w = self._motion_geometry(r_a[:, i], i)
            t = t_a[:, i]
            denom = np.sqrt(np.einsum("kcm,kcm->km", c, c)) * np.linalg.norm(t, axis=1)[:, None]
            dot = np.abs(np.einsum("kcm,kc->km", c, t))
            # A vanishing c or t_A counts as the worst residual, pi/2, as in epipolar_residuals.
            ratio = np.divide(dot, denom, out=np.ones(denom.shape), where=denom > 1e-300)
            worst = np.maximum(worst, np.max(ratio, axis=1, initial=0.0))
            chiral &= np.all(t @ self._v_t[i] - np.einsum("kcm,kc->km", w, t) >= 0, axis=1)
        # asin is increasing: take it of the largest ratio only.
        return np.arcsin(np.minimum(worst, 1.0)), chiral

    def _select(
        self, r_a: np.ndarray, i: int, sigma: float, eps: float, psi: float
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None, tuple | None]:
        """Algorithm 1 for motion i and K cubes with centre rotations R_A (K, 3, 3): :func:`algorithm1.select_constraints`."""
        return select_constraints(r_a, self._u_t[i], self._v_t[i], self._cross_maps[i], sigma, eps, psi,
                                  self.max_constraints)

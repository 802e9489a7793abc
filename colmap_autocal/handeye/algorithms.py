"""Algorithms 1 and 2 of Heller, Havlena, Pajdla (PAMI 2016): the feasibility test of one rotation cube.

For a cube D of half-side sigma around the rotation vector R_bar and the current best
residual eps_min, :meth:`FeasibilityProblem.test_batch` decides whether some rotation
of D can have a residual below eps_min (Algorithm 2):

* Algorithm 1 (``_select``): per motion, the cone intersections of Sect. 5.2 are
  built for R_bar with the bands widened to eps_min + gamma_ij (Problem 4; gamma
  from :func:`geometry.widened_bands`, our derivation), the constraints selected
  and pre-tested in 2D, with one addition for narrow fields of view: other bases
  than the widest-aperture one.
* The LP of Problem 5 (lp.py) over t' decides feasibility; a cube it keeps goes to the
  first-order LP of first_order.py (ours: bands widened by second-order terms only, once a
  pyramid of Sect. 5.2 localizes a motion's t_A), which prunes far more on small cubes; then the rows of
  dilated.py (Algorithm 1 again for the true t_A, without the turn of t_A in its bands, then that turn once
  per motion: ours, for coarse cubes) and, on the cubes those keep, common_turn.py's (one turn for every
  motion, first order, lifted).  A feasible cube's t' is refined by Problem 6 (problem6.py) and gives a
  candidate.

The problem solved is Problem 1 restricted to weak chirality (geometry.py): every
correspondence has t_A . (v - R_A u) >= 0.  It is what selects one pyramid of
the two of Sect. 5.2; a pair whose pyramid cannot be told apart from its mirror
image over the whole cube gives no constraint.

Speed (bench/bench_handeye.py timing): the geometry of a batch of cubes is
vectorized over all correspondences of a motion (v x R_A u as one matrix product,
bands without trigonometry, components as separate arrays); an LP is skipped when a
known t' (the parent's, or any LP solution of the batch) satisfies all its rows,
which only ever proves feasibility.

One job (the test of a batch of cubes and its vectorized geometry), hence the length.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import highspy
import numpy as np

from colmap_autocal.handeye.common_turn import COLUMNS, common_turn_rows
from colmap_autocal.handeye.dilated import dilated_rows
from colmap_autocal.handeye.first_order import first_order_test, pyramid_axis, solve_rows_lp
from colmap_autocal.handeye.geometry import (
    EpipolarTerms,
    chirality_margin,
    cross3,
    cross_map,
    cube_rotation_radius,
    dot3,
    epipolar_terms,
    motion_axis_perturbation,
    residual_and_chirality,
    rotation_from_vector,
    widened_bands,
)
from colmap_autocal.handeye.lp import margin_lp_highs, solve_margin_lp
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.problem6 import refine_translations

MAX_CONSTRAINTS = 20  # s of Algorithm 1 (the paper's value)
CANDIDATE_FACTOR = 2  # pairs examined per motion: up to this times MAX_CONSTRAINTS
LP_TOLERANCE = 1e-9  # margin (normalized translation units) below which an LP counts as infeasible
REFINE_FACTOR = 2.0  # Problem 6 runs from starting points with a residual below this times eps_min
REFINE_PER_BATCH = 8  # and from at most this many per batch of cubes, the lowest residuals first
# The turned pyramids (dilated.py) cost a second Algorithm 1 per motion; at a half-side where they refute under
# DILATED_MIN_YIELD of the first DILATED_TRIAL cubes this process tested (robot_arm at 0.098: 20 of 19,544, where
# they tripled the level's time) the rest of that level goes without them.  Speed only: skipping a valid test is valid.
DILATED_TRIAL = 256
DILATED_MIN_YIELD = 0.01
COMMON_TURN_PER_MOTION = 8  # rows of common_turn.py per motion (planar, half-side 0.098: 64 of 100 refuted; 68 with 20)
SCREEN_SIZE = 48  # correspondences per motion of the screening test (speed only: both tests are valid relaxations)


@dataclass(frozen=True)
class NodeOutcome:
    """What Algorithm 2 found for one cube."""

    feasible: bool
    residual: float  # L-inf residual of the candidate (inf when there is none)
    t_prime: np.ndarray | None  # candidate t' (normalized units)
    constraints: int  # rows of the LP (0: no constraint, feasible by default)
    lp_solved: bool  # False when the cube's hint already satisfied the constraints
    lp_seconds: float  # CPU time of building and solving the LP
    highs_seconds: float  # CPU time inside HiGHS's run()
    pretest_rejected: bool  # infeasibility decided before any LP (2D pre-test or chirality)
    first_order_lps: int = 0  # LPs of first_order.py (their time is in lp_seconds and highs_seconds)



class FeasibilityProblem:
    """Problem 5 and 6 for the data of one calibration; picklable, sent once to each worker."""

    def __init__(
        self, data: HandEyeData, max_constraints: int = MAX_CONSTRAINTS, first_order: bool = True, screen: bool = True,
        dilated: bool = True, common_turn: bool = False,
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
        self.dilated = dilated  # and dilated.py's rows (pyramids of the true t_A, turned once per motion)
        # and, on the cubes those keep, common_turn.py's (one turn for all motions; off by default: design 5.5)
        self.common_turn = common_turn
        self._dilated_yield: dict[float, list[int]] = {}  # half-side -> [cubes tested, refuted] by dilated.py here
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
            self.screen = FeasibilityProblem(subset, max_constraints, first_order=False, screen=False, dilated=dilated,
                                             common_turn=common_turn)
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

    def _highs_of(self) -> highspy.Highs:
        """This process's HiGHS instance, made at the first call (not pickled)."""
        if self._highs is None:
            self._highs = margin_lp_highs()
        return self._highs

    def _solve_lp(self, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
        """:func:`lp.solve_margin_lp` on this process's HiGHS instance."""
        return solve_margin_lp(self._highs_of(), rows, rhs)

    def test(self, center: np.ndarray, sigma: float, eps: float, hint: np.ndarray | None = None) -> NodeOutcome:
        """Algorithm 2 for one cube of half-side sigma around ``center`` at eps_min = eps."""
        hints = None if hint is None else np.asarray(hint, float)[None]
        return self.test_batch(np.asarray(center, float)[None], sigma, eps, hints)[0]

    def test_batch(
        self, centers: np.ndarray, sigma: float, eps: float, hints: np.ndarray | None = None
    ) -> list[NodeOutcome]:
        """Algorithm 2 for K cubes of half-side sigma at eps_min = eps, vectorized over the cubes.

        ``hints`` (K, 3), NaN for none: a t' per cube (the parent's solution).  Any t'
        that satisfies a cube's constraints proves its LP feasible, and the LP is then
        not solved: the cube's hint is tried first, then the solution of every LP solved
        in the batch (siblings and neighbours share most of their feasible sets).
        """
        if self.screen is not None and eps < np.pi / 2:
            # Cubes the subset's test rejects are rejected (fewer rows: a relaxation); the others get the full test.
            outcomes = self.screen.test_batch(centers, sigma, eps, hints)
            kept = np.flatnonzero([o.feasible for o in outcomes])
            if len(kept):
                full = self._test(centers[kept], sigma, eps, None if hints is None else np.asarray(hints)[kept])
                for k, outcome in zip(kept, full):
                    outcomes[k] = outcome
            return outcomes
        return self._test(centers, sigma, eps, hints)

    def _test(self, centers: np.ndarray, sigma: float, eps: float, hints: np.ndarray | None) -> list[NodeOutcome]:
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

        if hints is not None and len(pending):
            pending = accept(pending, np.asarray(hints, float)[pending])
        while len(pending):
            k, pending = pending[0], pending[1:]
            start = time.thread_time()
            s, t_prime, own = self._solve_lp(rows[k][use[k]], rhs[k][use[k]])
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
                self._first_order(k, r_a[k], g[k], h[k], pyramids[k], eps, sigma, rows[k][use[k]], rhs[k][use[k]],
                                  outcomes, stats, found)
        if self.dilated:
            # After the first-order LP: on small cubes it refutes most of what Problem 5 keeps, and the turned
            # pyramids' yield gate then sees only what it leaves.
            self._dilated(r_a, g, h, psi, eps, sigma, rows, rhs, use, counts, outcomes, stats, found)
        if stats:
            idx = np.array(sorted(stats))
            for k, outcome in zip(idx, self._candidates(r_a, g, h, idx, found[idx], [stats[k] for k in idx], eps)):
                outcomes[k] = outcome
        return outcomes

    def _first_order(self, k, r_a, g, h, pyramids, eps, sigma, rows, rhs, outcomes, stats, found) -> None:
        """first_order.py's LP of cube k with Problem 5's rows: prunes the cube or gives it a t' when it has none."""
        start = time.thread_time()
        t0 = found[k] if np.all(np.isfinite(found[k])) else self._least_squares_t(r_a[None], g[None], h[None])[0]
        w = np.einsum("kab,kb->ka", r_a[self.motion], self.u)
        feasible, t_prime, lps, own = first_order_test(self._highs_of(), r_a, g, h, self.v, w, self.motion, pyramids,
                                                       eps, sigma, rows, rhs, t0, LP_TOLERANCE, self.beta)
        seconds = time.thread_time() - start
        count, solved, lp_s, highs_s = stats.pop(int(k), (len(rows), False, 0.0, 0.0))
        if not feasible:
            outcomes[k] = NodeOutcome(False, math.inf, None, count, solved, lp_s + seconds, highs_s + own, False, lps)
        elif np.all(np.isfinite(found[k])) or t_prime is not None:
            found[k] = found[k] if np.all(np.isfinite(found[k])) else t_prime
            stats[int(k)] = (count, solved, lp_s + seconds, highs_s + own, lps)

    def _dilated(self, r_a, g, h, psi, eps, sigma, rows, rhs, use, counts, outcomes, stats, found) -> None:
        """dilated.py's test of the cubes still kept: pyramids of the true t_A (``_select`` without the turn of
        t_A, sigma 0 in its bands and margins; its infeasibility proofs hold for the true t_A too), turned by
        r = sqrt(3) sigma once per motion, as rows on t' beside Problem 5's in one LP."""
        alive = np.array([k for k in range(len(r_a)) if outcomes[k] is None or outcomes[k].feasible], dtype=int)
        tried = self._dilated_yield.setdefault(float(sigma), [0, 0])
        if len(alive) == 0 or (tried[0] >= DILATED_TRIAL and tried[1] < DILATED_MIN_YIELD * tried[0]):
            return
        tried[0] += len(alive)
        start = time.thread_time()
        n = len(self.rotation_b)
        dead = np.zeros(len(alive), bool)
        on_t, on_h = [], []
        cones = np.zeros((len(alive), n, 3)), np.full((len(alive), n), -1.0)
        all_faces = [np.zeros((len(alive), 0, 3))] * n
        for i in range(n):
            infeasible, normals, use_i, _, region = self._select(r_a[alive, i], i, 0.0, eps, float(psi[i]))
            dead |= infeasible
            if region is None:
                continue
            faces = np.where(use_i[..., None], normals, 0.0)
            cones[0][:, i], cones[1][:, i], all_faces[i] = region[0], region[1], faces
            turned, valid = dilated_rows(*region, faces, cube_rotation_radius(sigma))  # (A, F + 4, 3) on x = G t' + h
            turned = np.where(valid[:, None, None], turned, np.nan)
            on_t.append(turned @ g[alive, i])
            on_h.append(-np.einsum("afc,ac->af", turned, h[alive, i]))
        on_t = np.concatenate(on_t, axis=1) if on_t else np.zeros((len(alive), 0, 3))
        on_h = np.concatenate(on_h, axis=1) if on_h else np.zeros((len(alive), 0))
        valid = np.isfinite(on_h)
        geometry_seconds = (time.thread_time() - start) / len(alive)
        for a, k in enumerate(alive):
            kept = stats.pop(int(k), (int(counts[k]), False, 0.0, 0.0))
            (count, solved, lp_s, highs_s), first_order_lps = kept[:4], kept[4:]  # (first-order LPs, when it ran)
            if dead[a]:
                outcomes[k] = NodeOutcome(False, math.inf, None, count, solved, lp_s + geometry_seconds, highs_s, True,
                                          *first_order_lps)
                tried[1] += 1
                continue
            extra_rows, extra_rhs = on_t[a][valid[a]].reshape(-1, 3), on_h[a][valid[a]].reshape(-1)
            known = found[k]
            if len(extra_rhs) == 0:
                if np.all(np.isfinite(known)):
                    stats[int(k)] = (count, solved, lp_s + geometry_seconds, highs_s, *first_order_lps)
                continue
            lp_start = time.thread_time()
            if np.all(np.isfinite(known)) and np.all(extra_rows @ known - extra_rhs >= 0):
                s, t_prime, own = 0.0, known, 0.0
            else:
                s, t_prime, own = self._solve_lp(np.vstack([rows[k][use[k]], extra_rows]),
                                                 np.concatenate([rhs[k][use[k]], extra_rhs]))
            if self.common_turn and s >= -LP_TOLERANCE:
                lifted, lifted_rhs = self._common_turn_rows(r_a[k], g[k], h[k], cones[0][a], cones[1][a], eps, sigma)
                base = np.vstack([rows[k][use[k]], extra_rows])
                mu, _, own_l = solve_rows_lp(self._highs_of(), np.vstack([np.pad(base, ((0, 0), (0, COLUMNS - 3))), lifted]),
                                             np.concatenate([rhs[k][use[k]], extra_rhs, lifted_rhs]))
                own += own_l
                if mu < -LP_TOLERANCE:
                    s = -math.inf
            seconds = lp_s + geometry_seconds + time.thread_time() - lp_start
            if s < -LP_TOLERANCE:
                outcomes[k] = NodeOutcome(False, math.inf, None, count + len(extra_rhs), True, seconds, highs_s + own,
                                          False, *first_order_lps)
                tried[1] += 1
            elif math.isfinite(s):
                found[k] = t_prime
                stats[int(k)] = (count + len(extra_rhs), True, seconds, highs_s + own, *first_order_lps)
            elif np.all(np.isfinite(known)):
                stats[int(k)] = (count, solved, seconds, highs_s + own, *first_order_lps)

    def _common_turn_rows(self, r_a, g, h, axis, cos_rho, eps, sigma) -> tuple[np.ndarray, np.ndarray]:
        """common_turn.py's rows of one cube, from the COMMON_TURN_PER_MOTION correspondences of each motion with the
        largest |v x R_A u| (the bands its remainder widens least; a subset is a relaxation too)."""
        w = np.einsum("kab,kb->ka", r_a[self.motion], self.u)
        strength = np.linalg.norm(np.cross(self.v, w), axis=1)
        pick = np.concatenate([a + np.argsort(-strength[a:b])[:COMMON_TURN_PER_MOTION]
                               for a, b in zip(self.bounds[:-1], self.bounds[1:]) if b > a])
        return common_turn_rows(r_a, g, h, self.v[pick], w[pick], self.motion[pick], axis, cos_rho, eps,
                                cube_rotation_radius(sigma))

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
        """Algorithm 1 for motion i and K cubes with centre rotations R_A (K, 3, 3).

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
        k_cubes, m = len(r_a), self._u_t[i].shape[1]
        none = (np.zeros(k_cubes, bool), None, np.zeros((k_cubes, 0), bool), None, None)
        if m < 2:
            return none
        c = (r_a.reshape(-1, 9) @ self._cross_maps[i]).reshape(k_cubes, 3, m)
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
            better = (count_far > count) & (count < self.max_constraints)
            j = np.where(better, far, j)
            cj_arr = np.where(better[:, None], cj_far, cj_arr)
            cos = np.where(better[:, None], cos_far, cos)
            meet = np.where(better[:, None], meet_far, meet)
            count = np.where(better, count_far, count)
            search = cos_far  # the next end is sought from the last one tried
        width = min(int(np.max(np.count_nonzero(meet, axis=1))), CANDIDATE_FACTOR * self.max_constraints)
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
        u_t, v_t = self._u_t[i], self._v_t[i]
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
        keep = ok_j & (np.cumsum(ok_j, axis=1) <= self.max_constraints)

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


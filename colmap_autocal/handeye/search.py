"""Globally optimal hand-eye calibration by branch and bound over rotations (Heller, Havlena, Pajdla, PAMI 2016).

:func:`solve_branch_and_bound` is Algorithm 3 of the paper: it subdivides the cube
[-pi, pi]^3 of rotation vectors breadth first.  A cube D of half-side sigma is kept
when the LP of Problem 5 is feasible for the current best residual eps_min
(Algorithms 1-2, algorithms.py; the LPs in lp.py, run by the worker processes of
pool.py).  A feasible LP's t' is refined by Problem 6 and gives a candidate solution.
The search stops when the cubes reach sigma_min: as in Algorithm 3, the children of
the last level tested (half-side <= sigma_min) are not tested themselves.

Beyond the paper: the start is polished by a local L-inf descent (a lower eps_min
prunes far more cubes), so is the search's best point; cubes are pruned at eps_min less
the certificate's tolerance (a better point by less than that is not needed), so a
search whose queue empties has proven that bound; otherwise the surviving cubes,
subdivided past sigma_min where an eps below the residual cannot refute them, give a
proven lower bound of the optimum (lower_bound.py).
The result is certified only when that bound meets the residual within
:func:`certificate_tolerance`: reaching sigma_min bounds the rotation's resolution,
not the residual's gap.
"""

from __future__ import annotations

import logging
import math
import numbers
import operator
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.algorithms import MAX_CONSTRAINTS, FeasibilityProblem, NodeOutcome
from colmap_autocal.handeye.axis_sets import AxisSets
from colmap_autocal.handeye.geometry import (
    cube_meets_ball,
    rotation_from_vector,
    signed_plane_angles,
    subdivide,
    transform_from,
    vector_from_rotation,
)
from colmap_autocal.handeye.lower_bound import gap_target, refined_lower_bound
from colmap_autocal.handeye.lp import quiet_highs, solve_minimax_step
from colmap_autocal.handeye.motions import HandEyeData
from colmap_autocal.handeye.outcome import hint_of, no_hints
from colmap_autocal.handeye.pool import Tester

logger = logging.getLogger(__name__)

SIGMA_MIN = 5e-4  # half-side; the paper's stopping criterion 2 sigma_min = 0.001 rad (Sect. 7)
# The certificate: residual - lower bound <= max(GAP_ABS_TOL, GAP_REL_TOL * residual).  The
# absolute floor is for noise-free data, whose optimum is 0 to rounding (1e-6 rad, 0.2 arc
# seconds, is far below any bearing's accuracy and above the LPs' 1e-9 tolerance).  The
# relative one: 1 % of the L-inf residual is far below that residual's own spread between
# noise draws, and reached by lower_bound.py in about 7 halvings of the gap.  Reaching sigma_min alone proves nothing about the gap: the
# band widening gamma_ij of the last cubes (Problem 4) is of the order of sqrt(3) sigma
# (1 + ||beta_i|| / sin phi), often larger than the residual itself.
GAP_ABS_TOL = 1e-6
GAP_REL_TOL = 1e-2
AXIS_YIELD = 0.01  # share of a level's cubes the axis sets must refute to be used at the next level (speed only)
LOWER_BOUND_MIN_SECONDS = 5.0  # wall time the lower bound may always take (search.py, lower_bound.py)


@dataclass(frozen=True)
class LevelStats:
    """One level of Algorithm 3: cubes of half-side sigma."""

    sigma: float
    cubes: int
    feasible: int
    lps: int
    pretest_rejected: int
    eps_after: float
    seconds: float = 0.0  # wall time of the level
    axis_rejected: int = 0  # cubes of the level refuted by the motions' axis sets (axis_sets.py), not in ``cubes``
    axis_seconds: float = 0.0  # wall time of the axis sets at this level (in ``seconds``)


@dataclass(frozen=True)
class SearchProgress:
    """Where the search is, for a display: the level being tested and a projection of the time left."""

    sigma: float  # half-side of the level's cubes
    level_done: int  # cubes of this level tested so far
    level_cubes: int
    eps: float  # best residual so far (rad)
    seconds: float  # since the search started
    projected_seconds: float  # time left for the levels down to sigma_min (projected_seconds_left), lower bound not included
    max_seconds: float | None  # the search's time limit


def projected_seconds_left(level_seconds: float, done: int, cubes: int, feasible: int, sigma: float,
                           sigma_min: float) -> float:
    """Seconds the search needs for the rest of this level and the levels after it, down to ``sigma_min``.

    A projection, not a bound: each later level is 8x the survivors of the one before, at this
    level's survival rate ``feasible / done`` and its time per cube.  The lower bound's
    subdivision (lower_bound.py) comes after and is not included.
    """
    if done <= 0:
        return math.inf
    per_cube = level_seconds / done
    left = (cubes - done) * per_cube
    survivors = cubes * feasible / done
    while sigma / 2 > sigma_min:
        sigma /= 2
        left += 8 * survivors * per_cube
        survivors *= 8 * feasible / done
    return left


@dataclass(frozen=True)
class HandEyeResult:
    """Result of the search; translations in robot units."""

    cam_from_gripper: np.ndarray  # (4, 4) X
    residual_linf_rad: float  # Problem 1 objective at X
    lower_bound_rad: float  # certified: no rotation has a residual below this (0 when not computed)
    nodes: int  # cubes processed
    seconds: float
    certified: bool  # reached sigma_min (or emptied the queue) and gap_rad <= gap_tolerance_rad
    stopped_by: str  # what stopped the search: "sigma_min", "no_cube_left", "node_limit", "time_limit"
    sigma_min: float
    initial_residual_rad: float  # eps_min the search started from (the start after its local descent)
    lps: int
    lp_seconds: float  # total CPU time in the LPs (building + solving), all workers
    highs_seconds: float  # of which inside HiGHS's run()
    workers: int
    levels: tuple[LevelStats, ...] = ()
    baselines: tuple = field(default=())  # BaselineResult, when asked
    lower_bound_seconds: float = 0.0  # wall time of the certificate's lower bound (included in seconds)
    lower_bound_lps: int = 0  # LPs of the lower bound (not in lps)
    gap_tolerance_rad: float = GAP_ABS_TOL  # the certificate's tolerance on gap_rad (certificate_tolerance)
    stop_reason: str = ""  # one sentence: what stopped the search, the gap and whether it closed
    axis_rejected: int = 0  # cubes refuted by the axis sets before any LP (not in nodes)
    axis_cell_tests: int = 0  # cells of the axis sets tested (axis_sets.py)
    axis_seconds: float = 0.0  # wall time of the axis sets (in seconds)

    @property
    def gap_rad(self) -> float:
        return self.residual_linf_rad - self.lower_bound_rad



def certificate_tolerance(residual: float) -> float:
    """The largest gap (rad) that certifies a residual: max(GAP_ABS_TOL, GAP_REL_TOL * residual)."""
    return max(GAP_ABS_TOL, GAP_REL_TOL * residual)


def certificate_verdict(stopped_by: str, residual: float, lower_bound: float) -> tuple[bool, str]:
    """(certified, stop_reason): the search reached its resolution and the gap closed to its tolerance.

    A node or time limit leaves cubes untested, so no lower bound holds beyond 0;
    at sigma_min (or with no cube left) the proven lower bound (lower_bound.py) holds, and the
    result is certified only when residual - lower_bound <= :func:`certificate_tolerance`.
    """
    gap, tolerance = residual - lower_bound, certificate_tolerance(residual)
    figures = f"gap {gap:.3g} rad (residual {residual:.6g}, lower bound {lower_bound:.6g}), tolerance {tolerance:.3g} rad"
    if stopped_by not in ("sigma_min", "no_cube_left"):
        return False, f"stopped by {stopped_by} before reaching sigma_min: {figures}"
    if gap <= tolerance:
        return True, f"resolution reached ({stopped_by}), gap closed: {figures}"
    return False, f"resolution reached ({stopped_by}), gap not closed: {figures}"


def check_search_options(sigma_min: float, workers: int | None, max_seconds: float | None) -> tuple[float, int]:
    """(sigma_min, workers) of a search, or an AutocalError naming the bad option.

    sigma_min must be finite and > 0 (else the subdivision never stops), max_seconds
    None or finite and > 0, workers None (one per CPU) or an integer >= 1; more
    workers than CPUs only contend, so a larger request is capped with a warning.
    """
    if not _positive_real(sigma_min):
        raise AutocalError(f"sigma_min must be a finite number > 0 (rad), got {sigma_min!r}")
    if max_seconds is not None and not _positive_real(max_seconds):
        raise AutocalError(f"max_seconds must be a finite number > 0 or None (no limit), got {max_seconds!r}")
    cpus = os.cpu_count() or 1
    if workers is None:
        return float(sigma_min), cpus
    try:
        count = operator.index(workers)
    except TypeError:
        raise AutocalError(f"workers must be an integer >= 1, got {workers!r}") from None
    if count < 1:
        raise AutocalError(f"workers must be at least 1, got {count}")
    if count > cpus:
        logger.warning("workers=%d capped at the %d CPU(s) of this machine", count, cpus)
        count = cpus
    return float(sigma_min), count


def _positive_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@threadpool_limits.wrap(limits=1, user_api="blas")  # small matrix products: threads only contend (workers too)
def solve_branch_and_bound(
    data: HandEyeData,
    *,
    initial: np.ndarray | None = None,
    sigma_min: float = SIGMA_MIN,
    workers: int | None = None,
    max_nodes: int | None = None,
    max_seconds: float | None = None,
    max_constraints: int = MAX_CONSTRAINTS,
    lower_bound: bool = True,
    root_center: np.ndarray | None = None,
    root_half_side: float = math.pi,
    first_order: bool = True,
    screen: bool = True,
    coupled: bool = True,
    dilated: bool = True,
    common_turn: bool = False,
    axis_sets: bool = True,
    progress: Callable[[SearchProgress], None] | None = None,
) -> HandEyeResult:
    """Algorithm 3 from the start ``initial`` (a cam_from_gripper, e.g. the best OpenCV baseline).

    eps_min starts at the residual of ``initial`` after a local L-inf descent when it
    satisfies weak chirality, otherwise at pi/2 (no pruning until the search finds a
    candidate).  The search covers the cube of rotation vectors of half-side
    ``root_half_side`` around ``root_center`` (default: [-pi, pi]^3, all rotations);
    a smaller one is a prior on R_X and the certificate then holds inside it only.
    ``max_seconds`` None is no time limit; bad options are an AutocalError
    (:func:`check_search_options`).  ``first_order`` False tests Problem 5 alone, without the
    first-order LP of first_order.py, ``coupled`` False without coupled.py's, ``screen`` False without the
    screening test (algorithms.py), ``dilated`` False without the turned pyramids of dilated.py, ``common_turn``
    True with coupled.py's LP on the cones of those (one turn for all motions; off by default: about even in
    time on the coarse cubes, and its lower-bound steps can overrun their budget), ``axis_sets`` False without the
    test of whole levels by the motions' axis sets (axis_sets.py): all for comparison.
    ``progress`` (if given) is called with a :class:`SearchProgress` after each batch of cubes.
    """
    sigma_min, workers = check_search_options(sigma_min, workers, max_seconds)
    start_time = time.perf_counter()
    problem = FeasibilityProblem(data, max_constraints, first_order, screen, coupled, dilated, common_turn)
    best_rotation, best_t, eps = np.eye(3), np.zeros(3), math.pi / 2
    if initial is not None:
        r0 = np.asarray(initial, float)[:3, :3]
        t0 = -r0.T @ np.asarray(initial, float)[:3, 3] / problem.unit
        residual, chiral = problem.residuals(r0, t0)
        if chiral:
            # A local L-inf descent first: a lower eps_min prunes far more cubes.
            best_rotation, best_t, eps = _polish(problem, r0, t0, residual)
        else:
            logger.info("the starting solution violates chirality; starting from eps = pi/2")
    initial_eps = eps
    logger.info("hand-eye search: %d motions, %d correspondences, eps_min %.6g, %d worker(s)",
                data.num_motions, data.num_correspondences, eps, workers)

    state = dict(eps=eps, rotation=best_rotation, t=best_t, nodes=0, lps=0, lp_s=0.0, highs_s=0.0)
    stopped_by = "sigma_min"

    def over_limit() -> str | None:
        if max_nodes is not None and state["nodes"] >= max_nodes:
            return "node_limit"
        if max_seconds is not None and time.perf_counter() - start_time >= max_seconds:
            return "time_limit"
        return None

    def pruning_eps() -> float:
        # The certificate's target from the start: at eps_min itself the cubes around a flat optimum survive until
        # the relaxations' gap is below what the lower bound must then close anyway.
        eps_min = state["eps"]
        return gap_target(eps_min, certificate_tolerance(eps_min)) if eps_min < math.pi / 2 else eps_min

    centers = np.zeros((1, 3)) if root_center is None else np.asarray(root_center, float).reshape(1, 3)
    sigma = float(root_half_side)
    hints = no_hints(1)
    levels: list[LevelStats] = []
    survivors = centers
    tester = Tester(problem, workers)
    axes = None
    if axis_sets:
        axes = AxisSets(problem, lambda i, centers, radius, eps, witness: tester.test_cells(i, centers, radius, eps,
                                                                                        max_constraints, witness))
    axis_rejected, productive = 0, False
    try:
        while True:
            level_start = time.perf_counter()
            level_axis_rejected, axis_seconds = 0, 0.0
            if axes is not None and axes.active and over_limit() is None:  # the cells' refinement is not cut short
                before = axes.seconds
                keep = axes.prune(centers, sigma, pruning_eps())
                level_axis_rejected, axis_seconds = int(np.count_nonzero(~keep)), axes.seconds - before
                axis_rejected += level_axis_rejected
                centers, hints = centers[keep], hints[keep]
            feasible = np.zeros(len(centers), bool)
            solutions = hints.copy()  # each cube's t' and t' box for its children (outcome.hint_of)
            level_lps = level_pre = level_done = 0

            def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
                nonlocal level_lps, level_pre, level_done
                for k, outcome in zip(range(sl.start, sl.stop), outcomes):
                    feasible[k] = outcome.feasible
                    solutions[k] = hint_of(outcome, hints[k])
                    state["nodes"] += 1
                    if outcome.lps:
                        level_lps += outcome.lps
                        state["lps"] += outcome.lps
                        state["lp_s"] += outcome.lp_seconds
                        state["highs_s"] += outcome.highs_seconds
                    level_pre += outcome.pretest_rejected
                    if outcome.t_prime is not None and outcome.residual < state["eps"]:
                        state.update(eps=outcome.residual, rotation=rotation_from_vector(centers[k]), t=outcome.t_prime)
                level_done += len(outcomes)
                if progress is not None:
                    now = time.perf_counter()
                    progress(SearchProgress(
                        sigma, level_done, len(centers), state["eps"], now - start_time,
                        projected_seconds_left(now - level_start, level_done, len(centers), int(feasible.sum()), sigma,
                                               sigma_min),
                        max_seconds))

            tester.run(centers, hints, sigma, pruning_eps, on_done, lambda: over_limit() is not None,
                       None if max_seconds is None else lambda: max_seconds - (time.perf_counter() - start_time))
            limit = over_limit()
            levels.append(LevelStats(sigma, len(centers), int(feasible.sum()), level_lps, level_pre, state["eps"],
                                     time.perf_counter() - level_start, level_axis_rejected, axis_seconds))
            logger.info("sigma %.3g: %d cubes (%d more refuted by the axis sets), %d feasible, %d LPs, eps_min %.6g",
                        sigma, len(centers), level_axis_rejected, feasible.sum(), level_lps, state["eps"])
            if limit is not None:
                stopped_by = limit
                break
            if axes is not None and axes.active:
                # Speed only (fewer tests are never invalid): once the axis sets have refuted a share AXIS_YIELD of a
                # level, a level where they refute less ends them (their cells would be refined for nothing).
                enough = level_axis_rejected >= AXIS_YIELD * (len(centers) + level_axis_rejected)
                axes.active = enough or not productive
                productive |= enough
            survivors = centers[feasible]
            # Children are first tried with their parent's t', else with the incumbent's.
            known = solutions[feasible]
            known[np.isnan(known[:, 0]), :3] = state["t"]
            if len(survivors) == 0:
                stopped_by = "no_cube_left"
                break
            if sigma / 2 <= sigma_min:
                # Algorithm 3 stops when the cubes reach sigma_min: the children of the
                # survivors are not tested (at sigma_min they would be the largest level by far).
                break
            centers = subdivide(survivors, sigma)
            hints = np.repeat(known, 8, axis=0)
            sigma /= 2
            inside = cube_meets_ball(centers, sigma)
            centers, hints = centers[inside], hints[inside]

        rotation, t_prime, residual = _polish(problem, state["rotation"], state["t"], state["eps"])
        bound, bound_seconds, bound_lps = 0.0, 0.0, 0
        if stopped_by == "no_cube_left":  # proven by the search itself, asked for or not
            bound = pruning_eps()
        elif lower_bound and stopped_by == "sigma_min":
            # The certificate may take as long as the search did, and at least LOWER_BOUND_MIN_SECONDS:
            # a search of a fraction of a second leaves too little time to subdivide anything.
            budget = max(time.perf_counter() - start_time, LOWER_BOUND_MIN_SECONDS)
            if max_seconds is not None:  # the user's time limit covers the certificate too
                budget = min(budget, max(max_seconds - (time.perf_counter() - start_time), 0.0))
            bound_start = time.perf_counter()
            proof = refined_lower_bound(tester, survivors, known, sigma, residual, certificate_tolerance, budget,
                                        vector_from_rotation(rotation))
            bound, bound_lps = proof.bound, proof.lps
            bound_seconds = time.perf_counter() - bound_start
            logger.info("lower bound %.6g of residual %.6g: %d cube tests down to half-side %.3g in %.1f s",
                        bound, residual, proof.tests, proof.finest_sigma, bound_seconds)
            if proof.residual < residual:
                # The subdivision met a better point than the search: polish it (the bound stands).
                rotation, t_prime, residual = _polish(problem, proof.rotation, proof.t_prime, proof.residual)
    finally:
        tester.close()
    t_x = -rotation @ t_prime * problem.unit
    certified, stop_reason = certificate_verdict(stopped_by, residual, min(bound, residual))
    if not certified:
        logger.warning("hand-eye search not certified: %s", stop_reason)
    return HandEyeResult(
        cam_from_gripper=transform_from(rotation, t_x),
        residual_linf_rad=residual,
        lower_bound_rad=min(bound, residual),
        nodes=state["nodes"],
        seconds=time.perf_counter() - start_time,
        certified=certified,
        stopped_by=stopped_by,
        sigma_min=sigma_min,
        initial_residual_rad=initial_eps,
        lps=state["lps"],
        lp_seconds=state["lp_s"],
        highs_seconds=state["highs_s"],
        workers=workers,
        levels=tuple(levels),
        lower_bound_seconds=bound_seconds,
        lower_bound_lps=bound_lps,
        gap_tolerance_rad=certificate_tolerance(residual),
        stop_reason=stop_reason,
        axis_rejected=axis_rejected,
        axis_cell_tests=0 if axes is None else axes.cell_tests,
        axis_seconds=0.0 if axes is None else axes.seconds,
    )


def _polish(problem: FeasibilityProblem, rotation: np.ndarray, t_prime: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Local L-inf descent on (R_X, t') from the search's best point (sequential LP with a trust region).

    It only lowers the upper bound: the certificate does not depend on it.  Keeps
    weak chirality.  Returns (R_X, t', residual).
    """
    residual, chiral = problem.residuals(rotation, t_prime)
    if not chiral:
        return rotation, t_prime, eps
    x = np.concatenate([np.zeros(3), t_prime])

    def signed(xx: np.ndarray) -> np.ndarray:
        return signed_plane_angles(problem.terms(rotation_from_vector(xx[:3]) @ rotation, xx[3:]))

    radius = 1e-2
    highs = quiet_highs()
    for _ in range(40):
        e0 = signed(x)
        jac = np.empty((len(e0), 6))
        for k in range(6):
            step = np.zeros(6)
            step[k] = 1e-7
            jac[:, k] = (signed(x + step) - signed(x - step)) / 2e-7
        # min z  s.t.  -z <= e0 + J dx <= z,  |dx| <= radius.  Within the trust region row k
        # moves by at most |J_k|_1 radius: rows that stay below the largest guaranteed value
        # can never bind, and dropping them leaves the LP's optimum unchanged.
        reach = np.abs(jac).sum(axis=1) * radius
        binding = np.abs(e0) + reach >= np.max(np.abs(e0) - reach)
        dx = solve_minimax_step(highs, e0[binding], jac[binding], radius)
        if dx is None:
            break
        candidate = x + dx
        r_new = rotation_from_vector(candidate[:3]) @ rotation
        res_new, chiral_new = problem.residuals(r_new, candidate[3:])
        if chiral_new and res_new < residual - 1e-15:
            gain = residual - res_new
            x, residual = candidate, res_new
            radius = min(radius * 2, 0.1)
            if gain < 1e-12:
                break
        else:
            radius /= 4
            if radius < 1e-12:
                break
    final_rotation = rotation_from_vector(x[:3]) @ rotation
    if residual <= eps:
        return final_rotation, x[3:], residual
    return rotation, t_prime, eps

"""The certificate's lower bound of the hand-eye branch and bound (Heller, Havlena, Pajdla, PAMI 2016).

Algorithm 3 stops at sigma_min, where the band widening gamma_ij of Problem 4 (of the
order of sqrt(3) sigma (1 + ||beta_i|| / sin phi)) is often larger than the residual
itself: no eps > 0 can be refuted on cubes of that size, and a bisection over them
proves nothing.  :func:`refined_lower_bound` keeps subdividing, past sigma_min, only
the cubes that an eps below the residual cannot refute.

Why it is valid: a cube refuted by Algorithm 2 at eps (Problem 5 infeasible, a
relaxation of Problem 3) holds no rotation with a residual <= eps, and every cube
pruned by the search was refuted at an eps_min >= the final residual.  The leaves
(refuted or not) always tile the survivors of the search, so min over the leaves of
the eps each was refuted at bounds the residual of every rotation from below.

Why it is fast: near a sharp L-inf minimum f*, the cubes of half-side sigma not refuted
at f* - Delta lie where f <= f* - Delta + gamma(sigma); the region shrinks with sigma and
is empty once gamma(sigma) < Delta, so the leaves stay few, level after level.  With
coupled.py's relaxation the widening is second order in sigma near the optimum: on the timing
task most survivors of the search are refuted at the final target (1 % below the residual) as
they are, so the bound tries that target first, on every cube once, before its schedule.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from colmap_autocal.handeye.algorithms import NodeOutcome
from colmap_autocal.handeye.geometry import rotation_from_vector, subdivide
from colmap_autocal.handeye.outcome import HINT_WIDTH, hint_of
from colmap_autocal.handeye.pool import Tester

logger = logging.getLogger(__name__)

SIGMA_FLOOR = 1e-9  # rad: finer cubes are below the LPs' 1e-9 tolerance; a leaf feasible here ends the bound
MAX_LEAVES = 2_000_000  # memory guard: a bound that needs more leaves stops at the last proven value


@dataclass(frozen=True)
class LowerBound:
    """What :func:`refined_lower_bound` proved, and the best point it met on the way."""

    bound: float  # no rotation has a residual below this
    lps: int
    tests: int  # cube tests, all levels
    finest_sigma: float  # smallest half-side reached
    residual: float  # best candidate residual seen (inf: none below the incumbent)
    rotation: np.ndarray | None  # its R_X
    t_prime: np.ndarray | None  # its t' (normalized units)


def gap_target(residual: float, tolerance: float) -> float:
    """residual - tolerance, a hair inside it, so that residual - target <= tolerance survives rounding."""
    return residual - tolerance * (1 - 1e-9)


def next_target(lower: float, residual: float, tolerance: float) -> float:
    """The next eps to refute: half the residual from 0, then residual - tolerance (never above it).

    The first target gives a bound of half the residual early, should the budget end the rest.  After it the
    final target at once: the coupled relaxation's gap closes at second order in the cubes' size, so the
    intermediate targets of a finer schedule (5/8, 23/32, ... of the residual) mostly tested the same leaves
    again (sample_scenes/robot_arm: 4,504 cube tests and 44 s for 99 % of the residual with them, 1,777 and
    19 s without, 2 workers at load 2.5).
    """
    if lower > 0:
        return gap_target(residual, tolerance)
    return min(residual / 2, gap_target(residual, tolerance))


def refined_lower_bound(
    tester: Tester,
    cubes: np.ndarray,
    hints: np.ndarray,
    sigma: float,
    residual: float,
    tolerance_of,
    budget_seconds: float,
    incumbent: np.ndarray | None = None,
) -> LowerBound:
    """Largest proven eps at which every point of the surviving ``cubes`` (half-side sigma) is refuted.

    First a probe: every cube is tested once at the final target, residual - ``tolerance_of(residual)``;
    the cubes it refutes are done (with coupled.py's LP, most of them near the optimum).  Then targets
    from :func:`next_target`; for each, the leaves not yet refuted at it are tested at it, the largest
    first; a leaf found feasible is replaced by its 8 children (hint: its t'), which inherit its proven
    bound.  When all leaves are refuted at the target, the bound becomes the target and the next one
    is tried, until residual - bound <= ``tolerance_of(residual)``, ``budget_seconds``, SIGMA_FLOOR or
    MAX_LEAVES.  A candidate better than ``residual`` lowers the residual (and the targets).  Leaves
    are taken nearest to the ``incumbent`` rotation vector first, where the feasible ones cluster.
    """
    deadline = time.perf_counter() + budget_seconds
    centers, leaf_hints = np.asarray(cubes, float), np.asarray(hints, float)
    leaf_hints = np.pad(leaf_hints, ((0, 0), (0, HINT_WIDTH - leaf_hints.shape[1])), constant_values=np.nan)
    if incumbent is not None and len(centers):
        order = np.argsort(np.linalg.norm(centers - incumbent, axis=1), kind="stable")
        centers, leaf_hints = centers[order], leaf_hints[order]
    sigmas = np.full(len(centers), float(sigma))
    refuted = np.zeros(len(centers))  # largest eps at which each leaf was refuted
    best = dict(residual=residual, rotation=None, t=None)
    counts = dict(lps=0, tests=0)

    def test(group: np.ndarray, s: float, target: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tested, feasible, t' or NaN) of the leaves ``group`` (half-side s) at eps = target, until the deadline."""
        tested, feasible = np.zeros(len(group), bool), np.zeros(len(group), bool)
        solutions = leaf_hints[group].copy()  # t' (the leaf's own when the test gives none) and box (hint_of)

        def on_done(sl: slice, outcomes: list[NodeOutcome]) -> None:
            for n, outcome in zip(range(sl.start, sl.stop), outcomes):
                counts["tests"] += 1
                counts["lps"] += outcome.lps
                tested[n], feasible[n] = True, outcome.feasible
                solutions[n] = hint_of(outcome, solutions[n])
                if np.isnan(solutions[n, 0]):
                    solutions[n, :3] = leaf_hints[group[n], :3]
                if outcome.t_prime is not None:
                    if outcome.residual < best["residual"]:
                        best.update(residual=outcome.residual, rotation=rotation_from_vector(centers[group[n]]),
                                    t=outcome.t_prime)

        tester.run(centers[group], leaf_hints[group], s, lambda: target, on_done, lambda: time.perf_counter() > deadline,
                   lambda: deadline - time.perf_counter())
        return tested, feasible, solutions

    if len(centers):
        final = gap_target(residual, tolerance_of(residual))
        tested, feasible, solutions = test(np.arange(len(centers)), float(sigma), final)
        refuted[tested & ~feasible] = final
        leaf_hints = solutions
    lower = float(np.min(refuted, initial=residual))
    finest = float(sigma)
    while residual - lower > tolerance_of(residual) and time.perf_counter() <= deadline:
        target = next_target(lower, residual, tolerance_of(residual))
        if target <= lower:
            break  # no progress left in floating point
        reached = True
        while reached:
            todo = np.flatnonzero(refuted < target)
            if len(todo) == 0:
                break
            s = float(np.max(sigmas[todo]))
            group = todo[sigmas[todo] == s]
            _, feasible, solutions = test(group, s, target)
            if time.perf_counter() > deadline:
                reached = False
                logger.info("lower bound stopped by its time budget at %.6g (target %.6g)", lower, target)
                break
            refuted[group[~feasible]] = np.maximum(refuted[group[~feasible]], target)
            split = group[feasible]
            if len(split) == 0:
                continue
            if s / 2 < SIGMA_FLOOR or len(centers) + 7 * len(split) > MAX_LEAVES:
                reached = False
                logger.info("lower bound stopped at %.6g: %d leaves of half-side %.3g feasible at %.6g",
                            lower, len(split), s, target)
                break
            known = solutions[feasible]
            keep = np.ones(len(centers), bool)
            keep[split] = False
            centers = np.concatenate([centers[keep], subdivide(centers[split], s)])
            leaf_hints = np.concatenate([leaf_hints[keep], np.repeat(known, 8, axis=0)])
            refuted = np.concatenate([refuted[keep], np.repeat(refuted[split], 8)])
            sigmas = np.concatenate([sigmas[keep], np.full(8 * len(split), s / 2)])
            finest = min(finest, s / 2)
            if best["residual"] < residual:
                residual = best["residual"]
                if target >= residual - tolerance_of(residual):
                    break  # the target is no longer below the residual by the tolerance: retarget
        if not reached:
            break
        if np.all(refuted >= target):
            lower = float(np.min(refuted))
            logger.debug("lower bound %.6g proven on %d leaves (finest half-side %.3g)", lower, len(centers), finest)
    return LowerBound(min(lower, residual), counts["lps"], counts["tests"], finest,
                      best["residual"] if best["rotation"] is not None else math.inf, best["rotation"], best["t"])

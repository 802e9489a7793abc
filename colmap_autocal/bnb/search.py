"""Generic best-first branch and bound over axis-aligned boxes (Sect. 4).

The problem supplies one function, ``bound(lower, upper) -> NodeBound``: a valid
lower bound of the objective over the box (condition L1) and, when it has one, a
point of the box with its true objective value (an upper bound), and optionally a
smaller box that still holds every point of the box whose objective is below the
problem's incumbent (bounds tightening): the search then splits that one.  It keeps
open boxes in a priority queue by lower bound, splits the most promising one in
two along its longest edge, prunes boxes whose lower bound cannot beat the
incumbent by more than the tolerance, and stops when the gap between the incumbent
and the lowest open lower bound is within tolerance (certified) or a limit is hit
(not certified, with the gap reached).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeBound:
    """What the problem says about one box."""

    lower_bound: float  # <= min of the objective over the box; +inf if the box is infeasible
    point: np.ndarray | None = None  # a feasible point of the box, if any
    value: float = math.inf  # the true objective at ``point``
    solver_seconds: float = 0.0  # time spent inside the conic solver(s) for this node
    # Optional tightened box inside [lower, upper]: every point of the box left out has
    # an objective no lower than the incumbent the problem knew (so ``lower_bound``
    # must hold for min(objective, that incumbent) over the whole box).
    box_lower: np.ndarray | None = None
    box_upper: np.ndarray | None = None


@dataclass(frozen=True)
class Progress:
    nodes: int
    lower_bound: float
    upper_bound: float
    open_boxes: int  # boxes in the queue, some of which the incumbent may since have closed
    seconds: float


@dataclass(frozen=True)
class BnBResult:
    x: np.ndarray | None  # the incumbent (None if no feasible point was ever found)
    upper_bound: float  # objective at x
    lower_bound: float  # lowest lower bound over the boxes still open (== upper if closed)
    nodes: int  # number of boxes bounded
    seconds: float
    solver_seconds: float  # sum of NodeBound.solver_seconds
    certified: bool
    stop_reason: str  # "gap", "infeasible", "node_limit", "time_limit"
    history: tuple[Progress, ...] = field(default=())  # convergence, for plots

    @property
    def gap(self) -> float:
        return self.upper_bound - self.lower_bound


BoundFunction = Callable[[np.ndarray, np.ndarray], NodeBound]


def within_tolerance(lower: float, upper: float, abs_gap: float, rel_gap: float) -> bool:
    """True when ``upper - lower`` is within the absolute or the relative tolerance."""
    if not math.isfinite(upper):
        return False
    gap = upper - lower
    return gap <= abs_gap or gap <= rel_gap * abs(upper)


def split_longest_edge(lower: np.ndarray, upper: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Bisect a box across its longest edge."""
    axis = int(np.argmax(upper - lower))
    middle = 0.5 * (lower[axis] + upper[axis])
    left_upper = upper.copy()
    left_upper[axis] = middle
    right_lower = lower.copy()
    right_lower[axis] = middle
    return (lower, left_upper), (right_lower, upper)


def branch_and_bound(
    bound: BoundFunction,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    abs_gap: float = 1e-7,
    rel_gap: float = 0.0,
    max_nodes: int = 100_000,
    max_seconds: float = math.inf,
    incumbent: tuple[np.ndarray, float] | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> BnBResult:
    """Minimize over the box [lower, upper] to within ``abs_gap`` or ``rel_gap``.

    ``incumbent`` is an optional known feasible point and its value (a starting
    upper bound).  The result is ``certified`` only when the gap closed.
    """
    start = time.perf_counter()
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    best_x, best_value = (None, math.inf) if incumbent is None else (np.asarray(incumbent[0]), float(incumbent[1]))
    tie = itertools.count()
    queue: list[tuple[float, int, np.ndarray, np.ndarray]] = []
    nodes = 0
    solver_seconds = 0.0
    history: list[Progress] = []
    # Lowest lower bound of the boxes closed within tolerance: the certificate's lower
    # bound is min(open, closed), not the incumbent itself.
    closed_lower = math.inf

    def evaluate(box_lower: np.ndarray, box_upper: np.ndarray) -> None:
        nonlocal nodes, solver_seconds, best_x, best_value, closed_lower
        node = bound(box_lower, box_upper)
        nodes += 1
        solver_seconds += node.solver_seconds
        if node.point is not None and node.value < best_value:
            best_x, best_value = np.asarray(node.point, dtype=float), float(node.value)
        # A NaN bound (solver failure) proves nothing: keep the box open at -inf.
        node_lower = -math.inf if math.isnan(node.lower_bound) else node.lower_bound
        if node_lower == math.inf:
            return
        if within_tolerance(node_lower, best_value, abs_gap, rel_gap):
            closed_lower = min(closed_lower, node_lower)
            return
        if node.box_lower is not None and node.box_upper is not None:
            box_lower = np.maximum(box_lower, np.asarray(node.box_lower, dtype=float))
            box_upper = np.minimum(box_upper, np.asarray(node.box_upper, dtype=float))
        heapq.heappush(queue, (node_lower, next(tie), box_lower, box_upper))

    def snapshot() -> Progress:
        open_lower = queue[0][0] if queue else math.inf
        lowest = min(open_lower, closed_lower, best_value)
        return Progress(nodes, lowest, best_value, len(queue), time.perf_counter() - start)

    evaluate(lower, upper)
    stop_reason = "gap"
    while True:
        if not queue:
            stop_reason = "gap" if best_x is not None else "infeasible"
            break
        state = snapshot()
        history.append(state)
        if progress is not None:
            progress(state)
        if within_tolerance(state.lower_bound, best_value, abs_gap, rel_gap):
            stop_reason = "gap"
            break
        if nodes >= max_nodes:
            stop_reason = "node_limit"
            break
        if time.perf_counter() - start >= max_seconds:
            stop_reason = "time_limit"
            break
        _, _, box_lower, box_upper = heapq.heappop(queue)
        for child_lower, child_upper in split_longest_edge(box_lower, box_upper):
            evaluate(child_lower, child_upper)

    final = snapshot()
    history.append(final)
    certified = stop_reason == "gap" and best_x is not None
    logger.info(
        "branch and bound: %s after %d nodes, %.3f s, lower %.6g upper %.6g",
        stop_reason, nodes, final.seconds, final.lower_bound, best_value,
    )
    return BnBResult(
        x=best_x,
        upper_bound=best_value,
        lower_bound=final.lower_bound,
        nodes=nodes,
        seconds=final.seconds,
        solver_seconds=solver_seconds,
        certified=certified,
        stop_reason=stop_reason,
        history=tuple(history),
    )

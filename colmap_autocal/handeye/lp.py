"""The HiGHS linear programs of the hand-eye branch and bound (Heller, Havlena, Pajdla, PAMI 2016).

Two LPs, both tiny and solved thousands of times:

* :func:`solve_margin_lp`, the feasibility LP of Problem 5 (Sect. 5.2) in t':
  max s subject to n_f . t' - s >= b_f, s <= 1; the cube is feasible when s >= 0.
  It goes to HiGHS as arrays, without a HighsLp object: filling a HighsLp
  attribute by attribute cost more than the solve.
* :func:`solve_minimax_step`, one step of the local L-inf descent that polishes the
  search's best point (not in the paper; search.py): min z subject to
  -z <= e0 + J dx <= z and |dx|_inf <= radius.
"""

from __future__ import annotations

import math
import time

import highspy
import numpy as np

# The fixed parts of Problem 5's LP (columns t'_1, t'_2, t'_3, s): maximize s, s <= 1.
_LP_COST = np.array([0.0, 0.0, 0.0, -1.0])
_LP_COL_LOWER = np.full(4, -highspy.kHighsInf)
_LP_COL_UPPER = np.array([highspy.kHighsInf, highspy.kHighsInf, highspy.kHighsInf, 1.0])
_COLWISE = int(highspy.MatrixFormat.kColwise)
_MINIMIZE = int(highspy.ObjSense.kMinimize)


def quiet_highs() -> highspy.Highs:
    """A HiGHS instance that logs nothing, not even its banner.

    ``highspy.Highs()`` enables its callbacks in the constructor, which prints the
    banner before output_flag can be set (HiGHS issues #1932, #2749); the core class
    underneath has the same solver methods and does not.
    """
    core = getattr(getattr(highspy, "_core", None), "_Highs", None)
    # the core class is private: should a release drop it, a banner is the only cost
    highs = core() if core is not None else highspy.Highs()
    highs.setOptionValue("output_flag", False)
    return highs


def margin_lp_highs() -> highspy.Highs:
    """A quiet HiGHS instance set up for :func:`solve_margin_lp` (kept per worker and reused)."""
    highs = quiet_highs()
    highs.setOptionValue("presolve", "off")
    highs.setOptionValue("simplex_strategy", 1)  # dual simplex: the fastest on these 4-column LPs
    return highs


def solve_max_margin(
    highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray, bound: tuple[slice, float] | None = None,
) -> tuple[float, np.ndarray, float]:
    """max mu subject to rows x - mu >= rhs, mu <= 1; rows (F, N), rhs (F,); the rows are feasible when mu >= 0.

    ``bound`` (columns, b) boxes those columns of x in [-b, b] (the coupled LP's turn d); x is free otherwise.
    The LP of Problem 5 and of the relaxations that add rows to it (first_order.py, coupled.py).
    Returns (mu, x (N,), HiGHS seconds).  mu is inf on a solver failure: the caller must never
    prune on it (the cube then counts as feasible without a candidate).
    """
    f, n = rows.shape
    if n == 3 and bound is None:  # Problem 5's LP, thousands per search: its fixed arrays are kept
        cost, lower, upper = _LP_COST, _LP_COL_LOWER, _LP_COL_UPPER
    else:
        cost, lower, upper = np.zeros(n + 1), np.full(n + 1, -highspy.kHighsInf), np.full(n + 1, highspy.kHighsInf)
        cost[-1], upper[-1] = -1.0, 1.0
        if bound is not None:
            lower[bound[0]], upper[bound[0]] = -bound[1], bound[1]
    cols = n + 1
    status = highs.passModel(
        cols, f, cols * f, _COLWISE, _MINIMIZE, 0.0, cost, lower, upper,
        np.ascontiguousarray(rhs), np.full(f, highspy.kHighsInf), np.arange(0, cols * f, f, dtype=np.int32),
        np.tile(np.arange(f, dtype=np.int32), cols), np.concatenate([np.ascontiguousarray(rows.T).ravel(), np.full(f, -1.0)]),
        np.zeros(cols, dtype=np.int32),
    )
    if status == highspy.HighsStatus.kError:
        return math.inf, np.zeros(n), 0.0
    return _run_margin(highs, n)


def extend_max_margin(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Adds rows x - mu >= rhs (F, N) to the LP of the last :func:`solve_max_margin` on ``highs`` and solves again.

    HiGHS keeps the last basis (the new rows enter with basic slacks), so the dual simplex resumes from it
    instead of starting over: the rounds of a row generation (coupled.py) cost a few pivots each.
    Returns what :func:`solve_max_margin` returns.
    """
    f, n = rows.shape
    values = np.column_stack([rows, -np.ones(f)]).ravel()
    status = highs.addRows(f, np.ascontiguousarray(rhs, float), np.full(f, highspy.kHighsInf), f * (n + 1),
                           np.arange(0, f * (n + 1), n + 1, dtype=np.int32),
                           np.tile(np.arange(n + 1, dtype=np.int32), f), values)
    if status == highspy.HighsStatus.kError:
        return math.inf, np.zeros(n), 0.0
    return _run_margin(highs, n)


def _run_margin(highs: highspy.Highs, n: int) -> tuple[float, np.ndarray, float]:
    """Solves the margin LP passed to ``highs`` (N columns and mu): (mu, x (N,), HiGHS seconds), mu inf on failure."""
    # CPU time of this thread: on a shared machine HiGHS's own (wall) run time counts other processes too.
    before = time.thread_time()
    if highs.run() == highspy.HighsStatus.kError:
        return math.inf, np.zeros(n), time.thread_time() - before
    own = time.thread_time() - before
    if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return math.inf, np.zeros(n), own
    x = np.array(highs.getSolution().col_value)
    return float(x[-1]), x[:-1], own


def solve_margin_lp(highs: highspy.Highs, rows: np.ndarray, rhs: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Problem 5: max s subject to rows t' - s >= rhs, s <= 1; rows (F, 3), rhs (F,): (s, t' (3,), HiGHS seconds)."""
    return solve_max_margin(highs, rows, rhs)


def solve_minimax_step(highs: highspy.Highs, e0: np.ndarray, jac: np.ndarray, radius: float) -> np.ndarray | None:
    """min z subject to -z <= e0 + J dx <= z, |dx|_inf <= radius; e0 (m,), J (m, 6).

    Returns dx (6,), or None when HiGHS does not reach the optimum.
    """
    inf = highspy.kHighsInf
    m = len(e0)
    a = np.vstack([np.column_stack([jac, -np.ones(m)]), np.column_stack([-jac, -np.ones(m)])])
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = 7, 2 * m
    lp.col_cost_ = np.r_[np.zeros(6), 1.0]
    lp.col_lower_ = np.r_[np.full(6, -radius), 0.0]
    lp.col_upper_ = np.r_[np.full(6, radius), inf]
    lp.row_lower_ = np.full(2 * m, -inf)
    lp.row_upper_ = np.r_[-e0, e0]
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = np.arange(0, 7 * 2 * m + 1, 2 * m, dtype=np.int32)
    lp.a_matrix_.index_ = np.tile(np.arange(2 * m, dtype=np.int32), 7)
    lp.a_matrix_.value_ = a.T.ravel()
    highs.clearModel()
    highs.passModel(lp)
    highs.run()
    if highs.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return None
    return np.array(highs.getSolution().col_value)[:6]

"""Conic programs with a fixed sparsity pattern, built once and updated per node (Sect. 4).

The branch and bound of Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal
algorithms for stratified autocalibration", IJCV 2010 (Sect. 4) solves one small
conic relaxation per box: (21) for the affine stage (Sect. 6), (26) and (28) for the
metric stage (Sect. 7.2-7.3).  From box to box only the values of A and b change,
never which entries are nonzero, so each relaxation is handed to Clarabel once and
then updated in place: this module keeps the map from the order in which a
relaxation lists its entries to Clarabel's CSC order, and the settings that in-place
updates need.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

# Solver states whose objective values bound the optimum up to the solver's tolerances.
SOLVED = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


def safe_minimum(solution, margin: float) -> float:
    """A value no larger than the minimum of a program that ``solution`` (a SOLVED Clarabel solution) solved.

    The lower of the primal and dual objectives, less their gap and ``margin`` x (1 + |primal|):
    the solver's tolerances never move a bound tightened with it past a feasible point.
    """
    primal, dual = float(solution.obj_val), float(solution.obj_val_dual)
    return min(primal, dual) - abs(primal - dual) - margin * (1.0 + abs(primal))


class FixedPattern:
    """The CSC layout of a sparse (rows x cols) matrix whose values are listed in construction order.

    ``rows``, ``cols`` (nnz,): the position of each entry, distinct, in the order in
    which :meth:`data` receives their values.  Entries sit
    column by column, rows ascending within a column, explicit zeros kept (the
    pattern must not change when a value happens to be zero).
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        self.shape = shape
        self.order = np.lexsort((rows, cols))
        sorted_rows, sorted_cols = rows[self.order], cols[self.order]
        if np.any((np.diff(sorted_rows) == 0) & (np.diff(sorted_cols) == 0)):
            raise ValueError("duplicate entries in a sparsity pattern")
        self.indices = sorted_rows
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=shape[1]))]).astype(np.int64)

    def data(self, values: np.ndarray) -> np.ndarray:
        """The CSC values (nnz,) of the matrix whose values in construction order are ``values``.

        What ``solver.update(A=...)`` takes.
        """
        return np.asarray(values, dtype=float)[self.order]

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """The matrix of the CSC values ``data`` (from :meth:`data`), for the first solve."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)


def update_settings() -> clarabel.DefaultSettings:
    """Quiet Clarabel settings under which ``solver.update`` may change A's values in place.

    Presolve could drop rows and dropping zeros would change the pattern; either
    breaks the fixed layout.
    """
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.input_sparse_dropzeros = False
    return settings

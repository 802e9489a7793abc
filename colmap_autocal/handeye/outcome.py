"""What the feasibility test of one rotation cube found (algorithms.py, Algorithm 2 of Heller, Havlena, Pajdla, PAMI 2016)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    coupled_lps: int = 0  # LPs of coupled.py, its t' boxes included (time as above)
    box: np.ndarray | None = None  # (7,) coupled.py's t' box of the cube (lower, upper) and the eps it holds at

    @property
    def lps(self) -> int:
        """All LPs of the cube's test."""
        return int(self.lp_solved) + self.first_order_lps + self.coupled_lps


HINT_WIDTH = 10  # a cube's hint: a t' (3), a t' box (lower 3, upper 3) and the eps it holds at (1); NaN for none


def hint_of(outcome: NodeOutcome, previous: np.ndarray) -> np.ndarray:
    """The hint (HINT_WIDTH,) a cube's outcome leaves for its children: its t' (NaN: none) and its box, else the
    box of ``previous`` (the cube's own hint).

    A box holds for every sub-cube at every eps up to the one it was proven at (coupled.coupled_test).
    """
    hint = np.array(previous, float)
    hint[:3] = np.nan if outcome.t_prime is None else outcome.t_prime
    if outcome.box is not None:
        hint[3:] = outcome.box
    return hint


def no_hints(n: int) -> np.ndarray:
    """(n, HINT_WIDTH) hints that know nothing."""
    return np.full((n, HINT_WIDTH), np.nan)

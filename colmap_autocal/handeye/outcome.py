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

    @property
    def lps(self) -> int:
        """All LPs of the cube's test."""
        return int(self.lp_solved) + self.first_order_lps + self.coupled_lps

"""Traditional (local) solutions, for the side-by-side comparisons of Sect. 8."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from colmap_autocal.projective.chirality import QuasiAffineFrame
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction
from colmap_autocal.stratified.affine import reference_plane
from colmap_autocal.stratified.modulus import (
    VIEW_SCALINGS,
    modulus_coefficients,
    modulus_objective,
    modulus_polynomial_residuals,
    plane_from_v,
    scale_views,
)

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- plane at infinity (Sect. 6.1)


@dataclass(frozen=True)
class LocalAffineResult:
    """Best of the Levenberg-Marquardt restarts (Pollefeys and Van Gool 1999)."""

    plane_at_infinity: np.ndarray  # (4,) (p, 1) in the projective frame: the best restart
    objective: float  # eq. (13) at the plane, whatever ``formulation`` was minimised
    chirality_feasible: bool  # whether that plane satisfies the chiral inequalities of a frame
    feasible_plane: np.ndarray | None  # the best restart that does (None if none does)
    feasible_objective: float  # (13) there (inf if none)
    restarts: int
    converged: int  # restarts whose LM run reported success
    seconds: float


def _chirality_feasible(frames: list[QuasiAffineFrame], p: np.ndarray) -> bool:
    plane = np.append(p, 1.0)
    return any(frame.contains(frame.plane_in_frame(plane)) for frame in frames)


def lm_affine_upgrade(
    reconstruction: ProjectiveReconstruction,
    frames: list[QuasiAffineFrame],
    *,
    restarts: int = 50,
    formulation: str = "13",
    seed: int = 0,
    view_scaling: str = "determinant",
) -> LocalAffineResult:
    """Levenberg-Marquardt (scipy ``method="lm"``) on (13) or (12) from random starts.

    Starts are uniform in the chirality box of a randomly chosen frame (the paper's
    "random initializations"), mapped to p; LM itself runs unconstrained in p, as
    the traditional method does.  The best restart by the objective (13) is kept,
    so both formulations are judged by the same measure as the global method.
    LM knows nothing of chirality, so its best minimum may lie outside every chirality
    region (then not a valid plane at infinity); the best restart that ends inside
    one is reported beside it.
    ``view_scaling`` weights the views as :func:`~colmap_autocal.stratified.affine.affine_upgrade`
    does (same default), so that both minimise the same objective.
    """
    if formulation not in ("12", "13"):
        raise ValueError(f"formulation must be '12' or '13', not {formulation!r}")
    if view_scaling not in VIEW_SCALINGS:
        raise ValueError(f"view_scaling must be one of {VIEW_SCALINGS}, not {view_scaling!r}")
    start_time = time.perf_counter()
    coefficients = modulus_coefficients(reconstruction.cameras)
    if view_scaling == "determinant":
        coefficients = scale_views(coefficients, reference_plane(frames[0])[:3])
    rng = np.random.default_rng(seed)
    if formulation == "13":
        def residuals(p):
            q = np.append(p, 1.0)
            return np.cbrt(coefficients.gamma @ q) * (coefficients.alpha @ q) - coefficients.beta @ q
    else:
        def residuals(p):
            return modulus_polynomial_residuals(coefficients, p)

    best_p, best_value, converged = None, np.inf, 0
    feasible_p, feasible_value = None, np.inf
    for _ in range(restarts):
        frame = frames[rng.integers(len(frames))]
        v0 = rng.uniform(frame.box_lower, frame.box_upper)
        p0 = plane_from_v(frame.H_qa, v0)[:3]
        try:
            result = least_squares(residuals, p0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
        except ValueError:  # non-finite residuals at the start
            continue
        converged += int(result.success)
        value = modulus_objective(coefficients, result.x)
        if not np.isfinite(value):
            continue
        if value < best_value:
            best_p, best_value = result.x, value
        if value < feasible_value and _chirality_feasible(frames, result.x):
            feasible_p, feasible_value = result.x, value
    if best_p is None:
        best_p = np.zeros(3)
    logger.info("LM affine baseline: best (13) = %.6g over %d restarts", best_value, restarts)
    return LocalAffineResult(
        plane_at_infinity=np.append(best_p, 1.0),
        objective=float(best_value),
        chirality_feasible=_chirality_feasible(frames, best_p),
        feasible_plane=None if feasible_p is None else np.append(feasible_p, 1.0),
        feasible_objective=float(feasible_value),
        restarts=restarts,
        converged=converged,
        seconds=time.perf_counter() - start_time,
    )


"""Globally optimal metric upgrade: the DIAC by branch and bound (Sect. 7.2-7.3).

Input: the infinite homographies H_inf^i = A_i - a_i p^T (m, 3, 3) in normalized image
coordinates (x_norm = T x_pix, ``image_normalization``), with P_1 = [I|0].  We minimize
(24), sum_i ||omega - lambda_i H_i omega H_i^T||_F^2 with omega_33 = 1,
lambda_i h3_i^T omega h3_i = 1, over the DIAC domain D of the intrinsics bounds, by
best-first branch and bound on the five entries (w11, w12, w13, w22, w23) only,
whatever the number of views.  A node's lower bound is relaxation (28): McCormick rows
(A.4) for v_i = lambda_i omega and bounds L_i <= lambda_i <= U_i from the small SDPs (26),
both assembled for Clarabel in :mod:`colmap_autocal.stratified.diac_relaxation` (with
their own choices beyond the paper: the lifted equality, (26) from box corners).

Choices beyond the paper, each valid (every feasible point of (24) satisfies them):

* D = box(bounds) intersected with {omega >= eps I}, eps = ``diac_min_eigenvalue``: a
  bound on lambda_min(K K^T) over the intrinsics ranges.  A plain PSD constraint admits
  singular omega, where h3^T omega h3 can vanish and U_i is infinite.
* Scale of H_i: the objective (24) does not depend on it (lambda_i absorbs it), but the
  conditioning of the relaxation does; each H_i is divided by the cube root of its
  determinant (22) so that lambda_i ~ 1 and the solver tolerances mean the same for
  every view.
* Bound tightening at the root (``tighten``): with the incumbent's value f, the min and
  max of each DIAC entry over relaxation (28) plus ||residual||^2 <= f + epsilon (a
  second-order cone) bound every omega that can still beat the incumbent; repeated
  until it stalls, it shrinks the default box (w11 in [0.36, 400]) to a few 1e-3 per
  entry in 6-14 rounds, and the search then closes the gap in 1-2 nodes instead of
  150-450 (the depth of bisection down to the optimum's neighbourhood was the cost).
* Tightening on a subset of the views first (``tightening_stages``): (24) is a sum of
  non-negative terms, one per view, so over any subset S of the views f_S <= f, and
  every omega with f(omega) <= f + epsilon also has f_S(omega) <= f + epsilon: the same
  tightening over relaxation (28) of S's views alone, capped by the incumbent's value of
  the whole objective, keeps the global optimum inside, whatever S is.  Its solves cost
  about |S| / m of the full ones; the cap, loose for a part of the sum, stalls them at a
  wider box, from which the rounds over a larger subset (10x, while at most half the views),
  then over all views go on.  The search and its
  certificate are over all views.
* The DIAC box is the bounding box of the DIACs of the K box, a superset.  Each node's
  box is contracted (interval arithmetic, ``contract_diac_box``) to the DIACs of K in
  the ranges, and boxes holding none are dropped; the lower bound over the rest holds
  for the K box.  The upper bound is (24) at the K of the relaxation's omega clipped
  into the ranges, so the returned K always satisfies them and ``certified`` holds for
  the K box given (``MetricResult.scope``); when it improves the incumbent it is
  refined by bounded least squares over the intrinsics (optional, ``refine``).

Camera models (``camera_model``).  "square" (the default): square pixels and zero skew,
omega = [[f^2 + u^2, uv, u], [uv, f^2 + v^2, v], [u, v, 1]], three unknowns; the branch
and bound is over the (f, u, v) box of the ranges, and relaxation (28) gains the
model's lifted terms with their McCormick and second-order-cone envelopes
(:mod:`colmap_autocal.stratified.diac_relaxation`), so the certificate is for (24)
over the square-pixel K of the ranges.  "free": the paper's five DIAC entries (fx, fy,
cx, cy and skew), as described above.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.optimize

from colmap_autocal.bnb.search import BnBResult, NodeBound, Progress, branch_and_bound
from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.diac_relaxation import DiacRelaxation, SolverFailure
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    contract_diac_box,
    diac_box,
    diac_from_parameters,
    diac_matrix,
    diac_min_eigenvalue,
    intrinsics_from_diac,
    intrinsics_from_parameters,
    nearest_parameters,
    parameter_box,
    parameters_from_diac,
    pixel_intrinsics,
    square_diac_box,
    square_model_box,
    square_parameter_box,
    square_parameters,
)

logger = logging.getLogger(__name__)

# The data fix the calibration only if the Jacobian of (24) in the five DIAC entries has
# full rank; below this singular-value ratio it is rank deficient to numerical precision.
RANK_TOLERANCE = 1e-7
# Above this first-order relative standard deviation of fx or fy on (24) the metric stage
# says so in its message.  It decides nothing: (24) is algebraic, and its first-order
# figure misjudges the data both ways (measured: 28 % on 3 views whose tracks fix f to
# 0.7 %, 2.3 % on 15 px noise that leaves f 16 % off); the ranges the tracks allow
# (stratified/ranges.py, from the bundle adjustment's covariance) decide a weak calibration.
FOCAL_UNCERTAINTY_NOTE = 0.1
# Root bound tightening: at most this many rounds per stage, stopping after a round in which every
# edge of the box kept more than this fraction of its width (measured on noisy 10- and
# 20-view problems: 0.5 sometimes stops after 2 rounds and leaves ~300 nodes to the
# search, 0.75 and 0.9 leave 2 nodes; 0.75 needs fewer rounds).
MAX_TIGHTENING_ROUNDS = 30
TIGHTENING_STALL = 0.75
# The views of the first tightening stage (module docstring), when they are at most half of
# them.  Measured on the 400-view orbit of bench/bench_scale.py: 25 views stall in 5 rounds of
# 0.07 s, where their box took 2-3 rounds of all views at 0.8-2 s each; stages of 50, 100
# and 200 views in between (one round each, and one more to stall) took longer than the one
# more round of all views they saved (12.1-12.7 s against 10.3-10.8 s for the stage).
TIGHTENING_FIRST_VIEWS = 25
# Each further subset stage holds this many times the views of the one before (while at most half
# of them): 250 of 1000 views.  Measured on the 1000-view orbit of bench/bench_scale.py (one run
# each, load 2.7): 25 views then all, 22.0 s (3 + 8 rounds); 25, 250, all: 15.6-15.7 s (3 + 4 + 6);
# 25, 150: 16.6 s; 25, 500: 19.5 s; 25, 100, 400: 17.4 s.  The 400-view orbit keeps 25 then all.
TIGHTENING_STAGE_GROWTH = 10
CAMERA_MODELS = ("square", "free")  # square pixels and zero skew; the paper's general K


@dataclass(frozen=True)
class MetricResult:
    omega: np.ndarray  # (3, 3) normalized DIAC, omega_33 = 1
    K_normalized: np.ndarray  # (3, 3) upper triangular, K_33 = 1, omega = K K^T
    K: np.ndarray  # (3, 3) pixels: T^-1 K_normalized
    lower_bound: float
    upper_bound: float
    nodes: int  # boxes bounded: the full box, the tightening's checks of the gap (all views), then the search
    seconds: float
    solver_seconds: float  # Clarabel's own time (SDPs (26) + relaxations (28))
    certified: bool
    stop_reason: str  # "gap", "node_limit", "time_limit"
    history: tuple[Progress, ...] = field(default=())
    focal_uncertainty: float = 0.0  # first-order relative std of fx, fy (the larger)
    tightening_rounds: int = 0  # rounds of root bound tightening (10 small conic solves each)
    sdp_solves: int = 0  # nodes whose bounds (26) needed the SDPs (the rest used box corners)
    sdp_seconds: float = 0.0  # Clarabel time in those SDPs (part of solver_seconds)
    message: str = ""  # empty, or why the result deserves a second look
    scope: str = ""  # the region the certificate holds for: the intrinsics ranges, resolved
    camera_model: str = "square"  # "square" (fx = fy, no skew) or "free": the K the certificate ranges over

    @property
    def gap(self) -> float:
        return self.upper_bound - self.lower_bound


def normalize_homographies(H_inf: np.ndarray) -> np.ndarray:
    """H / cbrt(det H) for every view (22): unit determinant, sign included."""
    H = np.asarray(H_inf, dtype=float)
    if H.ndim != 3 or H.shape[1:] != (3, 3) or len(H) == 0:
        raise AutocalError(f"infinite homographies must have shape (m, 3, 3), got {H.shape}")
    if not np.all(np.isfinite(H)):
        raise AutocalError("infinite homographies contain NaN or infinite entries")
    det = np.linalg.det(H)
    size = np.linalg.norm(H, axis=(1, 2)) ** 3
    singular = np.flatnonzero(~(np.abs(det) > 1e-12 * size))
    if singular.size:
        raise AutocalError(f"infinite homography of view(s) {singular.tolist()} is singular")
    return H / np.cbrt(det)[:, None, None]


def diac_residuals(omega: np.ndarray, H: np.ndarray) -> np.ndarray:
    """omega - lambda_i H_i omega H_i^T with lambda_i = 1 / (h3_i^T omega h3_i), the terms of (24)."""
    mapped = H @ omega @ H.transpose(0, 2, 1)
    return omega[None] - mapped / mapped[:, 2, 2][:, None, None]


def diac_objective(omega: np.ndarray, H: np.ndarray) -> float:
    """Objective (24) at omega (omega_33 = 1), lambda_i from the equality constraint."""
    return float(np.sum(diac_residuals(omega, H) ** 2))


def _refine(
    p0: np.ndarray, H: np.ndarray, lower: np.ndarray, upper: np.ndarray, square: bool = False
) -> np.ndarray:
    """Local minimum of (24) from the intrinsics p0 = (a, b, u, v, s) within their ranges (no certificate role).

    Over the intrinsics rather than the DIAC entries, so that the result is a K of the
    ranges by construction (every such omega is positive definite: h3^T omega h3 > 0).
    ``square``: over x = (f, u, v) (p0 = (f, f, u, v, 0)), ``lower``, ``upper`` then
    being the (f, u, v) box.
    """
    x = np.clip(p0[[0, 2, 3]] if square else p0, lower, upper)
    full = square_parameters if square else (lambda y: y)
    free = upper > lower  # parameters the bounds fix (e.g. a known principal point) stay put

    def residuals(z):
        y = x.copy()
        y[free] = z
        return diac_residuals(diac_matrix(diac_from_parameters(full(y))), H).ravel()

    if np.any(free):
        result = scipy.optimize.least_squares(
            residuals, x[free], bounds=(lower[free], upper[free]), method="trf",
            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200,
        )
        x[free] = result.x
    return full(x)


def _calibration_uncertainty(
    w: np.ndarray, H: np.ndarray, free: np.ndarray, to_diac: Callable[[np.ndarray], np.ndarray] = lambda x: x
) -> tuple[float, float]:
    """(singular-value ratio of d residuals / d w, first-order relative std of fx, fy).

    ``w``: the model's parameters, ``to_diac`` their DIAC entries (the identity for the
    free model's w; (f, u, v) -> omega for the square one).  Only the ``free`` entries
    count (those the bounds fix need no support from the data).  The residual noise
    level is estimated from the optimum of (24); only the 8 entries per view other than
    the (3, 3) one (identically zero) count as observations.
    """
    def residuals(x):
        return diac_residuals(diac_matrix(to_diac(x)), H).ravel()

    steps = [d for d in np.diag(1e-6 * np.maximum(1.0, np.abs(w)))[free]]
    if not steps:
        return 1.0, 0.0
    J = np.stack([(residuals(w + d) - residuals(w - d)) / (2 * d.max()) for d in steps], axis=1)
    s = np.linalg.svd(J, compute_uv=False)
    ratio = float(s[-1] / s[0]) if s[0] > 0 else 0.0
    if ratio <= RANK_TOLERANCE:
        return ratio, math.inf
    dof = max(8 * len(H) - len(steps), 1)
    r = residuals(w)
    covariance = float(r @ r) / dof * np.linalg.inv(J.T @ J)
    def focals(x):
        K = intrinsics_from_diac(diac_matrix(to_diac(x)))
        return np.array([K[0, 0], K[1, 1]])

    gradients = np.stack([(focals(w + d) - focals(w - d)) / (2 * d.max()) for d in steps], axis=1)  # (2, free)
    variances = np.einsum("ij,jk,ik->i", gradients, covariance, gradients)
    return ratio, float(np.max(np.sqrt(np.maximum(variances, 0.0)) / focals(w)))


def tightening_stages(
    num_views: int, first: int = TIGHTENING_FIRST_VIEWS, growth: int = TIGHTENING_STAGE_GROWTH
) -> list[np.ndarray]:
    """The views of each stage of root bound tightening (module docstring): ``first`` of them, then ``growth``
    times more, each while at most half of ``num_views``, then all of them.

    Each subset (indices, ascending) is spread evenly over the views' order, the ones a
    sequence or an orbit visits in turn.  Any choice is valid (it only decides how far
    its stage shrinks the box).
    """
    sizes = []
    while 2 * first <= num_views:
        sizes.append(first)
        first *= growth
    subsets = [np.unique(np.linspace(0, num_views - 1, size).round().astype(int)) for size in sizes]
    return subsets + [np.arange(num_views)]


def certificate_scope(bounds: IntrinsicsBounds, image_size: tuple[float, float], camera_model: str = "free") -> str:
    """What the certificate covers: (24) over the K of the resolved ranges (pixels; skew as a fraction of fx)."""
    b = bounds.resolved(image_size)
    if camera_model == "square":
        f = (max(b.fx[0], b.fy[0]), min(b.fx[1], b.fy[1]))
        ranges = ", ".join(f"{name} [{lo:.6g}, {hi:.6g}]" for name, (lo, hi) in (("f", f), ("cx", b.cx), ("cy", b.cy)))
        return f"objective (24) over every square-pixel K (fx = fy = f, zero skew) with {ranges} (pixels)"
    ranges = ", ".join(f"{name} [{lo:.6g}, {hi:.6g}]" for name, (lo, hi) in
                       (("fx", b.fx), ("fy", b.fy), ("cx", b.cx), ("cy", b.cy), ("skew", b.skew)))
    return f"objective (24) over every K with {ranges} (pixels; skew as a fraction of fx)"


def metric_upgrade(
    H_inf: np.ndarray,
    image_size: tuple[float, float],
    bounds: IntrinsicsBounds = IntrinsicsBounds(),
    *,
    epsilon: float = 1e-5,
    max_nodes: int = 20_000,
    max_seconds: float = 120.0,
    refine: bool = True,
    tighten: bool = True,
    lifted_equality: bool = True,
    camera_model: str = "square",
    progress: Callable[[Progress], None] | None = None,
) -> MetricResult:
    """Globally optimal DIAC (24) over the K of ``bounds``, by branch and bound over their DIAC box.

    The DIAC box is the bounding box of the DIACs of the K box (Sect. 7.3), a superset:
    each node's box is first contracted to the DIACs that have a K in the ranges
    (:func:`contract_diac_box`), and every upper bound is (24) at a K inside the ranges
    (:func:`nearest_parameters`, then :func:`_refine` over the intrinsics).  The lower
    bound, over a superset, holds for the K box; ``certified`` means the returned K,
    inside the ranges, is within ``epsilon`` of the minimum of (24) over them.

    ``H_inf`` (m, 3, 3): infinite homographies in normalized image coordinates (any
    scale per view).  ``epsilon``: absolute gap on (24) at which the result is
    certified (the paper's 1e-5).  Raises AutocalError for bad bounds, singular
    homographies, or data that do not fix the calibration (pure translation, rotations
    all about one axis, ...: rank-deficient Jacobian of (24) at the optimum); data that
    barely fix it (first-order focal uncertainty above FOCAL_UNCERTAINTY_NOTE) give a
    result with a message, and the upgrade decides from the tracks (stratified/ranges.py).  A node or time limit
    returns ``certified=False`` with the gap reached; ``max_nodes`` counts every box
    bounded, the full box included, so root tightening needs ``max_nodes >= 2``, and
    ``max_seconds`` is checked by the search only (tightening rounds are not cut).
    ``refine``: local refinement of the incumbent; ``tighten``: root bound tightening;
    ``lifted_equality=False``: the paper's relaxation (28) exactly (see the module
    docstring); the last three are for comparisons, the defaults are the fast path.
    ``camera_model``: "square" (fx = fy, zero skew; the search is over (f, u, v)) or
    "free" (the five DIAC entries); see the module docstring.
    """
    start = time.perf_counter()
    if camera_model not in CAMERA_MODELS:
        raise AutocalError(f"metric upgrade: camera model {camera_model!r} is not one of {', '.join(CAMERA_MODELS)}")
    square = camera_model == "square"
    H = normalize_homographies(H_inf)
    p_lower, p_upper = parameter_box(bounds, image_size)
    # the search box: (f, u, v) for the square model, the DIAC box of the K box for the free one
    lower, upper = square_parameter_box(bounds, image_size) if square else diac_box(bounds, image_size)
    x_lower, x_upper = (lower, upper) if square else (p_lower, p_upper)  # the box _refine works in
    eps = diac_min_eigenvalue(bounds, image_size)  # omega >= eps I holds for every K of the ranges
    relaxation = DiacRelaxation(H, eps, lifted_equality=lifted_equality, square=square)
    best: list = [math.inf, None]  # incumbent value and point, across tightening and search

    def boxes(box_lower: np.ndarray, box_upper: np.ndarray):
        """(w box, square model's (t, u, v) box or None, search box), or None when no K of the ranges is in it."""
        if square:
            return (*square_diac_box(box_lower, box_upper), square_model_box(box_lower, box_upper), box_lower, box_upper)
        contracted = contract_diac_box(box_lower, box_upper, p_lower, p_upper)
        return None if contracted is None else (*contracted, None, *contracted)

    def parameters(x: np.ndarray) -> np.ndarray | None:
        """The intrinsics (a, b, u, v, s) in the ranges nearest a relaxation's point (w, and t when square)."""
        if not square:
            return nearest_parameters(x, p_lower, p_upper)
        f = math.sqrt(max(x[5], 0.0))  # t = f^2; u = w13, v = w23
        return square_parameters(np.clip([f, x[2], x[4]], lower, upper))

    def bound(box_lower: np.ndarray, box_upper: np.ndarray) -> NodeBound:
        node = boxes(box_lower, box_upper)
        if node is None:  # no K of the ranges has its DIAC in this box
            return NodeBound(lower_bound=math.inf)
        w_lower, w_upper, model_box, box_lower, box_upper = node
        try:
            value, x, seconds = relaxation.lower_bound(w_lower, w_upper, model_box)
        except SolverFailure as failure:
            logger.warning("metric upgrade: %s on box %s..%s; box kept open", failure, box_lower, box_upper)
            return NodeBound(lower_bound=math.nan, box_lower=box_lower, box_upper=box_upper)
        p = None if x is None else parameters(x)
        if p is None:
            return NodeBound(lower_bound=value, solver_seconds=seconds, box_lower=box_lower, box_upper=box_upper)
        point_value = diac_objective(diac_matrix(diac_from_parameters(p)), H)
        if refine and point_value < best[0]:
            refined = _refine(p, H, x_lower, x_upper, square)
            refined_value = diac_objective(diac_matrix(diac_from_parameters(refined)), H)
            if refined_value < point_value:
                p, point_value = refined, refined_value
        # a K inside the ranges, as a point of the search box: an honest upper bound
        point = p[[0, 2, 3]] if square else diac_from_parameters(p)
        if point_value < best[0]:
            best[0], best[1] = point_value, point
        return NodeBound(
            lower_bound=value, point=point, value=point_value, solver_seconds=seconds,
            box_lower=box_lower, box_upper=box_upper,
        )

    def tightened(box_lower: np.ndarray, box_upper: np.ndarray, cap: float, views: DiacRelaxation):
        """One round of root bound tightening over the relaxation of ``views``, the result contracted to the ranges
        (never empty but for rounding)."""
        w_lower, w_upper, model_box, _, _ = boxes(box_lower, box_upper)
        new_lower, new_upper, seconds = views.tighten(w_lower, w_upper, cap, model_box)
        if square:  # (t, u, v) -> (f, u, v)
            new_lower[0], new_upper[0] = math.sqrt(max(new_lower[0], 0.0)), math.sqrt(max(new_upper[0], 0.0))
            return np.clip(new_lower, box_lower, box_upper), np.clip(new_upper, box_lower, box_upper), seconds
        contracted = contract_diac_box(new_lower, new_upper, p_lower, p_upper)
        return (*(contracted if contracted is not None else (new_lower, new_upper)), seconds)

    box_lower, box_upper = lower, upper
    tightening_seconds, rounds, root_nodes = 0.0, 0, 0
    tightening_history: list[Progress] = []
    if tighten and max_nodes > 1:  # the full box's bound counts as a node
        root = bound(lower, upper)
        tightening_seconds, root_nodes = root.solver_seconds, 1
        # Bound tightening at the root: each round shrinks the box to where (24) can
        # still be within epsilon of the incumbent; a stage's rounds stop once they stall,
        # and the last stage's (all views) once relaxation (28) over the box closes the gap:
        # the search's first node would then certify, and the rounds left only shrink a box
        # already decided (measured on the 400-view orbit of bench/bench_scale.py: 2 of 6
        # rounds, 0.56 and 0.97 of the width, for one bound a round).
        closed = False
        for views in tightening_stages(len(H), TIGHTENING_FIRST_VIEWS):
            whole = len(views) == len(H)
            stage = relaxation if whole else DiacRelaxation(
                H[views], eps, lifted_equality=lifted_equality, square=square)
            stage_rounds = 0
            while root.lower_bound < math.inf and best[1] is not None and stage_rounds < MAX_TIGHTENING_ROUNDS:
                new_lower, new_upper, seconds = tightened(box_lower, box_upper, best[0] + epsilon, stage)
                tightening_seconds += seconds
                rounds, stage_rounds = rounds + 1, stage_rounds + 1
                shrink = (new_upper - new_lower) / np.maximum(box_upper - box_lower, 1e-300)
                box_lower, box_upper = new_lower, new_upper
                logger.debug("metric tightening round %d over %d views: %.2f s of solvers, width ratios %s",
                             rounds, len(views), seconds, np.round(shrink, 3))
                state = Progress(1, min(root.lower_bound, best[0]), best[0], 1, time.perf_counter() - start)
                tightening_history.append(state)
                if progress is not None:
                    progress(state)
                if whole and max_nodes - root_nodes > 2:  # the search keeps a node to certify in
                    node = bound(box_lower, box_upper)
                    tightening_seconds, root_nodes = tightening_seconds + node.solver_seconds, root_nodes + 1
                    closed = not node.lower_bound < best[0] - epsilon  # inf: no K of the ranges left in the box
                if closed or shrink.min() > TIGHTENING_STALL:
                    break
    search: BnBResult = branch_and_bound(
        bound,
        box_lower,
        box_upper,
        abs_gap=epsilon,
        max_nodes=max_nodes - root_nodes,
        max_seconds=max(max_seconds - (time.perf_counter() - start), 0.0),
        incumbent=None if best[1] is None else (best[1], best[0]),
        progress=progress,
    )
    if search.x is None:
        raise AutocalError(
            "metric upgrade: no DIAC inside the intrinsics bounds is positive definite"
            if search.stop_reason == "infeasible"
            else f"metric upgrade: no feasible DIAC found ({search.stop_reason} after {search.nodes} nodes)"
        )
    # The conditioning diagnostics need the residual at a local minimum, not at an
    # incumbent a node limit may have left far from one.  Every incumbent is the DIAC of
    # a K of the ranges, so its parameters only need re-clipping against rounding.
    if square:
        p_search = square_parameters(np.clip(search.x, lower, upper))
    else:
        p_search = np.clip(parameters_from_diac(search.x), p_lower, p_upper)
    p_local = _refine(p_search, H, x_lower, x_upper, square)
    local = diac_from_parameters(p_local)
    local_value = diac_objective(diac_matrix(local), H)
    p_best, upper_bound = p_search, diac_objective(diac_matrix(diac_from_parameters(p_search)), H)
    if refine and local_value < upper_bound:
        p_best, upper_bound = p_local, local_value
    K_normalized = intrinsics_from_parameters(p_best)
    omega = K_normalized @ K_normalized.T
    K = pixel_intrinsics(K_normalized, image_size)

    if square:
        ratio, focal_uncertainty = _calibration_uncertainty(
            p_local[[0, 2, 3]], H, upper > lower, lambda x: diac_from_parameters(square_parameters(x))
        )
    else:
        ratio, focal_uncertainty = _calibration_uncertainty(local, H, upper > lower)
    if ratio <= RANK_TOLERANCE:
        raise AutocalError(
            "metric upgrade: the views do not fix the calibration (the infinite homographies leave a "
            "family of DIACs with the same cost: pure translation, or rotations all about one axis?)"
        )

    messages = []
    if focal_uncertainty > FOCAL_UNCERTAINTY_NOTE:
        messages.append(
            f"objective (24) barely fixes the focal length (first-order uncertainty {100 * focal_uncertainty:.0f} %): "
            "the motion may be close to critical; the ranges the tracks allow say how far"
        )
    if not search.certified:
        gap = upper_bound - min(search.lower_bound, upper_bound)
        messages.append(f"not certified: {search.stop_reason} after {search.nodes} nodes, gap {gap:.3g}")
    at_bounds = bounds.parameters_at_bounds(K, image_size)
    if at_bounds:
        messages.append(
            f"the estimate of {', '.join(at_bounds)} lies on the edge of its range (the optimum over the ranges "
            "given, not beyond them): widen them"
        )
    message = "; ".join(messages)
    if message:
        logger.warning("metric upgrade: %s", message)
    return MetricResult(
        omega=omega,
        K_normalized=K_normalized,
        K=K,
        lower_bound=min(search.lower_bound, upper_bound),
        upper_bound=upper_bound,
        nodes=search.nodes + root_nodes,
        seconds=time.perf_counter() - start,
        solver_seconds=search.solver_seconds + tightening_seconds,
        certified=search.certified,
        stop_reason=search.stop_reason,
        history=tuple(tightening_history) + search.history,
        focal_uncertainty=focal_uncertainty,
        tightening_rounds=rounds,
        sdp_solves=relaxation.sdp_solves,
        sdp_seconds=relaxation.sdp_seconds,
        message=message,
        scope=certificate_scope(bounds, image_size, camera_model),
        camera_model=camera_model,
    )

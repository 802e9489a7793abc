"""Globally optimal affine upgrade: the plane at infinity from the modulus constraints (Sect. 6).

Objective.  For cameras P_i = [A_i|a_i] (P_1 = [I|0]) the modulus residual of view
i is gamma_i^(1/3) alpha_i - beta_i (13), where alpha, beta, gamma are the
coefficients of det(lambda I - (A_i - a_i p^T)) (6), affine in p.  The search runs
in the centred quasi-affine frame of a chirality region, where pi_inf = H_qa^T (v, 1),
alpha_i = a_i(v)/d(v) etc. with a, b, c, d linear in v, and (13) becomes (19).  The
reference view contributes nothing and is left out (the algebra:
:mod:`colmap_autocal.stratified.modulus`).

Weights of the views.  The residual is homogeneous of degree 2 in the scale of P_i,
so the scale of each camera is its weight (to the 4th power) in (13): (13) is only
defined once a scale per camera is fixed.  The default (``view_scaling=
"determinant"``, :func:`scale_views`) scales every camera so that
|det(A_i - a_i p_hat^T)| = 1 at one plane p_hat fixed before the search (the
Chebyshev centre of the chirality region, :func:`reference_plane`).  At the true
plane H_inf^i ~ K R_i K^-1, whose determinant is 1: this scaling depends only on the
physical plane p_hat and the images, not on the projective frame (a change of frame
that keeps P_1 = [I|0] leaves it, hence the objective, unchanged; tested) nor on the
cameras' translations.  Unit Frobenius norm (``"unit"``) does depend on them: |a_i|
grows with the camera's distance to the origin of the projective frame, so a far
camera gets a small A_i and a small weight, by an amount the gauge decides (on Table
1's scenes the two scalings' weights differ by up to ~5x between views; far more in
a badly scaled frame).
Measured (bench/bench_affine.py --scaling-study, sigma 0.1 %, 10 seeds, Delta f of the
certified DIAC from the certified plane): m = 5 1.63e-2 -> 1.70e-2, m = 10 4.47e-3
-> 3.68e-3, m = 20 3.10e-3 -> 2.99e-3 (Delta uv 1.52e-2 -> 1.55e-2, 6.70e-3 ->
5.14e-3, 2.68e-3 -> 2.45e-3): a modest gain at m >= 10, none at m = 5, node counts
unchanged.  The objective being fixed before the search, the certificate holds for it.

Tolerance.  ``epsilon`` is absolute on (13) (the paper's 1e-7).  With the
determinant scaling the residuals are those of det-one infinite homographies,
alpha = beta = 1 + 2 cos(theta_i) at the true plane, O(1) whatever the gauge, so
1e-7 has one meaning for every scene (about 15x the value of the unit-norm objective
on Table 1's scenes: a tighter stop); ``rel_gap`` adds a relative stop, gap <=
rel_gap * upper bound.

Relaxation (21), per box (:mod:`colmap_autocal.stratified.modulus_relaxation`): bounds
on a_j, b_j, c_j, d over the box intersected with the chirality polytope
(:mod:`colmap_autocal.stratified.polytope`), the envelopes of
:mod:`colmap_autocal.bnb.envelopes`, the polytope's facets as linear rows and the
rotated cone r e >= sum (f_j - g_j)^2.  The upper bound is (19) at the relaxation's
point; with ``refine`` (the paper's pi_inf(2)) a few projected Levenberg-Marquardt
steps inside the box improve it, for boxes whose point is within a factor 2 of the
best value seen (elsewhere the refinement cannot matter and costs a solve's time).

Bounds tightening (``tighten``, optimality-based range reduction; not in the paper).
With an incumbent of value U, a node's box is shrunk to the bounding box of
{v: relaxation (21) holds with r <= U} (six solves, the envelopes recomputed on the
narrowed box after each), and again while a round halves the volume; every point
left out has an objective above U.  Why: the refined incumbent is the optimum from
the root on, so the search only has to raise lower bounds, and the relaxation's gap
falls with the square of the box size only (2e-7 at half-width 1e-3 around the
optimum of a 20-view scene whose optimum is 7.6e-5, unit-norm cameras): bisection needs ~27 halvings
along the optimum's path to reach 1e-7, while one tightening round shrinks all
three edges about four times.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from colmap_autocal.bnb.search import BnBResult, Progress, branch_and_bound, within_tolerance
from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.chirality import QuasiAffineFrame
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction
from colmap_autocal.stratified.frame_problem import RELAXATIONS as RELAXATIONS  # re-exported
from colmap_autocal.stratified.frame_problem import FrameProblem
from colmap_autocal.stratified.modulus import (
    VIEW_SCALINGS,
    modulus_coefficients,
    pair_modulus_coefficients,
    plane_from_v,
    scale_views,
)
from colmap_autocal.stratified.polytope import box_planes, chebyshev_centre, d_sign, facet_rows

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameSearch:
    """The result of the search in one quasi-affine frame."""

    frame_index: int
    result: BnBResult


@dataclass(frozen=True)
class AffineResult:
    """The plane at infinity and its certificate (Sect. 6).

    ``plane_at_infinity`` is (p, 1) in the projective frame; ``plane_at_infinity_input``
    the same plane in the input model's frame (pi_input = from_input^T pi, unit
    norm, sign with a positive last coordinate when it has one).  Values are of
    (13) (sum of squared modulus residuals) with the cameras scaled as
    ``view_scaling`` says.
    """

    plane_at_infinity: np.ndarray  # (4,)
    plane_at_infinity_input: np.ndarray  # (4,)
    v: np.ndarray  # (3,) in the frame that holds the optimum
    frame_index: int
    lower_bound: float
    upper_bound: float
    nodes: int
    seconds: float
    solver_seconds: float
    certified: bool
    stop_reason: str
    epsilon: float
    rel_gap: float
    refine: bool
    conic_solves: int = 0  # relaxations solved, bounds tightening included
    history: tuple[Progress, ...] = field(default=())
    frame_searches: tuple[FrameSearch, ...] = field(default=())
    view_scaling: str = "determinant"  # the weighting of the views in (13), see affine_upgrade
    view_reference: np.ndarray | None = None  # (3,) the p at which "determinant" scaled the views
    passes: int = 1  # searches run, each reweighted at the previous one's plane (stratified.upgrade)
    relaxation: str = "residual"  # the nodes' lower bounds (RELAXATIONS)

    @property
    def gap(self) -> float:
        return self.upper_bound - self.lower_bound

    @property
    def iterations(self) -> int:
        """Branchings (each bounds two children): the paper's iteration count."""
        return (self.nodes - 1) // 2

    def to_report(self) -> dict:
        return {
            "plane_at_infinity": self.plane_at_infinity.tolist(),
            "plane_at_infinity_input": self.plane_at_infinity_input.tolist(),
            "lower_bound": self.lower_bound,
            "upper_bound": self.upper_bound,
            "nodes": self.nodes,
            "seconds": self.seconds,
            "solver_seconds": self.solver_seconds,
            "conic_solves": self.conic_solves,
            "certified": self.certified,
            "stop_reason": self.stop_reason,
            "epsilon": self.epsilon,
            "view_scaling": self.view_scaling,
            "relaxation": self.relaxation,
        }


def reference_plane(frame: QuasiAffineFrame, facets: np.ndarray | None = None) -> np.ndarray:
    """(p, 1) of the Chebyshev centre of the frame's chirality polytope (in its box).

    A plane deep inside the region, known before the search (for :func:`scale_views`).
    The frame is checked first as :class:`FrameProblem` does (non-empty polytope, d of
    one sign), so a bad frame gets the same message.  ``facets``: the frame's
    :func:`facet_rows` when the caller has them (0.5 s at 400 views, 32,400 rows).
    """
    lower, upper = np.asarray(frame.box_lower, float), np.asarray(frame.box_upper, float)
    if facets is None:
        facets = facet_rows(frame.inequalities, lower, upper)
    d_sign(np.asarray(frame.H_qa, float)[:, 3], facets, lower, upper)
    centre, _ = chebyshev_centre(np.vstack([box_planes(lower, upper), facets]))
    return plane_from_v(frame.H_qa, centre)


def _input_plane(reconstruction: ProjectiveReconstruction, plane: np.ndarray) -> np.ndarray:
    pi = reconstruction.from_input.T @ plane
    pi = pi / np.linalg.norm(pi)
    return pi if pi[3] >= 0 else -pi


def affine_upgrade(
    reconstruction: ProjectiveReconstruction,
    frames: list[QuasiAffineFrame],
    *,
    epsilon: float = 1e-7,
    rel_gap: float = 0.0,
    refine: bool = True,
    tighten: bool = True,
    max_nodes: int = 20_000,
    max_seconds: float = math.inf,
    progress: Callable[[Progress], None] | None = None,
    view_scaling: str = "determinant",
    pairs: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    relaxation: str = "residual",
) -> AffineResult:
    """The globally optimal plane at infinity of (13) over the chirality regions ``frames``.

    ``refine`` selects the paper's pi_inf(2) (local optimisation of each box's point)
    over pi_inf(1); ``tighten`` adds optimality-based bounds tightening at each node
    (six more conic solves per round, far fewer nodes).  When two frames are feasible both are searched and the better
    optimum kept; the certificate then covers both (lowest lower bound of the two).
    The frames are searched in the order of their :meth:`FrameProblem.start_point`
    values, each search starting from the incumbent of the ones before it: a frame
    without the optimum then only has to be proved above that incumbent (not its own
    minimum to ``epsilon``).  Valid because every search's lower bound holds for
    min(objective, incumbent) over its region.
    A node or time limit gives ``certified=False`` and the gap reached.
    ``view_scaling`` weights the views of (13): "unit" keeps the reconstruction's
    unit-norm cameras, "determinant" applies :func:`scale_views` at the
    :func:`reference_plane` of the first frame (one objective for every frame).
    ``pairs`` (M, 2): the pairs of views (r, j) of one camera whose modulus constraints
    make (13) when the model holds several cameras
    (:func:`colmap_autocal.stratified.modulus.pair_modulus_coefficients`); None: every
    view with the first, the paper's (13).  ``reference`` (3,): the p at which
    "determinant" scales the views instead of the first frame's :func:`reference_plane`.
    """
    start = time.perf_counter()
    if not frames:
        raise AutocalError("no quasi-affine frame: the chiral inequalities are infeasible")
    if view_scaling not in VIEW_SCALINGS:
        raise AutocalError(f"view_scaling must be one of {VIEW_SCALINGS}, got {view_scaling!r}")
    if pairs is None:
        coefficients = modulus_coefficients(reconstruction.cameras)
    else:
        coefficients = pair_modulus_coefficients(reconstruction.cameras, pairs)
    facets = [facet_rows(frame.inequalities, np.asarray(frame.box_lower, float), np.asarray(frame.box_upper, float))
              for frame in frames]
    view_reference = None
    if view_scaling == "determinant":
        view_reference = (
            reference_plane(frames[0], facets[0])[:3] if reference is None else np.asarray(reference, dtype=float)
        )
        coefficients = scale_views(coefficients, view_reference)
    problems = [
        FrameProblem(coefficients, frame, refine, tighten=tighten, tolerance=epsilon, relaxation=relaxation,
                     facets=frame_facets)
        for frame, frame_facets in zip(frames, facets)
    ]
    # Search the frame with the best local optimum first, and hand the incumbent on:
    # a later frame then only has to prove that it holds nothing below it.
    # (One frame needs no order; its search finds its own first incumbent.)
    starts = [problem.start_point() for problem in problems] if len(frames) > 1 else [(None, math.inf)]
    order = sorted(range(len(frames)), key=lambda k: starts[k][1])
    best_index, best_v, best_value = -1, None, math.inf
    searches: list[FrameSearch] = []
    nodes_left, deadline = max_nodes, start + max_seconds
    for index in order:
        frame, problem = frames[index], problems[index]
        incumbent = None
        if best_v is not None:
            v_here = frame.plane_in_frame(frames[best_index].H_qa.T @ np.append(best_v, 1.0))
            if np.all(np.isfinite(v_here)):
                incumbent = (v_here, best_value)
                problem.best_value = min(problem.best_value, best_value)
        result = branch_and_bound(
            problem.bound,
            problem.lower,
            problem.upper,
            abs_gap=epsilon,
            rel_gap=rel_gap,
            max_nodes=max(nodes_left, 1),
            max_seconds=max(deadline - time.perf_counter(), 0.0),
            incumbent=incumbent,
            progress=progress,
        )
        nodes_left -= result.nodes
        searches.append(FrameSearch(index, result))
        if result.x is not None and result.upper_bound < best_value:
            best_index, best_v, best_value = index, result.x, result.upper_bound
        logger.info(
            "affine: frame %d (delta %+d): %s, %d nodes, lower %.6g upper %.6g",
            index, frame.delta, result.stop_reason, result.nodes, result.lower_bound, result.upper_bound,
        )
    searches.sort(key=lambda s: s.frame_index)
    if best_v is None:
        raise AutocalError(
            "the modulus search found no point satisfying the chiral inequalities "
            f"({', '.join(s.result.stop_reason for s in searches)})"
        )
    best = next(s for s in searches if s.frame_index == best_index)
    lower_bound = min(s.result.lower_bound for s in searches)
    upper_bound = best_value
    limits = [s.result.stop_reason for s in searches if s.result.stop_reason not in ("gap", "infeasible")]
    certified = not limits and within_tolerance(lower_bound, upper_bound, epsilon, rel_gap)
    stop_reason = limits[0] if limits else "gap"
    plane = plane_from_v(frames[best_index].H_qa, best_v)
    seconds = time.perf_counter() - start
    if not certified:
        logger.warning(
            "affine upgrade not certified (%s): gap %.3g between lower %.6g and upper %.6g",
            stop_reason, upper_bound - lower_bound, lower_bound, upper_bound,
        )
    return AffineResult(
        plane_at_infinity=plane,
        plane_at_infinity_input=_input_plane(reconstruction, plane),
        v=best_v,
        frame_index=best_index,
        lower_bound=lower_bound,
        upper_bound=upper_bound,
        nodes=sum(s.result.nodes for s in searches),
        seconds=seconds,
        solver_seconds=sum(s.result.solver_seconds for s in searches),
        certified=certified,
        stop_reason=stop_reason,
        epsilon=epsilon,
        rel_gap=rel_gap,
        refine=refine,
        conic_solves=sum(p.solves for p in problems),
        history=best.result.history,
        frame_searches=tuple(searches),
        view_scaling=view_scaling,
        view_reference=view_reference,
        relaxation=relaxation,
    )

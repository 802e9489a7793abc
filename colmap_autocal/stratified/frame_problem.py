"""The modulus problem in one quasi-affine frame: the ``bound`` of the affine stage's search (Sect. 6).

From Chandraker, Agarwal, Kriegman, Belongie, "Globally optimal algorithms for
stratified autocalibration", IJCV 2010.  Per box: a lower bound of (19) over the box
and the chirality polytope (the whole-residual relaxation of
:mod:`colmap_autocal.stratified.residual_relaxation` where the region keeps d off 0,
else (21) of :mod:`colmap_autocal.stratified.modulus_relaxation`), a feasible point
improved by projected Levenberg-Marquardt steps (the paper's pi_inf(2)), and
optimality-based bounds tightening (not in the paper); see
:mod:`colmap_autocal.stratified.affine` for the search and the reasons.
"""

from __future__ import annotations

import math

import numpy as np

from colmap_autocal.bnb.search import NodeBound
from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.chirality import QuasiAffineFrame
from colmap_autocal.stratified.modulus import (
    ModulusCoefficients,
    frame_forms,
    frame_jacobian,
    frame_objective,
    frame_residuals,
)
from colmap_autocal.stratified.modulus_relaxation import ModulusRelaxation, TermBounds
from colmap_autocal.stratified.polytope import (
    bounds_at_vertices,
    box_planes,
    chebyshev_centre,
    d_sign,
    facet_rows,
    region_vertices,
)
from colmap_autocal.stratified.residual_relaxation import ResidualBox, ResidualRelaxation

_REFINE_ITERATIONS = 10
_REFINE_FACTOR = 2.0  # refine a box's point only if within this factor of the best seen
# Bounds tightening is repeated on a node while a round shrinks its box's volume to
# at most this fraction; at most _TIGHTEN_ROUNDS rounds per node.
_TIGHTEN_VOLUME = 0.5
_TIGHTEN_ROUNDS = 4
# "residual": each modulus residual relaxed as a whole (stratified/residual_relaxation.py), (21) where that
# relaxation does not exist; "paper": (21) everywhere, Chandraker et al.'s relaxation.
RELAXATIONS = ("residual", "paper")


def _volume_ratio(lower: np.ndarray, upper: np.ndarray, new_lower: np.ndarray, new_upper: np.ndarray) -> float:
    """Volume of the box (new_lower, new_upper) over that of (lower, upper) (3,); flat edges count 1."""
    old_width = upper - lower
    return float(np.prod((new_upper - new_lower) / np.where(old_width > 0, old_width, 1.0)))


class FrameProblem:
    """The modulus problem in one quasi-affine frame: the ``bound`` of the search."""

    def __init__(
        self,
        coefficients: ModulusCoefficients,
        frame: QuasiAffineFrame,
        refine: bool,
        tighten: bool = True,
        tolerance: float = 0.0,
        relaxation: str = "residual",
        facets: np.ndarray | None = None,
    ) -> None:
        self.frame = frame
        self.forms = frame_forms(coefficients, frame.H_qa)
        self.lower = np.asarray(frame.box_lower, dtype=float)
        self.upper = np.asarray(frame.box_upper, dtype=float)
        # ``facets``: the frame's facet_rows, when the caller computed them already
        self.facets = facet_rows(frame.inequalities, self.lower, self.upper) if facets is None else facets
        self.refine = refine
        self.relaxation = ModulusRelaxation(self.forms, self.facets)
        # ``tighten``: optimality-based bounds tightening at every node that the
        # incumbent does not close; nodes within ``tolerance`` of it are left alone.
        self.tighten = tighten
        self.tolerance = tolerance
        self.cap_relaxation = ModulusRelaxation(self.forms, self.facets, cap=True)
        self.d_sign = d_sign(self.forms.d, self.facets, self.lower, self.upper)
        if relaxation not in RELAXATIONS:
            raise AutocalError(f"relaxation must be one of {RELAXATIONS}, got {relaxation!r}")
        self.residual, self.residual_cap = None, None
        if relaxation == "residual":
            self.residual = ResidualRelaxation(self.forms, frame.H_qa, self.facets, self.d_sign)
            self.residual_cap = ResidualRelaxation(self.forms, frame.H_qa, self.facets, self.d_sign, cap=True)
        self.best_value = math.inf  # best objective seen by bound(), to decide when to refine
        self._fallback_boxes: list[tuple[np.ndarray, np.ndarray, int]] = []  # see _may_fall_back

    def _term_bounds(self, vertices: np.ndarray | None) -> TermBounds | None:
        """Bounds of a_j, b_j, c_j, d over the region with these vertices (None: empty region)."""
        if vertices is None:
            return None
        low, high = bounds_at_vertices(self.forms.W, vertices)
        # d keeps the root's sign on the polytope; on a box only the closure can reach 0
        if self.d_sign > 0:
            low[-1] = max(low[-1], 0.0)
        else:
            high[-1] = min(high[-1], 0.0)
        if low[-1] >= high[-1]:
            return None
        return TermBounds(low, high)

    def bounds(self, lower: np.ndarray, upper: np.ndarray) -> TermBounds | None:
        """Bounds of a_j, b_j, c_j, d over the box intersected with the polytope (None: they miss)."""
        return self._term_bounds(region_vertices(self.facets, lower, upper))

    def _relax(self, lower: np.ndarray, upper: np.ndarray):
        """One relaxation of the box: (lower bound, the minimiser's v or None, solver seconds, its data).

        The whole-residual relaxation where it exists (the region keeps d away from 0),
        else (21); the data (a ResidualBox or TermBounds) is what bounds tightening
        needs, None for an empty region (bound +inf).
        """
        vertices = region_vertices(self.facets, lower, upper)
        if vertices is None:
            return math.inf, None, 0.0, None
        if self.residual is not None:
            box = self.residual.prepare(vertices, lower, upper)
            if box is not None:
                bound, p, seconds = self.residual.solve(box)
                if not math.isnan(bound):  # a failed solve (conditioning) falls back to (21)
                    v = None if p is None else self.frame.plane_in_frame(np.append(p, 1.0))
                    return bound, v, seconds, box
        bounds = self._term_bounds(vertices)
        if bounds is None:
            return math.inf, None, 0.0, None
        solution = self.relaxation.solve(lower, upper, bounds)
        return solution.lower_bound, solution.v, solution.solver_seconds, bounds

    def _tighten(self, lower: np.ndarray, upper: np.ndarray, data, cap: float, fall_back: bool = False):
        """A box around {v in the box: the relaxation of ``data`` holds with objective <= cap}, or None if empty.

        Returns (lower, upper, solver seconds, whether (21)'s tightening followed and paid).
        With ``fall_back``, a whole-residual round that gains little (volume ratio above
        ``_TIGHTEN_VOLUME``) is followed by (21)'s tightening of the box it left: on wide
        boxes whose Taylor remainders void most of its rows (21) narrows far more (the
        400-view orbit's root: volume 0.94 against 0.26); where no Taylor row holds at
        all, (21)'s tightening replaces the residual round.  Each box keeps every point of
        objective <= cap, so the nested result does too.
        """
        if not isinstance(data, ResidualBox):
            result = self.cap_relaxation.tighten(lower, upper, data, cap, self.bounds)
            return None if result is None else (*result, False)
        if fall_back and not np.isfinite(data.remainder).any():
            # no Taylor row holds: the residual relaxation is its envelopes alone, (21)'s kind
            bounds = self.bounds(lower, upper)
            result = None if bounds is None else self.cap_relaxation.tighten(lower, upper, bounds, cap, self.bounds)
            if result is None:
                return None
            return (*result, _volume_ratio(lower, upper, result[0], result[1]) <= _TIGHTEN_VOLUME)
        result = self._tighten_residual(lower, upper, data, cap)
        if result is None or not fall_back or _volume_ratio(lower, upper, result[0], result[1]) <= _TIGHTEN_VOLUME:
            return None if result is None else (*result, False)
        new_lower, new_upper, seconds = result
        bounds = self.bounds(new_lower, new_upper)
        if bounds is None:
            return None
        result = self.cap_relaxation.tighten(new_lower, new_upper, bounds, cap, self.bounds)
        if result is None:
            return None
        paid = _volume_ratio(new_lower, new_upper, result[0], result[1]) <= _TIGHTEN_VOLUME
        return result[0], result[1], seconds + result[2], paid

    def _may_fall_back(self, lower: np.ndarray, upper: np.ndarray) -> bool:
        """Whether this node tries (21)'s tightening after a whole-residual round that gains little.

        At the root, and at the children of every node where that fallback paid: those
        nodes' boxes are kept in ``_fallback_boxes`` with the count of their children
        (the search bisects each kept box once, into two children evaluated before any
        grandchild).  Where the residual relaxation's tightening beats (21)'s (narrow
        lenses: 108 of 109 rounds on robot_arm's model) the fallback costs 6 solves a
        node for nothing, so a branch stops trying it once it did not pay.
        """
        if np.array_equal(lower, self.lower) and np.array_equal(upper, self.upper):
            return True
        for k, (lo, up, children) in enumerate(self._fallback_boxes):
            if np.all(lower >= lo) and np.all(upper <= up):
                if children == 1:
                    del self._fallback_boxes[k]
                else:
                    self._fallback_boxes[k] = (lo, up, children - 1)
                return True
        return False

    def _tighten_residual(self, lower: np.ndarray, upper: np.ndarray, data: ResidualBox, cap: float):
        """The whole-residual relaxation's tightening: (lower, upper, solver seconds) or None if empty."""
        # One axis at a time, the relaxation rebuilt on the narrowed box in between (its
        # ranges and Taylor remainders shrink with it), as (21)'s tightening does.
        lower, upper, seconds = lower.copy(), upper.copy(), 0.0
        for axis in range(3):
            result = self.residual_cap.tighten(data, cap, (axis,))
            if result is None:
                return None
            v_low, v_high, spent = result
            seconds += spent
            lower[axis] = min(max(lower[axis], v_low[axis]), upper[axis])
            upper[axis] = max(min(upper[axis], v_high[axis]), lower[axis])
            if axis < 2:
                vertices = region_vertices(self.facets, lower, upper)
                if vertices is None:
                    return None
                data = self.residual_cap.prepare(vertices, lower, upper) or data
        return lower, upper, seconds

    @property
    def solves(self) -> int:
        """Conic programs solved so far, bounds tightening included."""
        counts = [self.relaxation.solves, self.cap_relaxation.solves]
        if self.residual is not None:
            counts += [self.residual.solves, self.residual_cap.solves]
        return sum(counts)

    def feasible(self, v: np.ndarray) -> bool:
        return bool(np.all(self.facets[:, :3] @ v + self.facets[:, 3] > 0.0))

    def local_refine(self, v: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """Local least squares on (19) inside the box, from v ("pi_inf(2)").

        A few projected Levenberg-Marquardt steps in the three unknowns: cheaper than a
        general solver's set-up, and any point of the box it reaches is a valid upper
        bound (checked against the polytope by the caller).
        """
        v = np.clip(v, lower, upper)
        r = frame_residuals(self.forms, v)
        cost = float(r @ r)
        if not math.isfinite(cost):
            return v
        damping = 1e-3
        for _ in range(_REFINE_ITERATIONS):
            J = frame_jacobian(self.forms, v)
            if not np.all(np.isfinite(J)):
                break
            JtJ, Jtr = J.T @ J, J.T @ r
            scale = np.diag(JtJ).copy() + 1e-300
            improved = False
            for _ in range(8):
                step = np.linalg.solve(JtJ + damping * np.diag(scale), -Jtr)
                candidate = np.clip(v + step, lower, upper)
                r_new = frame_residuals(self.forms, candidate)
                cost_new = float(r_new @ r_new)
                if math.isfinite(cost_new) and cost_new < cost:
                    improved = True
                    converged = cost - cost_new <= 1e-10 * cost
                    v, r, cost = candidate, r_new, cost_new
                    damping = max(damping / 10.0, 1e-12)
                    break
                damping *= 10.0
            if not improved or converged:
                break
        return v

    def start_point(self) -> tuple[np.ndarray | None, float]:
        """A feasible point before the search and its value: local refinement from the Chebyshev centre.

        Used to order the frames' searches (best first); it does not change ``best_value``.
        """
        centre, radius = chebyshev_centre(np.vstack([box_planes(self.lower, self.upper), self.facets]))
        if not radius > 0.0:
            return None, math.inf
        point, value = centre, frame_objective(self.forms, centre)
        refined = self.local_refine(centre, self.lower, self.upper)
        if self.feasible(refined):
            refined_value = frame_objective(self.forms, refined)
            if refined_value < value:
                point, value = refined, refined_value
        return point, value

    def candidate(self, v: np.ndarray | None, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, float]:
        """A feasible point of the box from the relaxation's v (refined if asked) and its value."""
        if v is None:
            return None, math.inf
        v = np.clip(v, lower, upper)
        point, value = None, math.inf
        if self.feasible(v):
            point, value = v, frame_objective(self.forms, v)
        # Refining costs as much as the solve; a point far above the incumbent would
        # have to improve by more than half to matter, which local steps rarely give.
        if self.refine and (point is None or value < _REFINE_FACTOR * self.best_value):
            start = v if point is not None else 0.5 * (lower + upper)
            refined = self.local_refine(start, lower, upper)
            if self.feasible(refined):
                refined_value = frame_objective(self.forms, refined)
                if refined_value < value:
                    point, value = refined, refined_value
        self.best_value = min(self.best_value, value)
        return point, value

    def bound(self, lower: np.ndarray, upper: np.ndarray) -> NodeBound:
        """Lower bound (21) of the box, a point of it, and (with ``tighten``) a smaller box.

        Bounds tightening keeps every point whose objective is at most the best value
        seen (the incumbent), so the lower bound returned holds for min(objective,
        incumbent) over the whole box, which is what the search needs.
        """
        lower_bound, v, seconds, data = self._relax(lower, upper)
        if v is None:
            return NodeBound(lower_bound=lower_bound, solver_seconds=seconds)
        best_point, best_value = self.candidate(v, lower, upper)
        box_lower, box_upper = lower, upper
        cap = math.inf
        fall_back, paid = self.residual is not None and self._may_fall_back(lower, upper), False
        for _ in range(_TIGHTEN_ROUNDS if self.tighten else 0):
            if not (math.isfinite(self.best_value) and lower_bound < self.best_value - self.tolerance):
                break
            cap = self.best_value
            tightened = self._tighten(box_lower, box_upper, data, cap, fall_back)
            if tightened is None:
                lower_bound = max(lower_bound, cap)
                break
            new_lower, new_upper, tighten_seconds, fell_back = tightened
            paid = paid or fell_back
            seconds += tighten_seconds
            ratio = _volume_ratio(box_lower, box_upper, new_lower, new_upper)
            box_lower, box_upper = new_lower, new_upper
            if ratio > _TIGHTEN_VOLUME:
                break  # little gained: the bound of the larger box stands
            new_bound, v, relax_seconds, new_data = self._relax(box_lower, box_upper)
            seconds += relax_seconds
            if math.isnan(new_bound):
                break
            lower_bound = max(lower_bound, new_bound)
            if new_data is None:
                break  # the narrowed box misses the polytope: bound +inf, capped below
            data = new_data
            point, value = self.candidate(v, box_lower, box_upper)
            if value < best_value:
                best_point, best_value = point, value
        if paid:
            self._fallback_boxes.append((box_lower.copy(), box_upper.copy(), 2))
        return NodeBound(
            lower_bound=min(lower_bound, cap),
            point=best_point,
            value=best_value,
            solver_seconds=seconds,
            box_lower=None if cap == math.inf else box_lower,
            box_upper=None if cap == math.inf else box_upper,
        )

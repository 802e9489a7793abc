"""Bounds on the intrinsics, mapped to a box on the DIAC (Sect. 7.3, last paragraph).

The user states ranges for fx, fy, cx, cy (pixels) and the skew (a fraction of fx);
interval arithmetic (Moore 1966) turns them into ranges of the five unknown entries of
the normalized DIAC omega = K_n K_n^T (K_n = T K_pix, T from ``image_normalization``,
so omega_33 = 1).  Entry order everywhere in the stratified package:

    DIAC_ENTRIES = (w11, w12, w13, w22, w23)

With K_n = [[a, s a, u], [0, b, v], [0, 0, 1]] (s the skew fraction):

    w11 = a^2 (1 + s^2) + u^2,  w12 = s a b + u v,  w13 = u,  w22 = b^2 + v^2,  w23 = v.

Each entry is a sum of terms in disjoint parameters, so the interval box below is the
exact bounding box of the set of DIACs the ranges allow (no dependency blow-up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.projective.normalization import image_normalization

DIAC_ENTRIES = ("w11", "w12", "w13", "w22", "w23")
_DIAC_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2))

Interval = tuple[float, float]

# The CLI option that sets each range, so a refused range names what the user typed.
OPTION = {
    "fx": "--focal-range",
    "fy": "--focal-range",
    "focal_factors": "--focal-range",
    "cx": "--principal-point-range",
    "cy": "--principal-point-range",
    "skew": "--skew-max",
}
# Focal lengths are refused beyond these multiples of the larger image side: past them the
# DIAC box's entries (squares of the normalized focal) lose all precision or overflow.
MIN_FOCAL_FACTOR = 1e-2
MAX_FOCAL_FACTOR = 1e3
MAX_SKEW = 1.0  # |K_12| / fx: a 45-degree pixel shear; anything larger is not a camera
MAX_FOCAL_PIXELS = 1e9  # before the image size is known: MAX_FOCAL_FACTOR times a million-pixel side


@dataclass(frozen=True)
class IntrinsicsBounds:
    """Ranges of the pinhole intrinsics, in pixels (COLMAP convention, pixel centres at +0.5).

    ``None`` means the default a user would accept without thinking, resolved against
    the image size by ``resolved``: focal lengths from 0.3x to 10x the larger image
    side, the principal point within the central half of the image (each axis), and
    ``skew`` (K_12 as a fraction of fx) within +/-1 %.
    """

    fx: Interval | None = None
    fy: Interval | None = None
    cx: Interval | None = None
    cy: Interval | None = None
    skew: Interval = (-0.01, 0.01)
    focal_factors: Interval = (0.3, 10.0)  # default focal range, in units of the larger side

    def __post_init__(self) -> None:
        # What needs no image size is refused at once, so a CLI fails before reading the model.
        _check_ranges(self)

    def resolved(self, image_size: tuple[float, float]) -> "IntrinsicsBounds":
        """All ranges explicit for this image size, validated (AutocalError if not)."""
        width, height = _image_size(image_size)
        side = max(width, height)
        lo_factor, hi_factor = _interval("focal_factors", self.focal_factors)
        default_focal = (lo_factor * side, hi_factor * side)
        resolved = IntrinsicsBounds(
            fx=_interval("fx", self.fx if self.fx is not None else default_focal),
            fy=_interval("fy", self.fy if self.fy is not None else default_focal),
            cx=_interval("cx", self.cx if self.cx is not None else (0.25 * width, 0.75 * width)),
            cy=_interval("cy", self.cy if self.cy is not None else (0.25 * height, 0.75 * height)),
            skew=_interval("skew", self.skew),
            focal_factors=(lo_factor, hi_factor),
        )
        _check_against_image(resolved, width, height)
        return resolved

    def parameters_at_bounds(
        self, K_pix: np.ndarray, image_size: tuple[float, float], rtol: float = 1e-6
    ) -> tuple[str, ...]:
        """Names of the parameters of the pixel K outside their range or on its edge.

        "On the edge" means within ``rtol`` of the range's width; a range of zero width
        (a parameter the user fixed) only counts when K leaves it by more than ``rtol``
        of the value.
        """
        b = self.resolved(image_size)
        fx = K_pix[0, 0]
        values = {"fx": fx, "fy": K_pix[1, 1], "cx": K_pix[0, 2], "cy": K_pix[1, 2], "skew": K_pix[0, 1] / fx}
        names = []
        for name, value in values.items():
            lo, hi = getattr(b, name)
            slack = rtol * (hi - lo) if hi > lo else -rtol * max(abs(lo), 1.0)
            if not lo + slack < value < hi - slack:
                names.append(name)
        return tuple(names)


def _image_size(image_size: tuple[float, float]) -> tuple[float, float]:
    try:
        width, height = (float(x) for x in image_size)
    except (TypeError, ValueError):
        raise AutocalError(f"image size must be (width, height), got {image_size!r}") from None
    if not (math.isfinite(width) and math.isfinite(height) and width > 0 and height > 0):
        raise AutocalError(f"image size must be positive, got {image_size!r}")
    return width, height


def _refuse(name: str, problem: str) -> AutocalError:
    return AutocalError(f"intrinsics bounds ({OPTION[name]}): {problem}")


def _interval(name: str, value) -> Interval:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise _refuse(name, f"{name} must be a (low, high) pair, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise _refuse(name, f"the {name} range ({lo}, {hi}) is not finite")
    if lo > hi:
        raise _refuse(name, f"the {name} range ({lo}, {hi}) is inverted (low > high)")
    return lo, hi


def _check_ranges(b: IntrinsicsBounds) -> None:
    """The image-independent checks: pairs, finite, ordered, positive focal, bounded focal and skew."""
    for name in ("fx", "fy", "cx", "cy"):
        if getattr(b, name) is None:
            continue
        lo, hi = _interval(name, getattr(b, name))
        if name in ("fx", "fy") and (lo <= 0.0 or hi > MAX_FOCAL_PIXELS):
            raise _refuse(name, f"the {name} range ({lo:g}, {hi:g}) px must lie within (0, {MAX_FOCAL_PIXELS:g}]")
    lo, hi = _interval("focal_factors", b.focal_factors)
    if lo < MIN_FOCAL_FACTOR or hi > MAX_FOCAL_FACTOR:
        raise _refuse(
            "focal_factors",
            f"the focal factors ({lo:g}, {hi:g}) must lie within {MIN_FOCAL_FACTOR:g}x..{MAX_FOCAL_FACTOR:g}x",
        )
    lo, hi = _interval("skew", b.skew)
    if max(abs(lo), abs(hi)) > MAX_SKEW:
        raise _refuse("skew", f"the skew range ({lo:g}, {hi:g}) exceeds {MAX_SKEW:g} (|K_12| / fx)")


def _check_against_image(b: IntrinsicsBounds, width: float, height: float) -> None:
    """Ranges that no camera of this image size can meet: a focal far from the image side, a principal point off it."""
    side = max(width, height)
    lo_focal, hi_focal = MIN_FOCAL_FACTOR * side, MAX_FOCAL_FACTOR * side
    for name in ("fx", "fy"):
        lo, hi = getattr(b, name)
        if lo < lo_focal or hi > hi_focal:
            raise _refuse(
                name,
                f"the {name} range ({lo:g}, {hi:g}) px leaves {lo_focal:g}..{hi_focal:g} px "
                f"({MIN_FOCAL_FACTOR:g}x to {MAX_FOCAL_FACTOR:g}x the larger side of a {width:g}x{height:g} image)",
            )
    for name, size in (("cx", width), ("cy", height)):
        lo, hi = getattr(b, name)
        if lo < 0.0 or hi > size:
            raise _refuse(name, f"the {name} range ({lo:g}, {hi:g}) px leaves the image (0..{size:g} px)")


# Interval arithmetic (Moore): exact ranges of +, *, square on independent intervals.
def _add(x: Interval, y: Interval) -> Interval:
    return x[0] + y[0], x[1] + y[1]


def _mul(x: Interval, y: Interval) -> Interval:
    products = (x[0] * y[0], x[0] * y[1], x[1] * y[0], x[1] * y[1])
    return min(products), max(products)


def _square(x: Interval) -> Interval:
    if x[0] >= 0.0:
        return x[0] ** 2, x[1] ** 2
    if x[1] <= 0.0:
        return x[1] ** 2, x[0] ** 2
    return 0.0, max(x[0] ** 2, x[1] ** 2)


def _negate(x: Interval) -> Interval:
    return -x[1], -x[0]


def _abs_max(x: Interval) -> float:
    return max(abs(x[0]), abs(x[1]))


def normalized_ranges(bounds: IntrinsicsBounds, image_size: tuple[float, float]) -> dict[str, Interval]:
    """Ranges of a = fx_n, b = fy_n, u = cx_n, v = cy_n (K_n = T K_pix) and s = skew fraction."""
    b = bounds.resolved(image_size)
    T = image_normalization(*_image_size(image_size))
    scale, ox, oy = T[0, 0], T[0, 2], T[1, 2]
    return {
        "a": (b.fx[0] * scale, b.fx[1] * scale),
        "b": (b.fy[0] * scale, b.fy[1] * scale),
        "u": (b.cx[0] * scale + ox, b.cx[1] * scale + ox),
        "v": (b.cy[0] * scale + oy, b.cy[1] * scale + oy),
        "s": b.skew,
    }


def diac_box(bounds: IntrinsicsBounds, image_size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Box [lower, upper] on (w11, w12, w13, w22, w23) of omega = K_n K_n^T (Sect. 7.3, interval arithmetic)."""
    r = normalized_ranges(bounds, image_size)
    a, b, u, v, s = r["a"], r["b"], r["u"], r["v"], r["s"]
    w11 = _add(_mul(_square(a), _add((1.0, 1.0), _square(s))), _square(u))
    w12 = _add(_mul(s, _mul(a, b)), _mul(u, v))
    w22 = _add(_square(b), _square(v))
    entries = (w11, w12, u, w22, v)
    return np.array([e[0] for e in entries]), np.array([e[1] for e in entries])


PARAMETERS = ("a", "b", "u", "v", "s")  # K_n = [[a, s a, u], [0, b, v], [0, 0, 1]]
# Relative widening of the contracted boxes against rounding, so that no K of the ranges is cut.
_CONTRACTION_MARGIN = 1e-12


def parameter_box(bounds: IntrinsicsBounds, image_size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Box [lower, upper] on p = (a, b, u, v, s), the normalized intrinsics (the order of PARAMETERS)."""
    r = normalized_ranges(bounds, image_size)
    return np.array([r[k][0] for k in PARAMETERS]), np.array([r[k][1] for k in PARAMETERS])


def diac_from_parameters(p: np.ndarray) -> np.ndarray:
    """(w11, w12, w13, w22, w23) of omega = K_n K_n^T for p = (a, b, u, v, s) (the module docstring's formulas)."""
    a, b, u, v, s = (float(x) for x in p)
    return np.array([a * a * (1.0 + s * s) + u * u, s * a * b + u * v, u, b * b + v * v, v])


def parameters_from_diac(w: np.ndarray) -> np.ndarray:
    """p = (a, b, u, v, s) of the K_n with omega = K_n K_n^T; AutocalError if omega is not positive definite."""
    K = intrinsics_from_diac(diac_matrix(w))
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1] / K[0, 0]])


def intrinsics_from_parameters(p: np.ndarray) -> np.ndarray:
    """K_n = [[a, s a, u], [0, b, v], [0, 0, 1]]."""
    a, b, u, v, s = (float(x) for x in p)
    return np.array([[a, s * a, u], [0.0, b, v], [0.0, 0.0, 1.0]])


def nearest_parameters(w: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
    """The K of omega(w), each parameter clipped into its range: a point of the K box near w.

    The DIAC box is only an outer approximation of the DIACs of the K box, so a point
    of the DIAC box can have its K outside the ranges; the clipped K is inside them
    (and its omega >= ``diac_min_eigenvalue`` I).  None when omega(w) has no K.
    """
    try:
        p = parameters_from_diac(w)
    except AutocalError:
        return None
    return np.clip(p, lower, upper)


def _meet(x: Interval, y: Interval) -> Interval | None:
    """x intersected with y widened by a relative 1e-12 (rounding never cuts a point of x)."""
    pad = _CONTRACTION_MARGIN * max(abs(y[0]), abs(y[1]), 1e-300)
    lo, hi = max(x[0], y[0] - pad), min(x[1], y[1] + pad)
    return (lo, hi) if lo <= hi else None


def _sqrt(x: Interval) -> Interval | None:
    return None if x[1] < 0.0 else (math.sqrt(max(x[0], 0.0)), math.sqrt(x[1]))


def _divide_positive(x: Interval, y: Interval) -> Interval:
    """x / y for y > 0."""
    return min(x[0] / y[0], x[0] / y[1]), max(x[1] / y[0], x[1] / y[1])


def contract_diac_box(
    lower: np.ndarray, upper: np.ndarray, p_lower: np.ndarray, p_upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """A sub-box of [lower, upper] holding every omega(p) in it with p in [p_lower, p_upper]; None if there is none.

    One forward-backward pass of interval arithmetic on the module docstring's formulas
    (u = w13, v = w23, b^2 = w22 - v^2, a^2 (1 + s^2) = w11 - u^2, s a b = w12 - u v,
    then the entries again from the narrowed parameters), each derived range widened
    by a relative 1e-12 against rounding.  Bounding this box instead of the node's keeps the
    branch and bound on DIACs that have a K inside the ranges (Sect. 7.3 maps the K
    box to its bounding DIAC box, a superset).
    """
    w = [(float(lo), float(hi)) for lo, hi in zip(lower, upper)]
    a, b, u, v, s = ((float(lo), float(hi)) for lo, hi in zip(p_lower, p_upper))
    u, v = _meet(u, w[2]), _meet(v, w[4])
    if u is None or v is None:
        return None
    b_sq = _meet(_square(b), _add(w[3], _negate(_square(v))))
    a_sq_scaled = _meet(_mul(_square(a), _add((1.0, 1.0), _square(s))), _add(w[0], _negate(_square(u))))
    if b_sq is None or a_sq_scaled is None:
        return None
    b = _meet(b, _sqrt(b_sq))
    a = _meet(a, _sqrt(_divide_positive(a_sq_scaled, _add((1.0, 1.0), _square(s)))))
    if a is None or b is None:
        return None
    s = _meet(s, _divide_positive(_add(w[1], _negate(_mul(u, v))), _mul(a, b)))
    if s is None:
        return None
    forward = (
        _add(_mul(_square(a), _add((1.0, 1.0), _square(s))), _square(u)),
        _add(_mul(s, _mul(a, b)), _mul(u, v)),
        u,
        _add(_square(b), _square(v)),
        v,
    )
    out = [_meet(x, y) for x, y in zip(w, forward)]
    if any(x is None for x in out):
        return None
    return np.array([x[0] for x in out]), np.array([x[1] for x in out])


def diac_min_eigenvalue(bounds: IntrinsicsBounds, image_size: tuple[float, float]) -> float:
    """A positive lower bound on lambda_min(omega) over every K_n the ranges allow.

    lambda_min(K K^T) = sigma_min(K)^2 = 1 / ||K^-1||_2^2 >= 1 / ||K^-1||_F^2, and
    ||K^-1||_F^2 = 1/a^2 + s^2/b^2 + (s v / b - u / a)^2 + (1 + v^2)/b^2 + 1 is bounded
    above term by term.  This keeps h3^T omega h3 away from zero, so the scale factors
    lambda_i of (24) have finite bounds (a plain PSD constraint would allow omega
    singular and lambda_i unbounded).
    """
    r = normalized_ranges(bounds, image_size)
    a_min, b_min = r["a"][0], r["b"][0]
    s_max, u_max, v_max = _abs_max(r["s"]), _abs_max(r["u"]), _abs_max(r["v"])
    frobenius_sq = (
        1.0 / a_min**2
        + s_max**2 / b_min**2
        + (s_max * v_max / b_min + u_max / a_min) ** 2
        + (1.0 + v_max**2) / b_min**2
        + 1.0
    )
    return 1.0 / frobenius_sq


def diac_vector(omega: np.ndarray) -> np.ndarray:
    """The five unknown entries (w11, w12, w13, w22, w23) of omega scaled to omega_33 = 1."""
    omega = np.asarray(omega, dtype=float)
    omega = omega / omega[2, 2]
    return np.array([omega[j, k] for j, k in _DIAC_INDEX])


def diac_matrix(w: np.ndarray) -> np.ndarray:
    """Symmetric omega with omega_33 = 1 from (w11, w12, w13, w22, w23)."""
    w11, w12, w13, w22, w23 = (float(x) for x in w)
    return np.array([[w11, w12, w13], [w12, w22, w23], [w13, w23, 1.0]])


def intrinsics_from_diac(omega: np.ndarray) -> np.ndarray:
    """Upper-triangular K with K_33 = 1 and omega = K K^T (Cholesky of the reversed matrix).

    Raises AutocalError if omega is not positive definite (no real K exists).
    """
    omega = np.asarray(omega, dtype=float)
    if not omega[2, 2] > 0.0:
        raise AutocalError("the DIAC is not positive definite (omega_33 <= 0): no camera matrix K exists")
    w = diac_vector(omega)
    k13, k23 = w[2], w[4]
    k22_sq = w[3] - k23**2
    if not k22_sq > 0.0:
        raise AutocalError("the DIAC is not positive definite: no camera matrix K exists")
    k22 = math.sqrt(k22_sq)
    k12 = (w[1] - k13 * k23) / k22
    k11_sq = w[0] - k13**2 - k12**2
    if not k11_sq > 0.0:
        raise AutocalError("the DIAC is not positive definite: no camera matrix K exists")
    return np.array([[math.sqrt(k11_sq), k12, k13], [0.0, k22, k23], [0.0, 0.0, 1.0]])


def normalize_intrinsics(K_pix: np.ndarray, image_size: tuple[float, float]) -> np.ndarray:
    """K_n = T K_pix (the convention of ``image_normalization``)."""
    return image_normalization(*_image_size(image_size)) @ np.asarray(K_pix, dtype=float)


def pixel_intrinsics(K_normalized: np.ndarray, image_size: tuple[float, float]) -> np.ndarray:
    """K_pix = T^-1 K_n, scaled so K_33 = 1."""
    K = np.linalg.solve(image_normalization(*_image_size(image_size)), np.asarray(K_normalized, dtype=float))
    return K / K[2, 2]


# The square-pixel model (fx = fy = f, zero skew): three unknowns x = (f, u, v), normalized.
def square_parameter_box(bounds: IntrinsicsBounds, image_size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Box [lower, upper] on x = (f, u, v) of K_n = [[f, 0, u], [0, f, v], [0, 0, 1]] inside the ranges.

    f lies in both the fx and the fy range; AutocalError when they do not overlap or
    the skew range excludes zero (no square-pixel camera satisfies the ranges).
    """
    r = normalized_ranges(bounds, image_size)
    f = (max(r["a"][0], r["b"][0]), min(r["a"][1], r["b"][1]))
    if f[0] > f[1]:
        raise _refuse("fx", "the fx and fy ranges do not overlap: no camera with square pixels (--camera-model free)")
    if not r["s"][0] <= 0.0 <= r["s"][1]:
        raise _refuse("skew", "the skew range excludes zero: no camera with square pixels (--camera-model free)")
    return np.array([f[0], r["u"][0], r["v"][0]]), np.array([f[1], r["u"][1], r["v"][1]])


def square_parameters(x: np.ndarray) -> np.ndarray:
    """p = (a, b, u, v, s) = (f, f, u, v, 0) of x = (f, u, v)."""
    f, u, v = (float(y) for y in x)
    return np.array([f, f, u, v, 0.0])


def square_model_box(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (t, u, v) box, t = f^2, of an (f, u, v) box with f > 0: what the square relaxation takes."""
    return (np.array([lower[0] ** 2, lower[1], lower[2]]), np.array([upper[0] ** 2, upper[1], upper[2]]))


def square_diac_box(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box on (w11, w12, w13, w22, w23) of the DIACs [[f^2 + u^2, uv, u], [uv, f^2 + v^2, v], [u, v, 1]] of an (f, u, v) box.

    Interval arithmetic; each entry is a sum of terms in distinct parameters, so the box is exact.
    """
    f, u, v = ((float(lo), float(hi)) for lo, hi in zip(lower, upper))
    t = _square(f)
    entries = (_add(t, _square(u)), _mul(u, v), u, _add(t, _square(v)), v)
    return np.array([e[0] for e in entries]), np.array([e[1] for e in entries])

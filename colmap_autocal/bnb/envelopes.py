"""Convex and concave relaxations of Appendix A as linear inequality rows.

Every relaxation comes in two forms:

* ``*_rows``: coefficient arrays ``G, h`` with ``G @ local_vars <= h``, vectorised
  over a leading axis (one set of bounds per term), so that a conic program can
  stack them.  The local variable order is documented on each function.
* evaluators (``*_under`` / ``*_over``): the value of the relaxation at given
  points, in closed form, used by the tests (and by anyone who wants to see the
  envelope).  The rows and the evaluators describe the same sets.

All bounds are arrays (or scalars) broadcast together; ``x_l <= x_u``.
"""

from __future__ import annotations

import numpy as np

# Below this width (relative to the magnitude of the interval) an interval is treated
# as a point: A.6/A.7 divide by x_u - x_l and stop being well conditioned.
_DEGENERATE_WIDTH = 1e-12
# Below this ratio |x_l| / x_u the line (A.9) is nearly vertical; its partner (A.8)
# alone is still a valid (slightly looser) overestimator, and far better conditioned.
_STEEP_RATIO = 1e-6

CBRT_TIMES_ROWS = 13  # rows per term of cbrt_times_rows (8 without the exact halves)
CBRT_TIMES_VARS = 5  # local variables (x, y, z, t, y_p) (4 without the exact halves)
LIFTED_ROWS = 8


def _arrays(*values: np.ndarray | float) -> list[np.ndarray]:
    return [np.asarray(a, dtype=float) for a in np.broadcast_arrays(*values)]


# --------------------------------------------------------------------------- A.2-A.4


def mccormick_rows(x_l, x_u, y_l, y_u) -> tuple[np.ndarray, np.ndarray]:
    """Relaxation (A.4) of z = x y over [x_l, x_u] x [y_l, y_u].

    Local variables (x, y, z).  Returns G (..., 4, 3), h (..., 4): the two
    under-estimating planes (A.2) and the two over-estimating planes (A.3).
    """
    x_l, x_u, y_l, y_u = _arrays(x_l, x_u, y_l, y_u)
    G = np.zeros(x_l.shape + (4, 3))
    h = np.zeros(x_l.shape + (4,))
    # z >= x_l y + y_l x - x_l y_l
    G[..., 0, :] = np.stack([y_l, x_l, -np.ones_like(x_l)], axis=-1)
    h[..., 0] = x_l * y_l
    # z >= x_u y + y_u x - x_u y_u
    G[..., 1, :] = np.stack([y_u, x_u, -np.ones_like(x_l)], axis=-1)
    h[..., 1] = x_u * y_u
    # z <= x_u y + y_l x - x_u y_l
    G[..., 2, :] = np.stack([-y_l, -x_u, np.ones_like(x_l)], axis=-1)
    h[..., 2] = -x_u * y_l
    # z <= x_l y + y_u x - x_l y_u
    G[..., 3, :] = np.stack([-y_u, -x_l, np.ones_like(x_l)], axis=-1)
    h[..., 3] = -x_l * y_u
    return G, h


def mccormick_under(x, y, x_l, x_u, y_l, y_u) -> np.ndarray:
    """Convex envelope (A.2) of x y."""
    return np.maximum(x_l * y + y_l * x - x_l * y_l, x_u * y + y_u * x - x_u * y_u)


def mccormick_over(x, y, x_l, x_u, y_l, y_u) -> np.ndarray:
    """Concave envelope (A.3) of x y."""
    return np.minimum(x_u * y + y_l * x - x_u * y_l, x_l * y + y_u * x - x_l * y_u)


# --------------------------------------------------------------------------- A.1


def power_8_3_over_line(x_l, x_u) -> tuple[np.ndarray, np.ndarray]:
    """Chord (A.1) of |x|^(8/3) over [x_l, x_u]: ``slope, intercept``.

    |x|^(8/3) = (x^(1/3))^8 is convex on the whole line, so the chord overestimates
    it whatever the signs; for a point-like interval the constant max is used.
    """
    x_l, x_u = _arrays(x_l, x_u)
    f_l = np.abs(x_l) ** (8.0 / 3.0)
    f_u = np.abs(x_u) ** (8.0 / 3.0)
    width = x_u - x_l
    thin = width <= _DEGENERATE_WIDTH * np.maximum(1.0, np.maximum(np.abs(x_l), np.abs(x_u)))
    safe = np.where(thin, 1.0, width)
    slope = np.where(thin, 0.0, (f_u - f_l) / safe)
    intercept = np.where(thin, np.maximum(f_l, f_u), f_l - slope * x_l)
    return slope, intercept


def power_8_3_over_rows(x_l, x_u) -> tuple[np.ndarray, np.ndarray]:
    """Row (A.1): e <= chord of |x|^(8/3).  Local variables (x, e); G (..., 1, 2)."""
    slope, intercept = power_8_3_over_line(x_l, x_u)
    G = np.stack([-slope, np.ones_like(slope)], axis=-1)[..., None, :]
    return G, intercept[..., None]


def power_8_3_over(x, x_l, x_u) -> np.ndarray:
    """Value of the concave overestimator (A.1) of |x|^(8/3)."""
    slope, intercept = power_8_3_over_line(x_l, x_u)
    return slope * x + intercept


# --------------------------------------------------------------------------- A.8-A.12


def _cbrt_chord(x_l: np.ndarray, x_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line (A.10) through (x_l, x_l^(1/3)) and (x_u, x_u^(1/3))."""
    slope = (np.cbrt(x_u) - np.cbrt(x_l)) / (x_u - x_l)
    return slope, np.cbrt(x_l) - slope * x_l


def _cbrt_tangent(x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent of x^(1/3) at x0 != 0 (A.8 at x0 = x_u)."""
    c0 = np.cbrt(x0)
    return 1.0 / (3.0 * c0**2), 2.0 / 3.0 * c0


def _cbrt_over_across(x_l: np.ndarray, x_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A.11) for x_l < 0 < x_u: lines (A.9) and (A.8), or the chord (A.10) twice."""
    two_lines = -x_l / 8.0 < x_u
    # A.8, the tangent at x_u, stays above x^(1/3) for x >= -8 x_u, hence on the box.
    tangent_slope, tangent_icpt = _cbrt_tangent(x_u)
    # A.9: from (x_l, x_l^(1/3)) to (0, 2/3 x_u^(1/3)), a point of the tangent.
    steep = np.abs(x_l) < _STEEP_RATIO * x_u
    safe_l = np.where(steep, -1.0, x_l)
    left_slope = np.where(steep, tangent_slope, (np.cbrt(safe_l) - tangent_icpt) / safe_l)
    chord_slope, chord_icpt = _cbrt_chord(x_l, x_u)
    slopes = np.stack(
        [np.where(two_lines, left_slope, chord_slope), np.where(two_lines, tangent_slope, chord_slope)], axis=-1
    )
    icpts = np.stack(
        [np.where(two_lines, tangent_icpt, chord_icpt), np.where(two_lines, tangent_icpt, chord_icpt)], axis=-1
    )
    return slopes, icpts


def _cbrt_over_positive(x_l: np.ndarray, x_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Overestimator of the concave x^(1/3) on 0 <= x_l < x_u: tangents at x_l and x_u.

    Near x_l = 0 the tangent at x_l is nearly vertical; the tangent at x_u alone is
    valid there (for x >= -8 x_u) and well conditioned.
    """
    steep = x_l < _STEEP_RATIO * x_u
    left_slope, left_icpt = _cbrt_tangent(np.where(steep, x_u, x_l))
    right_slope, right_icpt = _cbrt_tangent(x_u)
    return np.stack([left_slope, right_slope], axis=-1), np.stack([left_icpt, right_icpt], axis=-1)


def _cbrt_over_general(x_l: np.ndarray, x_u: np.ndarray, cases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    slopes = np.zeros(x_l.shape + (2,))
    icpts = np.zeros(x_l.shape + (2,))
    k = cases == 0
    slopes[k], icpts[k] = _cbrt_over_positive(x_l[k], x_u[k])
    k = cases == 1  # x^(1/3) convex: its chord is the concave envelope
    s, i = _cbrt_chord(x_l[k], x_u[k])
    slopes[k], icpts[k] = np.stack([s, s], axis=-1), np.stack([i, i], axis=-1)
    k = cases == 2
    slopes[k], icpts[k] = _cbrt_over_across(x_l[k], x_u[k])
    k = cases == 3  # point-like interval: the constant x_u^(1/3)
    icpts[k] = np.cbrt(x_u[k])[..., None]
    return slopes, icpts


def cbrt_cases(x_l, x_u) -> np.ndarray:
    """0: x_l >= 0, 1: x_u <= 0, 2: x_l < 0 < x_u (Case II), 3: point-like interval."""
    x_l, x_u = _arrays(x_l, x_u)
    thin = (x_u - x_l) <= _DEGENERATE_WIDTH * np.maximum(1.0, np.maximum(np.abs(x_l), np.abs(x_u)))
    return np.where(thin, 3, np.where(x_l >= 0.0, 0, np.where(x_u <= 0.0, 1, 2)))


def cbrt_over_lines(x_l, x_u) -> tuple[np.ndarray, np.ndarray]:
    """Concave overestimator of x^(1/3) over [x_l, x_u] as the min of two lines.

    Across zero this is (A.11); on one sign the tangents at the ends (x >= 0) or the
    chord (x <= 0).  Returns ``slopes, intercepts`` of shape (..., 2).
    """
    x_l, x_u = _arrays(x_l, x_u)
    return _cbrt_over_general(x_l, x_u, cbrt_cases(x_l, x_u))


def cbrt_under_lines(x_l, x_u) -> tuple[np.ndarray, np.ndarray]:
    """Convex underestimator of x^(1/3) over [x_l, x_u] as the max of two lines.

    x^(1/3) is odd, so this is minus the overestimator over [-x_u, -x_l] at -x: across
    zero that is (A.12).
    """
    x_l, x_u = _arrays(x_l, x_u)
    slopes, icpts = cbrt_over_lines(-x_u, -x_l)
    return slopes, -icpts


def cbrt_over(x, x_l, x_u) -> np.ndarray:
    """Value of the overestimator of :func:`cbrt_over_lines` at x."""
    slopes, icpts = cbrt_over_lines(x_l, x_u)
    return np.min(slopes * np.asarray(x)[..., None] + icpts, axis=-1)


def cbrt_under(x, x_l, x_u) -> np.ndarray:
    """Value of the underestimator of :func:`cbrt_under_lines` at x."""
    slopes, icpts = cbrt_under_lines(x_l, x_u)
    return np.max(slopes * np.asarray(x)[..., None] + icpts, axis=-1)


# --------------------------------------------------------------------------- A.5-A.7


def _tawarmalani_rows(x_l, x_u, y_l, y_u, convex: bool) -> tuple[np.ndarray, np.ndarray]:
    """(A.6) (``convex``) or (A.7) of z = x^(1/3) y for 0 <= x_l < x_u: 5 rows.

    Local variables (x, y, z, y_p): lambda = (x - x_l)/(x_u - x_l) is affine in x and
    substituted, so it is no variable of the program.

    Valid only for one sign of y: (A.5) needs f concave in x, i.e. y >= 0 for (A.6),
    and (A.7) is minus (A.6) for -y, so it needs y <= 0.  The paper states them for
    any y; sampling shows both fail by ~0.1 on [0.5, 2] x [-2, 2].
    """
    c_l, c_u = np.cbrt(x_l), np.cbrt(x_u)
    w = x_u - x_l
    z0 = np.zeros_like(w)
    one = np.ones_like(w)
    if convex:
        rows = [
            # z >= x_l^(1/3) y_p + x_u^(1/3) (y - y_p)
            ((z0, c_u, -one, c_l - c_u), z0),
            # (1 - lambda) y_l <= y_p <= (1 - lambda) y_u, with 1 - lambda = (x_u - x)/w
            ((-y_l / w, z0, z0, -one), -x_u * y_l / w),
            ((y_u / w, z0, z0, one), x_u * y_u / w),
            # lambda y_l <= y - y_p <= lambda y_u, with lambda = (x - x_l)/w
            ((y_l / w, -one, z0, one), x_l * y_l / w),
            ((-y_u / w, one, z0, -one), -x_l * y_u / w),
        ]
    else:
        rows = [
            # z <= (x_u^(1/3) - x_l^(1/3)) y'_p + x_u^(1/3) y
            ((z0, -c_u, one, -(c_u - c_l)), z0),
            # lambda y_l <= y + y'_p <= lambda y_u
            ((y_l / w, -one, z0, -one), x_l * y_l / w),
            ((-y_u / w, one, z0, one), -x_l * y_u / w),
            # (1 - lambda) y_l <= -y'_p <= (1 - lambda) y_u
            ((-y_l / w, z0, z0, one), -x_u * y_l / w),
            ((y_u / w, z0, z0, -one), x_u * y_u / w),
        ]
    G = np.stack([np.stack(c, axis=-1) for c, _ in rows], axis=-2)
    h = np.stack([r for _, r in rows], axis=-1)
    return G, h


def _tawarmalani_value(x, y, x_l, x_u, y_l, y_u, convex: bool) -> np.ndarray:
    """Closed form of (A.6) / (A.7): y_p at its bound that favours z."""
    lam = (x - x_l) / (x_u - x_l)
    if convex:
        y_p = np.minimum((1.0 - lam) * y_u, y - lam * y_l)
        return np.cbrt(x_l) * y_p + np.cbrt(x_u) * (y - y_p)
    y_q = np.minimum(-(1.0 - lam) * y_l, lam * y_u - y)
    return (np.cbrt(x_u) - np.cbrt(x_l)) * y_q + np.cbrt(x_u) * y


def tawarmalani_kind(x_l, x_u, y_l, y_u) -> np.ndarray:
    """Which half of x^(1/3) y gets the exact envelope (A.6)/(A.7), per term.

    0: none (y changes sign or x does); 1: the convex side; 2: the concave side.
    For x >= 0: y >= 0 gives (A.6) for the convex side, y <= 0 gives (A.7) for the
    concave side.  For x <= 0, x^(1/3) y = -(s^(1/3) y) with s = -x swaps the sides.
    """
    x_l, x_u, y_l, y_u = _arrays(x_l, x_u, y_l, y_u)
    cases = cbrt_cases(x_l, x_u)
    y_pos, y_neg = y_l >= 0.0, y_u <= 0.0
    kind = np.zeros(x_l.shape, dtype=int)
    kind[(cases == 0) & y_pos] = 1
    kind[(cases == 0) & y_neg & ~y_pos] = 2
    kind[(cases == 1) & y_neg] = 1
    kind[(cases == 1) & y_pos & ~y_neg] = 2
    return kind


def cbrt_times_rows(x_l, x_u, y_l, y_u, exact_halves: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Convex and concave relaxation of z = x^(1/3) y over [x_l, x_u] x [y_l, y_u].

    Local variables (x, y, z, t, y_p); returns G (..., 13, 5), h (..., 13).

    * rows 0-3: t between the under- and overestimators of x^(1/3) (A.11, A.12 across
      zero; chord and end tangents on one sign); rows 4-7: McCormick (A.4) of z = t y
      with t in [x_l^(1/3), x_u^(1/3)].  This lifting is valid for every sign pattern.
    * rows 8-12: when x and y each keep one sign, the exact half envelope of
      Tawarmalani and Sahinidis, (A.6) or (A.7), in x (x >= 0) or in s = -x (x <= 0,
      with z -> -z), which cuts the lifted set further.  Otherwise y_p is unused and
      kept in [-1, 1].  ``exact_halves=False`` leaves these rows (and y_p) out:
      G (..., 8, 4) over (x, y, z, t).
    """
    x_l, x_u, y_l, y_u = _arrays(x_l, x_u, y_l, y_u)
    cases = cbrt_cases(x_l, x_u)
    shape = x_l.shape
    G = np.zeros(shape + (CBRT_TIMES_ROWS, CBRT_TIMES_VARS))
    h = np.zeros(shape + (CBRT_TIMES_ROWS,))

    over_s, over_i = _cbrt_over_general(x_l, x_u, cases)
    under_s, under_i = cbrt_under_lines(x_l, x_u)
    for k in range(2):
        G[..., k, 0] = -over_s[..., k]  # t <= slope x + icpt
        G[..., k, 3] = 1.0
        h[..., k] = over_i[..., k]
        G[..., 2 + k, 0] = under_s[..., k]  # t >= slope x + icpt
        G[..., 2 + k, 3] = -1.0
        h[..., 2 + k] = -under_i[..., k]
    Gm, hm = mccormick_rows(np.cbrt(x_l), np.cbrt(x_u), y_l, y_u)  # local (t, y, z)
    G[..., 4:8, 3] = Gm[..., 0]
    G[..., 4:8, 1] = Gm[..., 1]
    G[..., 4:8, 2] = Gm[..., 2]
    h[..., 4:8] = hm
    if not exact_halves:
        return G[..., :LIFTED_ROWS, :4], h[..., :LIFTED_ROWS]

    kind = tawarmalani_kind(x_l, x_u, y_l, y_u)
    unused = kind == 0
    G[unused, 8:13, 4] = np.array([1.0, -1.0, 1.0, -1.0, 1.0])
    h[unused, 8:13] = 1.0
    for case, sign in ((0, 1.0), (1, -1.0)):
        for kind_value in (1, 2):
            k = (cases == case) & (kind == kind_value)
            if not np.any(k):
                continue
            # on x <= 0 the convex side of z is the concave side of z_s = s^(1/3) y
            convex = (kind_value == 1) == (sign > 0)
            s_l, s_u = (x_l[k], x_u[k]) if sign > 0 else (-x_u[k], -x_l[k])
            Gt, ht = _tawarmalani_rows(s_l, s_u, y_l[k], y_u[k], convex)
            block = np.zeros(Gt.shape[:-1] + (CBRT_TIMES_VARS,))
            block[..., 0] = sign * Gt[..., 0]  # s = sign x
            block[..., 1] = Gt[..., 1]
            block[..., 2] = sign * Gt[..., 2]  # z_s = sign z
            block[..., 4] = Gt[..., 3]
            G[k, 8:13] = block
            h[k, 8:13] = ht
    return G, h


def _lifted_extreme(t_lo, t_hi, y, t_l, t_u, y_l, y_u, lower: bool):
    """min (lower) or max over t in [t_lo, t_hi] of the McCormick bound of t y.

    The bound is a max (min) of two lines in t, convex (concave): its extreme over an
    interval is at an end or where the lines cross.
    """
    denom = y_l - y_u
    if lower:
        f = lambda t: mccormick_under(t, y, t_l, t_u, y_l, y_u)  # noqa: E731
        num = (t_u - t_l) * y - t_u * y_u + t_l * y_l
        pick = np.minimum
    else:
        f = lambda t: mccormick_over(t, y, t_l, t_u, y_l, y_u)  # noqa: E731
        num = (t_l - t_u) * y - t_l * y_u + t_u * y_l
        pick = np.maximum
    safe = np.where(denom == 0.0, 1.0, denom)
    t_cross = np.clip(np.where(denom == 0.0, t_lo, num / safe), t_lo, t_hi)
    return pick(pick(f(t_lo), f(t_hi)), f(t_cross))


def _cbrt_times_extreme(x, y, x_l, x_u, y_l, y_u, lower: bool, exact_halves: bool) -> np.ndarray:
    x, y, x_l, x_u, y_l, y_u = _arrays(x, y, x_l, x_u, y_l, y_u)
    t_l, t_u = np.cbrt(x_l), np.cbrt(x_u)
    t_lo = np.maximum(cbrt_under(x, x_l, x_u), np.minimum(t_l, t_u))
    t_hi = np.minimum(cbrt_over(x, x_l, x_u), np.maximum(t_l, t_u))
    value = np.array(_lifted_extreme(np.minimum(t_lo, t_hi), t_hi, y, t_l, t_u, y_l, y_u, lower), dtype=float)
    if not exact_halves:
        return value
    kind = tawarmalani_kind(x_l, x_u, y_l, y_u)
    cases = cbrt_cases(x_l, x_u)
    for case, sign in ((0, 1.0), (1, -1.0)):
        k = (cases == case) & (kind == (1 if lower else 2))
        if not np.any(k):
            continue
        convex = lower == (sign > 0)
        s_l, s_u = (x_l[k], x_u[k]) if sign > 0 else (-x_u[k], -x_l[k])
        exact = sign * _tawarmalani_value(sign * x[k], y[k], s_l, s_u, y_l[k], y_u[k], convex)
        value[k] = np.maximum(value[k], exact) if lower else np.minimum(value[k], exact)
    return value


def cbrt_times_under(x, y, x_l, x_u, y_l, y_u, exact_halves: bool = True) -> np.ndarray:
    """Value of the convex relaxation of x^(1/3) y encoded by :func:`cbrt_times_rows`."""
    return _cbrt_times_extreme(x, y, x_l, x_u, y_l, y_u, lower=True, exact_halves=exact_halves)


def cbrt_times_over(x, y, x_l, x_u, y_l, y_u, exact_halves: bool = True) -> np.ndarray:
    """Value of the concave relaxation of x^(1/3) y encoded by :func:`cbrt_times_rows`."""
    return _cbrt_times_extreme(x, y, x_l, x_u, y_l, y_u, lower=False, exact_halves=exact_halves)

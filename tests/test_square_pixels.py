"""The metric stage's square-pixel model (fx = fy, zero skew): relaxation validity, certificates, accuracy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_metric import IMAGE, homographies

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.diac_relaxation import DiacRelaxation
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    diac_from_parameters,
    diac_matrix,
    diac_min_eigenvalue,
    normalize_intrinsics,
    square_diac_box,
    square_model_box,
    square_parameter_box,
    square_parameters,
)
from colmap_autocal.stratified.metric import diac_objective, metric_upgrade, normalize_homographies

K_SQUARE = np.array([[1000.0, 0.0, 540.0], [0.0, 1000.0, 370.0], [0.0, 0.0, 1.0]])


def _objective(x, H):
    return diac_objective(diac_matrix(diac_from_parameters(square_parameters(x))), H)


def _true_x(K):
    Kn = normalize_intrinsics(K, IMAGE)
    return np.array([Kn[0, 0], Kn[0, 2], Kn[1, 2]])


def _box(rng, centre, lower, upper, size):
    lo = np.maximum(centre - size * rng.uniform(0.2, 1.0, 3) * (upper - lower), lower)
    hi = np.minimum(centre + size * rng.uniform(0.2, 1.0, 3) * (upper - lower), upper)
    return lo, hi


def test_square_diac_box_holds_every_diac_of_the_box():
    rng = np.random.default_rng(0)
    lo, hi = np.array([0.8, -0.3, 0.1]), np.array([2.5, 0.2, 0.4])
    w_lo, w_hi = square_diac_box(lo, hi)
    samples = rng.uniform(lo, hi, (500, 3))
    w = np.array([diac_from_parameters(square_parameters(x)) for x in samples])
    assert np.all(w >= w_lo - 1e-12) and np.all(w <= w_hi + 1e-12)
    corners = np.array([diac_from_parameters(square_parameters(x)) for x in (lo, hi)])
    assert np.all(w_lo <= corners.min(axis=0) + 1e-12)


def test_square_relaxation_never_exceeds_the_objective():
    rng = np.random.default_rng(1)
    bounds = IntrinsicsBounds()
    lower, upper = square_parameter_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 5, K=K_SQUARE, noise=3e-3))
    relaxation = DiacRelaxation(H, eps, square=True)
    centres = [_true_x(K_SQUARE)] + list(rng.uniform(lower, upper, (3, 3)))
    tightest = 0.0
    for centre in centres:
        for size in (0.5, 0.05, 0.002):
            lo, hi = _box(rng, centre, lower, upper, size)
            value, x, _ = relaxation.lower_bound(*square_diac_box(lo, hi), square_model_box(lo, hi))
            objective = np.array([_objective(s, H) for s in rng.uniform(lo, hi, (60, 3))])
            assert value <= objective.min() + 1e-9, (value, objective.min(), size)
            tightest = max(tightest, value / objective.min())
    assert tightest > 0.5, "the relaxation never came near the objective"  # it must also bound something


def test_square_tightening_keeps_every_point_below_the_value_bound():
    rng = np.random.default_rng(2)
    bounds = IntrinsicsBounds()
    lower, upper = square_parameter_box(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 4, K=K_SQUARE, noise=1e-2))
    relaxation = DiacRelaxation(H, diac_min_eigenvalue(bounds, IMAGE), square=True)
    lo, hi = _box(rng, _true_x(K_SQUARE), lower, upper, 0.05)
    samples = rng.uniform(lo, hi, (400, 3))
    values = np.array([_objective(s, H) for s in samples])
    value_bound = np.quantile(values, 0.2)
    t_lo, t_hi, _ = relaxation.tighten(*square_diac_box(lo, hi), value_bound, square_model_box(lo, hi))
    t_old_lo, t_old_hi = square_model_box(lo, hi)
    assert np.all(t_lo >= t_old_lo) and np.all(t_hi <= t_old_hi)
    assert np.any(t_hi - t_lo < 0.9 * (t_old_hi - t_old_lo)), "tightening did nothing"
    kept = square_model_box(samples[values <= value_bound].T, samples[values <= value_bound].T)[0]
    assert kept.shape[1] > 50
    assert np.all(kept.T >= t_lo - 1e-12) and np.all(kept.T <= t_hi + 1e-12)


@pytest.mark.parametrize("m, seed", [(3, 3), (5, 4), (10, 5)])
def test_noise_free_square_K_is_certified(m, seed):
    result = metric_upgrade(homographies(np.random.default_rng(seed), m, K=K_SQUARE), IMAGE)
    assert result.camera_model == "square" and result.certified and result.stop_reason == "gap"
    np.testing.assert_allclose(result.K, K_SQUARE, rtol=1e-6, atol=1e-6 * 1000)
    assert "square-pixel" in result.scope and "skew" not in result.scope.split("zero skew")[1]


def test_square_model_is_certified_and_no_less_accurate_than_the_free_one():
    """Square-pixel truth, noisy homographies (5 views, 10 seeds): the square optimum beats the truth on (24)
    (certificate sanity); its mean focal error is no larger than the free model's (mean of fx and fy), and its
    principal point error no larger than the free model's but for 10 % of seed-to-seed scatter (30 seeds:
    2.80 against 2.93 px)."""
    x_true = _true_x(K_SQUARE)
    errors = {"square": [], "free": []}
    for seed in range(10):
        H = homographies(np.random.default_rng(100 + seed), 5, K=K_SQUARE, noise=3e-3)
        for model in errors:
            result = metric_upgrade(H, IMAGE, camera_model=model)
            assert result.certified
            K = result.K
            focal = (abs(K[0, 0] / 1000 - 1) + abs(K[1, 1] / 1000 - 1)) / 2
            errors[model].append([focal, np.hypot(*(K[:2, 2] - K_SQUARE[:2, 2]))])
            if model == "square":
                value_true = _objective(x_true, normalize_homographies(H))
                assert result.lower_bound <= value_true and result.upper_bound <= value_true + 1e-12
                assert K[0, 0] == K[1, 1] and K[0, 1] == 0.0
    square, free = np.mean(errors["square"], axis=0), np.mean(errors["free"], axis=0)
    assert square[0] <= free[0] and square[1] <= 1.1 * free[1], (square, free)


def test_square_pixels_need_compatible_ranges():
    H = homographies(np.random.default_rng(6), 4, K=K_SQUARE)
    with pytest.raises(AutocalError, match="do not overlap"):
        metric_upgrade(H, IMAGE, IntrinsicsBounds(fx=(500, 600), fy=(700, 800)))
    with pytest.raises(AutocalError, match="excludes zero"):
        metric_upgrade(H, IMAGE, IntrinsicsBounds(skew=(0.001, 0.01)))
    with pytest.raises(AutocalError, match="camera model"):
        metric_upgrade(H, IMAGE, camera_model="fisheye")


def test_square_pure_translation_is_rejected():
    H = np.array([s * np.eye(3) for s in (1.0, 2.0, 0.5, 1.5)])
    with pytest.raises(AutocalError, match="do not fix the calibration"):
        metric_upgrade(H, IMAGE)


def _one_axis(rng, axis, noise=0.0):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    rotations = [Rotation.from_rotvec(angle * axis).as_matrix() for angle in (0.0, 0.3, -0.5, 0.8, 1.1, 0.6)]
    return homographies(rng, 6, K=K_SQUARE, noise=noise, rotations=rotations)


def test_rotations_about_a_vertical_axis_fix_a_square_pixel_K():
    """The castle's motion (every rotation axis within 5 degrees of the camera's tilted y axis): critical for the
    free K (the family K (I + mu a a^T) K^T changes fy and cy), not for square pixels, where it would change the
    aspect ratio."""
    axis = (0.013, 0.984, -0.18)
    with pytest.raises(AutocalError, match="fix the calibration"):
        metric_upgrade(_one_axis(np.random.default_rng(30), axis), IMAGE, camera_model="free")
    result = metric_upgrade(_one_axis(np.random.default_rng(30), axis), IMAGE)
    assert result.certified
    np.testing.assert_allclose(result.K, K_SQUARE, rtol=1e-6, atol=1e-6 * 1000)
    noisy = metric_upgrade(_one_axis(np.random.default_rng(31), axis, noise=1e-3), IMAGE)
    assert noisy.certified and abs(noisy.K[0, 0] / 1000 - 1) < 0.01
    assert np.hypot(*(noisy.K[:2, 2] - K_SQUARE[:2, 2])) < 10.0


def test_rotations_about_the_optical_axis_stay_critical_for_square_pixels():
    """K (I + mu e3 e3^T) K^T is the DIAC of a square-pixel K with f / sqrt(1 + mu): the focal stays free."""
    with pytest.raises(AutocalError, match="fix the calibration"):
        metric_upgrade(_one_axis(np.random.default_rng(32), (0.0, 0.0, 1.0)), IMAGE)

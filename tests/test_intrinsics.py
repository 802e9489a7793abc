import numpy as np
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    contract_diac_box,
    diac_box,
    diac_from_parameters,
    diac_matrix,
    diac_min_eigenvalue,
    diac_vector,
    intrinsics_from_diac,
    nearest_parameters,
    normalize_intrinsics,
    parameter_box,
    parameters_from_diac,
    pixel_intrinsics,
)

IMAGE = (1024, 768)


def sample_K(rng, bounds: IntrinsicsBounds, image_size, n):
    b = bounds.resolved(image_size)
    fx = rng.uniform(*b.fx, n)
    fy = rng.uniform(*b.fy, n)
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 2, 2] = fx, fy, 1.0
    K[:, 0, 1] = rng.uniform(*b.skew, n) * fx
    K[:, 0, 2] = rng.uniform(*b.cx, n)
    K[:, 1, 2] = rng.uniform(*b.cy, n)
    return K


def test_defaults_resolve_against_the_image():
    b = IntrinsicsBounds().resolved(IMAGE)
    assert b.fx == pytest.approx((0.3 * 1024, 10 * 1024))
    assert b.fy == b.fx
    assert b.cx == pytest.approx((256, 768))
    assert b.cy == pytest.approx((192, 576))
    assert b.skew == (-0.01, 0.01)


@pytest.mark.parametrize(
    "bounds",
    [
        IntrinsicsBounds(),
        IntrinsicsBounds(fx=(800, 1200), fy=(700, 1300), cx=(400, 600), cy=(300, 420), skew=(-0.05, 0.02)),
        IntrinsicsBounds(fx=(900, 1100), fy=(900, 1100), cx=(0, 1024), cy=(0, 768), skew=(0.0, 0.0)),
    ],
)
def test_box_contains_every_diac_of_the_bounds(bounds):
    rng = np.random.default_rng(3)
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    K = sample_K(rng, bounds, IMAGE, 4000)
    w = np.array([diac_vector(Kn @ Kn.T) for Kn in (normalize_intrinsics(k, IMAGE) for k in K)])
    assert np.all(w >= lower - 1e-12) and np.all(w <= upper + 1e-12)
    eig = np.array([np.linalg.eigvalsh(diac_matrix(x))[0] for x in w])
    assert np.all(eig >= eps) and eps > 0
    # the box is the exact hull: every face is reached by some K of the bounds, at
    # parameters on a range end (or 0, where a square or product is smallest)
    b = bounds.resolved(IMAGE)
    T = normalize_intrinsics(np.eye(3), IMAGE)

    def candidates(r, centre=0.0):
        return [x for x in (r[0], r[1], centre) if r[0] <= x <= r[1]]

    grid = []
    for fx in b.fx:
        for fy in b.fy:
            for cx in candidates(b.cx, -T[0, 2] / T[0, 0]):
                for cy in candidates(b.cy, -T[1, 2] / T[1, 1]):
                    for s in candidates(b.skew):
                        Kn = normalize_intrinsics(np.array([[fx, s * fx, cx], [0, fy, cy], [0, 0, 1]]), IMAGE)
                        grid.append(diac_vector(Kn @ Kn.T))
    grid = np.array(grid)
    np.testing.assert_allclose(grid.min(axis=0), lower, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(grid.max(axis=0), upper, rtol=1e-12, atol=1e-12)


def test_box_extremes_by_hand():
    bounds = IntrinsicsBounds(fx=(512, 1024), fy=(256, 512), cx=(512, 512), cy=(384, 384), skew=(0, 0))
    lower, upper = diac_box(bounds, IMAGE)
    # normalized by 512 px, centred: a in [1, 2], b in [0.5, 1], u = v = 0
    np.testing.assert_allclose(lower, [1, 0, 0, 0.25, 0])
    np.testing.assert_allclose(upper, [4, 0, 0, 1, 0])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"fx": (1200, 800)},
        {"cy": (500, 100)},
        {"skew": (0.01, -0.01)},
        {"fy": (-100, 100)},
        {"fx": (0, 100)},
        {"cx": (float("nan"), 3)},
        {"fx": 1000},
        {"focal_factors": (10, 0.3)},
    ],
)
def test_bad_ranges_raise(kwargs):
    with pytest.raises(AutocalError):
        diac_box(IntrinsicsBounds(**kwargs), IMAGE)


def test_bad_image_size_raises():
    with pytest.raises(AutocalError):
        diac_box(IntrinsicsBounds(), (0, 768))


def test_cholesky_round_trip_and_pixels():
    K = np.array([[1000.0, 3.0, 540.0], [0.0, 1010.0, 370.0], [0.0, 0.0, 1.0]])
    Kn = normalize_intrinsics(K, IMAGE)
    omega = Kn @ Kn.T
    np.testing.assert_allclose(intrinsics_from_diac(5.0 * omega), Kn, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(pixel_intrinsics(Kn, IMAGE), K, rtol=1e-12)
    with pytest.raises(AutocalError):
        intrinsics_from_diac(np.diag([1.0, -1.0, 1.0]))


def test_parameters_at_bounds():
    bounds = IntrinsicsBounds(fx=(800, 1200), fy=(800, 1200), skew=(0, 0))
    K = np.array([[1200.0, 0.0, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])
    assert bounds.parameters_at_bounds(K, IMAGE) == ("fx",)
    K[0, 0] = 1000.0
    assert bounds.parameters_at_bounds(K, IMAGE) == ()
    K[0, 1] = 5.0  # skew fixed at 0 by the user
    assert bounds.parameters_at_bounds(K, IMAGE) == ("skew",)


def test_contraction_keeps_every_K_of_the_ranges_and_drops_boxes_without_one():
    """Sub-boxes of the DIAC box around omega(K) for random K of the ranges: the contracted box still holds
    omega(K); a corner of the DIAC box, where no K of the ranges maps, is dropped."""
    bounds = IntrinsicsBounds(fx=(800, 1200), fy=(700, 1300), cx=(400, 600), cy=(300, 420), skew=(-0.05, 0.02))
    lower, upper = diac_box(bounds, IMAGE)
    p_lower, p_upper = parameter_box(bounds, IMAGE)
    rng = np.random.default_rng(4)
    for _ in range(2000):
        p = rng.uniform(p_lower, p_upper)
        w = diac_from_parameters(p)
        np.testing.assert_allclose(parameters_from_diac(w), p, rtol=1e-9, atol=1e-12)
        width = (upper - lower) * rng.uniform(0.0, 0.05, (2, 5))
        box = contract_diac_box(w - width[0], w + width[1], p_lower, p_upper)
        assert box is not None and np.all(box[0] <= w) and np.all(w <= box[1])
        assert np.all(box[0] >= w - width[0]) and np.all(box[1] <= w + width[1])
    assert contract_diac_box(lower, lower + 0.05 * (upper - lower), p_lower, p_upper) is None


def test_nearest_parameters_clips_the_K_into_the_ranges():
    bounds = IntrinsicsBounds(fx=(800, 1200), fy=(800, 1200))
    p_lower, p_upper = parameter_box(bounds, IMAGE)
    outside = normalize_intrinsics(np.array([[1500.0, 60.0, 512.0], [0, 700.0, 384.0], [0, 0, 1]]), IMAGE)
    p = nearest_parameters(diac_vector(outside @ outside.T), p_lower, p_upper)
    K = pixel_intrinsics(intrinsics_from_diac(diac_matrix(diac_from_parameters(p))), IMAGE)
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 1] / K[0, 0]], [1200.0, 800.0, 0.01], rtol=1e-9)
    assert nearest_parameters(np.array([1.0, 2.0, 0.0, 1.0, 0.0]), p_lower, p_upper) is None  # indefinite omega

"""The bounds of the hand-eye search hold for rotations sampled in cubes (our derivation of gamma_ij)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.handeye.geometry import (
    chirality_margin,
    cube_meets_ball,
    epipolar_residuals,
    gamma_bound,
    motion_axis_perturbation,
    rotation_from_vector,
    subdivide,
    widened_bands,
)

SIGMAS = (0.4, 0.1, 0.01, 1e-3)


def _unit(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _samples_in_cube(rng, center, sigma, n):
    """Uniform points and all corners (where the bounds are tightest)."""
    corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
    return np.vstack([center + sigma * rng.uniform(-1, 1, size=(n, 3)), center + sigma * corners])


def _angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


@pytest.mark.parametrize("sigma", SIGMAS)
def test_rotation_distance_is_bounded_by_vector_distance(sigma):
    rng = np.random.default_rng(1)
    for _ in range(50):
        center = rng.uniform(-np.pi, np.pi, 3)
        r_bar = rotation_from_vector(center)
        samples = _samples_in_cube(rng, center, sigma, 40)
        angles = Rotation.from_matrix(rotation_from_vector(samples) @ r_bar.T).magnitude()
        assert np.all(angles <= np.sqrt(3) * sigma + 1e-12)


@pytest.mark.parametrize("sigma", SIGMAS)
def test_motion_axis_perturbation_bounds_the_turn_of_rotated_bearings(sigma):
    rng = np.random.default_rng(2)
    for _ in range(50):
        beta = Rotation.random(random_state=rng).as_rotvec()
        r_b = rotation_from_vector(beta)
        center = rng.uniform(-np.pi, np.pi, 3)
        r_bar = rotation_from_vector(center)
        u = _unit(rng, 5)
        w_bar = u @ (r_bar @ r_b @ r_bar.T).T
        psi = motion_axis_perturbation(np.linalg.norm(beta), sigma)
        for r in rotation_from_vector(_samples_in_cube(rng, center, sigma, 20)):
            w = u @ (r @ r_b @ r.T).T
            assert np.all(_angle(w, w_bar) <= psi + 1e-12)


@pytest.mark.parametrize("sigma", SIGMAS)
def test_gamma_bounds_the_change_of_the_residual_over_the_cube(sigma):
    """| |e(R)| - |e(R_bar)| | <= gamma for every R of the cube, t' fixed (Problem 4)."""
    rng = np.random.default_rng(3)
    checked = 0
    tightest = 0.0
    for _ in range(60):
        n = 3
        r_b = Rotation.random(n, random_state=rng).as_matrix()
        t_b = rng.normal(size=(n, 3))
        beta = Rotation.from_matrix(r_b).magnitude()
        u, v = _unit(rng, 30), _unit(rng, 30)
        motion = np.repeat(np.arange(n), 10)
        t_prime = rng.normal(size=3)
        center = rng.uniform(-np.pi, np.pi, 3)
        r_bar = rotation_from_vector(center)
        e_bar = epipolar_residuals(r_bar, t_prime, r_b, t_b, u, v, motion)
        w_bar = np.einsum("kij,kj->ki", (r_bar @ r_b @ r_bar.T)[motion], u)
        gamma = gamma_bound(_angle(v, w_bar), beta[motion], sigma)
        informative = gamma < np.pi / 2
        for r in rotation_from_vector(_samples_in_cube(rng, center, sigma, 20)):
            e = epipolar_residuals(r, t_prime, r_b, t_b, u, v, motion)
            change = np.abs(e - e_bar)
            assert np.all(change[informative] <= gamma[informative] + 1e-12)
            checked += int(informative.sum())
            if informative.any():
                tightest = max(tightest, float(np.max(change[informative] / gamma[informative])))
    assert checked > 1000
    assert tightest > 0.3  # the bound is not vacuous: sampled changes come near it


@pytest.mark.parametrize("sigma", SIGMAS)
def test_chirality_margin_bounds_the_change_of_the_chirality_value(sigma):
    rng = np.random.default_rng(4)
    for _ in range(40):
        r_b = Rotation.random(random_state=rng).as_matrix()
        beta = Rotation.from_matrix(r_b).magnitude()
        t_rob = rng.normal(size=3)
        u, v = _unit(rng, 10), _unit(rng, 10)
        center = rng.uniform(-np.pi, np.pi, 3)
        r_bar = rotation_from_vector(center)
        psi = motion_axis_perturbation(beta, sigma)
        w_bar = u @ (r_bar @ r_b @ r_bar.T).T
        t_bar = r_bar @ t_rob
        value_bar = (v - w_bar) @ t_bar / np.linalg.norm(t_bar)
        margin = chirality_margin(sigma, psi, np.linalg.norm(v - w_bar, axis=1))
        for r in rotation_from_vector(_samples_in_cube(rng, center, sigma, 20)):
            w = u @ (r @ r_b @ r.T).T
            t = r @ t_rob
            value = (v - w) @ t / np.linalg.norm(t)
            assert np.all(np.abs(value - value_bar) <= margin + 1e-12)


def test_subdivision_covers_the_cube_and_ball_test_keeps_cubes_meeting_the_ball():
    children = subdivide(np.zeros((1, 3)), np.pi)
    assert children.shape == (8, 3)
    assert np.allclose(np.abs(children), np.pi / 2)
    centers = np.array([[0.0, 0.0, 0.0], [3.0, 3.0, 3.0], [np.pi + 0.1, 0.0, 0.0]])
    assert cube_meets_ball(centers, 0.2).tolist() == [True, False, True]


@pytest.mark.parametrize("sigma", SIGMAS)
def test_band_functions_of_sin_phi_agree_with_gamma_bound(sigma):
    """widened_bands (the search's trigonometry-free form) agrees with gamma_bound of phi."""
    rng = np.random.default_rng(5)
    phi = np.concatenate([rng.uniform(0, np.pi, 4000), [0.0, np.pi / 2, np.pi]])
    for beta in (0.05, 0.5, 2.0, 3.1):
        psi = float(motion_axis_perturbation(beta, sigma))
        gamma = gamma_bound(phi, np.full(phi.shape, beta), sigma)
        for eps in (1e-3, 0.05, 0.5):
            usable, cos_d, sin_d = widened_bands(np.sin(phi), psi, sigma, eps)
            delta = eps + gamma
            clear = np.abs(delta - np.pi / 2) > 1e-9  # away from the boundary, where rounding may decide
            assert np.array_equal(usable[clear], (delta < np.pi / 2)[clear])
            assert np.allclose(cos_d[usable], np.cos(delta[usable]), atol=1e-12)
            assert np.allclose(sin_d[usable], np.sin(delta[usable]), atol=1e-12)

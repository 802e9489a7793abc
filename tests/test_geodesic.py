"""Geodesic acceleration of the projective BA's steps (projective/geodesic.py) against an exact quadratic model."""

import numpy as np

from colmap_autocal.projective.geodesic import geodesic_acceleration
from colmap_autocal.projective.schur import CAMERA_DOF


def _problem(rng: np.random.Generator, curvature: float):
    """Residuals exactly quadratic in the step: r(d) = r0 + J d + curvature/2 (d^T Q_k d per coordinate)."""
    m, n, k = 3, 4, 10  # camera 0 fixed: 2 free cameras of 11 unknowns, 4 points of 3
    obs_image, obs_point = rng.integers(0, m, k), rng.integers(0, n, k)
    Jc = rng.normal(size=(k, 2, CAMERA_DOF))
    Jc[obs_image == 0] = 0.0
    Jp = rng.normal(size=(k, 2, 3))
    size = CAMERA_DOF * (m - 1) + 3 * n
    Q = rng.normal(size=(k, 2, size, size))
    Q = Q + Q.transpose(0, 1, 3, 2)
    # The dense Jacobian over (cameras 1.., points) of the blocks above.
    J = np.zeros((k, 2, size))
    for i in range(k):
        if obs_image[i] > 0:
            c = CAMERA_DOF * (obs_image[i] - 1)
            J[i, :, c:c + CAMERA_DOF] = Jc[i]
        p = CAMERA_DOF * (m - 1) + 3 * obs_point[i]
        J[i, :, p:p + 3] = Jp[i]
    r0 = rng.normal(size=(k, 2))
    H = J.reshape(-1, size).T @ J.reshape(-1, size) + np.eye(size)  # the damped normal matrix

    def residuals_at(d_cam, d_pt):
        d = np.concatenate([d_cam, d_pt.ravel()])
        return r0 + J @ d + 0.5 * curvature * np.einsum("kaij,i,j->ka", Q, d, d)

    def gradient(r):
        g = J.reshape(-1, size).T @ r.ravel()
        return g[: CAMERA_DOF * (m - 1)], g[CAMERA_DOF * (m - 1):].reshape(n, 3)

    def solve(g_cam, g_pt):
        d = -np.linalg.solve(H, np.concatenate([g_cam, g_pt.ravel()]))
        return d[: CAMERA_DOF * (m - 1)], d[CAMERA_DOF * (m - 1):].reshape(n, 3)

    return residuals_at, gradient, solve, r0, Jc, Jp, obs_image, obs_point, Q, H, J, size


def test_the_acceleration_of_a_quadratic_residual_is_the_exact_second_order_correction():
    rng = np.random.default_rng(0)
    residuals_at, gradient, solve, r0, Jc, Jp, oi, op, Q, H, J, size = _problem(rng, curvature=1e-3)
    v_cam, v_pt = solve(*gradient(r0))
    a_cam, a_pt = geodesic_acceleration(residuals_at, gradient, solve, r0, Jc, Jp, (v_cam, v_pt), oi, op,
                                        np.ones(size))
    v = np.concatenate([v_cam, v_pt.ravel()])
    r_vv = 1e-3 * np.einsum("kaij,i,j->ka", Q, v, v)  # exact: the finite difference of a quadratic
    expected = -np.linalg.solve(H, J.reshape(-1, size).T @ r_vv.ravel())
    a = np.concatenate([a_cam, a_pt.ravel()])
    assert np.linalg.norm(a) > 0
    np.testing.assert_allclose(a, expected, rtol=1e-6, atol=1e-12)


def test_no_acceleration_where_the_path_curves_more_than_the_step_allows():
    rng = np.random.default_rng(1)
    residuals_at, gradient, solve, r0, Jc, Jp, oi, op, *_, size = _problem(rng, curvature=10.0)
    v_cam, v_pt = solve(*gradient(r0))
    a_cam, a_pt = geodesic_acceleration(residuals_at, gradient, solve, r0, Jc, Jp, (v_cam, v_pt), oi, op,
                                        np.ones(size))
    assert not a_cam.any() and not a_pt.any()

"""First-order covariance of a PINHOLE model's intrinsics at its bundle adjustment optimum, without pycolmap.

The reference that tests/test_uncertainty.py and bench/bench_uncertainty.py check
stratified/uncertainty.py (pycolmap's BA covariance) against: analytic Jacobian of the
projection, points eliminated by the Schur complement, the 7 gauge directions of a
metric model dropped (the intrinsics are gauge invariant), and the noise estimated with
the degrees-of-freedom correction.
"""

from __future__ import annotations

import numpy as np
import pycolmap


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return S - np.swapaxes(S, -1, -2)


def first_order_std(reconstruction: pycolmap.Reconstruction) -> tuple[dict[int, np.ndarray], float]:
    """camera_id -> (4,) first-order std of fx, fy, cx, cy of a PINHOLE model at its BA optimum, and sigma.

    Residual pix(K, R, t, X) - xy; parameters: per image a left rotation increment and t,
    per point X, per camera fx, fy, cx, cy.  sigma^2 = sum r^2 / (2k - (p - 7)).
    """
    image_ids, point_ids, camera_ids = (sorted(x) for x in (
        reconstruction.reg_image_ids(), reconstruction.points3D, reconstruction.cameras))
    image_of = {i: k for k, i in enumerate(image_ids)}
    point_of = {p: k for k, p in enumerate(point_ids)}
    camera_of = {c: g for g, c in enumerate(camera_ids)}
    obs = [(image_of[i], point_of[p.point3D_id], p.xy) for i in image_ids
           for p in reconstruction.image(i).points2D if p.has_point3D()]
    oi, op = np.array([o[0] for o in obs]), np.array([o[1] for o in obs])
    xy = np.array([o[2] for o in obs])
    m, n, G, k = len(image_ids), len(point_ids), len(camera_ids), len(obs)
    poses = np.array([reconstruction.image(i).cam_from_world().matrix() for i in image_ids])
    X = np.array([reconstruction.point3D(p).xyz for p in point_ids])
    params = np.array([reconstruction.camera(c).params for c in camera_ids])
    og = np.array([camera_of[reconstruction.image(i).camera_id] for i in image_ids])[oi]
    R, RX = poses[oi, :, :3], np.einsum("kij,kj->ki", poses[oi, :, :3], X[op])
    xc = RX + poses[oi, :, 3]
    u, v = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    fx, fy = params[og, 0], params[og, 1]
    residual = np.stack([fx * u + params[og, 2], fy * v + params[og, 3]], 1) - xy
    D = np.zeros((k, 2, 3))
    D[:, 0, 0], D[:, 0, 2] = fx / xc[:, 2], -fx * u / xc[:, 2]
    D[:, 1, 1], D[:, 1, 2] = fy / xc[:, 2], -fy * v / xc[:, 2]
    # camera-side Jacobian (k, 2, 6m + 4G) dense, point-side (k, 2, 3) per observation
    num_cam = 6 * m + 4 * G
    Jc = np.zeros((k, 2, num_cam))
    rows = np.arange(k)[:, None]
    Jc[rows, :, 6 * oi[:, None] + np.arange(3)] = np.swapaxes(D @ -_skew(RX), 1, 2)
    Jc[rows, :, 6 * oi[:, None] + 3 + np.arange(3)] = np.swapaxes(D, 1, 2)
    intr = 6 * m + 4 * og
    Jc[np.arange(k), 0, intr], Jc[np.arange(k), 1, intr + 1] = u, v
    Jc[np.arange(k), 0, intr + 2], Jc[np.arange(k), 1, intr + 3] = 1.0, 1.0
    Jp = D @ R
    Jc2 = Jc.reshape(2 * k, num_cam)
    S = Jc2.T @ Jc2
    Hpp = np.zeros((n, 3, 3))
    np.add.at(Hpp, op, np.swapaxes(Jp, 1, 2) @ Jp)
    Hcp = np.zeros((n, num_cam, 3))
    np.add.at(Hcp, op, np.swapaxes(Jc, 1, 2) @ Jp)
    S -= np.einsum("nca,nab,ndb->cd", Hcp, np.linalg.inv(Hpp), Hcp)
    w, V = np.linalg.eigh(S)
    covariance = (V[:, 7:] / w[7:]) @ V[:, 7:].T  # the 7 gauge directions dropped
    dof = 2 * k - (6 * m + 3 * n + 4 * G - 7)
    sigma = float(np.sqrt(np.sum(residual**2) / dof))
    diag = np.diag(covariance)
    return {c: sigma * np.sqrt(diag[6 * m + 4 * g: 6 * m + 4 * g + 4]) for c, g in camera_of.items()}, sigma

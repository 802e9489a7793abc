"""Where the K error on real photos arises: the tracks, the plane at infinity, or the objectives.

    nice python bench/bench_real_diagnosis.py MODEL [--truth ../shared/data/strecha-castle-P19/truth.json]

MODEL is a COLMAP model of the photos (for example ``SCENE/autocal/colmap/incremental/sparse/0``
of a ``colmap-autocal run``); truth.json holds the measured K and, per image, the true
rotation (world_from_cam) and centre.  Upgrades MODEL (``--bundle-adjust``) with every track
(``min_track_length`` 2, the former behaviour) and with the default (two-view tracks dropped,
projective/tracks.py), in one run, and prints for each:

- the certified K and the final K against the truth, the aspect ratio test;
- the plane at infinity three ways, in the projective frame of the run: the affine stage's,
  the bundle-adjusted model's and the true one (both: the p with A_i - a_i p^T ~ K R_i R_1^T K^-1
  for that K and those rotations, least squares), with the objective (13) at each (the
  search's weights) and the certified K the metric stage gives on each (the metric stage's
  own error is the last one's);
- the K the tracks give at the true poses (poses held, points and K fitted, PINHOLE).

About 3 min for the castle's 19 views on 2 shared cores.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.io.model import read_model
from colmap_autocal.projective.outliers import restrict_observations
from colmap_autocal.projective.tracks import verified_tracks
from colmap_autocal.stratified.camera_model import bundle_adjustment_options, set_camera_model
from colmap_autocal.stratified.metric import metric_upgrade
from colmap_autocal.stratified.metric_model import infinite_homographies
from colmap_autocal.stratified.modulus import modulus_coefficients, modulus_objective, scale_views
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations

DEFAULT_TRUTH = Path(__file__).resolve().parents[2] / "shared" / "data" / "strecha-castle-P19" / "truth.json"


def errors(K: np.ndarray, truth: np.ndarray) -> str:
    """fx, fy errors (%) and principal point distance (px) of K against the truth."""
    return (f"fx {100 * (K[0, 0] / truth[0, 0] - 1):+6.3f} %  fy {100 * (K[1, 1] / truth[1, 1] - 1):+6.3f} %  "
            f"pp {math.hypot(K[0, 2] - truth[0, 2], K[1, 2] - truth[1, 2]):5.2f} px")


def plane_for(cameras: np.ndarray, normalization: np.ndarray, K: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """p (3,) with A_i - a_i p^T = lambda_i T K R_i R_1^T K^-1 T^-1 (least squares over p and the m lambda_i).

    cameras (m, 3, 4) projective, normalized coordinates (T the normalization (3, 3)); rotations
    (m, 3, 3) cam_from_world of the same views; K (3, 3) pixels.
    """
    Kn = normalization @ K
    m = len(cameras)
    rows, rhs = [], []
    for i in range(m):
        G = Kn @ rotations[i] @ rotations[0].T @ np.linalg.inv(Kn)
        a = cameras[i][:, 3]
        for r in range(3):
            for c in range(3):
                row = np.zeros(3 + m)
                row[c], row[3 + i] = -a[r], -G[r, c]
                rows.append(row)
                rhs.append(-cameras[i][r, c])
    return np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0][:3]


def truth_pose_K(model: pycolmap.Reconstruction, truth: dict) -> np.ndarray:
    """K (PINHOLE) the tracks of ``model`` give with every pose held at the truth's (points and K fitted)."""
    model = pycolmap.Reconstruction(model)
    ids = sorted(i for i, image in model.images.items() if image.has_pose)
    centres = np.array([model.image(i).projection_center() for i in ids])
    true_centres = np.array([truth["cameras"][model.image(i).name]["center"] for i in ids])
    # The similarity onto the truth's frame from the centres (Umeyama), so the points start near their place.
    mu, nu = centres.mean(0), true_centres.mean(0)
    U, s, Vt = np.linalg.svd((true_centres - nu).T @ (centres - mu) / len(ids))
    E = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ E @ Vt
    scale = np.sum(s * np.diag(E)) / np.mean(np.sum((centres - mu) ** 2, axis=1))
    model.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), nu - scale * R @ mu))
    config = pycolmap.BundleAdjustmentConfig()
    for i in ids:
        image = model.image(i)
        rotation = np.array(truth["cameras"][image.name]["world_from_cam_rotation"]).T
        centre = np.array(truth["cameras"][image.name]["center"])
        model.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        config.add_image(i)
        config.set_constant_rig_from_world_pose(image.frame_id)
    set_camera_model(model, "PINHOLE")
    pycolmap.create_default_ceres_bundle_adjuster(bundle_adjustment_options(True), config, model).solve()
    return next(iter(model.cameras.values())).calibration_matrix()


def diagnose(path: Path, truth: dict, min_track_length: int) -> None:
    K_true = np.asarray(truth["K"], float)
    observations = read_model(path)
    result = upgrade_observations(observations, UpgradeOptions(bundle_adjust=True, min_track_length=min_track_length))
    used = restrict_observations(verified_tracks(observations, min_track_length)[0], result.outliers)
    test = result.bundle_adjustment.aspect_test
    print(f"min_track_length {min_track_length}: {used.num_points} points, {len(used.obs_image)} observations")
    print(f"  certified K   {errors(result.K_certified, K_true)}")
    print(f"  final K       {errors(result.K, K_true)}  (aspect test F = {test.statistic:.1f}, p = {test.p_value:.2g}: "
          f"{test.chosen}; square fit {errors(test.K_square, K_true)})")
    cameras, T = result.projective.cameras, result.projective.normalization[0]
    adjusted = {image.name: image.cam_from_world().rotation.matrix() for image in result.reconstruction.images.values()}
    true = {name: np.array(c["world_from_cam_rotation"]).T for name, c in truth["cameras"].items()}
    planes = {
        "affine stage's": result.affine.plane_at_infinity[:3] / result.affine.plane_at_infinity[3],
        "bundle-adjusted": plane_for(cameras, T, result.K, np.array([adjusted[n] for n in used.image_names])),
        "true": plane_for(cameras, T, K_true, np.array([true[n] for n in used.image_names])),
    }
    weights = scale_views(modulus_coefficients(cameras), result.affine.view_reference)
    for label, p in planes.items():
        metric = metric_upgrade(infinite_homographies(cameras, p), result.image_size)
        print(f"  plane {label:16s} |p - p_true| {np.linalg.norm(p - planes['true']):.4f}  (13) "
              f"{modulus_objective(weights, p):.3g}  certified K on it {errors(metric.K, K_true)}  (24) {metric.upper_bound:.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="a COLMAP model of the photos (only read)")
    parser.add_argument("--truth", type=Path, default=DEFAULT_TRUTH, help="truth.json: K, per image rotation and centre")
    args = parser.parse_args()
    truth = json.loads(args.truth.read_text())
    K_true = np.asarray(truth["K"], float)
    print(f"{args.model}: K at the true poses (PINHOLE, points and K fitted) "
          f"{errors(truth_pose_K(pycolmap.Reconstruction(args.model), truth), K_true)}")
    for min_track_length in (2, 3):
        diagnose(args.model, truth, min_track_length)


if __name__ == "__main__":
    main()

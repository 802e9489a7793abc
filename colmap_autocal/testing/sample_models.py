"""Lab COLMAP models of the committed sample scenes (sample_scenes/*): true poses, points on their planes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.io.model import Observations, build_reconstruction

# Keypoints this far (pixels) inside the image border are kept.
BORDER = 2.0


def _distort(xy: np.ndarray, k1: float) -> np.ndarray:
    """OPENCV's radial term with k2 = p1 = p2 = 0: x (1 + k1 r^2), normalized coordinates (n, 2)."""
    return xy * (1.0 + k1 * np.sum(xy**2, axis=1, keepdims=True))


def sample_scene_model(
    folder: str | Path, points_per_plane: int = 80, noise_pixels: float = 0.3, k1: float = 0.0, seed: int = 0
) -> pycolmap.Reconstruction:
    """The scene's true cameras (truth.json) seeing random points of its planes, with Gaussian pixel noise.

    With ``k1`` the camera is OPENCV (k1, 0, 0, 0) and the keypoints are distorted
    accordingly; else PINHOLE.  Occlusion is ignored (the images are not consulted).
    """
    truth = json.loads((Path(folder) / "truth.json").read_text())
    rng = np.random.default_rng(seed)
    points = []
    for plane in truth["planes"]:
        ab = rng.uniform(0.05, 0.95, (points_per_plane, 2)) * np.asarray(plane["size"], float)
        points.append(np.asarray(plane["origin"]) + ab[:, :1] * plane["u_axis"] + ab[:, 1:] * plane["v_axis"])
    points = np.vstack(points)
    K, size = np.asarray(truth["K"], float), np.array([truth["width"], truth["height"]])
    names = sorted(truth["images"])
    poses = np.array([truth["images"][name]["cam_from_world"] for name in names], float)[:, :3, :4]
    obs_image, obs_point, obs_xy = [], [], []
    for i, pose in enumerate(poses):
        cam = points @ pose[:, :3].T + pose[:, 3]
        xy = _distort(cam[:, :2] / cam[:, 2:], k1) @ K[:2, :2].T + K[:2, 2]
        xy = xy + rng.normal(0.0, noise_pixels, xy.shape)
        seen = np.flatnonzero((cam[:, 2] > 0) & np.all((xy > BORDER) & (xy < size - BORDER), axis=1))
        obs_image += [i] * len(seen)
        obs_point += seen.tolist()
        obs_xy.append(xy[seen])
    obs_image, obs_point = np.array(obs_image), np.array(obs_point)
    tracked = np.flatnonzero(np.bincount(obs_point, minlength=len(points)) >= 2)
    keep = np.isin(obs_point, tracked)
    observations = Observations(
        image_ids=np.arange(1, len(names) + 1), image_names=tuple(names), camera_ids=np.ones(len(names), np.int64),
        image_sizes=np.tile(size, (len(names), 1)), point_ids=tracked + 1, obs_image=obs_image[keep],
        obs_point=np.searchsorted(tracked, obs_point[keep]), obs_xy=np.concatenate(obs_xy)[keep],
        cam_from_world=poses, K=np.tile(K, (len(names), 1, 1)), points_xyz=points[tracked],
    )
    model = build_reconstruction(observations, K, poses, points[tracked])
    if k1:
        camera = model.camera(1)
        camera.model = pycolmap.CameraModelId.OPENCV
        camera.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], k1, 0.0, 0.0, 0.0]
    return model

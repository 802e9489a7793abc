"""The committed sample scenes agree with their stored truth and with their generator."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.pipeline.colmap import list_images
from colmap_autocal.testing.render import TexturedPlane, cast_rays, render, sample_texture

SAMPLES = Path(__file__).resolve().parents[1] / "sample_scenes"
SCENES = ["corner", "robot_arm"]


def load_generator():
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("make_samples", module)  # dataclasses look their module up there
    spec.loader.exec_module(sys.modules["make_samples"])
    module = sys.modules["make_samples"]
    return module


@pytest.fixture(scope="module", params=SCENES)
def scene(request):
    folder = SAMPLES / request.param
    truth = json.loads((folder / "truth.json").read_text())
    planes = [TexturedPlane.from_dict(p) for p in truth["planes"]]
    return folder, truth, planes


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Image colour at continuous COLMAP pixel coordinates (pixel centres at +0.5)."""
    x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    j, i = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - j)[:, None], (y - i)[:, None]
    return (
        image[i, j] * (1 - fx) * (1 - fy) + image[i, j + 1] * fx * (1 - fy)
        + image[i + 1, j] * (1 - fx) * fy + image[i + 1, j + 1] * fx * fy
    )


def visible_surface_points(planes, K, cam_from_world, width, height, rng, per_plane=800):
    """Random points on the planes, the pixels they project to, and their texture colours,
    keeping those inside the image and not hidden behind another plane."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    centre = -R.T @ t
    pixels, colours = [], []
    for k, plane in enumerate(planes):
        ab = rng.uniform(0, 1, (per_plane, 2)) * np.array(plane.size)
        X = plane.origin + ab[:, :1] * plane.u_axis + ab[:, 1:] * plane.v_axis
        x_cam = X @ R.T + t
        in_front = x_cam[:, 2] > 1e-6
        x = x_cam[:, :2] / np.where(in_front, x_cam[:, 2], 1.0)[:, None] @ K[:2, :2].T + K[:2, 2]
        inside = in_front & (x[:, 0] > 3) & (x[:, 0] < width - 3) & (x[:, 1] > 3) & (x[:, 1] < height - 3)
        directions = X[inside] - centre
        distance = np.linalg.norm(directions, axis=1)
        depth, index, _ = cast_rays(planes, centre, directions / distance[:, None])
        seen = (index == k) & (np.abs(depth - distance) < 1e-6 * distance)
        pixels.append(x[inside][seen])
        colours.append(sample_texture(plane, ab[inside][seen]))
    return np.concatenate(pixels), np.concatenate(colours)


def test_truth_lists_exactly_the_images(scene):
    folder, truth, _ = scene
    assert list_images(folder / "images") == sorted(truth["images"])
    for name in truth["images"]:
        image = cv2.imread(str(folder / "images" / name))
        assert image.shape == (truth["height"], truth["width"], 3)


def test_calibration_breaks_colmaps_assumptions(scene):
    """The point of the scenes: COLMAP's default guess (f = 1.2 x larger side, centred
    principal point) is wrong, by at least 30% in focal and 40 px in principal point."""
    _, truth, _ = scene
    fx, fy, cx, cy = truth["params"]
    K = np.array(truth["K"])
    assert np.allclose(K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    default_focal = 1.2 * max(truth["width"], truth["height"])
    assert abs(np.log(fx / default_focal)) > np.log(1.3)
    assert np.hypot(cx - truth["width"] / 2, cy - truth["height"] / 2) >= 40


def test_motion_is_general(scene):
    """Rotations about three independent axes (no critical motion such as a pure
    rotation about one axis): the axes of the relative rotations to the first view span 3D."""
    _, truth, _ = scene
    poses = [np.array(entry["cam_from_world"]) for entry in truth["images"].values()]
    rotvecs = np.array([Rotation.from_matrix(P[:3, :3] @ poses[0][:3, :3].T).as_rotvec() for P in poses[1:]])
    singular = np.linalg.svd(rotvecs, compute_uv=False)
    assert singular[-1] > 0.1 * singular[0]
    assert np.degrees(np.linalg.norm(rotvecs, axis=1)).max() > 20


def test_pixels_show_the_texture_where_the_truth_projects(scene):
    """Project points of the textured planes with the stored K and cam_from_world: the
    JPEG shows the texture there (grey levels, as JPEG subsamples colour), and moving
    the principal point by half a pixel in any direction makes the agreement worse."""
    folder, truth, planes = scene
    K = np.array(truth["K"])
    luma = np.array([0.299, 0.587, 0.114])
    shifts = [(dx, dy) for dx in (-0.5, 0.0, 0.5) for dy in (-0.5, 0.0, 0.5)]
    for name in sorted(truth["images"])[::5]:
        image = cv2.imread(str(folder / "images" / name))[..., ::-1].astype(float) / 255
        cam_from_world = np.array(truth["images"][name]["cam_from_world"])
        mean_error = {}
        for dx, dy in shifts:
            shifted = K + np.array([[0, 0, dx], [0, 0, dy], [0, 0, 0]])
            pixels, colours = visible_surface_points(
                planes, shifted, cam_from_world, truth["width"], truth["height"], np.random.default_rng(1)
            )
            assert len(pixels) > 1000
            error = np.abs((bilinear(image, pixels) - colours) @ luma)
            mean_error[dx, dy] = error.mean()
            if (dx, dy) == (0.0, 0.0):
                assert np.median(error) < 0.01, name
        assert min(mean_error, key=mean_error.get) == (0.0, 0.0), (name, mean_error)


def test_generator_reproduces_truth_and_images(scene):
    """make_samples.py rebuilds the stored scene from its seeds: same K, poses, planes;
    a re-rendered crop matches the committed JPEG up to compression."""
    folder, truth, _ = scene
    spec = getattr(load_generator(), folder.name)()
    assert np.array_equal(spec.K, np.array(truth["K"]))
    assert spec.image_names == sorted(truth["images"])
    for name, view in zip(spec.image_names, spec.views):
        assert np.abs(view - np.array(truth["images"][name]["cam_from_world"])).max() < 1e-12
    assert [p.to_dict() for p in spec.planes] == truth["planes"]
    name, view = spec.image_names[-1], spec.views[-1]
    x0, y0, w, h = 240, 176, 160, 128
    crop_K = spec.K - np.array([[0, 0, x0], [0, 0, y0], [0, 0, 0]])
    crop, _ = render(spec.planes, crop_K, view, w, h)
    stored = cv2.imread(str(folder / "images" / name))[y0 : y0 + h, x0 : x0 + w]
    # Compared in grey: JPEG's chroma subsampling alone moves colours by up to ~10 levels.
    grey = [cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_BGR2GRAY).astype(float) for a in (crop[..., ::-1], stored)]
    assert np.abs(grey[0] - grey[1]).mean() < 2.0


def test_robot_log_is_consistent_with_poses_and_hand_eye():
    """robot_poses.csv (DESIGN contract) = base_from_world world_from_cam cam_from_gripper, to 1e-9."""
    folder = SAMPLES / "robot_arm"
    truth = json.loads((folder / "truth.json").read_text())
    cam_from_gripper = np.array(truth["cam_from_gripper"])
    base_from_world = np.array(truth["base_from_world"])
    for T in (cam_from_gripper, base_from_world):
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0) and np.allclose(T[3], [0, 0, 0, 1])
    with open(folder / "robot_poses.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["image_name", "tx", "ty", "tz", "qw", "qx", "qy", "qz"]
    assert sorted(row[0] for row in rows[1:]) == sorted(truth["images"])
    for row in rows[1:]:
        t = np.array(row[1:4], float)
        qw, qx, qy, qz = map(float, row[4:8])
        assert abs(np.linalg.norm([qw, qx, qy, qz]) - 1) < 1e-12
        base_from_gripper = np.eye(4)
        base_from_gripper[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()  # scipy: scalar last
        base_from_gripper[:3, 3] = t
        cam_from_world = np.vstack([np.array(truth["images"][row[0]]["cam_from_world"]), [0, 0, 0, 1]])
        expected = base_from_world @ np.linalg.inv(cam_from_world) @ cam_from_gripper
        assert np.abs(base_from_gripper - expected).max() < 1e-9

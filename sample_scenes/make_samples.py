"""Generate the sample scenes: rendered images, ground truth and a robot log.

    /tmp/venv/bin/python sample_scenes/make_samples.py [--only corner|robot_arm]

Each scene folder follows the scene contract of DESIGN.md (``SCENE/images/``,
optionally ``SCENE/robot_poses.csv``) plus ``truth.json``: image size, the true K
(no distortion; COLMAP pixel convention, pixel centres at +0.5), cam_from_world of
every image as a 3x4 matrix, the textured planes (re-creatable with
``colmap_autocal.testing.render.TexturedPlane.from_dict``), and for the robot scene the true
cam_from_gripper and base_from_world (4x4). Seeded: running it again rewrites
identical truth and, with the same OpenCV build, identical images.

The true K is deliberately not what COLMAP assumes without EXIF (focal 1.2 x the
larger image side, principal point at the centre).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from colmap_autocal.testing.render import TexturedPlane, box_planes, look_at, make_plane, render

HERE = Path(__file__).resolve().parent
WIDTH, HEIGHT = 640, 480
JPEG_QUALITY = 90
MIN_COVERAGE = 0.85  # fraction of the image that must see textured planes

logger = logging.getLogger("make_samples")


def spherical_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def coverage(planes: list[TexturedPlane], K: np.ndarray, cam_from_world: np.ndarray) -> float:
    """Fraction of the image covered by planes, from a cheap 1/8-resolution render."""
    scale = np.diag([1 / 8, 1 / 8, 1.0])
    _, covered = render(planes, scale @ K, cam_from_world, WIDTH // 8, HEIGHT // 8, supersample=1)
    return covered


def sample_views(
    rng: np.random.Generator,
    planes: list[TexturedPlane],
    K: np.ndarray,
    num_views: int,
    *,
    target: np.ndarray,
    target_jitter: float,
    azimuth: tuple[float, float],
    elevation: tuple[float, float],
    distance: tuple[float, float],
    max_roll: float,
) -> list[np.ndarray]:
    """Cameras looking at ``target`` from random directions, sorted by azimuth.

    Viewing directions spread over azimuth and elevation and a random roll about
    the optical axis give rotations about three independent axes (general motion,
    no critical sequence); views that would see too much background are redrawn.
    Sorting by azimuth makes consecutive images neighbours (sequential matching).
    """
    views = []
    while len(views) < num_views:
        az = rng.uniform(*azimuth)
        el = rng.uniform(*elevation)
        d = rng.uniform(*distance)
        aim = target + rng.uniform(-target_jitter, target_jitter, 3)
        cam_from_world = look_at(aim + d * spherical_direction(az, el), aim, roll=np.radians(rng.uniform(-max_roll, max_roll)))
        if coverage(planes, K, cam_from_world) >= MIN_COVERAGE:
            views.append((az, cam_from_world))
    return [view for _, view in sorted(views, key=lambda item: item[0])]


def to_4x4(cam_from_world: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3] = cam_from_world
    return out


@dataclass(frozen=True)
class SceneSpec:
    """Everything a sample scene is made of, before rendering."""

    name: str
    description: str
    planes: list[TexturedPlane]
    K: np.ndarray
    views: list[np.ndarray]  # cam_from_world (3, 4), in image order
    cam_from_gripper: np.ndarray | None = None  # (4, 4), robot scenes only
    base_from_world: np.ndarray | None = None  # (4, 4), robot scenes only

    @property
    def image_names(self) -> list[str]:
        return [f"img_{index:02d}.jpg" for index in range(len(self.views))]


def base_from_gripper(spec: SceneSpec, cam_from_world: np.ndarray) -> np.ndarray:
    """The robot pose that puts the camera at ``cam_from_world``: base_from_world world_from_cam cam_from_gripper."""
    return spec.base_from_world @ np.linalg.inv(to_4x4(cam_from_world)) @ spec.cam_from_gripper


def write_scene(spec: SceneSpec, root: Path = HERE) -> None:
    """Render the views and write images/, truth.json and, for a robot scene, robot_poses.csv."""
    name, planes, K, views = spec.name, spec.planes, spec.K, spec.views
    scene = root / name
    images = scene / "images"
    images.mkdir(parents=True, exist_ok=True)
    for old in images.glob("*.jpg"):
        old.unlink()
    truth_images = {}
    for image_name, cam_from_world in zip(spec.image_names, views):
        rgb, covered = render(planes, K, cam_from_world, WIDTH, HEIGHT)
        cv2.imwrite(str(images / image_name), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        truth_images[image_name] = {"cam_from_world": cam_from_world.tolist(), "coverage": covered}
        logger.info("%s/%s rendered (%.0f%% covered)", name, image_name, 100 * covered)
    truth = {
        "description": spec.description,
        "width": WIDTH,
        "height": HEIGHT,
        "camera_model": "PINHOLE",
        "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        "K": K.tolist(),
        "pixel_convention": "COLMAP: pixel (col, row) covers [col, col+1) x [row, row+1), centre at +0.5",
        "colmap_default_focal": 1.2 * max(WIDTH, HEIGHT),
        "units": "metres",
        "images": truth_images,
        "planes": [plane.to_dict() for plane in planes],
    }
    if spec.cam_from_gripper is not None:
        truth["cam_from_gripper"] = spec.cam_from_gripper.tolist()
        truth["base_from_world"] = spec.base_from_world.tolist()
        with open(scene / "robot_poses.csv", "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["image_name", "tx", "ty", "tz", "qw", "qx", "qy", "qz"])
            for image_name, cam_from_world in zip(spec.image_names, views):
                pose = base_from_gripper(spec, cam_from_world)
                q = Rotation.from_matrix(pose[:3, :3]).as_quat(scalar_first=True)
                # repr keeps all 17 digits, so the log reproduces the poses to 1e-15.
                writer.writerow([image_name, *map(repr, pose[:3, 3].tolist()), *map(repr, q.tolist())])
    (scene / "truth.json").write_text(json.dumps(truth, indent=1))


def corner() -> SceneSpec:
    """A room corner (floor and two walls) with a box on the floor, wide-angle lens."""
    tpu = 150.0  # texels per metre: about a texel per pixel at the typical distance
    planes = [
        make_plane((0, 0, 0), (1, 0, 0), (0, 1, 0), (5, 5), texture_seed=101, texels_per_unit=tpu),  # floor
        make_plane((0, 0, 0), (0, 1, 0), (0, 0, 1), (5, 3), texture_seed=102, texels_per_unit=tpu),  # wall x=0
        make_plane((0, 0, 0), (0, 0, 1), (1, 0, 0), (3, 5), texture_seed=103, texels_per_unit=tpu),  # wall y=0
        *box_planes((1.2, 1.4, 0.0), (2.0, 2.1, 0.7), first_seed=110, texels_per_unit=2 * tpu),
    ]
    # f = 0.7 x width (COLMAP assumes 1.2 x), principal point 40 px right, 30 px down.
    K = np.array([[448.0, 0.0, 360.0], [0.0, 448.0, 270.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(20240601)
    views = sample_views(
        rng, planes, K, 14, target=np.array([1.3, 1.3, 0.7]), target_jitter=0.3,
        azimuth=(12, 78), elevation=(18, 55), distance=(3.8, 5.0), max_roll=30,
    )
    return SceneSpec("corner", corner.__doc__, planes, K, views)


def robot_arm() -> SceneSpec:
    """A camera on a robot arm over a table between two walls, with two boxes; long lens."""
    tpu = 500.0
    # The long lens sees a small area: denser shapes keep SIFT features plentiful.
    texture = dict(texels_per_unit=tpu, shape_density=1 / 250)
    planes = [
        make_plane((-0.6, -0.6, 0), (1, 0, 0), (0, 1, 0), (1.2, 1.2), texture_seed=201, **texture),  # table
        make_plane((-0.6, 0.6, 0), (1, 0, 0), (0, 0, 1), (1.2, 0.8), texture_seed=202, **texture),  # back wall
        make_plane((-0.6, -0.6, 0), (0, 1, 0), (0, 0, 1), (1.2, 0.8), texture_seed=203, **texture),  # side wall
        *box_planes((-0.25, 0.05, 0.0), (0.05, 0.35, 0.25), first_seed=210, **texture),
        *box_planes((0.1, -0.3, 0.0), (0.3, -0.1, 0.12), first_seed=220, **texture),
    ]
    # f = 1.95 x width (COLMAP assumes 1.2 x), principal point 35 px left, 28 px down.
    K = np.array([[1250.0, 0.0, 285.0], [0.0, 1250.0, 268.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(20240602)
    views = sample_views(
        rng, planes, K, 14, target=np.array([-0.1, 0.1, 0.15]), target_jitter=0.12,
        azimuth=(-85, -5), elevation=(25, 60), distance=(1.5, 2.0), max_roll=35,
    )
    cam_from_gripper = np.eye(4)
    cam_from_gripper[:3, :3] = Rotation.from_euler("xyz", [4.0, -7.0, 92.0], degrees=True).as_matrix()
    cam_from_gripper[:3, 3] = [0.031, -0.058, 0.094]
    base_from_world = np.eye(4)
    base_from_world[:3, :3] = Rotation.from_euler("z", 123.0, degrees=True).as_matrix()
    base_from_world[:3, 3] = [0.42, -0.77, 0.05]
    return SceneSpec("robot_arm", robot_arm.__doc__, planes, K, views, cam_from_gripper, base_from_world)


SCENES = {"corner": corner, "robot_arm": robot_arm}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(SCENES), help="generate one scene only")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for name, make in SCENES.items():
        if args.only in (None, name):
            write_scene(make())


if __name__ == "__main__":
    main()

"""The metric scene as PLY files: coloured points, and the cameras as frustums (trimesh).

``points.ply`` holds one coloured vertex per 3D point; ``cameras.ply`` one small
pyramid per image (apex at the camera centre, base the image rectangle at a depth of
``frustum_fraction`` of the scene's extent), as a triangle mesh with the apex edges
visible in any mesh viewer (MeshLab, CloudCompare, Open3D).  Both are written
atomically (:func:`colmap_autocal.io.files.atomic_file`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import trimesh

from colmap_autocal.io.files import atomic_file

FRUSTUM_FRACTION = 0.05  # frustum depth as a fraction of the points' robust extent
POINT_GREY = (160, 160, 160)
FRUSTUM_COLOUR = (220, 40, 40)
# Faces of a pyramid with apex 0 and base corners 1..4 (the base closes it as two triangles).
FRUSTUM_FACES = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3]])


def model_arrays(reconstruction: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(points (n, 3), colours (n, 3) uint8, cam_from_world (m, 3, 4), K (m, 3, 3), sizes (m, 2)) of a model."""
    point_ids = sorted(reconstruction.points3D)
    points = np.array([reconstruction.points3D[i].xyz for i in point_ids], float).reshape(-1, 3)
    colours = np.array([reconstruction.points3D[i].color for i in point_ids], np.uint8).reshape(-1, 3)
    images = [reconstruction.images[i] for i in sorted(reconstruction.reg_image_ids())]
    poses = np.array([image.cam_from_world().matrix() for image in images], float).reshape(-1, 3, 4)
    K = np.array([image.camera.calibration_matrix() for image in images], float).reshape(-1, 3, 3)
    sizes = np.array([(image.camera.width, image.camera.height) for image in images], float).reshape(-1, 2)
    return points, colours, poses, K, sizes


def scene_extent(points: np.ndarray, centres: np.ndarray) -> float:
    """A robust size of the scene: the 5-95 percentile diagonal of points and camera centres."""
    everything = np.vstack([points.reshape(-1, 3), centres.reshape(-1, 3)])
    if len(everything) == 0:
        return 1.0
    low, high = np.percentile(everything, [5, 95], axis=0)
    extent = float(np.linalg.norm(high - low))
    return extent if extent > 0 else 1.0


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """(m, 3) centres C = -R^T t."""
    R, t = cam_from_world[:, :, :3], cam_from_world[:, :, 3]
    return -np.einsum("mji,mj->mi", R, t)


def frustum_vertices(cam_from_world: np.ndarray, K: np.ndarray, size: tuple[float, float], depth: float) -> np.ndarray:
    """(5, 3) world points: the centre, then the image corners back-projected to ``depth``."""
    w, h = size
    corners = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [w, h, 1.0], [0.0, h, 1.0]])
    rays = corners @ np.linalg.inv(K).T
    in_camera = np.vstack([np.zeros(3), rays / rays[:, 2:] * depth])
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return (in_camera - t) @ R


def frustum_mesh(cam_from_world: np.ndarray, K: np.ndarray, sizes: np.ndarray, depth: float) -> trimesh.Trimesh:
    """All cameras' frustums as one coloured mesh (5 vertices, 6 faces each)."""
    vertices = [frustum_vertices(cam_from_world[i], K[i], tuple(sizes[i]), depth) for i in range(len(cam_from_world))]
    faces = [FRUSTUM_FACES + 5 * i for i in range(len(vertices))]
    colours = np.tile(np.array([*FRUSTUM_COLOUR, 255], np.uint8), (5 * len(vertices), 1))
    return trimesh.Trimesh(
        vertices=np.vstack(vertices) if vertices else np.zeros((0, 3)),
        faces=np.vstack(faces) if faces else np.zeros((0, 3), int),
        vertex_colors=colours,
        process=False,
    )


def export_ply(
    reconstruction: pycolmap.Reconstruction,
    points_path: str | Path,
    cameras_path: str | Path,
    *,
    frustum_fraction: float = FRUSTUM_FRACTION,
) -> tuple[Path, Path]:
    """Write the model's points (``points_path``) and camera frustums (``cameras_path``) as binary PLY."""
    points, colours, poses, K, sizes = model_arrays(reconstruction)
    if not colours.any():  # a model built from arrays has no colours: grey reads better than black
        colours = np.tile(np.array(POINT_GREY, np.uint8), (len(points), 1))
    depth = frustum_fraction * scene_extent(points, camera_centres(poses))
    cloud = trimesh.PointCloud(points, colors=np.hstack([colours, np.full((len(points), 1), 255, np.uint8)]))
    with atomic_file(points_path) as temporary:
        cloud.export(str(temporary), file_type="ply")
    with atomic_file(cameras_path) as temporary:
        frustum_mesh(poses, K, sizes, depth).export(str(temporary), file_type="ply")
    return Path(points_path), Path(cameras_path)

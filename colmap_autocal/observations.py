"""COLMAP models <-> plain arrays, and writing metric models back through pycolmap."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Observations:
    """Tracks of a COLMAP model as arrays; the input of every later stage.

    Images are indexed 0..m-1 in ``image_ids`` order, points 0..n-1 in
    ``point_ids`` order; observation k is point ``obs_point[k]`` seen at pixel
    ``obs_xy[k]`` in image ``obs_image[k]``.
    """

    image_ids: np.ndarray  # (m,) COLMAP image ids
    image_names: tuple[str, ...]  # (m,)
    camera_ids: np.ndarray  # (m,) COLMAP camera id of each image
    image_sizes: np.ndarray  # (m, 2) width, height in pixels
    point_ids: np.ndarray  # (n,) COLMAP point3D ids
    obs_image: np.ndarray  # (k,) image index
    obs_point: np.ndarray  # (k,) point index
    obs_xy: np.ndarray  # (k, 2) pixel coordinates (COLMAP convention, pixel centre at +0.5)
    cam_from_world: np.ndarray  # (m, 3, 4) the model's poses
    K: np.ndarray  # (m, 3, 3) the model's calibration (possibly wrong)
    points_xyz: np.ndarray  # (n, 3) the model's points
    source: Path | None = None  # the file or folder read, for error messages

    @property
    def num_images(self) -> int:
        return len(self.image_ids)

    @property
    def num_points(self) -> int:
        return len(self.point_ids)

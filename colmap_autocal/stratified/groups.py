"""Several physical cameras in one model: one plane at infinity, one K per camera.

A COLMAP model may hold images of several physical cameras (several folders, zoom
settings, rigs).  The plane at infinity is one for the whole scene, but the infinite
homography H_j = A_j - a_j p^T from the first view to view j is K_j R_j K_1^-1,
conjugate to a rotation only when K_j = K_1.  So:

* affine stage: the modulus constraints of the pairs (r_g, j) of views within each
  group g (r_g its first view), whose H_j H_r^-1 ~ K_g R K_g^-1 is conjugate to a
  rotation (:func:`colmap_autocal.stratified.modulus.pair_modulus_coefficients`);
* metric stage: one DIAC per group, the search of (24) run on H_j H_r^-1 of its views;
* eq. (4) needs the first view's K_1: its group's, or, when that group could not be
  calibrated, transferred from another group through its reference r:
  omega_1 ~ H_r^-1 omega_g H_r^-T (H_r maps the first view's image to r's).

Groups are COLMAP camera ids by default: two ids are two cameras even when their
parameters are equal (COLMAP writes one starting guess for every folder of one image
size), unless the user says they are one (``single_camera``).  When the ids are wrong
(COLMAP's default of one camera per image, or one camera for several folders) the
images can be grouped instead by their folder (the image name's directory part), their
size, or their EXIF camera (make, model, focal length and size; :mod:`colmap_autocal.io.exif`).
A group too small or whose motion does not fix its K keeps its input K, with a message.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.exif import exif_camera_keys
from colmap_autocal.io.model import Observations
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.stratified.metric import MetricResult
from colmap_autocal.stratified.metric_model import metric_poses

logger = logging.getLogger(__name__)

# Views of one camera its DIAC search needs: two relative rotations about different axes.
MIN_GROUP_VIEWS = 3
# What images of one physical camera share (``group_by``): the COLMAP camera id, the image name's folder,
# the image size, or the EXIF camera (make, model, focal length) and size.
GROUP_BY = ("camera", "folder", "size", "exif")
MODULUS_PAIRS = ("first", "all")  # the view pairs of the affine stage's objective (modulus_pairs)


@dataclass(frozen=True, eq=False)
class CameraGroup:
    """The images of one physical camera."""

    camera_id: int  # the COLMAP camera id written for it (see group_camera_ids)
    input_camera_ids: tuple[int, ...]  # the input ids its images had
    views: np.ndarray  # (m_g,) image indices, ascending; views[0] is the group's reference r_g
    image_size: tuple[int, int]  # width, height
    group_by: str = "camera"  # one of GROUP_BY ("single" for single_camera)
    key: str = ""  # what its images share: "camera 3", "folder left", "size 1024x768", "exif Canon EOS 5D f=50mm 1024x768"


@dataclass(frozen=True, eq=False)
class GroupCalibration:
    """K of one group: the metric stage's (``metric`` set) or the input's (``message`` says why)."""

    group: CameraGroup
    K: np.ndarray  # (3, 3) pixels
    K_normalized: np.ndarray  # (3, 3) T K, K_33 = 1
    metric: MetricResult | None
    message: str = ""

    @property
    def certified(self) -> bool:
        return self.metric is not None and self.metric.certified


def check_grouping(single_camera: bool, group_by: str) -> None:
    """AutocalError for a ``group_by`` not in GROUP_BY, or one given with ``single_camera``."""
    if group_by not in GROUP_BY:
        raise AutocalError(f"group_by must be one of {', '.join(GROUP_BY)}, got {group_by!r}")
    if single_camera and group_by != "camera":
        raise AutocalError(
            f"single_camera makes all images one camera; it cannot be combined with group_by={group_by!r} "
            "(CLI: --single-camera or --group-by, not both)"
        )


def image_keys(
    observations: Observations, group_by: str, image_path: str | Path | None = None
) -> tuple[str, ...]:
    """(m,) what each image shares with the others of its physical camera, by ``group_by`` (GROUP_BY)."""
    sizes = [f"{int(w)}x{int(h)}" for w, h in np.asarray(observations.image_sizes)]
    if group_by == "camera":
        return tuple(f"camera {int(c)}" for c in observations.camera_ids)
    if group_by == "folder":
        return tuple(f"folder {PurePosixPath(name).parent}" for name in observations.image_names)
    if group_by == "size":
        return tuple(f"size {size}" for size in sizes)
    if group_by == "exif":
        if image_path is None:
            raise AutocalError("grouping by EXIF needs the images: image_path (CLI: --image-path)", observations.source)
        exif = exif_camera_keys(image_path, observations.image_names)
        return tuple(f"exif {camera} {size}" for camera, size in zip(exif, sizes))
    raise AutocalError(f"group_by must be one of {', '.join(GROUP_BY)}, got {group_by!r}")


def group_camera_ids(input_ids: list[tuple[int, ...]]) -> list[int]:
    """The COLMAP camera id written for each group (``input_ids``: each group's input ids, ascending).

    Each group's first input id when no input id is shared by two groups (grouping by
    camera, or merging whole cameras), so the ids stay the user's; else 1..G in order.
    """
    flat = [c for ids in input_ids for c in ids]
    return [ids[0] for ids in input_ids] if len(flat) == len(set(flat)) else list(range(1, len(input_ids) + 1))


def camera_groups(
    observations: Observations, single_camera: bool, group_by: str = "camera", image_path: str | Path | None = None
) -> tuple[CameraGroup, ...]:
    """Images grouped by ``group_by`` (:func:`image_keys`; one group with ``single_camera``), the first view's first.

    AutocalError when one group's images differ in size.
    """
    ids = np.asarray(observations.camera_ids)
    keys = ("all images",) * len(ids) if single_camera else image_keys(observations, group_by, image_path)
    labels = np.unique(np.array(keys, dtype=object), return_inverse=True)[1].reshape(-1)
    order = sorted(set(labels.tolist()), key=lambda g: int(np.flatnonzero(labels == g)[0]))
    views_of = [np.flatnonzero(labels == label) for label in order]
    input_ids = [tuple(sorted(set(int(c) for c in ids[views]))) for views in views_of]
    groups = []
    for views, inputs, camera_id in zip(views_of, input_ids, group_camera_ids(input_ids)):
        sizes = np.unique(np.asarray(observations.image_sizes)[views], axis=0)
        if len(sizes) != 1:
            raise AutocalError(
                f"the images of {keys[views[0]]} (COLMAP camera(s) {list(inputs)}) are taken for one physical camera "
                f"but have different sizes {sizes.tolist()}",
                observations.source,
            )
        groups.append(CameraGroup(
            camera_id, inputs, views, (int(sizes[0][0]), int(sizes[0][1])),
            "single" if single_camera else group_by, keys[views[0]],
        ))
    return tuple(groups)


def modulus_pairs(groups: tuple[CameraGroup, ...], which: str = "first") -> np.ndarray | None:
    """(M, 2) pairs of views of one group whose modulus constraints (13) the affine stage sums.

    ``which`` "first": (r_g, j) for each group's first view r_g and j != r_g, None for one
    group (the paper's (13), every view against the first); "all": every pair (i, j), i < j,
    within each group, M = sum m_g (m_g - 1) / 2 (the constraint holds for any two views of
    one camera, H_j H_i^-1 ~ K R_j R_i^T K^-1; no view's noise enters every residual).
    """
    if which not in MODULUS_PAIRS:
        raise AutocalError(f"modulus pairs must be one of {', '.join(MODULUS_PAIRS)}, got {which!r}")
    if which == "all":
        pairs = [(int(i), int(j)) for g in groups for a, i in enumerate(g.views) for j in g.views[a + 1:]]
    elif len(groups) == 1:
        return None
    else:
        pairs = [(int(g.views[0]), int(j)) for g in groups for j in g.views[1:]]
    if len(pairs) < 3:
        raise AutocalError(
            f"the affine upgrade needs at least 3 pairs of views of one camera (3 modulus constraints for the "
            f"plane at infinity); the {len(groups)} cameras give {len(pairs)}. If they are one camera, use "
            "single_camera=True (CLI: --single-camera)"
        )
    return np.array(pairs, dtype=np.int64)


def relative_homographies(H_inf: np.ndarray, views: np.ndarray) -> np.ndarray:
    """H_j H_r^-1 (m_g, 3, 3) for j in ``views``, r = views[0]: from r's image to j's (identity first)."""
    return H_inf[views] @ np.linalg.inv(H_inf[views[0]])[None]


def _input_calibration(group: CameraGroup, K_input: np.ndarray, message: str) -> GroupCalibration:
    logger.warning("camera %d: %s; it keeps its input K", group.camera_id, message)
    K_normalized = image_normalization(*group.image_size) @ K_input
    return GroupCalibration(group, K_input, K_normalized / K_normalized[2, 2], None, message)


def calibrate_groups(
    H_inf: np.ndarray,
    groups: tuple[CameraGroup, ...],
    K_input: np.ndarray,
    search: Callable[[np.ndarray, tuple[int, int]], MetricResult],
) -> tuple[GroupCalibration, ...]:
    """One DIAC search per group: ``search(H_j H_r^-1 of its views, image size)``.

    ``H_inf`` (m, 3, 3) from the first view to each (normalized coordinates), ``K_input``
    (m, 3, 3) pixels, the model's K per image.  A group with fewer than MIN_GROUP_VIEWS
    views, or whose search raises AutocalError (motion that does not fix K), keeps its input K.
    """
    calibrations = []
    for group in groups:
        K_in = np.asarray(K_input[group.views[0]], float)
        if len(group.views) < MIN_GROUP_VIEWS:
            calibrations.append(_input_calibration(
                group, K_in, f"{len(group.views)} view(s), a K needs at least {MIN_GROUP_VIEWS}"
            ))
            continue
        try:
            metric = search(relative_homographies(H_inf, group.views), group.image_size)
        except AutocalError as error:
            if len(groups) == 1:
                raise
            calibrations.append(_input_calibration(group, K_in, f"not calibrated ({error})"))
            continue
        calibrations.append(GroupCalibration(group, metric.K, metric.K_normalized, metric))
    return tuple(calibrations)


def first_view_calibration(calibrations: tuple[GroupCalibration, ...], H_inf: np.ndarray) -> np.ndarray:
    """K_1 (3, 3, normalized) of the first view for eq. (4), from the calibrated groups.

    The first view's group when it was calibrated; else the largest calibrated group's
    DIAC moved to the first view, omega_1 ~ H_r^-1 omega_g H_r^-T, and K_1 its upper
    triangular factor.  AutocalError when no group was calibrated.
    """
    calibrated = [c for c in calibrations if c.metric is not None]
    if not calibrated:
        raise AutocalError("no camera of the model could be calibrated: " + "; ".join(
            f"camera {c.group.camera_id}: {c.message}" for c in calibrations
        ))
    if calibrations[0].metric is not None:
        return calibrations[0].K_normalized
    best = max(calibrated, key=lambda c: len(c.group.views))
    H_r_inv = np.linalg.inv(H_inf[best.group.views[0]])
    omega = H_r_inv @ best.K_normalized @ best.K_normalized.T @ H_r_inv.T
    omega = omega / omega[2, 2]
    # upper triangular K with K K^T = omega: the Cholesky factor of the reversed matrix, reversed
    flip = np.eye(3)[::-1]
    K = flip @ np.linalg.cholesky(flip @ omega @ flip) @ flip
    return K / K[2, 2]


def image_groups(groups: tuple[CameraGroup, ...], num_images: int) -> np.ndarray:
    """(m,) the group index of every image."""
    labels = np.full(num_images, -1, np.int64)
    for g, group in enumerate(groups):
        labels[group.views] = g
    return labels


def group_metric_poses(cameras: np.ndarray, H: np.ndarray, calibrations: tuple[GroupCalibration, ...]) -> np.ndarray:
    """cam_from_world (m, 3, 4) with P_i H ~ K_g [R_i | t_i] (eq. 3), K_g of the group of view i."""
    poses = np.empty((len(cameras), 3, 4))
    for c in calibrations:
        poses[c.group.views] = metric_poses(cameras[c.group.views], H, c.K_normalized)
    return poses


def camera_label(calibration: GroupCalibration, calibrations: tuple[GroupCalibration, ...]) -> str:
    """'camera N: ' when the model has several cameras, else ''."""
    return f"camera {calibration.group.camera_id}: " if len(calibrations) > 1 else ""


def group_warnings(calibrations: tuple[GroupCalibration, ...]) -> list[str]:
    """The metric stage's messages and the groups that kept their input K, one line each."""
    lines = []
    for c in calibrations:
        if c.metric is None:
            lines.append(f"camera {c.group.camera_id}: {c.message}; it keeps its input K")
        elif c.metric.message:
            lines.append(f"{camera_label(c, calibrations)}metric stage: {c.metric.message}")
    return lines

"""Restarts of the metric least-squares fit when the certified K lies on the edge of its ranges.

The least-squares fit of the tracks (the final bundle adjustment, or the copy's fit the
ranges come from, stratified/ranges.py) starts from the certified K.  When that K lies on
an edge of the intrinsics ranges, the region decided it, not the data, and the start can
be far off: the adjustment then stops in a worse minimum (measured, 3 views, 0.5 px: from
the certified fx 192 on the 0.3x edge the square fit stops at RMS 5.35 px with fx 158, the
free one at 0.335 px with fx 475, where the maximum-likelihood fit is fx 501 at 0.303 px).
The metric model is then also rebuilt by eq. (4) from the plane at infinity with each K
of a ladder (RESTART_FOCALS focal lengths geometric over each camera's focal range,
square pixels, principal point at the image centre), and the input COLMAP model itself is
a start too: its poses do not depend on the plane at infinity, which every other start
shares, and on a narrow lens that plane can be far off (docs/design.md 5.10).  Each is
fitted in the same camera model; the fit of lowest RMS whose K lies inside the intrinsics
ranges (the user's region is where K is) replaces the one from the certified K.  Like the bundle adjustment itself
this is local: it finds a better minimum when one of the starts lies in its basin, and
certifies nothing.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import pycolmap

from colmap_autocal.io.model import Observations, build_reconstruction
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction
from colmap_autocal.reprojection import model_residuals, residuals, rms
from colmap_autocal.stratified.camera_model import BundleAdjustment
from colmap_autocal.stratified.groups import (
    CameraGroup,
    GroupCalibration,
    first_view_calibration,
    group_metric_poses,
    image_groups,
)
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.metric_model import metric_points, metric_upgrade_transform, orient_in_front

# On the default focal range (0.3x to 10x the larger side) 7 focal lengths are 1.8x apart,
# within the basin of a bundle adjustment in the cases measured (docs/design.md 5.10).
RESTART_FOCALS = 7

# Two fits whose RMS differ by less than this (relative) reached one minimum: Ceres' default
# function_tolerance (1e-6, relative cost change), the resolution of an adjustment's cost.
SAME_MINIMUM_RTOL = 1e-6

Fit = TypeVar("Fit")


@dataclass(frozen=True)
class Restart:
    """Why the written fit is not the one from the certified K: the start it came from and both fits."""

    start: str  # the start of the fit kept: a ladder K (fx = fy) or the input model
    rms_certified_start: float  # RMS (px) of the fit from the certified K (NaN: it failed)
    K_certified_start: np.ndarray  # (3, 3) the first camera's K of that fit
    rms: float  # RMS (px) of the fit kept

    def message(self, written: bool) -> str:
        """The warning: ``written``, the restart's fit is the model written; else only its ranges are reported."""
        return (
            f"the least-squares fit from the certified K (on the edge of the intrinsics ranges) stops at RMS "
            f"{self.rms_certified_start:.4g} px with fx {self.K_certified_start[0, 0]:.1f}, outside the ranges of the "
            f"fit from {self.start}, which reaches "
            f"{self.rms:.4g} px: " + ("that fit is written" if written else "the ranges come from that fit")
        )


def start_on_edge(calibrations: Sequence[GroupCalibration], bounds: IntrinsicsBounds) -> bool:
    """Whether a calibrated group's certified K has fx, fy, cx or cy on the edge of its ranges (not the skew)."""
    return any(name != "skew" for c in calibrations if c.metric is not None
               for name in bounds.parameters_at_bounds(c.K, c.group.image_size))


def ladder_calibrations(
    calibrations: Sequence[GroupCalibration], bounds: IntrinsicsBounds, count: int = RESTART_FOCALS,
) -> list[tuple[GroupCalibration, ...]]:
    """``count`` sets of calibrations: each camera's K fx = fy = low (high / low)^t, t in [0, 1], centred."""
    ladder = []
    for fraction in np.linspace(0.0, 1.0, count):
        group = []
        for c in calibrations:
            low, high = bounds.resolved(c.group.image_size).fx
            f, (w, h) = low * (high / low) ** fraction, c.group.image_size
            K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
            K_normalized = image_normalization(w, h) @ K
            group.append(dataclasses.replace(c, K=K, K_normalized=K_normalized / K_normalized[2, 2]))
        ladder.append(tuple(group))
    return ladder


def ladder_start(calibrations: Sequence[GroupCalibration]) -> str:
    """How :class:`Restart` names a start of :func:`ladder_calibrations`."""
    return f"fx = fy = {calibrations[0].K[0, 0]:.1f} px (eq. (4), centred principal point)"


INPUT_START = "the input model's own poses, points and K"


def input_model(observations: Observations, groups: Sequence[CameraGroup]) -> pycolmap.Reconstruction | None:
    """The input COLMAP model itself (its poses, points and each camera's K), a start that needs no plane at
    infinity; None for a database's tracks, which have no metric model."""
    if not observations.model_frame:
        return None
    return build_reconstruction(
        observations, np.array([observations.K[g.views[0]] for g in groups]), observations.cam_from_world,
        observations.points_xyz, skew_warning_tol=math.inf, image_camera=image_groups(tuple(groups),
                                                                                      observations.num_images),
        camera_ids=tuple(g.camera_id for g in groups))


def best_fit(
    from_certified: Fit,
    restarts: Callable[[], list[tuple[str, Fit]]],
    rms: Callable[[Fit], float],
    inside: Callable[[Fit], bool],
    K: Callable[[Fit], np.ndarray],
) -> tuple[Fit, Restart | None]:
    """The fit from the certified K, or the restart fit (its start, fit) of lowest RMS inside the ranges when lower.

    ``restarts`` is called once (the fits are costly); a fit from the certified K whose
    RMS is not finite (a failed adjustment, :func:`fit_rms`) loses to any finite restart inside the ranges.
    """
    candidates = [(start, fit) for start, fit in restarts() if math.isfinite(rms(fit)) and inside(fit)]
    if not candidates:
        return from_certified, None
    start, best = min(candidates, key=lambda candidate: rms(candidate[1]))
    reference = rms(from_certified)
    if math.isfinite(reference) and not rms(best) < reference * (1.0 - SAME_MINIMUM_RTOL):
        return from_certified, None
    return best, Restart(start, reference, K(from_certified), rms(best))


def metric_model(
    observations: Observations, projective: ProjectiveReconstruction, p: np.ndarray, H_inf: np.ndarray,
    groups: Sequence[CameraGroup], calibrations: Sequence[GroupCalibration],
) -> tuple[pycolmap.Reconstruction, int, float]:
    """(metric model, observations behind their camera, its reprojection RMS in px) of eq. (4) with the groups'
    ``calibrations``, in its gauge.

    ``p`` (3,) the plane at infinity of the projective frame, ``H_inf`` (m, 3, 3) the infinite
    homographies.  Eq. (4)'s gauge (first camera at the origin, the scene about unit size)
    is the one the bundle adjustment converges in (measured, docs/design.md 5.10): the
    model is moved onto the input only afterwards (:func:`align_to_input`).  The RMS is the
    written PINHOLE model's (skew dropped) over the observations in front, as
    :func:`colmap_autocal.reprojection.model_residuals` counts them, from the arrays (at 400
    images reading them back through pycolmap's objects cost about 0.3 s).
    """
    H = metric_upgrade_transform(first_view_calibration(tuple(calibrations), H_inf), p)
    poses = group_metric_poses(projective.cameras, H, tuple(calibrations))
    poses, points, behind = orient_in_front(poses, metric_points(projective.points, H), observations.obs_image,
                                            observations.obs_point)
    image_camera = image_groups(tuple(groups), observations.num_images)
    reconstruction = build_reconstruction(
        observations, np.array([c.K for c in calibrations]), poses, points, skew_warning_tol=math.inf,
        image_camera=image_camera, camera_ids=tuple(g.camera_id for g in groups),
    )
    written = np.array([c.K / c.K[2, 2] for c in calibrations])
    written[:, 0, 1] = 0.0  # a PINHOLE camera has no skew
    in_camera = np.einsum("kij,kj->ki", poses[observations.obs_image, :, :3], points[observations.obs_point])
    in_front = in_camera[:, 2] + poses[observations.obs_image, 2, 3] > 0
    cameras = written[image_camera] @ poses
    rms_pixels = rms(residuals(cameras, points, observations.obs_image[in_front], observations.obs_point[in_front],
                               observations.obs_xy[in_front]))
    return reconstruction, behind, rms_pixels


def align_to_input(reconstruction: pycolmap.Reconstruction, observations: Observations) -> str:
    """Move ``reconstruction`` onto the input's points by their least-squares similarity (Umeyama), in place.

    Changes no angle, ratio, intrinsic or reprojection.  Returns a warning when the points
    are degenerate for a similarity (the model then keeps its gauge), else ''.
    """
    kept = [j for j, i in enumerate(observations.point_ids) if int(i) in reconstruction.points3D]  # BA may drop some
    points = np.array([reconstruction.points3D[int(observations.point_ids[j])].xyz for j in kept]).reshape(-1, 3)
    input_from_metric = pycolmap.estimate_sim3d(points, observations.points_xyz[kept])  # None when degenerate
    if input_from_metric is None:
        return "the points are degenerate for a similarity: the metric model keeps eq. (4)'s gauge"
    reconstruction.transform(input_from_metric)
    return ""


def fit_rms(reconstruction: pycolmap.Reconstruction, bundle: BundleAdjustment) -> float:
    """The fit's RMS (px) when every observation lies in front of its camera, else NaN (a failed fit).

    The RMS counts only the observations in front (:func:`colmap_autocal.reprojection.model_residuals`):
    measured at 15 px noise, a restart with 80 of 800 behind reached 13.58 px against 13.80 px,
    a better figure from fewer residuals, not a better fit.
    """
    observed = sum(point.track.length() for point in reconstruction.points3D.values())
    return bundle.rms_after if len(model_residuals(reconstruction)) == observed else math.nan


def inside_bounds(bundle: BundleAdjustment, bounds: IntrinsicsBounds, sizes: dict[int, tuple[int, int]]) -> bool:
    """Whether every camera's fitted K has fx, fy, cx, cy strictly inside the intrinsics ranges (``sizes``: per id)."""
    return not any(name != "skew" for c in bundle.cameras
                   for name in bounds.parameters_at_bounds(c.K_after, sizes[c.camera_id]))

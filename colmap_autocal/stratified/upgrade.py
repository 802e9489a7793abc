"""The stratified upgrade, end to end: COLMAP model -> certified K and a metric model.

Stages (each its own module, chained here):

    Observations -> projective_reconstruction -> quasi_affine_frames -> affine_upgrade
      -> infinite homographies -> metric_upgrade -> H of eq. (4) -> metric poses, points
      -> (optional) pycolmap bundle adjustment -> pycolmap.Reconstruction

Gauge of the output.  Eq. (4) gives the metric scene with the first camera at the
origin and an arbitrary scale.  The model written out is moved onto the input model by
the best similarity of the points (Umeyama), so it keeps the user's placement and
units; this changes no angle, ratio or intrinsic.

Sign of the metric frame.  Eq. (4) fixes the scene up to a similarity of either sign:
X -> -X, t -> -t reprojects identically and flips every depth.  The sign that puts the
majority of the observed points in front is kept; any observation left behind its
camera is counted and reported (it means the plane at infinity or K is wrong, or the
track is an outlier).

Outliers.  The projective stage rejects outlier observations (and the tracks and images
left too thin by them, :func:`colmap_autocal.projective.outliers.robust_fit`); every
later stage, and the model written out, uses the tracks it kept.  The result counts
what was dropped.  Before it, tracks seen in two images only are dropped: no residual can
tell a wrong match along the epipolar line from a right one (projective/tracks.py).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
import pycolmap

from colmap_autocal.bnb.search import Progress
from colmap_autocal.errors import AutocalError
from colmap_autocal.io.files import check_outputs_apart, check_writable
from colmap_autocal.io.model import Observations, write_reconstruction
from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.projective.incremental import read_input
from colmap_autocal.projective.linked_views import LinkedViews, describe_left_out, linked_views
from colmap_autocal.projective.outliers import OutlierRejection, restrict_observations
from colmap_autocal.projective.reconstruction import ProjectiveReconstruction, projective_reconstruction
from colmap_autocal.projective.tracks import MIN_VERIFIED_TRACK_LENGTH, TrackSelection, verified_tracks
from colmap_autocal.reporting.json_report import model_files
from colmap_autocal.stratified.affine import AffineResult, affine_upgrade
from colmap_autocal.stratified.camera_model import (
    CAMERA_MODELS,
    BundleAdjustment,
    final_bundle_adjustment,
)
from colmap_autocal.stratified.camera_model import bundle_adjust_model as bundle_adjust_model  # re-exported
from colmap_autocal.stratified.camera_model import bundle_adjustment_options as bundle_adjustment_options
from colmap_autocal.stratified.groups import (
    MODULUS_PAIRS,
    GroupCalibration,
    calibrate_groups,
    camera_groups,
    camera_label,
    check_grouping,
    group_warnings,
    modulus_pairs,
)
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.jackknife import JACKKNIFE_MODES
from colmap_autocal.stratified.metric import MetricResult, metric_upgrade
from colmap_autocal.stratified.metric_model import infinite_homographies
from colmap_autocal.stratified.metric_model import orient_in_front as orient_in_front  # re-exported
from colmap_autocal.stratified.ranges import IntrinsicsRanges, least_squares_ranges, ranges_warnings
from colmap_autocal.stratified.restarts import (
    INPUT_START,
    align_to_input,
    best_fit,
    fit_rms,
    input_model,
    inside_bounds,
    ladder_calibrations,
    ladder_start,
    metric_model,
    start_on_edge,
)

logger = logging.getLogger(__name__)

# ``progress(stage, state)``: stage is "affine" or "metric", state the search's snapshot,
# then None once when the stage is over.
StageProgress = Callable[[str, Progress | None], None]
StageResult = TypeVar("StageResult", AffineResult, MetricResult)
# Reweighting of the affine stage (_affine_stage): at most this many searches, stopping
# when the plane moves by less than this (relative).  On the castle photos the second
# pass moves the plane by 0.015, the third by 8e-5, which moves K by less than 0.1 px.
REWEIGHT_PASSES = 4
REWEIGHT_TOLERANCE = 1e-4

@dataclass(frozen=True)
class UpgradeOptions:
    """Everything the user can choose about an upgrade; the paper's values by default.

    ``max_nodes`` and ``max_seconds`` are per stage.  ``chirality_points`` selects
    the points whose chiral inequalities bound the plane at infinity ("all", None for
    the camera centres only, an int k for the k best-tracked points; see
    :func:`colmap_autocal.projective.chirality.select_points`).  ``camera_model``:
    "auto" (square pixels and zero skew in the metric stage and the bundle adjustment,
    the aspect ratio freed in the latter when a likelihood-ratio test demands it,
    :mod:`colmap_autocal.stratified.camera_model`), "square" (never freed) or "free"
    (the paper's general K in the metric stage, fx and fy in the bundle adjustment).
    ``group_by`` says what the images of one physical camera share
    (:data:`colmap_autocal.stratified.groups.GROUP_BY`; ``single_camera`` makes them all
    one); ``image_path`` is where the images are, for "exif".  Tracks seen in fewer than
    ``min_track_length`` images are dropped before any stage
    (:mod:`colmap_autocal.projective.tracks`; 2 keeps every track).  ``modulus_pairs``
    "all" sums the affine stage's modulus constraints over every pair of views of one
    camera instead of the paper's pairs with the first view
    (:func:`colmap_autocal.stratified.groups.modulus_pairs`); the certificate is then for
    that objective.  ``jackknife`` widens the ranges of the intrinsics to the spread of the fit
    with groups of images left out (:mod:`colmap_autocal.stratified.jackknife`): "auto" on
    models of at most its MAX_AUTO_IMAGES images, "on" at any size, "off" never.
    """

    bounds: IntrinsicsBounds = field(default_factory=IntrinsicsBounds)
    affine_epsilon: float = 1e-7
    metric_epsilon: float = 1e-5
    affine_max_nodes: int = 20_000
    metric_max_nodes: int = 20_000
    affine_max_seconds: float = 120.0
    metric_max_seconds: float = 120.0
    affine_refine: bool = True
    bundle_adjust: bool = False
    refine_distortion: bool = False
    single_camera: bool = False
    group_by: str = "camera"
    image_path: Path | None = None
    chirality_points: None | str | int = "all"
    align_to_input: bool = True
    skew_warning_tol: float = 1e-3  # |K_12| / K_11 above which dropping the skew is warned about
    text: bool = False  # write the model as text instead of binary
    camera_model: str = "auto"
    affine_reweight: bool = False  # scale the views at the found plane and search again (_affine_stage)
    strict: bool = False  # tracks that barely fix K (stratified/ranges.py) are an error, not a warning
    min_track_length: int = MIN_VERIFIED_TRACK_LENGTH  # shorter tracks cannot be verified (projective/tracks.py)
    modulus_pairs: str = "first"  # the affine objective's view pairs: the paper's, or "all" (groups.modulus_pairs)
    jackknife: str = "auto"  # the ranges' jackknife over images: "auto", "on", "off" (stratified/jackknife.py)

    def __post_init__(self) -> None:
        if self.camera_model not in CAMERA_MODELS:
            raise AutocalError(f"camera_model must be one of {', '.join(CAMERA_MODELS)}, got {self.camera_model!r}")
        if self.refine_distortion and not self.bundle_adjust:
            raise AutocalError("refine_distortion needs bundle_adjust (CLI: --refine-distortion needs --bundle-adjust)")
        check_grouping(self.single_camera, self.group_by)
        for name in ("affine_epsilon", "metric_epsilon", "affine_max_seconds", "metric_max_seconds"):
            value = getattr(self, name)
            if not value > 0:
                raise AutocalError(f"{name} must be positive, got {value}")
        for name in ("affine_max_nodes", "metric_max_nodes"):
            if int(getattr(self, name)) < 1:
                raise AutocalError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.jackknife not in JACKKNIFE_MODES:
            raise AutocalError(f"jackknife must be one of {', '.join(JACKKNIFE_MODES)}, got {self.jackknife!r}")
        if self.modulus_pairs not in MODULUS_PAIRS:
            raise AutocalError(f"modulus_pairs must be one of {', '.join(MODULUS_PAIRS)}, got {self.modulus_pairs!r}")
        if int(self.min_track_length) < 2:
            raise AutocalError(f"min_track_length must be at least 2 (a point needs two views), got {self.min_track_length}")


@dataclass(frozen=True, eq=False)
class UpgradeResult:
    """The metric model, its intrinsics and the certificates of both stages.

    ``K`` is the calibration of the model written out (after bundle adjustment when it
    ran); ``K_certified`` the globally optimal one of the metric stage (pixels, skew
    included).  ``plane_at_infinity`` is in the input model's frame (unit norm,
    positive last coordinate).  RMS figures are reprojection errors in pixels (the
    project's convention: over image coordinates).
    """

    reconstruction: pycolmap.Reconstruction
    K: np.ndarray  # (3, 3) pixels, of the written model
    K_certified: np.ndarray  # (3, 3) pixels, the metric stage's optimum (with skew)
    skew: float  # K_certified[0, 1] in pixels (dropped in the PINHOLE model)
    plane_at_infinity: np.ndarray  # (4,) input frame
    plane_at_infinity_projective: np.ndarray  # (4,) (p, 1) in the projective frame
    projective: ProjectiveReconstruction
    affine: AffineResult
    metric: MetricResult
    rms_input: float
    rms_projective: float
    rms_metric: float  # of the metric model before bundle adjustment
    behind_cameras: int  # observations with a non-positive depth in the metric model
    num_observations: int
    bundle_adjustment: BundleAdjustment | None
    options: UpgradeOptions
    seconds: float
    stage_seconds: dict[str, float]
    image_size: tuple[int, int]
    num_images: int
    num_points: int
    warnings: tuple[str, ...] = ()
    input_path: Path | None = None
    output_path: Path | None = None
    outliers: OutlierRejection | None = None
    tracks: TrackSelection | None = None  # the unverifiable (short) tracks dropped before the projective stage
    linked: LinkedViews | None = None  # the images left out as too weakly tied to the rest (projective/linked_views.py)
    # One per physical camera (COLMAP camera id), the first view's first; ``K`` and
    # ``metric`` above are the first's.  K_written: the written model's K per camera.
    cameras: tuple[GroupCalibration, ...] = ()
    K_written: tuple[np.ndarray, ...] = ()
    # The metric least-squares fit of the tracks (the written model's bundle adjustment, or
    # a copy's when none ran) and the ranges of the intrinsics it allows (stratified/ranges.py).
    least_squares: BundleAdjustment | None = None
    ranges: IntrinsicsRanges | None = None
    # Without bundle adjustment: the RMS of the tracks fitted with the written K held (poses and
    # points; stratified/ranges.held_fit), the intrinsics check's smaller fit.  None with one.
    rms_held: float | None = None

    @property
    def certified(self) -> bool:
        """Both stages certified, for every camera (one that kept its input K is not)."""
        groups_certified = all(c.certified for c in self.cameras)
        return bool(self.affine.certified and self.metric.certified and groups_certified)


def _searched(stage: str, search: Callable[..., StageResult], progress: StageProgress | None, *args, **kwargs) -> StageResult:
    """``search(*args, **kwargs)``, one branch and bound, its snapshots sent to ``progress`` as ``stage``.

    The stage's last snapshot is sent once more at the end (the search reports only those
    before each branching), then None.
    """
    result = search(*args, progress=None if progress is None else lambda state: progress(stage, state), **kwargs)
    if progress is not None:
        if result.history:
            progress(stage, result.history[-1])
        progress(stage, None)
    return result


def _chirality_frames(reconstruction: ProjectiveReconstruction, options: UpgradeOptions):
    """Quasi-affine frames; delta from the input model's own (quasi-affine) frame when it is one."""
    if not reconstruction.has_input_frame:
        logger.info("no input model frame (database input): searching both signs of the camera centres")
        delta = None
    else:
        try:
            delta = input_frame_delta(reconstruction)
        except AutocalError as error:
            logger.warning("%s; searching both signs of the camera centres", error)
            delta = None
    return quasi_affine_frames(reconstruction, point_subset=options.chirality_points, delta=delta)


def _affine_stage(
    projective: ProjectiveReconstruction, frames, options: UpgradeOptions, pairs: np.ndarray | None,
    progress: StageProgress | None,
) -> AffineResult:
    """The affine stage, reweighted: each pass scales the views at the previous pass's plane.

    The determinant weighting (docs/design.md 5.3) is exact at the true plane and fixed
    before the search at a proxy, the chirality region's Chebyshev centre; with
    ``options.affine_reweight`` the search runs again with the weights at the plane it
    found, until the plane moves by less than REWEIGHT_TOLERANCE (a fixed point, where
    the weights are the returned plane's own) or after REWEIGHT_PASSES searches.  Each
    pass is certified for its own weights; the result is the last pass's, its seconds
    and nodes those of every pass, ``view_reference`` its weights' plane.
    """
    def search(reference):
        return _searched(
            "affine", affine_upgrade, progress, projective, frames, epsilon=options.affine_epsilon,
            refine=options.affine_refine, max_nodes=options.affine_max_nodes, max_seconds=options.affine_max_seconds,
            pairs=pairs, reference=reference,
        )

    affine = search(None)
    seconds, nodes, passes = affine.seconds, affine.nodes, 1
    while options.affine_reweight and affine.certified and passes < REWEIGHT_PASSES:
        p = affine.plane_at_infinity[:3] / affine.plane_at_infinity[3]
        if np.linalg.norm(p - affine.view_reference) <= REWEIGHT_TOLERANCE * max(1.0, np.linalg.norm(p)):
            break
        affine = search(p)
        seconds, nodes, passes = seconds + affine.seconds, nodes + affine.nodes, passes + 1
    return replace(affine, seconds=seconds, nodes=nodes, passes=passes)


def metric_camera_model(camera_model: str) -> str:
    """The metric stage's model for the option: the free K for "free", square pixels for "auto" and "square"."""
    return "free" if camera_model == "free" else "square"


def upgrade_observations(
    observations: Observations,
    options: UpgradeOptions = UpgradeOptions(),
    progress: StageProgress | None = None,
) -> UpgradeResult:
    """The whole stratified upgrade of one model's tracks; touches no file.

    Raises AutocalError for data that cannot be upgraded (degenerate motion, no
    quasi-affine frame, bounds excluding every DIAC, ...).  A stage stopped by a node or
    time limit does not raise: its result says ``certified=False`` with the gap reached
    and the upgrade continues from its best point.
    """
    start = time.perf_counter()
    warnings: list[str] = []
    stage_seconds: dict[str, float] = {}
    for group in camera_groups(observations, options.single_camera, options.group_by, options.image_path):
        options.bounds.resolved(group.image_size)  # impossible ranges for an image fail here, before any numerics

    num_input_observations = len(observations.obs_image)
    clock = time.perf_counter()
    observations, tracks = verified_tracks(observations, options.min_track_length)
    observations, linked = linked_views(observations, tracks.min_track_length if tracks.applied else 2)
    if linked.left_out:
        warnings.append(f"the model falls into {linked.num_parts} parts held together by few tracks: upgraded the "
                        f"largest, {observations.num_images} of {linked.num_images} images; left out "
                        f"{describe_left_out(linked)}")
        if not tracks.applied:  # the images the verified tracks alone would starve may be among those left out
            observations, tracks = verified_tracks(observations, options.min_track_length)
    elif not linked.applied:
        warnings.append(f"the model falls into {linked.num_parts} parts held together by few tracks, none large "
                        "enough to upgrade alone: every image is kept, and the plane at infinity may fit none")
    if not tracks.applied:  # verified_tracks has logged it already
        warnings.append(f"tracks seen in fewer than {tracks.min_track_length} images are kept (they cannot be "
                        "verified): without them an image would lose its pose")
    projective = projective_reconstruction(observations)
    stage_seconds["projective"] = time.perf_counter() - clock
    rejection = projective.outliers
    if rejection is not None and rejection.num_dropped_observations:
        warnings.append(
            f"{rejection.num_outliers} of {rejection.num_observations} observations are outliers (robust noise "
            f"{rejection.sigma_pixels:.3g} px); dropped {rejection.num_dropped_observations} observations, "
            f"{rejection.num_points_dropped} points and {rejection.num_images_dropped} images"
        )
    observations = restrict_observations(observations, rejection)  # the tracks every later stage uses
    groups = camera_groups(observations, options.single_camera, options.group_by, options.image_path)
    image_size = groups[0].image_size

    clock = time.perf_counter()
    frames = _chirality_frames(projective, options)
    stage_seconds["chirality"] = time.perf_counter() - clock

    affine = _affine_stage(projective, frames, options, modulus_pairs(groups, options.modulus_pairs), progress)
    stage_seconds["affine"] = affine.seconds
    if not affine.certified:  # affine_upgrade has logged it already
        warnings.append(f"affine stage not certified ({affine.stop_reason}): gap {affine.gap:.3g}")

    p = affine.plane_at_infinity[:3] / affine.plane_at_infinity[3]
    H_inf = infinite_homographies(projective.cameras, p)
    calibrations = calibrate_groups(H_inf, groups, observations.K, lambda H_group, size: _searched(
        "metric", metric_upgrade, progress, H_group, size, options.bounds, epsilon=options.metric_epsilon,
        max_nodes=options.metric_max_nodes, max_seconds=options.metric_max_seconds,
        camera_model=metric_camera_model(options.camera_model),
    ))
    metric = next(c.metric for c in calibrations if c.metric is not None)
    stage_seconds["metric"] = sum(c.metric.seconds for c in calibrations if c.metric is not None)
    warnings.extend(group_warnings(calibrations))  # metric_upgrade has logged its messages already
    stage_warnings = len(warnings)

    clock = time.perf_counter()
    reconstruction, behind, rms_metric = metric_model(observations, projective, p, H_inf, groups, calibrations)
    if behind:
        warnings.append(
            f"{behind} of {len(observations.obs_image)} observations lie behind their camera in the metric model "
            "(wrong plane at infinity or intrinsics, or outlier tracks)"
        )
    if not observations.model_frame:
        logger.info(
            "database input: the metric model keeps eq. (4)'s gauge (first camera at the origin, arbitrary scale) and "
            "plane_at_infinity is given in the projective frame (there is no input model frame)"
        )

    K_certified = calibrations[0].K
    skew = float(K_certified[0, 1])
    for c in calibrations:
        if abs(c.K[0, 1]) > options.skew_warning_tol * abs(c.K[0, 0]):
            warnings.append(
                f"{camera_label(c, calibrations)}skew {c.K[0, 1]:.3g} px ({c.K[0, 1] / c.K[0, 0]:.2g} of fx) is "
                "dropped: a COLMAP PINHOLE camera has none"
            )
    stage_seconds["metric_model"] = time.perf_counter() - clock

    def restart_models() -> list[tuple[str, pycolmap.Reconstruction]]:
        if not start_on_edge(calibrations, options.bounds):  # a start the data chose: no restart
            return []
        # Every ladder start shares the plane at infinity; the input model's poses do not (its K is the one
        # the user distrusts, but a fit from it frees every intrinsic).
        starts = [(ladder_start(ladder), metric_model(observations, projective, p, H_inf, groups, ladder)[0])
                  for ladder in ladder_calibrations(calibrations, options.bounds)]
        given = input_model(observations, groups)
        return starts + ([] if given is None else [(INPUT_START, given)])

    sizes = {g.camera_id: g.image_size for g in groups}
    bundle, restart = None, None
    if options.bundle_adjust:
        clock = time.perf_counter()

        def adjusted(model: pycolmap.Reconstruction) -> tuple[pycolmap.Reconstruction, BundleAdjustment]:
            return final_bundle_adjustment(model, options.refine_distortion, options.camera_model, groups[0].camera_id)

        (reconstruction, bundle), restart = best_fit(
            adjusted(reconstruction), lambda: [(f, adjusted(model)) for f, model in restart_models()],
            lambda fit: fit_rms(*fit), lambda fit: inside_bounds(fit[1], options.bounds, sizes),
            lambda fit: fit[1].K_after)
        stage_seconds["bundle_adjustment"] = time.perf_counter() - clock
    K_final = reconstruction.camera(groups[0].camera_id).calibration_matrix()
    clock = time.perf_counter()
    least_squares, ranges, copy_restart, rms_held = least_squares_ranges(
        reconstruction, bundle, metric_camera_model(options.camera_model), options.bounds, groups[0].camera_id,
        restart_models, sizes, observations, options.jackknife)
    restart = copy_restart or restart  # one of them is None: the copy's fit runs without bundle adjustment only
    if restart is not None and not np.all(ranges.cameras[0].contains(restart.K_certified_start)):  # the start mattered
        warnings.append(restart.message(written=bundle is not None))
    if options.align_to_input and observations.model_frame:  # after the adjustments, which converge in eq. (4)'s gauge
        warnings.extend(filter(None, [align_to_input(reconstruction, observations)]))
    stage_seconds["ranges"] = time.perf_counter() - clock
    warnings.extend(ranges_warnings(ranges, reconstruction, bundle is not None, options.strict, observations.source))

    for message in warnings[stage_warnings:]:
        logger.warning("upgrade: %s", message)
    result = UpgradeResult(
        reconstruction=reconstruction,
        K=K_final,
        K_certified=K_certified,
        skew=skew,
        plane_at_infinity=affine.plane_at_infinity_input,
        plane_at_infinity_projective=affine.plane_at_infinity,
        projective=projective,
        affine=affine,
        metric=metric,
        rms_input=projective.input_rms_pixels,
        rms_projective=projective.rms_pixels,
        rms_metric=rms_metric,
        behind_cameras=behind,
        num_observations=num_input_observations,
        bundle_adjustment=bundle,
        options=options,
        seconds=time.perf_counter() - start,
        stage_seconds=stage_seconds,
        image_size=image_size,
        num_images=observations.num_images,
        num_points=observations.num_points,
        warnings=tuple(warnings),
        input_path=observations.source,
        outliers=rejection,
        tracks=tracks,
        linked=linked,
        cameras=calibrations,
        K_written=tuple(reconstruction.camera(g.camera_id).calibration_matrix() for g in groups),
        least_squares=least_squares,
        ranges=ranges,
        rms_held=rms_held,
    )
    logger.info(
        "upgrade: fx %.2f fy %.2f cx %.2f cy %.2f; affine %s, metric %s; %.2f s",
        K_final[0, 0], K_final[1, 1], K_final[0, 2], K_final[1, 2],
        "certified" if affine.certified else "NOT certified",
        "certified" if metric.certified else "NOT certified",
        result.seconds,
    )
    return result


def check_output_path(input_path: str | Path, output_path: str | Path) -> None:
    """AutocalError when ``output_path`` is the input, inside it, or contains it (through symlinks)."""
    check_outputs_apart({"output model": output_path}, {"input": input_path}, folders=frozenset({"output model"}))
    check_writable(output_path, "output model folder", folder=True)


def upgrade_model(
    input_path: str | Path,
    output_dir: str | Path,
    options: UpgradeOptions = UpgradeOptions(),
    progress: StageProgress | None = None,
) -> UpgradeResult:
    """Read a COLMAP model, upgrade it (:func:`upgrade_observations`), write the metric model.

    The input is only read; the output folder is written atomically (never over the
    input).  The returned result's ``total seconds`` include reading and writing.
    """
    start = time.perf_counter()
    check_output_path(input_path, output_dir)
    observations = read_input(input_path, single_camera=options.single_camera)
    result = upgrade_observations(observations, options, progress)
    write_reconstruction(
        result.reconstruction, output_dir, source=observations.source, text=options.text, extra_files=model_files(result)
    )
    return replace(result, seconds=time.perf_counter() - start, output_path=Path(output_dir))

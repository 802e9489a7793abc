"""Seeded scenes of the paper's experiments (Sect. 8), with their ground truth.

Conventions (shared by every generator):

* World frame = the first camera's frame, so ``cam_from_world[0] == [I|0]``.
* Normalized image coordinates are x_norm = T x_pix with T from
  :func:`image_normalization`; noise is Gaussian with std ``noise_percent / 100`` in
  those units (the paper's "percentage of image coordinates"), i.e.
  ``noise_percent / 100 * max(w, h) / 2`` pixels.  The Table 1 and Table 2 generators
  also take ``noise_reference`` (:func:`noise_scale`), what the percentage is of:
  "image" (the default above), "projections" (the projections' own half extent, max
  |x_norm| over every exact projection, i.e. the smallest centred image that holds
  the scene: about 0.44 of the half image for Table 1's scene, 0.57 for Table 2's)
  or "rms" (the RMS of the exact image coordinates about the centre, about 0.15 for
  Table 1's scene).  The paper says only "percentage noise in image coordinates" with
  a true K = I, so each reading is plausible; bench/bench_tables.py prints the
  maximum-likelihood floor and ours under each (``--noise-reference``).
* The projective scene of Table 1 is the metric one moved by H of eq. (4),
  H = [[K_n, 0], [-p^T K_n, 1]] with K_n = T K: cameras P_i = T K [R_i|t_i] H^-1
  (so P_0 = [I|0]), points X_j = H (x_j, 1), plane at infinity (p, 1).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from colmap_autocal.io.model import Observations, build_reconstruction
from colmap_autocal.projective.normalization import image_normalization
from colmap_autocal.reprojection import model_reprojection_rms
from colmap_autocal.stratified.camera_model import bundle_adjustment_options, pycolmap_model, set_camera_model
from colmap_autocal.testing.render import look_at

logger = logging.getLogger(__name__)

NOMINAL_DISTANCE = 40.0  # Table 1: cameras at a nominal distance of 40 units
CUBE_SIDE = 20.0  # Table 1: points uniform in a cube of side 20 centred at the origin
DISTANCE_JITTER = 0.05  # relative jitter of each camera's distance
LOOK_AT_JITTER = 1.0  # std (scene units) of the point each camera looks at
NOISE_REFERENCES = ("image", "projections", "rms")
IMAGE_MARGIN = 0.02  # fraction of the image size kept free at the borders (room for noise)
MIN_DEPTH = 1.0  # scene units
PLANE_CLEARANCE = 0.5  # |p^T K_n X| <= 1 - PLANE_CLEARANCE for every point and camera centre
GRID_SIZE = 5
GRID_SPACING = 4.0  # grid points at 4, 8, ..., 20: the structure spans 20 units like the cube
MIN_FACE_COSINE = 0.35  # grid cameras see every face at least ~20 degrees from grazing
MAX_CAMERA_TRIES = 1000


@dataclass(frozen=True, eq=False)
class GridLines:
    """Ground truth of the grid scene (Table 2): which points lie on which grid line.

    Line l passes through points ``point_indices[l]`` (in order along the line); it
    is parallel to axis ``direction_axis[l]`` of the grids' own frame and lies in the
    grid whose normal is axis ``plane_axis[l]``. Lines with equal direction axes are
    parallel, lines with different ones perpendicular. ``plane_point_indices[a]`` are
    the 25 points of the grid with normal axis a.
    """

    point_indices: np.ndarray  # (30, 5) int
    direction_axis: np.ndarray  # (30,) int in {0, 1, 2}
    plane_axis: np.ndarray  # (30,) int in {0, 1, 2}
    plane_point_indices: np.ndarray  # (3, 25) int


@dataclass(frozen=True, eq=False)
class SyntheticScene:
    """A true metric scene, its noisy COLMAP model and its projective version.

    ``observations`` holds the noisy pixels in the same layout as
    :func:`colmap_autocal.io.model.read_model` gives for ``reconstruction``
    (image ids 1..m, point ids 1..n, point j of the arrays = point id j+1), and
    ``observations_normalized[k] = T obs_xy[k]``.
    """

    reconstruction: pycolmap.Reconstruction  # true poses, points and K; noisy 2D points
    observations: Observations
    observations_normalized: np.ndarray  # (k, 2) noisy, normalized coordinates
    K: np.ndarray  # (3, 3) true intrinsics, pixels
    K_normalized: np.ndarray  # (3, 3) T K, normalized (K[2, 2] = 1)
    normalization: np.ndarray  # (3, 3) T, pixels -> normalized
    image_size: tuple[int, int]  # width, height
    cam_from_world: np.ndarray  # (m, 3, 4) true poses, cam_from_world[0] = [I|0]
    points: np.ndarray  # (n, 3) true points
    noise_pixels: float  # std of the injected noise, pixels
    noise_normalized: float  # the same in normalized units (noise_percent / 100 * noise_scale)
    projective_transform: np.ndarray  # (4, 4) H of eq. (4)
    projective_cameras: np.ndarray  # (m, 3, 4) T K [R|t] H^-1, [I|0] first
    projective_points: np.ndarray  # (n, 4) H (x, 1)
    plane_at_infinity: np.ndarray  # (4,) (p, 1) = H^-T (0, 0, 0, 1)
    grid: GridLines | None = None  # grid scene only

    @property
    def num_views(self) -> int:
        return len(self.cam_from_world)

    @property
    def num_points(self) -> int:
        return len(self.points)


def pixel_intrinsics_of_normalized_identity(image_size: tuple[int, int]) -> np.ndarray:
    """The pixel K whose normalized form T K is the identity (the paper's true K)."""
    width, height = image_size
    return np.linalg.inv(image_normalization(width, height))


def _up_least_aligned(z: np.ndarray) -> np.ndarray:
    """The up rule of these scenes for :func:`render.look_at`: minus the world axis least aligned with z."""
    return -np.eye(3)[np.argmin(np.abs(z))]


def project(K: np.ndarray, cam_from_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) and depths (n,) of ``points`` (n, 3) in one camera."""
    cam = points @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def _sees_all(K: np.ndarray, image_size: tuple[int, int], pose: np.ndarray, points: np.ndarray) -> bool:
    xy, depth = project(K, pose, points)
    margin = IMAGE_MARGIN * np.asarray(image_size, float)
    inside = np.all(xy >= margin) and np.all(xy <= np.asarray(image_size, float) - margin)
    return bool(np.all(depth > MIN_DEPTH) and inside)


def nominal_distance(K: np.ndarray, image_size: tuple[int, int], radius: float) -> float:
    """The paper's distance 40, or farther when a narrow field of view needs it.

    A sphere of ``radius`` around the look-at point must fit in the image with room
    for the jitter; with the paper's K (normalized identity) 40 is always enough.
    """
    width, height = image_size
    half = min(K[0, 2], width - K[0, 2]) / K[0, 0], min(K[1, 2], height - K[1, 2]) / K[1, 1]
    half_angle = np.arctan(min(half) * (1.0 - 2.0 * IMAGE_MARGIN))
    needed = (radius + 3.0 * LOOK_AT_JITTER) / np.sin(half_angle) / (1.0 - DISTANCE_JITTER)
    return max(NOMINAL_DISTANCE, float(needed))


def _random_cameras(
    rng: np.random.Generator,
    num_views: int,
    points: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    sample_direction,
) -> np.ndarray:
    """Poses looking at the points' centroid from ``sample_direction(rng)``, all points visible."""
    target = points.mean(axis=0)
    radius = float(np.max(np.linalg.norm(points - target, axis=1)))
    distance = nominal_distance(K, image_size, radius)
    poses = []
    for _ in range(num_views):
        for _ in range(MAX_CAMERA_TRIES):
            direction = sample_direction(rng)
            centre = target + distance * (1.0 + rng.uniform(-DISTANCE_JITTER, DISTANCE_JITTER)) * direction
            aim = target + rng.normal(0.0, LOOK_AT_JITTER, 3)
            # render.look_at's roll turns the other way: the minus keeps the seeded poses.
            pose = look_at(centre, aim, _up_least_aligned, -rng.uniform(0.0, 2.0 * np.pi))
            if _sees_all(K, image_size, pose, points):
                poses.append(pose)
                break
        else:
            raise ValueError(f"no camera at distance {distance:.1f} sees every point inside the image {image_size}")
    return np.array(poses)


def _sphere_direction(rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


def _octant_direction(rng: np.random.Generator) -> np.ndarray:
    """A direction of the positive octant that sees all three grid faces well."""
    while True:
        d = np.abs(rng.normal(size=3))
        d /= np.linalg.norm(d)
        if d.min() >= MIN_FACE_COSINE:
            return d


def to_first_camera(cam_from_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move the world frame to the first camera: cam_from_world[0] becomes [I|0]."""
    R0, t0 = cam_from_world[0, :, :3], cam_from_world[0, :, 3]
    new_points = points @ R0.T + t0
    R = cam_from_world[:, :, :3] @ R0.T
    t = cam_from_world[:, :, 3] - np.einsum("mij,j->mi", R, t0)
    new_poses = np.concatenate([R, t[:, :, None]], axis=2)
    new_poses[0] = np.hstack([np.eye(3), np.zeros((3, 1))])
    return new_poses, new_points


def projective_transform(K_normalized: np.ndarray, p: np.ndarray) -> np.ndarray:
    """H of eq. (4): [[K, 0], [-p^T K, 1]]; it moves the plane at infinity to (p, 1)."""
    H = np.zeros((4, 4))
    H[:3, :3] = K_normalized
    H[3, :3] = -p @ K_normalized
    H[3, 3] = 1.0
    return H


def _random_plane(rng: np.random.Generator, K_normalized: np.ndarray, scene: np.ndarray) -> np.ndarray:
    """p with every entry of size in [0.25, 1] a, random sign, and the scene kept on one side.

    a is chosen so |p^T K_n X| <= 1 - PLANE_CLEARANCE for the points and camera
    centres (rows of ``scene``): the plane p^T K_n X = 1 that H sends to infinity
    stays well clear of the scene, so H is quasi-affine and the projective points'
    last coordinates lie in [PLANE_CLEARANCE, 2 - PLANE_CLEARANCE]. Entries are kept
    away from zero because Delta p (eq. 29) divides by them.
    """
    extent = float(np.max(np.linalg.norm(scene @ K_normalized.T, axis=1)))
    scale = (1.0 - PLANE_CLEARANCE) / (np.sqrt(3.0) * extent)
    return rng.choice([-1.0, 1.0], size=3) * rng.uniform(0.25, 1.0, size=3) * scale


def noise_scale(exact_normalized: np.ndarray, noise_reference: str) -> float:
    """The length (normalized units) that ``noise_percent`` is a percentage of.

    "image": half the larger image side (1 in normalized units); "projections": the
    half side of the smallest image centred like the real one that holds every exact
    projection, max |x_norm|; "rms": the root mean square of the exact coordinates
    x_norm, y_norm (about the image centre, the principal point of the true K).
    """
    if noise_reference == "image":
        return 1.0
    if noise_reference == "projections":
        return float(np.max(np.abs(exact_normalized)))
    if noise_reference == "rms":
        return float(np.sqrt(np.mean(np.square(exact_normalized))))
    raise ValueError(f"noise_reference must be one of {NOISE_REFERENCES}, got {noise_reference!r}")


def _build_scene(
    rng: np.random.Generator,
    K: np.ndarray,
    image_size: tuple[int, int],
    cam_from_world: np.ndarray,
    points: np.ndarray,
    noise_percent: float,
    grid: GridLines | None = None,
    noise_reference: str = "image",
) -> SyntheticScene:
    cam_from_world, points = to_first_camera(cam_from_world, points)
    m, n = len(cam_from_world), len(points)
    width, height = image_size
    T = image_normalization(width, height)
    K_normalized = T @ K
    K_normalized = K_normalized / K_normalized[2, 2]

    obs_image = np.repeat(np.arange(m), n)
    obs_point = np.tile(np.arange(n), m)
    exact = np.concatenate([project(K_normalized, pose, points)[0] for pose in cam_from_world])
    noise_normalized = noise_percent / 100.0 * noise_scale(exact, noise_reference)
    observations_normalized = exact + rng.normal(0.0, noise_normalized, exact.shape) if noise_normalized > 0 else exact
    T_inv = np.linalg.inv(T)
    obs_xy = observations_normalized @ T_inv[:2, :2].T + T_inv[:2, 2]

    observations = Observations(
        image_ids=np.arange(1, m + 1, dtype=np.int64),
        image_names=tuple(f"image{i:03d}.png" for i in range(m)),
        camera_ids=np.ones(m, dtype=np.int64),
        image_sizes=np.tile(np.array([width, height], dtype=np.int64), (m, 1)),
        point_ids=np.arange(1, n + 1, dtype=np.int64),
        obs_image=obs_image,
        obs_point=obs_point,
        obs_xy=obs_xy,
        cam_from_world=cam_from_world,
        K=np.tile(K, (m, 1, 1)),
        points_xyz=points,
    )
    reconstruction = build_reconstruction(observations, K, cam_from_world, points)

    centres = -np.einsum("mji,mj->mi", cam_from_world[:, :, :3], cam_from_world[:, :, 3])
    p = _random_plane(rng, K_normalized, np.vstack([points, centres]))
    H = projective_transform(K_normalized, p)
    H_inv = np.linalg.inv(H)
    projective_cameras = np.einsum("ij,mjk,kl->mil", K_normalized, cam_from_world, H_inv)
    projective_cameras[0] = np.hstack([np.eye(3), np.zeros((3, 1))])  # exact, not up to rounding
    projective_points = np.hstack([points, np.ones((n, 1))]) @ H.T

    return SyntheticScene(
        reconstruction=reconstruction,
        observations=observations,
        observations_normalized=observations_normalized,
        K=K,
        K_normalized=K_normalized,
        normalization=T,
        image_size=(int(width), int(height)),
        cam_from_world=cam_from_world,
        points=points,
        noise_pixels=noise_normalized * 0.5 * max(width, height),
        noise_normalized=noise_normalized,
        projective_transform=H,
        projective_cameras=projective_cameras,
        projective_points=projective_points,
        plane_at_infinity=np.append(p, 1.0),
        grid=grid,
    )


def random_scene(
    num_views: int,
    noise_percent: float,
    seed: int,
    num_points: int = 100,
    image_size: tuple[int, int] = (1000, 1000),
    K: np.ndarray | None = None,
    noise_reference: str = "image",
) -> SyntheticScene:
    """Table 1 protocol: points uniform in a cube of side 20, cameras at distance ~40.

    Cameras sit in random directions around the cube at 40 units (+-5%), look at
    its centre (jittered by ~1 unit) with a random roll, and see every point inside
    the image. The true K is the identity in normalized coordinates (pixel f =
    max(w, h) / 2, principal point at the centre) unless ``K`` (pixels) is given;
    a narrow field of view moves the cameras farther out (:func:`nominal_distance`).
    ``noise_reference`` says what the noise is a percentage of (:func:`noise_scale`).
    """
    rng = np.random.default_rng(seed)
    K = pixel_intrinsics_of_normalized_identity(image_size) if K is None else np.asarray(K, float)
    points = rng.uniform(-0.5 * CUBE_SIDE, 0.5 * CUBE_SIDE, size=(num_points, 3))
    poses = _random_cameras(rng, num_views, points, K, image_size, _sphere_direction)
    return _build_scene(rng, K, image_size, poses, points, noise_percent, noise_reference=noise_reference)


def grid_points() -> tuple[np.ndarray, GridLines]:
    """Three mutually orthogonal 5x5 grids on the planes x=0, y=0, z=0 (a cube corner).

    Grid a (normal axis a) holds the points with coordinate 0 on axis a and
    4, 8, ..., 20 on the two other axes, so no point is shared between grids.
    """
    ticks = GRID_SPACING * np.arange(1, GRID_SIZE + 1)
    points, lines, directions, planes, plane_points = [], [], [], [], []
    for a in range(3):
        b, c = [axis for axis in range(3) if axis != a]
        base = len(points)
        for u in ticks:
            for v in ticks:
                x = np.zeros(3)
                x[b], x[c] = u, v
                points.append(x)
        index = base + np.arange(GRID_SIZE * GRID_SIZE).reshape(GRID_SIZE, GRID_SIZE)
        plane_points.append(index.ravel())
        for r in range(GRID_SIZE):
            lines += [index[r, :], index[:, r]]
            directions += [c, b]
            planes += [a, a]
    grid = GridLines(
        point_indices=np.array(lines),
        direction_axis=np.array(directions),
        plane_axis=np.array(planes),
        plane_point_indices=np.array(plane_points),
    )
    return np.array(points), grid


def grid_scene(
    num_views: int,
    noise_percent: float,
    seed: int,
    image_size: tuple[int, int] = (1000, 1000),
    noise_reference: str = "image",
) -> SyntheticScene:
    """Table 2 protocol: three orthogonal 5x5 grids seen by random cameras.

    The cameras look at the grids' centroid from the octant that faces all three
    grids (every face seen at least ~20 degrees from grazing), at distance ~40,
    with the true K of :func:`random_scene`. ``scene.grid`` gives the lines.
    ``noise_reference`` as in :func:`random_scene`.
    """
    rng = np.random.default_rng(seed)
    K = pixel_intrinsics_of_normalized_identity(image_size)
    points, grid = grid_points()
    poses = _random_cameras(rng, num_views, points, K, image_size, _octant_direction)
    return _build_scene(rng, K, image_size, poses, points, noise_percent, grid, noise_reference=noise_reference)


def wrong_intrinsics_model(
    num_views: int,
    noise_percent: float,
    seed: int,
    f_true: float = 1000.0,
    f_wrong: float = 600.0,
    principal_point_offset: float = 80.0,
    image_size: tuple[int, int] = (1024, 768),
    principal_point_true: tuple[float, float] | None = None,
    num_points: int = 100,
    fy_true: float | None = None,
) -> tuple[pycolmap.Reconstruction, SyntheticScene]:
    """A user's uncalibrated COLMAP model: true geometry, wrong fixed intrinsics, then BA.

    The true scene (:func:`random_scene` geometry, true K with ``f_true`` and
    ``principal_point_true``, default the image centre) is written with one wrong
    PINHOLE camera (focal ``f_wrong``, principal point moved by
    ``principal_point_offset`` px along both axes) and bundle-adjusted by pycolmap
    with all intrinsics held fixed. ``fy_true`` (default ``f_true``) makes the true
    pixels non-square. Returns (wrong model, true scene).
    """
    width, height = image_size
    cx, cy = (0.5 * width, 0.5 * height) if principal_point_true is None else principal_point_true
    fy = f_true if fy_true is None else fy_true
    K_true = np.array([[f_true, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    scene = random_scene(num_views, noise_percent, seed, num_points=num_points, image_size=image_size, K=K_true)

    model = pycolmap.Reconstruction(scene.reconstruction)
    for camera in model.cameras.values():
        camera.params = [f_wrong, f_wrong, cx + principal_point_offset, cy + principal_point_offset]
    pycolmap.bundle_adjustment(model, bundle_adjustment_options(refine_intrinsics=False))
    logger.info(
        "wrong-intrinsics model: reprojection RMS %.3f px (noise %.3f px)",
        model_reprojection_rms(model),
        scene.noise_pixels,
    )
    return model, scene


def maximum_likelihood_intrinsics(
    reconstruction: pycolmap.Reconstruction, camera_model: str = "free"
) -> tuple[np.ndarray, float]:
    """(K, reprojection RMS px) of the maximum-likelihood model: BA of a copy, f and principal point free.

    ``camera_model`` "free": fx and fy (PINHOLE); "square": one focal (SIMPLE_PINHOLE).

    Started from a scene's TRUE reconstruction this is the floor the data allow.  Solver
    tolerances far below pycolmap's defaults, so this is the minimum itself, not where
    a default stopping rule happens to stop.
    """
    reconstruction = pycolmap.Reconstruction(reconstruction)
    set_camera_model(reconstruction, pycolmap_model(camera_model, refine_distortion=False))
    options = bundle_adjustment_options(refine_intrinsics=True)
    solver = options.ceres.solver_options
    solver.gradient_tolerance = solver.function_tolerance = solver.parameter_tolerance = 1e-14
    solver.max_num_iterations = 1000
    pycolmap.bundle_adjustment(reconstruction, options)
    (camera,) = reconstruction.cameras.values()
    return camera.calibration_matrix(), model_reprojection_rms(reconstruction)

def write_database(
    scene: SyntheticScene,
    path: str | Path,
    *,
    seed: int = 0,
    wrong_matches: int = 0,
    spurious_tracks: int = 0,
    garbage_images: tuple[int, ...] = (),
    cameras: list[pycolmap.Camera] | None = None,
) -> Path:
    """The scene's noisy 2D points as a COLMAP database whose inlier matches count as verified.

    What COLMAP's mapper gets after matching, with no model: keypoints (shuffled per
    image, float32 as COLMAP stores them), matches and UNCALIBRATED two-view geometries
    of every pair sharing points, each pair written in a random orientation.
    Outliers: ``spurious_tracks`` random keypoints per image matched consistently
    across all images (outlier tracks through every view); ``wrong_matches`` pairs get
    one match between two different true points; the true keypoints of the images in
    ``garbage_images`` (indices) are replaced by random pixels.  One camera (COLMAP's
    default prior, SIMPLE_RADIAL with f = 1.2 x the larger side) unless ``cameras``
    (image i gets camera min(i, len - 1)).  Image ids are 1..m, names ``img000.jpg``...
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    obs = scene.observations
    m = scene.num_views
    width, height = scene.image_size
    cameras = cameras or [
        pycolmap.Camera(model="SIMPLE_RADIAL", width=width, height=height,
                        params=[1.2 * max(width, height), width / 2, height / 2, 0.0])
    ]
    database = pycolmap.Database.open(str(path))
    try:
        for camera_id, camera in enumerate(cameras, start=1):
            camera.camera_id = camera_id
            database.write_camera(camera, use_camera_id=True)
        keypoint_of, spurious = [], []
        for i in range(m):
            rows = np.flatnonzero(obs.obs_image == i)
            xy = obs.obs_xy[rows]
            if i in garbage_images:
                xy = rng.uniform([0, 0], [width, height], size=xy.shape)
            xy = np.vstack([xy, rng.uniform([0, 0], [width, height], size=(spurious_tracks, 2))])
            order = rng.permutation(len(xy))
            position = np.empty_like(order)
            position[order] = np.arange(len(order))
            keypoints = np.full(scene.num_points, -1)
            keypoints[obs.obs_point[rows]] = position[: len(rows)]
            keypoint_of.append(keypoints)
            spurious.append(position[len(rows):])
            image = pycolmap.Image(name=f"img{i:03d}.jpg", camera_id=min(i + 1, len(cameras)), image_id=i + 1)
            database.write_image(image, use_image_id=True)
            database.write_keypoints(i + 1, xy[order].astype(np.float32))
        pairs = [(i, j) for i in range(m) for j in range(i + 1, m)]
        wrong = {pairs[k] for k in rng.choice(len(pairs), wrong_matches, replace=False)}
        for i, j in pairs:
            both = np.flatnonzero((keypoint_of[i] >= 0) & (keypoint_of[j] >= 0))
            matches = np.stack([keypoint_of[i][both], keypoint_of[j][both]], axis=1)
            matches = np.vstack([matches, np.stack([spurious[i], spurious[j]], axis=1)])
            if (i, j) in wrong:
                a, b = rng.choice(both, 2, replace=False)
                matches = np.vstack([matches, [[keypoint_of[i][a], keypoint_of[j][b]]]])
            if len(matches) == 0:
                continue
            if rng.random() < 0.5:
                i, j, matches = j, i, matches[:, ::-1]
            matches = np.ascontiguousarray(matches, dtype=np.uint32)
            database.write_matches(i + 1, j + 1, matches)
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            geometry.inlier_matches = matches
            database.write_two_view_geometry(i + 1, j + 1, geometry)
    finally:
        database.close()
    return path

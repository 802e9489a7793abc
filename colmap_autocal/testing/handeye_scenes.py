"""Seeded synthetic hand-eye scenes of Heller, Havlena, Pajdla (PAMI 2016), Sect. 7.1 (ball and planar experiments), with ground truth.

World frame = robot base frame.  The true X = cam_from_gripper is random; gripper
poses are base_from_gripper_k = world_from_cam_k X.  The "model" handed to the
calibration is the world moved by a random similarity (scale ``model_scale``), as
an SfM model would be.  Noise is Gaussian in the angular domain: each bearing gets
a tangent perturbation of std ``noise_rad`` per axis, then pixels are its pinhole
projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

from colmap_autocal.handeye.geometry import transform_from
from colmap_autocal.io.model import Observations, build_reconstruction
from colmap_autocal.testing.render import look_at

BALL_RADIUS = 1000.0  # mm, Sect. 7.1
FOV_LEVELS = 8  # each ball has half the volume of the previous one
CAMERA_DISTANCE = BALL_RADIUS / np.sin(np.radians(119.0) / 2)  # the widest FOV is 119 degrees
MOTION_OFFSET = 500.0  # mm between consecutive camera centres
FOCAL = 500.0  # pixels
DISTANCE_JITTER = 0.05  # relative, of the camera distances in the ball experiment
LOOK_AT_JITTER = 0.1  # std of the fixation point, relative to the ball radius
ROLL_JITTER = 0.3  # rad, about the optical axis (the paper's cameras face the centre, roll unstated)
GRID_SIDE = 11
PLANAR_DISTANCE = 1000.0
PLANAR_FOVS_DEG = (64.0, 47.0, 35.0)
GRID_DEFORMATION = 0.05  # largest z bend of the believed grid, relative to its side (Sect. 7.1)


@dataclass(frozen=True)
class SyntheticHandEye:
    base_from_gripper: np.ndarray  # (N, 4, 4)
    cam_from_world: np.ndarray  # (N, 3, 4) the model's poses (similarity-moved world, unknown scale)
    K: np.ndarray  # (N, 3, 3)
    image_size: tuple[int, int]
    obs_pose: np.ndarray
    obs_point: np.ndarray
    obs_xy: np.ndarray
    points_model: np.ndarray  # (n, 3) points in the model frame
    cam_from_gripper: np.ndarray  # (4, 4) ground truth X
    true_cam_from_world: np.ndarray  # (N, 3, 4) metric poses in the base frame
    names: tuple[str, ...]

    def observations(self) -> Observations:
        """The scene as the tracks of a COLMAP model: its poses, points and observations, one camera."""
        m = len(self.names)
        return Observations(
            image_ids=np.arange(1, m + 1), image_names=self.names, camera_ids=np.ones(m, dtype=np.int64),
            image_sizes=np.tile(self.image_size, (m, 1)), point_ids=np.arange(1, len(self.points_model) + 1),
            obs_image=self.obs_pose, obs_point=self.obs_point, obs_xy=self.obs_xy,
            cam_from_world=self.cam_from_world, K=self.K, points_xyz=self.points_model,
        )


def random_transform(rng: np.random.Generator, translation_norm: float) -> np.ndarray:
    """A random rotation with a translation of the given norm in a random direction."""
    direction = rng.normal(size=3)
    return transform_from(Rotation.random(random_state=rng).as_matrix(), translation_norm * direction / np.linalg.norm(direction))


def _up_unless_vertical(z: np.ndarray) -> np.ndarray:
    """The up rule of these scenes for :func:`render.look_at`: -e_3 unless the viewing direction z is near vertical, then -e_1."""
    return -np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else -np.array([1.0, 0.0, 0.0])


def _noisy_bearings(bearing: np.ndarray, noise_rad: float, rng: np.random.Generator) -> np.ndarray:
    if noise_rad == 0:
        return bearing
    step = rng.normal(scale=noise_rad, size=bearing.shape)
    step -= np.sum(step * bearing, axis=1, keepdims=True) * bearing
    out = bearing + step
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _assemble(
    cam_from_world: np.ndarray,
    points: np.ndarray,
    noise_rad: float,
    rng: np.random.Generator,
    x_true: np.ndarray,
    model_scale: float,
) -> SyntheticHandEye:
    n_poses = len(cam_from_world)
    obs_pose, obs_point, obs_xy = [], [], []
    for k in range(n_poses):
        cam = points @ cam_from_world[k, :, :3].T + cam_from_world[k, :, 3]
        bearing = _noisy_bearings(cam / np.linalg.norm(cam, axis=1, keepdims=True), noise_rad, rng)
        if np.any(bearing[:, 2] <= np.cos(np.radians(80))):
            raise ValueError("a point is behind a camera or more than 80 degrees off its axis")
        obs_pose.append(np.full(len(points), k))
        obs_point.append(np.arange(len(points)))
        obs_xy.append(FOCAL * bearing[:, :2] / bearing[:, 2:])
    # The image is just large enough for every projection; the principal point at its centre.
    size = int(np.ceil(2 * np.max(np.abs(np.concatenate(obs_xy))))) + 4
    K = np.array([[FOCAL, 0, size / 2], [0, FOCAL, size / 2], [0, 0, 1.0]])
    obs_xy = [xy + K[:2, 2] for xy in obs_xy]
    base_from_gripper = np.array([np.linalg.inv(np.vstack([c, [0, 0, 0, 1]])) @ x_true for c in cam_from_world])
    similarity = random_transform(rng, 1.0)  # model_from_world = model_scale * Q p + q
    q_rot, q_t = similarity[:3, :3], similarity[:3, 3]
    model_poses = np.array(
        [np.column_stack([c[:, :3] @ q_rot.T, model_scale * c[:, 3] - c[:, :3] @ q_rot.T @ q_t]) for c in cam_from_world]
    )
    return SyntheticHandEye(
        base_from_gripper=base_from_gripper,
        cam_from_world=model_poses,
        K=np.repeat(K[None], n_poses, axis=0),
        image_size=(size, size),
        obs_pose=np.concatenate(obs_pose),
        obs_point=np.concatenate(obs_point),
        obs_xy=np.concatenate(obs_xy),
        points_model=model_scale * points @ q_rot.T + q_t,
        cam_from_gripper=x_true,
        true_cam_from_world=cam_from_world,
        names=tuple(f"{k:06d}.png" for k in range(n_poses)),
    )


def ball_scene(
    fov_level: int = 0,
    noise_rad: float = 0.0,
    *,
    n_points: int = 100,
    n_poses: int = 10,
    seed: int = 0,
    x_translation: float = 300.0,
    model_scale: float = 0.0137,
) -> SyntheticHandEye:
    """The ball experiment: points in a ball of radius 1000 mm / 2^(level/3), cameras ~1160 mm
    from its centre facing it, consecutive centres ~500 mm apart (a random walk on the sphere),
    rolls within +-ROLL_JITTER; FOV 119 degrees at level 0 down to 19 at level 7."""
    rng = np.random.default_rng(seed)
    radius = BALL_RADIUS * 2.0 ** (-fov_level / 3.0)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    step = 2 * np.arcsin(MOTION_OFFSET / 2 / CAMERA_DISTANCE)
    poses = []
    for _ in range(n_poses):
        # Exactly equal distances to a common fixation point would make the translation along the
        # optical axes and the model scale interchangeable: "approximately" facing the centre, as the paper.
        distance = CAMERA_DISTANCE * rng.uniform(1 - DISTANCE_JITTER, 1 + DISTANCE_JITTER)
        target = rng.normal(scale=LOOK_AT_JITTER * radius, size=3)
        # render.look_at's roll turns the other way: the minus keeps the seeded poses.
        poses.append(look_at(distance * direction, target, _up_unless_vertical, -rng.uniform(-ROLL_JITTER, ROLL_JITTER)))
        axis = np.cross(direction, rng.normal(size=3))
        direction = Rotation.from_rotvec(step * axis / np.linalg.norm(axis)).apply(direction)
    points = rng.normal(size=(n_points, 3))
    points *= (radius * rng.uniform(size=(n_points, 1)) ** (1 / 3)) / np.linalg.norm(points, axis=1, keepdims=True)
    x_true = random_transform(rng, x_translation)
    return _assemble(np.array(poses), points, noise_rad, rng, x_true, model_scale)


def planar_scene(
    fov_deg: float = 64.0,
    noise_rad: float = 0.0,
    *,
    n_poses: int = 10,
    seed: int = 0,
    x_translation: float = 300.0,
    max_tilt_deg: float = 35.0,
    deformation: float = GRID_DEFORMATION,
) -> tuple[SyntheticHandEye, np.ndarray]:
    """The planar experiment: an 11 x 11 grid seen from ~1000 mm, its side set by the FOV.

    Returns the scene (the observations are of the true, flat grid) and the deformed
    grid a classical method would believe in: 1.005 times longer along y and bent by
    ``deformation`` times the side times sin x cos y along z, x and y spanning
    [-pi, pi] over the grid (Sect. 7.1: "no more than 5% of the grid's side").
    """
    rng = np.random.default_rng(seed)
    side = 2 * PLANAR_DISTANCE * np.tan(np.radians(fov_deg) / 2)
    g = np.linspace(-side / 2, side / 2, GRID_SIDE)
    gx, gy = np.meshgrid(g, g)
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    poses = []
    for _ in range(n_poses):
        tilt = np.radians(rng.uniform(5, max_tilt_deg))
        azimuth = rng.uniform(0, 2 * np.pi)
        center = PLANAR_DISTANCE * rng.uniform(0.9, 1.1) * np.array(
            [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)]
        )
        target = rng.normal(scale=0.05 * side, size=3) * [1, 1, 0]
        poses.append(look_at(center, target, _up_unless_vertical, -rng.uniform(0, 2 * np.pi)))
    x_true = random_transform(rng, x_translation)
    scene = _assemble(np.array(poses), grid, noise_rad, rng, x_true, 1.0)
    u = gx.ravel() / (side / 2) * np.pi
    w = gy.ravel() / (side / 2) * np.pi
    deformed = grid * [1.0, 1.005, 1.0]
    deformed[:, 2] += deformation * side * np.sin(u) * np.cos(w)
    return scene, deformed


# -- the eye-in-hand capture of a robot user (issue 10): a flat calibration grid, a 640x480 camera --------

EYE_IN_HAND_SIZE = (640, 480)
EYE_IN_HAND_GRID = (9, 6)  # inner corners of the usual chessboard
EYE_IN_HAND_SQUARE = 25.0  # mm
EYE_IN_HAND_TILT_DEG = 35.0  # largest angle of the viewing direction from the grid's normal


def _pose_error(rng: np.random.Generator, max_deg: float, max_mm: float) -> np.ndarray:
    """A 4x4 rigid error of a random axis and direction, angle uniform in [0, max_deg], offset in [0, max_mm]."""
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(0, max_deg))
    direction = rng.normal(size=3)
    return transform_from(Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix(),
                          rng.uniform(0, max_mm) * direction / np.linalg.norm(direction))


def _grid_in_view(cam_from_world: np.ndarray, K: np.ndarray, grid: np.ndarray, size: tuple[int, int]) -> bool:
    cam = grid @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    xy = cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2]
    return bool(np.all(cam[:, 2] > 0) and np.all((xy > 10) & (xy < np.array(size) - 10)))


def eye_in_hand_scene(
    n_poses: int = 10,
    *,
    focal: float = 600.0,
    pixel_noise: float = 0.3,
    fill: float = 1 / 3,
    rotation_range_deg: tuple[float, float] = (10.0, 40.0),
    robot_error_deg: float = 0.0,
    robot_error_mm: float = 0.0,
    x_translation: float = 100.0,
    seed: int = 0,
) -> SyntheticHandEye:
    """A planar-target eye-in-hand capture as a robot user makes one (issue 10), in mm.

    A flat 9 x 6 grid of 25 mm squares (z = 0) seen by a 640 x 480 camera of focal
    ``focal`` from a distance at which the grid's image covers ``fill`` of the image
    area when seen head-on; viewing directions up to EYE_IN_HAND_TILT_DEG from the
    normal, any roll, the grid centre jittered in the image.  Poses are drawn until each
    one turns by ``rotation_range_deg`` from the previous one.  Pixels get Gaussian
    noise of ``pixel_noise`` per coordinate; the model's poses are those PnP
    (OpenCV, iterative) finds from the noisy corners, moved by a random similarity of
    scale 1/137, as an SfM model of unknown scale would be.  The robot log
    (``base_from_gripper``) is exact unless ``robot_error_deg`` / ``robot_error_mm``:
    then each pose is off by a random rigid error of up to 1/sqrt(2) of each (two poses'
    independent errors add in quadrature), so that a motion is off by up to about
    robot_error_deg and robot_error_mm (a real arm's kinematic errors; the bench prints the
    errors the motions actually have).
    """
    import cv2  # the lab's PnP, as a calibration-target user gets board poses

    rng = np.random.default_rng(seed)
    width, height = EYE_IN_HAND_SIZE
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    cols, rows = EYE_IN_HAND_GRID
    gx, gy = np.meshgrid((np.arange(cols) - (cols - 1) / 2) * EYE_IN_HAND_SQUARE,
                         (np.arange(rows) - (rows - 1) / 2) * EYE_IN_HAND_SQUARE)
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    extent = np.array([(cols - 1), (rows - 1)]) * EYE_IN_HAND_SQUARE
    # Head-on, the grid's image is focal * extent / distance: its area is fill * width * height.
    distance = focal * np.sqrt(extent.prod() / (fill * width * height))
    poses: list[np.ndarray] = []
    for _ in range(100_000):
        if len(poses) == n_poses:
            break
        tilt = np.radians(rng.uniform(0, EYE_IN_HAND_TILT_DEG))
        azimuth = rng.uniform(0, 2 * np.pi)
        center = distance * rng.uniform(0.85, 1.15) * np.array(
            [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
        target = np.append(rng.uniform(-0.3, 0.3, size=2) * extent, 0.0)
        pose = look_at(center, target, _up_unless_vertical, rng.uniform(0, 2 * np.pi))
        if not _grid_in_view(pose, K, grid, EYE_IN_HAND_SIZE):
            continue
        if poses:
            turn = np.degrees(np.arccos(np.clip((np.trace(pose[:, :3] @ poses[-1][:, :3].T) - 1) / 2, -1, 1)))
            if not rotation_range_deg[0] <= turn <= rotation_range_deg[1]:
                continue
        poses.append(pose)
    else:
        raise ValueError("no eye-in-hand capture with these options")
    true_poses = np.array(poses)
    x_true = random_transform(rng, x_translation)
    obs_xy, pnp = [], []
    for pose in true_poses:
        cam = grid @ pose[:, :3].T + pose[:, 3]
        xy = cam[:, :2] / cam[:, 2:] @ K[:2, :2].T + K[:2, 2] + rng.normal(scale=pixel_noise, size=(len(grid), 2))
        obs_xy.append(xy)
        ok, rvec, tvec = cv2.solvePnP(grid, xy, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        pnp.append(np.column_stack([cv2.Rodrigues(rvec)[0], tvec.ravel()]))
    base_from_gripper = np.array([np.linalg.inv(np.vstack([c, [0, 0, 0, 1]])) @ x_true for c in true_poses])
    if robot_error_deg > 0 or robot_error_mm > 0:
        per_pose = (robot_error_deg / np.sqrt(2), robot_error_mm / np.sqrt(2))
        base_from_gripper = np.array([g @ _pose_error(rng, *per_pose) for g in base_from_gripper])
    model_scale = 1 / 137.0
    similarity = random_transform(rng, 1.0)
    q_rot, q_t = similarity[:3, :3], similarity[:3, 3]
    # model_from_world p = s Q p + q, so cam_from_model = [R Q^T | s t - R Q^T q].
    model_poses = np.array([np.column_stack([c[:, :3] @ q_rot.T, model_scale * c[:, 3] - c[:, :3] @ q_rot.T @ q_t])
                            for c in pnp])
    n = len(true_poses)
    return SyntheticHandEye(
        base_from_gripper=base_from_gripper,
        cam_from_world=model_poses,
        K=np.repeat(K[None], n, axis=0),
        image_size=EYE_IN_HAND_SIZE,
        obs_pose=np.repeat(np.arange(n), len(grid)),
        obs_point=np.tile(np.arange(len(grid)), n),
        obs_xy=np.concatenate(obs_xy),
        points_model=model_scale * grid @ q_rot.T + q_t,
        cam_from_gripper=x_true,
        true_cam_from_world=true_poses,
        names=tuple(f"{k:06d}.png" for k in range(n)),
    )


def distorted_model(scene: SyntheticHandEye, model: str, distortion: list[float]) -> pycolmap.Reconstruction:
    """The scene as a COLMAP model whose one camera (``model``, e.g. "SIMPLE_RADIAL" or "OPENCV") has the scene's K
    and ``distortion`` (its parameters after the focal and principal point): :func:`distort_keypoints`."""
    K = scene.K[0]
    intrinsics = [K[0, 0], K[0, 2], K[1, 2]] if model.startswith("SIMPLE") else [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    camera = pycolmap.Camera(model=model, width=scene.image_size[0], height=scene.image_size[1],
                             params=intrinsics + list(distortion))
    reconstruction = build_reconstruction(scene.observations(), K, scene.cam_from_world, scene.points_model)
    distort_keypoints(reconstruction, camera)
    return reconstruction


def distort_keypoints(reconstruction: pycolmap.Reconstruction, camera: pycolmap.Camera) -> None:
    """Give camera 1 of a pinhole ``reconstruction`` the model and parameters of ``camera`` (the same K), in place:
    every keypoint is its pinhole pixel moved by that distortion (pycolmap's img_from_cam), as a real lens's model
    holds them."""
    K_inv = np.linalg.inv(np.asarray(camera.calibration_matrix()))
    for image in reconstruction.images.values():
        xy = np.array([p.xy for p in image.points2D])
        for p2d, moved in zip(image.points2D, camera.img_from_cam(np.column_stack([xy, np.ones(len(xy))]) @ K_inv.T)):
            p2d.xy = moved
    reconstruction.camera(1).model, reconstruction.camera(1).params = camera.model, camera.params

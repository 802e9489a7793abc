"""Hand-eye benchmarks of Heller et al., Sect. 7: ball experiment, planar experiment, timing task.

    python bench/bench_handeye.py ball    [--fov-levels 0 3 7] [--noise-levels 0 5e-4 1e-3] [--trials 1]
    python bench/bench_handeye.py planar  [--noise-levels ...] [--trials 1]
    python bench/bench_handeye.py timing  [--workers 2] [--sigma-min 5e-4]

ball/planar print, per cell, the median and max L-inf residual and the calibration
error of the paper (mean distance between the scene points mapped into the gripper
frame by the true and by the estimated X, mm).  By default they search a prior
cube of half-side --root-half-side around the best OpenCV estimate (certified
inside it); --full-domain runs Algorithm 3 over all rotations (minutes per task
on 2 cores).  timing runs the full search on 9 motions with ~2,800
correspondences (the paper: 85 s on 8 threads in C++) and prints the time per LP
beside HiGHS's own time.

Known problem (open): in ``planar`` the EPnP poses of the deformed grid are ~3.5
degrees off and the OpenCV results ~1 m off, which points to a bug in this bench's
setup rather than in the methods; the prior cube centred on the best OpenCV
rotation then misses the truth.  Use --full-domain there, and do not quote its
figures until that is resolved.
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from colmap_autocal.handeye.baselines import METHODS, _opencv, opencv_baselines, solution_residual
from colmap_autocal.handeye.bnb import solve_branch_and_bound
from colmap_autocal.handeye.geometry import vector_from_rotation
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.synthetic import FOV_LEVELS, PLANAR_FOVS_DEG, ball_scene, planar_scene

PAPER_FOVS_DEG = (119, 85, 66, 52, 40, 31, 24, 19)
PAPER_NOISE = tuple(np.round(np.arange(11) * 1e-4, 6))


def calibration_error(scene, x_est: np.ndarray, points_world: np.ndarray) -> float:
    """Mean distance (robot units) between points in the gripper frames mapped with the true and estimated X."""
    out = []
    for c in scene.true_cam_from_world:
        cam = points_world @ c[:, :3].T + c[:, 3]
        hom = np.column_stack([cam, np.ones(len(cam))])
        out.append(np.linalg.norm((hom @ np.linalg.inv(scene.cam_from_gripper).T - hom @ np.linalg.inv(x_est).T)[:, :3], axis=1))
    return float(np.mean(np.concatenate(out)))


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1))))


def solve(data, args, start):
    if args.full_domain:
        return solve_branch_and_bound(data, initial=start, sigma_min=args.sigma_min, workers=args.workers, lower_bound=False)
    return solve_branch_and_bound(
        data, initial=start, sigma_min=args.sigma_min, workers=args.workers, lower_bound=False,
        root_center=vector_from_rotation(start[:3, :3]), root_half_side=args.root_half_side,
    )


def ball(args) -> None:
    print(f"ball experiment: {args.trials} X per cell (paper: 50), sigma_min {args.sigma_min}, "
          f"{'full domain' if args.full_domain else f'prior cube half-side {args.root_half_side}'}")
    print(f"{'FOV':>5} {'noise':>7} {'med res':>9} {'max res':>9} {'true res':>9} {'calib mm':>9} {'rot deg':>8} "
          f"{'OpenCV best mm':>14} {'nodes':>7} {'s':>6}")
    for level in args.fov_levels:
        for noise in args.noise_levels:
            med, mx, truth_res, err, rot, base_err, nodes, secs = [], [], [], [], [], [], [], []
            for trial in range(args.trials):
                scene = ball_scene(level, noise, seed=1000 * level + trial)
                # The classical methods need camera poses: EPnP on the known points and noisy pixels
                # (as with a calibration target); the search itself uses only the bearings and B.
                poses = _epnp_poses(scene, _points_world(scene), scene.obs_point)
                data = build_handeye_data(scene.base_from_gripper, poses, scene.K, scene.obs_pose,
                                          scene.obs_point, scene.obs_xy, consecutive=True)
                baselines = opencv_baselines(data)
                start = min(baselines, key=lambda b: b.residual_linf_rad).cam_from_gripper
                result = solve(data, args, start)
                residuals = _residuals(data, result.cam_from_gripper)
                med.append(np.median(residuals))
                mx.append(residuals.max())
                truth_res.append(solution_residual(data, scene.cam_from_gripper)[0])
                points = _points_world(scene)
                err.append(calibration_error(scene, result.cam_from_gripper, points))
                rot.append(rotation_error_deg(result.cam_from_gripper, scene.cam_from_gripper))
                base_err.append(min(calibration_error(scene, b.cam_from_gripper, points) for b in baselines))
                nodes.append(result.nodes)
                secs.append(result.seconds)
            print(f"{PAPER_FOVS_DEG[level]:>5} {noise:>7.1e} {np.median(med):>9.2e} {np.max(mx):>9.2e} "
                  f"{np.median(truth_res):>9.2e} {np.mean(err):>9.3f} {np.mean(rot):>8.3f} {np.mean(base_err):>14.3f} "
                  f"{int(np.mean(nodes)):>7} {np.mean(secs):>6.1f}", flush=True)


def _residuals(data, x):
    from colmap_autocal.handeye.geometry import epipolar_residuals

    r, t = x[:3, :3], x[:3, 3]
    return epipolar_residuals(r, -r.T @ t, data.rotation_b, data.t_b, data.u, data.v, data.motion)


def _points_world(scene) -> np.ndarray:
    """Scene points in the base frame: triangulation is not needed, the generator's model frame is a
    similarity of the world; recover it from the first two cameras' centres."""
    centres_model = np.array([-c[:, :3].T @ c[:, 3] for c in scene.cam_from_world])
    centres_true = np.array([-c[:, :3].T @ c[:, 3] for c in scene.true_cam_from_world])
    # Umeyama similarity model -> world.
    mu_m, mu_t = centres_model.mean(0), centres_true.mean(0)
    a, b = centres_model - mu_m, centres_true - mu_t
    u, s, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / np.sum(a * a)
    return scale * (scene.points_model - mu_m) @ r.T + mu_t


def _epnp_poses(scene, points: np.ndarray, obs_point: np.ndarray) -> np.ndarray:
    """cam_from_world (N, 3, 4) by EPnP from ``points`` (what the user believes) and the noisy pixels."""
    poses = []
    for k in range(len(scene.names)):
        rows = scene.obs_pose == k
        _, rvec, tvec = cv2.solvePnP(points[obs_point[rows]], scene.obs_xy[rows], scene.K[k], None, flags=cv2.SOLVEPNP_EPNP)
        poses.append(np.column_stack([cv2.Rodrigues(rvec)[0], tvec.ravel()]))
    return np.array(poses)


def planar(args) -> None:
    print(f"planar experiment: 11x11 grid at ~1000 mm, OpenCV methods on EPnP poses of the deformed grid, "
          f"{args.trials} X per cell (paper: 20)")
    names = list(METHODS)
    print(f"{'FOV':>5} {'noise':>7} {'BnB mm':>8} " + " ".join(f"{n:>10}" for n in names))
    for fov in PLANAR_FOVS_DEG:
        for noise in args.noise_levels:
            ours, theirs = [], {n: [] for n in names}
            for trial in range(args.trials):
                scene, deformed = planar_scene(fov, noise, seed=int(fov) * 100 + trial)
                # EPnP poses from the believed (deformed) grid and the noisy pixels.
                poses = _epnp_poses(scene, deformed, scene.obs_point)
                data = build_handeye_data(scene.base_from_gripper, poses, scene.K, scene.obs_pose, scene.obs_point,
                                          scene.obs_xy, consecutive=True)
                baselines = opencv_baselines(data)
                start = min(baselines, key=lambda b: b.residual_linf_rad).cam_from_gripper
                result = solve(data, args, start)
                grid = _points_world(scene)
                ours.append(calibration_error(scene, result.cam_from_gripper, grid))
                for n in names:
                    # The classical methods as users run them: EPnP poses taken as metric.
                    theirs[n].append(calibration_error(scene, _opencv(METHODS[n], scene.base_from_gripper, poses), grid))
            print(f"{fov:>5.0f} {noise:>7.1e} {np.mean(ours):>8.3f} " + " ".join(f"{np.mean(theirs[n]):>10.3f}" for n in names),
                  flush=True)


def timing(args) -> None:
    scene = ball_scene(0, args.noise, n_points=315, n_poses=10, seed=7)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point,
                              scene.obs_xy, consecutive=True, max_correspondences=None)
    baselines = opencv_baselines(data)
    start = min(baselines, key=lambda b: b.residual_linf_rad).cam_from_gripper
    print(f"timing task: {data.num_motions} motions, {data.num_correspondences} correspondences, noise {args.noise}, "
          f"sigma_min {args.sigma_min}, {args.workers} worker(s) on {os.cpu_count()} CPUs (machine shared: noisy)")
    wall = time.perf_counter()
    result = solve_branch_and_bound(data, initial=start, sigma_min=args.sigma_min, workers=args.workers,
                                    max_seconds=args.max_seconds)
    wall = time.perf_counter() - wall
    print(f"seconds {result.seconds:.1f} (paper: 85 s, 8 threads, C++; target < 60 s on 2 cores), ratio {result.seconds / 85:.2f}")
    print(f"certified {result.certified} ({result.stopped_by}), residual {result.residual_linf_rad:.6g} rad, "
          f"lower bound {result.lower_bound_rad:.6g}, true X {solution_residual(data, scene.cam_from_gripper)[0]:.6g}")
    print(f"nodes {result.nodes}, LPs {result.lps}; per LP {1e3 * result.lp_seconds / max(result.lps, 1):.3f} ms "
          f"(HiGHS's own {1e3 * result.highs_seconds / max(result.lps, 1):.3f} ms), LP share of the CPU time "
          f"{result.lp_seconds / max(wall * result.workers, 1e-9):.0%}")
    print(f"rotation error {rotation_error_deg(result.cam_from_gripper, scene.cam_from_gripper):.4f} deg, "
          f"calibration error {calibration_error(scene, result.cam_from_gripper, _points_world(scene)):.3f} mm")
    for level in result.levels:
        print(f"  sigma {level.sigma:.2e}: {level.cubes:>7} cubes, {level.feasible:>6} feasible, {level.lps:>6} LPs, "
              f"{level.pretest_rejected:>6} rejected before an LP, eps_min {level.eps_after:.6g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=("ball", "planar", "timing"))
    parser.add_argument("--fov-levels", type=int, nargs="+", default=list(range(FOV_LEVELS)))
    parser.add_argument("--noise-levels", type=float, nargs="+", default=list(PAPER_NOISE))
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--sigma-min", type=float, default=5e-4)
    parser.add_argument("--root-half-side", type=float, default=0.1)
    parser.add_argument("--full-domain", action="store_true")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--noise", type=float, default=1e-3, help="timing task noise (rad)")
    parser.add_argument("--max-seconds", type=float, default=None)
    args = parser.parse_args()
    {"ball": ball, "planar": planar, "timing": timing}[args.task](args)


if __name__ == "__main__":
    main()

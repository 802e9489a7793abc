"""Hand-eye benchmarks of Heller et al., Sect. 7: ball experiment, planar experiment, timing task.

    python bench/bench_handeye.py ball    [--fov-levels 0 3 7] [--noise-levels 0 5e-4 1e-3] [--trials 1]
    python bench/bench_handeye.py planar  [--noise-levels ...] [--trials 1]
    python bench/bench_handeye.py timing  [--workers 2] [--sigma-min 5e-4] [--before-module OLD_BNB.py] [--no-baseline]
    python bench/bench_handeye.py eyeinhand [--workers 2] [--max-seconds 60] [--trials 1] [--poses 10] [--focal 600] [--seed 0]
    python bench/bench_handeye.py eyeinhand-poses [--trials 8] [--pose-counts 8 10 12 15 20 30]

ball/planar print, per cell, the median and max L-inf residual and the calibration
error of the paper (mean distance between the scene points mapped into the gripper
frame by the true and by the estimated X, mm).  By default they search a prior
cube of half-side --root-half-side around the best OpenCV estimate (certified
inside it); --full-domain runs Algorithm 3 over all rotations (minutes per task
on 2 cores).  timing runs the full search on 9 motions with ~2,800
correspondences (the paper: 85 s on 8 threads in C++) and prints the time per LP
beside HiGHS's own time, beside a baseline in the same run: Problem 5 alone (no screening,
no first-order LP of handeye/first_order.py), or a saved copy of search.py (--before-module).

ball/planar also print the rotation (deg) and translation (mm) errors of three
estimates side by side: the certified L-inf optimum ("cert"), its least-squares
refinements (refine.py: "2view", Sampson least squares over the motions, and
"bundle", the bundle adjustment of all tracks with the cameras tied to the robot,
which calibrate_hand_eye reports as ``refined`` when it has the tracks), and the
OpenCV method of lowest L-inf residual ("cv", on EPnP poses), the one a user
without ground truth would pick; "calib" is the paper's calibration error (mm).  The
search's sigma_min only sets how close the certified residual is to the optimum
before the final local L-inf descent; --sigma-min 0.0125 is about 50 times faster
than 5e-4 and gave the same solution on the scenes checked.

eyeinhand is the capture of issue 10 (testing/handeye_scenes.eye_in_hand_scene): a flat 9x6
grid filling a third of a 640x480 image (f 600, ~34 degrees across the grid), PnP model poses,
0.3 px, once with an exact robot log and once with robot pose errors (motions off by up to
~0.5 degree / 5 mm), through calibrate_hand_eye as a user runs it: the paper's search with its
lower bound, the motions' certificate (another objective, with its own bounds), the robot check,
the recommended X and each OpenCV method (with the tool's own scale), errors against the truth.

EPnP: OpenCV's EPnP alone is unusable on the planar grid (rotations 15-25 degrees
off: its control points degenerate on a plane, the paper's EPnP has a planar case
and a Gauss-Newton step); it is followed by OpenCV's Levenberg-Marquardt
(solvePnPRefineLM), as the EPnP paper's own refinement.  With the 5% bend of the
believed grid the poses are then ~1 degree off (systematic, from the bend);
--deformation 0.005 shows a milder target.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import resource
import sys
import time

import cv2
import numpy as np

from colmap_autocal.handeye.baselines import METHODS, _opencv, opencv_baselines, solution_residual
from colmap_autocal.handeye.calibrate import tracks_from_observations
from colmap_autocal.handeye.geometry import vector_from_rotation
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.recommend import recommend
from colmap_autocal.handeye.search import solve_branch_and_bound
from colmap_autocal.testing.handeye_scenes import (
    FOV_LEVELS,
    GRID_DEFORMATION,
    PLANAR_FOVS_DEG,
    ball_scene,
    planar_scene,
)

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


def _errors(scene, x: np.ndarray, points: np.ndarray) -> tuple[float, float, float]:
    """(rotation error deg, translation error mm, calibration error mm of the paper) of an estimate."""
    return (rotation_error_deg(x, scene.cam_from_gripper), float(np.linalg.norm(x[:3, 3] - scene.cam_from_gripper[:3, 3])),
            calibration_error(scene, x, points))


def _estimates(scene, data, args):
    """Certified L-inf X, its two-view and bundle refinements, and the lowest-residual OpenCV X."""
    baselines = opencv_baselines(data)
    usable = [b for b in baselines if b.chirality_ok] or list(baselines)
    best = min(usable, key=lambda b: b.residual_linf_rad)
    result = solve(data, args, best.cam_from_gripper)
    starts = [("search", result.cam_from_gripper)] + [(b.method, b.cam_from_gripper) for b in usable]
    two_view = recommend(data, starts)
    bundle = recommend(data, starts, tracks_from_observations(scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy))
    estimates = [result.cam_from_gripper] + [result.cam_from_gripper if f is None else f.refined.cam_from_gripper
                                             for f in (two_view, bundle)]
    return result, estimates + [best.cam_from_gripper]


NAMES = ("cert", "2view", "bundle", "cv")
ESTIMATE_HEADER = " ".join(f"{n + ' ' + unit:>{w}}" for unit, w in (("deg", 10), ("mm", 9), ("calib", 12)) for n in NAMES)


def _estimate_columns(errors: np.ndarray) -> str:
    """Mean over trials of errors (trials, estimates, 3 measures), the layout of ESTIMATE_HEADER."""
    mean = errors.mean(axis=0)
    return " ".join(f"{mean[k, m]:>{w}.3f}" for m, w in ((0, 10), (1, 9), (2, 12)) for k in range(len(NAMES)))


def ball(args) -> None:
    print(f"ball experiment: {args.trials} X per cell (paper: 50), sigma_min {args.sigma_min}, "
          f"{'full domain' if args.full_domain else f'prior cube half-side {args.root_half_side}'}; "
          "errors are means over the trials; target: 0.1 deg and 1% of the 500 mm motions (5 mm)")
    print(f"{'FOV':>5} {'noise':>7} {'med res':>9} {'max res':>9} {'true res':>9} " + ESTIMATE_HEADER
          + f" {'bundle max deg':>14} {'bundle max mm':>13} {'nodes':>7} {'s':>6}")
    for level in args.fov_levels:
        for noise in args.noise_levels:
            med, mx, truth_res, errors, nodes, secs = [], [], [], [], [], []
            for trial in range(args.trials):
                scene = ball_scene(level, noise, seed=1000 * level + trial)
                # The classical methods need camera poses: EPnP on the known points and noisy pixels
                # (as with a calibration target); the search itself uses only the bearings and B.
                points = _points_world(scene)
                poses = _epnp_poses(scene, points, scene.obs_point)
                data = build_handeye_data(scene.base_from_gripper, poses, scene.K, scene.obs_pose,
                                          scene.obs_point, scene.obs_xy, consecutive=True)
                result, estimates = _estimates(scene, data, args)
                residuals = _residuals(data, result.cam_from_gripper)
                med.append(np.median(residuals))
                mx.append(residuals.max())
                truth_res.append(solution_residual(data, scene.cam_from_gripper)[0])
                errors.append([_errors(scene, x, points) for x in estimates])
                nodes.append(result.nodes)
                secs.append(result.seconds)
            errors = np.array(errors)
            print(f"{PAPER_FOVS_DEG[level]:>5} {noise:>7.1e} {np.median(med):>9.2e} {np.max(mx):>9.2e} "
                  f"{np.median(truth_res):>9.2e} {_estimate_columns(errors)} {errors[:, 2, 0].max():>14.3f} "
                  f"{errors[:, 2, 1].max():>13.3f} {int(np.mean(nodes)):>7} {np.mean(secs):>6.1f}", flush=True)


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
    """cam_from_world (N, 3, 4) by EPnP + Levenberg-Marquardt from ``points`` (what the user believes)
    and the noisy pixels (module docstring: EPnP alone fails on a plane)."""
    poses = []
    for k in range(len(scene.names)):
        rows = scene.obs_pose == k
        object_points, image_points = points[obs_point[rows]], scene.obs_xy[rows]
        _, rvec, tvec = cv2.solvePnP(object_points, image_points, scene.K[k], None, flags=cv2.SOLVEPNP_EPNP)
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, scene.K[k], None, rvec, tvec)
        poses.append(np.column_stack([cv2.Rodrigues(rvec)[0], tvec.ravel()]))
    return np.array(poses)


def planar(args) -> None:
    print(f"planar experiment: 11x11 grid at ~1000 mm, believed grid bent by {args.deformation:.1%} of its side; "
          f"OpenCV methods on EPnP+LM poses of the believed grid (their translation taken as metric); "
          f"{args.trials} X per cell (paper: 20); means over the trials")
    names = list(METHODS)
    print(f"{'FOV':>5} {'noise':>7} {'pose deg':>8} " + ESTIMATE_HEADER + " | calib mm: " + " ".join(f"{n:>10}" for n in names))
    for fov in PLANAR_FOVS_DEG:
        for noise in args.noise_levels:
            errors, pose_errors, theirs = [], [], {n: [] for n in names}
            for trial in range(args.trials):
                scene, deformed = planar_scene(fov, noise, seed=int(fov) * 100 + trial, deformation=args.deformation)
                poses = _epnp_poses(scene, deformed, scene.obs_point)
                pose_errors.append(np.mean([rotation_error_deg(p, t) for p, t in zip(poses, scene.true_cam_from_world)]))
                data = build_handeye_data(scene.base_from_gripper, poses, scene.K, scene.obs_pose, scene.obs_point,
                                          scene.obs_xy, consecutive=True)
                grid = _points_world(scene)
                _, estimates = _estimates(scene, data, args)
                errors.append([_errors(scene, x, grid) for x in estimates])
                for n in names:
                    # The classical methods as users run them: EPnP poses taken as metric (no scale fitted).
                    theirs[n].append(calibration_error(scene, _opencv(METHODS[n], scene.base_from_gripper, poses), grid))
            print(f"{fov:>5.0f} {noise:>7.1e} {np.mean(pose_errors):>8.3f} {_estimate_columns(np.array(errors))} | "
                  + " ".join(f"{np.mean(theirs[n]):>10.3f}" for n in names), flush=True)


def timing(args) -> None:
    """The timing task; with --before-module, the same task through a saved copy of the search module first, side by side."""
    scene = ball_scene(0, args.noise, n_points=315, n_poses=10, seed=7)
    data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point,
                              scene.obs_xy, consecutive=True, max_correspondences=None)
    baselines = opencv_baselines(data)
    start = min(baselines, key=lambda b: b.residual_linf_rad).cam_from_gripper
    print(f"timing task: {data.num_motions} motions, {data.num_correspondences} correspondences, noise {args.noise}, "
          f"sigma_min {args.sigma_min}, {args.workers} worker(s) on {os.cpu_count()} CPUs; load average "
          f"{os.getloadavg()[0]:.2f} (machine shared: wall times are noisy, CPU times less so)")
    solvers = {"after": solve_branch_and_bound}
    if args.before_module:
        solvers = {"before": _load_search_copy(args.before_module).solve_branch_and_bound, **solvers}
    elif not args.no_baseline:
        # The baseline in the same run: Problem 5 alone on every correspondence (no screening, no first-order LP).
        solvers = {"before": functools.partial(solve_branch_and_bound, first_order=False, screen=False, coupled=False,
                                                dilated=False, common_turn=False), **solvers}
    runs = {}
    for name, solver in solvers.items():
        cpu, wall = _cpu_seconds(), time.perf_counter()
        result = solver(data, initial=start, sigma_min=args.sigma_min, workers=args.workers, max_seconds=args.max_seconds)
        runs[name] = (result, time.perf_counter() - wall, _cpu_seconds() - cpu)
    true_t = scene.cam_from_gripper[:3, 3]
    rows = [
        ("seconds (wall)", lambda r, w, c: f"{r.seconds:.1f}"),
        ("CPU seconds, all processes", lambda r, w, c: f"{c:.1f}"),
        ("  of which lower bound (wall)", lambda r, w, c: f"{getattr(r, 'lower_bound_seconds', float('nan')):.1f}"),
        ("certified", lambda r, w, c: f"{r.certified} ({r.stopped_by})"),
        ("nodes (cubes tested)", lambda r, w, c: f"{r.nodes}"),
        ("cubes refuted by the axis sets", lambda r, w, c: f"{getattr(r, 'axis_rejected', '-')}"),
        ("  their cells tested / wall s", lambda r, w, c: f"{getattr(r, 'axis_cell_tests', '-')} / "
                                                           f"{getattr(r, 'axis_seconds', float('nan')):.1f}"),
        ("LPs (search)", lambda r, w, c: f"{r.lps}"),
        ("LPs (lower bound)", lambda r, w, c: f"{getattr(r, 'lower_bound_lps', 'not counted')}"),
        ("ms per LP (build + solve) *", lambda r, w, c: f"{1e3 * r.lp_seconds / max(r.lps, 1):.3f}"),
        ("HiGHS ms per LP *", lambda r, w, c: f"{1e3 * r.highs_seconds / max(r.lps, 1):.3f}"),
        ("CPU s / HiGHS s in the search *", lambda r, w, c: f"{c / max(r.highs_seconds, 1e-9):.1f}"),
        ("residual (rad)", lambda r, w, c: f"{r.residual_linf_rad:.9g}"),
        ("lower bound (rad)", lambda r, w, c: f"{r.lower_bound_rad:.6g}"),
        ("rotation error (deg)", lambda r, w, c: f"{rotation_error_deg(r.cam_from_gripper, scene.cam_from_gripper):.5f}"),
        ("translation error (robot units)", lambda r, w, c: f"{np.linalg.norm(r.cam_from_gripper[:3, 3] - true_t):.4f}"),
    ]
    print(f"{'':40}" + "".join(f"{name:>22}" for name in runs))
    for label, cell in rows:
        print(f"{label:40}" + "".join(f"{cell(*run):>22}" for run in runs.values()))
    print("* LP times: CPU time of the solving thread since this change (HiGHS's getRunTime, wall clock, in copies "
          "of the former bnb.py before it: inflated on a loaded machine); the ratio divides all CPU by the search's HiGHS time")
    from colmap_autocal.handeye.motion_certificate import certify_motions
    from colmap_autocal.handeye.search import certificate_tolerance

    motion = certify_motions(data, certificate_tolerance)
    print(f"motion certificate (another objective: L-inf angle(R_A R_X, R_X R_B)): {motion.rotation.seconds:.2f} s, "
          f"certified {motion.certified}, residual {motion.rotation.residual_rad:.6g}, lower bound "
          f"{motion.rotation.lower_bound_rad:.6g}; its X {rotation_error_deg(motion.cam_from_gripper, scene.cam_from_gripper):.4f}"
          f" deg / {np.linalg.norm(motion.cam_from_gripper[:3, 3] - true_t):.3f} units off")
    print(f"paper: 85 s on 8 threads in C++; target (issue 10) < 45 s on 2 cores, certified; true X's residual "
          f"{solution_residual(data, scene.cam_from_gripper)[0]:.6g} rad")
    if "before" in runs:
        a, b = runs["before"][0], runs["after"][0]
        print("before: " + ("the --before-module copy" if args.before_module else "Problem 5 alone (no screening, no first-order LP)")
              + "; after: this tree")
        print(f"before vs after: residual difference {abs(a.residual_linf_rad - b.residual_linf_rad):.2e} rad, "
              f"solutions {rotation_error_deg(a.cam_from_gripper, b.cam_from_gripper):.2e} deg and "
              f"{np.linalg.norm(a.cam_from_gripper[:3, 3] - b.cam_from_gripper[:3, 3]):.2e} units apart; "
              f"speed-up {runs['before'][1] / runs['after'][1]:.2f} (wall), {runs['before'][2] / runs['after'][2]:.2f} (CPU)")
    levels = {name: {f"{level.sigma:.2e}": level for level in run[0].levels} for name, run in runs.items()}
    sigmas = sorted({s for by_sigma in levels.values() for s in by_sigma}, key=float, reverse=True)
    print("per level: cubes / feasible / LPs / rejected before an LP / refuted by the axis sets / wall s"
          + (" (before | after)" if len(runs) > 1 else ""))
    for sigma in sigmas:
        cells = []
        for by_sigma in levels.values():
            level = by_sigma.get(sigma)
            cells.append("-" if level is None else f"{level.cubes:>6} {level.feasible:>6} {level.lps:>6} {level.pretest_rejected:>6}"
                         f" {getattr(level, 'axis_rejected', 0):>6} {getattr(level, 'seconds', float('nan')):>6.1f}")
        print(f"  sigma {sigma}: " + " | ".join(f"{cell:>41}" for cell in cells))


def _motion_errors(scene, data) -> tuple[float, float]:
    """Largest rotation (deg) and translation (mm) error of the log's motions B_i against the true ones."""
    true_g = np.array([np.linalg.inv(np.vstack([c, [0, 0, 0, 1]])) @ scene.cam_from_gripper for c in scene.true_cam_from_world])
    deg, mm = [], []
    for (p, q), r_b, t_b in zip(data.pairs, data.rotation_b, data.t_b):
        b_true = np.linalg.solve(true_g[p], true_g[q])
        deg.append(rotation_error_deg(b_true, np.vstack([np.column_stack([r_b, t_b]), [0, 0, 0, 1]])))
        mm.append(float(np.linalg.norm(b_true[:3, 3] - t_b)))
    return max(deg), max(mm)


def eyeinhand(args) -> None:
    """The planar-target eye-in-hand capture of issue 10, exact robot log and with robot pose errors, through
    calibrate_hand_eye as a user runs it (all OpenCV methods, the search with its lower bound, the refinement)."""
    from colmap_autocal.handeye.calibrate import calibrate_hand_eye
    from colmap_autocal.io.model import observations_from_reconstruction
    from colmap_autocal.testing.handeye_scenes import distorted_model, eye_in_hand_scene

    lens = (f"a SIMPLE_RADIAL lens of k1 {args.k1:g}, its keypoints "
            f"{'as measured' if args.as_measured else 'undistorted'}; ") if args.k1 else ""
    print(f"eye-in-hand: {args.poses} poses, 9x6 grid, 640x480, f {args.focal:g}, grid over a third of the image, 0.3 px; "
          f"{lens}"
          f"{args.workers} worker(s), "
          f"sigma_min {args.sigma_min}, max {args.max_seconds} s; load average {os.getloadavg()[0]:.2f}")
    print("targets: certified, lower bound >= 0.5 residual, < 60 s; refined X within 0.1 deg / 2 mm (exact log), "
          "0.2 deg / 3 mm (robot errors 0.5 deg / 5 mm)")
    for label, err_deg, err_mm in (("exact log", 0.0, 0.0), ("robot errors", 0.5, 5.0)):
        for trial in range(args.seed, args.seed + args.trials):
            scene = eye_in_hand_scene(args.poses, focal=args.focal, robot_error_deg=err_deg, robot_error_mm=err_mm,
                                      seed=trial)
            pixels = (scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy)
            if args.k1:
                model = observations_from_reconstruction(distorted_model(scene, "SIMPLE_RADIAL", [args.k1]),
                                                         undistort=not args.as_measured)
                pixels = (model.K, model.obs_image, model.obs_point, model.obs_xy)
            data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, *pixels)
            tracks = tracks_from_observations(*pixels)
            wall = time.perf_counter()
            result = calibrate_hand_eye(data, baselines=True, sigma_min=args.sigma_min, workers=args.workers,
                                        max_seconds=args.max_seconds, tracks=tracks)
            wall = time.perf_counter() - wall
            motion_deg, motion_mm = _motion_errors(scene, data)
            print(f"{label}, seed {trial}: {data.num_motions} motions, {data.num_correspondences} correspondences, "
                  f"motions off by up to {motion_deg:.3f} deg / {motion_mm:.2f} mm; {wall:.1f} s in all, "
                  f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
            print(f"  search: {result.seconds:.1f} s, {result.nodes} cubes, certified {result.certified} "
                  f"({result.stopped_by}), residual {result.residual_linf_rad:.5g}, lower bound "
                  f"{result.lower_bound_rad:.5g} ({result.lower_bound_rad / result.residual_linf_rad:.0%})")
            motion = result.motion_certificate
            if motion is not None:
                print(f"  motion certificate (rotation L-inf): {motion.rotation.seconds:.2f} s, certified "
                      f"{motion.certified}, residual {motion.rotation.residual_rad:.5g}, lower bound "
                      f"{motion.rotation.lower_bound_rad:.5g} "
                      f"({motion.rotation.lower_bound_rad / max(motion.rotation.residual_rad, 1e-300):.0%}), "
                      f"scale {motion.model_scale:.5g} (true 137)")
            if result.robot_check is not None:
                c = result.robot_check
                print(f"  robot check: consistent {c.consistent}, F {c.statistic:.3g}, p {c.p_value:.3g}, bearing RMS tied "
                      f"{c.rms_tied_rad:.3g} vs model {c.rms_free_rad:.3g} rad")
            rows = [("certified L-inf X", result.cam_from_gripper)]
            if motion is not None:
                rows.append(("motion certificate X", motion.cam_from_gripper))
            if result.refined_tied is not None:
                rows.append(("bundle tied to the robot (replaced)", result.refined_tied.cam_from_gripper))
            if result.refined is not None:
                rows.append((f"RECOMMENDED ({result.refined.residual}, from {result.refined.started_from})",
                             result.refined.cam_from_gripper))
            rows += [(f"OpenCV {b.method}", b.cam_from_gripper) for b in result.baselines]
            for name, x in rows:
                print(f"  {name:40} {rotation_error_deg(x, scene.cam_from_gripper):8.4f} deg "
                      f"{np.linalg.norm(x[:3, 3] - scene.cam_from_gripper[:3, 3]):8.3f} mm")


def eyeinhand_poses(args) -> None:
    """What the planar capture with robot pose errors allows, by pose count: the recommended X's errors beside
    its own 1-sigma (the corrected bundle's Gauss-Newton covariance, the Cramer-Rao bound to first order) and
    OpenCV Park with the tool's own scale (the recommended bundle's).  The paper's search is left out: it is one
    more start, and on this capture every start reaches the same X (the report's ``rests_on``)."""
    import math

    from colmap_autocal.handeye.motion_certificate import certify_motions
    from colmap_autocal.handeye.search import certificate_tolerance
    from colmap_autocal.testing.handeye_scenes import eye_in_hand_scene

    print(f"eye-in-hand with robot pose errors (motions off by up to ~0.5 deg / 5 mm), {args.trials} seeds per pose "
          f"count; errors median / max; 1-sigma as the expected norm of the error; z = RMS of error / 1-sigma; "
          f"target 0.2 deg and 3 mm; load average {os.getloadavg()[0]:.2f}")
    print(f"{'poses':>5} {'rot deg':>13} {'1-sigma':>8} {'z':>5} {'t mm':>13} {'1-sigma':>8} {'z':>5} {'scale %':>8} "
          f"{'in target':>9} | {'Park deg':>13} {'Park mm':>13} | seconds")
    for n in args.pose_counts:
        rows, park, wall = [], [], time.perf_counter()
        for seed in range(args.trials):
            scene = eye_in_hand_scene(n, robot_error_deg=0.5, robot_error_mm=5.0, seed=seed)
            data = build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose,
                                      scene.obs_point, scene.obs_xy)
            tracks = tracks_from_observations(scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy)
            motion = certify_motions(data, certificate_tolerance)
            starts = [("motion certificate", motion.cam_from_gripper)]
            starts += [(f"opencv {b.method}", b.cam_from_gripper) for b in opencv_baselines(data) if b.chirality_ok]
            refined = recommend(data, starts, tracks).refined
            deg = rotation_error_deg(refined.cam_from_gripper, scene.cam_from_gripper)
            mm = float(np.linalg.norm(refined.cam_from_gripper[:3, 3] - scene.cam_from_gripper[:3, 3]))
            sigma_deg = refined.rotation_std_deg * math.sqrt(3)  # RMS per axis -> expected norm
            rows.append([deg, sigma_deg, mm, refined.translation_std, 100 * abs(refined.model_scale / 137.0 - 1)])
            x = opencv_baselines(data, ("park",), scale=refined.model_scale)[0].cam_from_gripper
            park.append([rotation_error_deg(x, scene.cam_from_gripper),
                         float(np.linalg.norm(x[:3, 3] - scene.cam_from_gripper[:3, 3]))])
        a, p = np.array(rows), np.array(park)
        inside = int(np.sum((a[:, 0] <= 0.2) & (a[:, 2] <= 3.0)))
        print(f"{n:>5} {np.median(a[:, 0]):>6.3f}/{a[:, 0].max():<6.3f} {a[:, 1].mean():>8.3f} "
              f"{np.sqrt(np.mean((a[:, 0] / a[:, 1]) ** 2)):>5.2f} {np.median(a[:, 2]):>6.2f}/{a[:, 2].max():<6.2f} "
              f"{a[:, 3].mean():>8.2f} {np.sqrt(np.mean((a[:, 2] / a[:, 3]) ** 2)):>5.2f} {a[:, 4].mean():>8.2f} "
              f"{inside:>6}/{args.trials:<2} | {np.median(p[:, 0]):>6.3f}/{p[:, 0].max():<6.3f} "
              f"{np.median(p[:, 1]):>6.2f}/{p[:, 1].max():<6.2f} | {time.perf_counter() - wall:.0f}", flush=True)


def _cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished worker processes."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _load_search_copy(path: str):
    """A saved module defining solve_branch_and_bound as a module of its own (registered so workers can unpickle it).

    A copy of colmap_autocal/handeye/search.py imports the installed algorithms.py, lp.py and pool.py,
    so it compares the driver only.  Copies of the former bnb.py no longer load: they call geometry
    functions whose signatures have since changed.
    """
    spec = importlib.util.spec_from_file_location("bnb_before", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bnb_before"] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=("ball", "planar", "timing", "eyeinhand", "eyeinhand-poses"))
    parser.add_argument("--fov-levels", type=int, nargs="+", default=list(range(FOV_LEVELS)))
    parser.add_argument("--noise-levels", type=float, nargs="+", default=list(PAPER_NOISE))
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--poses", type=int, default=10, help="eyeinhand: poses of the capture (issue 10: 8-15)")
    parser.add_argument("--focal", type=float, default=600.0, help="eyeinhand: focal length, pixels (issue 10: 550-650)")
    parser.add_argument("--seed", type=int, default=0, help="eyeinhand: the first seed (then one per trial)")
    parser.add_argument("--k1", type=float, default=0.0,
                        help="eyeinhand: the model's camera is SIMPLE_RADIAL with this k1, its keypoints distorted by it")
    parser.add_argument("--as-measured", action="store_true",
                        help="eyeinhand with --k1: use the distorted keypoints as measured (no undistortion)")
    parser.add_argument("--pose-counts", type=int, nargs="+", default=[8, 10, 12, 15, 20, 30],
                        help="eyeinhand-poses: the pose counts to study")
    parser.add_argument("--sigma-min", type=float, default=5e-4)
    parser.add_argument("--root-half-side", type=float, default=0.1)
    parser.add_argument("--full-domain", action="store_true")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--noise", type=float, default=1e-3, help="timing task noise (rad)")
    parser.add_argument("--max-seconds", type=float, default=None)
    parser.add_argument("--no-baseline", action="store_true",
                        help="timing: skip the baseline run (Problem 5 alone) beside this tree's search")
    parser.add_argument("--before-module", default=None,
                        help="timing: also run a saved copy of handeye/search.py (a file path) on the same task, side by side")
    parser.add_argument("--deformation", type=float, default=GRID_DEFORMATION,
                        help="planar: bend of the believed grid, relative to its side (paper: 5%%)")
    args = parser.parse_args()
    {"ball": ball, "planar": planar, "timing": timing, "eyeinhand": eyeinhand,
     "eyeinhand-poses": eyeinhand_poses}[args.task](args)


if __name__ == "__main__":
    main()

"""Per-level prune counts of the hand-eye search: before, with the coupled LP (handeye/coupled.py) on Problem 5's
pyramids, with the turned pyramids (handeye/dilated.py) and the coupled LP on their cones (the common turn), and with
all of them, in one run.

    nice python bench/bench_handeye_levels.py [--workers 1] [--max-seconds 60] [--robot-arm-model DIR] [--cases planar robot_arm]
        [--configurations 0 3]

Cases (issue 10): ``planar``, the bench's eye-in-hand capture (testing/handeye_scenes.eye_in_hand_scene, seed 0:
10 poses of a 9x6 grid, 640x480, f 600, 0.3 px, exact robot log), and ``robot_arm``, sample_scenes/robot_arm
(28 degree lens, 14 poses): the COLMAP model of ``colmap-autocal run`` given by ``--robot-arm-model`` (its
``autocal/sparse``), else the scene's lab model (true cameras, points on its planes, 0.3 px:
testing/sample_models.py).  Both searches start from the same point, calibrate_hand_eye's (the best OpenCV
method or the motion certificate, whichever has the lower epipolar residual), and stop on the same limit.

Per level of Algorithm 3 (half-side sigma): cubes of the level, cubes tested (fewer on the level cut by the
time limit), refuted, LPs and seconds; then the result and the peak RSS of the process (both searches).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import resource
import time
from pathlib import Path

from colmap_autocal.handeye.baselines import opencv_baselines, solution_residual
from colmap_autocal.handeye.calibrate import handeye_data_from_model
from colmap_autocal.handeye.motion_certificate import certify_motions
from colmap_autocal.handeye.motions import HandEyeData, build_handeye_data
from colmap_autocal.handeye.search import certificate_tolerance, solve_branch_and_bound
from colmap_autocal.handeye.time_offset import read_synchronized_log
from colmap_autocal.io.model import observations_from_reconstruction, read_model
from colmap_autocal.testing.handeye_scenes import eye_in_hand_scene
from colmap_autocal.testing.sample_models import sample_scene_model

ROOT = Path(__file__).resolve().parents[1]
# (label, coupled LP on Problem 5's pyramids, turned pyramids, coupled LP on their cones): before, each alone, all.
CONFIGURATIONS = (("Problem 5 + first order (before)", False, False, False),
                  ("with the coupled LP", True, False, False),
                  ("with the turned pyramids and the common turn", False, True, True),
                  ("with all three", True, True, True),
                  ("the default: coupled LP and turned pyramids", True, True, False))


def planar() -> HandEyeData:
    scene = eye_in_hand_scene(10, seed=0)
    return build_handeye_data(scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point,
                              scene.obs_xy)


def robot_arm(model: str | None) -> HandEyeData:
    folder = ROOT / "sample_scenes" / "robot_arm"
    observations = read_model(model) if model else observations_from_reconstruction(sample_scene_model(folder))
    log = read_synchronized_log(folder / "robot_poses.csv", observations.image_names, observations.cam_from_world).log
    data = handeye_data_from_model(observations, log)
    return HandEyeData(**{f.name: getattr(data, f.name) for f in dataclasses.fields(HandEyeData)})


def start(data: HandEyeData):
    """calibrate_hand_eye's start: the chiral OpenCV method or motion certificate of lowest epipolar residual."""
    candidates = [(b.residual_linf_rad, b.cam_from_gripper) for b in opencv_baselines(data)
                  if b.chirality_ok and math.isfinite(b.residual_linf_rad)]
    motion = certify_motions(data, certificate_tolerance)
    residual, chiral = solution_residual(data, motion.cam_from_gripper)
    if chiral:
        candidates.append((residual, motion.cam_from_gripper))
    return min(candidates, key=lambda c: c[0])[1]


def report(label: str, result, wall: float) -> None:
    print(f"  {label}: {wall:.1f} s, {result.nodes} cubes, stopped by {result.stopped_by}, certified {result.certified}, "
          f"residual {result.residual_linf_rad:.5g}, lower bound {result.lower_bound_rad:.5g}")
    done_before = 0
    for n, level in enumerate(result.levels):
        last = n == len(result.levels) - 1
        tested = result.nodes - done_before if last and result.stopped_by not in ("sigma_min", "no_cube_left") else level.cubes
        done_before += level.cubes
        print(f"    half-side {level.sigma:.4g}: {level.cubes} cubes, {tested} tested, {tested - level.feasible} refuted, "
              f"{level.lps} LPs, {level.seconds:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--max-seconds", type=float, default=60.0)
    parser.add_argument("--robot-arm-model", help="COLMAP model of sample_scenes/robot_arm (default: its lab model)")
    parser.add_argument("--cases", nargs="+", default=["planar", "robot_arm"], choices=["planar", "robot_arm"])
    parser.add_argument("--configurations", nargs="+", type=int, default=list(range(len(CONFIGURATIONS))),
                        help="indices into CONFIGURATIONS (default: all; 0 is the baseline)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    for case in args.cases:
        data = planar() if case == "planar" else robot_arm(args.robot_arm_model)
        initial = start(data)
        print(f"{case}: {data.num_motions} motions, {data.num_correspondences} correspondences, "
              f"{args.workers} worker(s), limit {args.max_seconds:g} s")
        for label, coupled, dilated, common in (CONFIGURATIONS[n] for n in args.configurations):
            wall = time.perf_counter()
            result = solve_branch_and_bound(data, initial=initial, workers=args.workers, max_seconds=args.max_seconds,
                                            coupled=coupled, dilated=dilated, common_turn=common)
            report(label, result, time.perf_counter() - wall)
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()

"""Does the affine stage's lower bound lift on real tracks?  Today's relaxation (21) beside the whole-residual one.

    python bench/bench_affine_lift.py                                   # lab cases only (about 1 min)
    python bench/bench_affine_lift.py --models /tmp/castle/autocal/colmap/incremental/sparse/0 \\
        /tmp/castle_final/strecha-castle-P19/autocal/colmap/incremental/sparse/0   # + COLMAP models (castle)

Per case, the affine stage exactly as ``colmap-autocal upgrade MODEL`` feeds it
(stratified/upgrade.py: the model's tracks, the robust projective bundle adjustment
and its outliers dropped, chirality frames with the input frame's delta, the modulus
pairs of the camera groups, determinant view scaling at the Chebyshev centre), then
the search twice on the same frames: ``relaxation="paper"`` ((21) at every node, the
code before this bench) and ``"residual"`` (stratified/residual_relaxation.py, (21)
where d nears 0).  Printed: the root lower bound (after the root's bounds
tightening), the lower bound after 100 nodes, nodes, seconds and conic solves to
certify (epsilon 1e-7 absolute, 120 s limit), the optimum found, and the peak memory
of the search (tracemalloc, Python and numpy allocations, in a separate untimed run of
at most ``--memory-nodes`` nodes); then the ratios.

Cases:
* ``--models``: COLMAP models (folders), e.g. the castle-P19 photos' (real tracks) or
  sample_scenes/robot_arm's from ``colmap-autocal run`` (COLMAP's own tracks);
* ``robot_arm lab``, ``corner lab``: the sample scenes' true cameras seeing points on
  their planes (testing/sample_models.py; 28 and 48 degree lenses, planar targets);
* ``facade``: made here, truth known (fx = fy = 1200 on 640 x 480, a 30 degree lens):
  12 cameras at a distance of 40 from a nearly planar facade (20 x 10 x 0.5), in
  random directions within 25 degrees of its normal, looking at it with small jitter:
  narrow and near-planar.  Its true plane is (0, 0, 0, 1) in the input frame (points
  of size 10); the angle of the found plane's 4-vector from it is printed.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
import tracemalloc
from pathlib import Path

import numpy as np

from colmap_autocal.io.model import Observations, observations_from_reconstruction, read_model
from colmap_autocal.projective.chirality import input_frame_delta, quasi_affine_frames
from colmap_autocal.projective.outliers import restrict_observations
from colmap_autocal.projective.reconstruction import projective_reconstruction
from colmap_autocal.stratified.affine import affine_upgrade
from colmap_autocal.stratified.groups import camera_groups, modulus_pairs
from colmap_autocal.stratified.upgrade import UpgradeOptions
from colmap_autocal.testing.render import look_at
from colmap_autocal.testing.sample_models import sample_scene_model

ROOT = Path(__file__).resolve().parents[1]


def facade(seed: int = 0, views: int = 12, points: int = 150, noise_px: float = 0.5) -> Observations:
    """Cameras within 25 degrees of a nearly planar facade's normal, with a 30 degree lens (module docstring)."""
    rng = np.random.default_rng(seed)
    K = np.array([[1200.0, 0.0, 320.0], [0.0, 1200.0, 240.0], [0.0, 0.0, 1.0]])
    xyz = np.column_stack([rng.uniform(-10, 10, points), rng.uniform(-5, 5, points), rng.uniform(-0.25, 0.25, points)])
    tilt, azimuth = np.radians(25.0) * np.sqrt(rng.uniform(0.0, 1.0, views)), rng.uniform(0.0, 2.0 * math.pi, views)
    directions = np.column_stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
    poses = np.array([look_at(40.0 * d, rng.normal(0.0, 1.0, 3), up=(0.0, -1.0, 0.0)) for d in directions])
    in_camera = np.einsum("mij,nj->mni", poses[:, :, :3], xyz) + poses[:, None, :, 3]
    uvw = in_camera @ K.T
    xy = (uvw[..., :2] / uvw[..., 2:]).reshape(-1, 2) + rng.normal(0.0, noise_px, (views * points, 2))
    return Observations(
        image_ids=np.arange(1, views + 1), image_names=tuple(f"image{i:03d}.png" for i in range(views)),
        camera_ids=np.ones(views, dtype=np.int64), image_sizes=np.tile([640, 480], (views, 1)),
        point_ids=np.arange(1, points + 1), obs_image=np.repeat(np.arange(views), points),
        obs_point=np.tile(np.arange(points), views), obs_xy=xy, cam_from_world=poses,
        K=np.tile(K, (views, 1, 1)), points_xyz=xyz,
    )


def affine_input(observations: Observations):
    """(projective reconstruction, frames, pairs) as stratified/upgrade.py builds them for the affine stage."""
    options = UpgradeOptions()
    projective = projective_reconstruction(observations)
    observations = restrict_observations(observations, projective.outliers)
    groups = camera_groups(observations, options.single_camera, options.group_by, options.image_path)
    frames = quasi_affine_frames(projective, point_subset=options.chirality_points, delta=input_frame_delta(projective))
    return projective, frames, modulus_pairs(groups)


def search(inputs, relaxation: str, max_seconds: float):
    projective, frames, pairs = inputs
    result = affine_upgrade(projective, frames, pairs=pairs, max_seconds=max_seconds, relaxation=relaxation)
    history = result.history
    after_100 = next((state for state in history if state.nodes >= 100), history[-1])
    return result, history[0].lower_bound, after_100


def peak_memory(inputs, relaxation: str, nodes: int) -> int:
    """Peak bytes allocated by a search of at most ``nodes`` nodes (tracemalloc slows it: not timed)."""
    projective, frames, pairs = inputs
    tracemalloc.start()
    affine_upgrade(projective, frames, pairs=pairs, max_nodes=nodes, relaxation=relaxation)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def plane_angle_deg(plane: np.ndarray) -> float:
    """Angle between the plane's normal direction (the 4-vector) and (0, 0, 0, 1)."""
    return math.degrees(math.acos(min(1.0, abs(plane[3]) / np.linalg.norm(plane))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="*", default=[], help="COLMAP model folders (real tracks)")
    parser.add_argument("--max-seconds", type=float, default=120.0)
    parser.add_argument("--memory-nodes", type=int, default=60, help="nodes of the (untimed) memory run")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the table says what stopped each search
    cases = [(f"model {m}"[-34:], lambda m=m: read_model(Path(m), single_camera=False)) for m in args.models]
    cases += [
        ("robot_arm lab", lambda: observations_from_reconstruction(sample_scene_model(ROOT / "sample_scenes/robot_arm"))),
        ("corner lab", lambda: observations_from_reconstruction(sample_scene_model(ROOT / "sample_scenes/corner"))),
        ("facade", facade),
    ]
    print(f"{'case':<34} {'relaxation':<9} | {'root LB':>10} {'LB@100':>10} {'upper':>10} | {'nodes':>6} {'s':>6} "
          f"{'solves':>6} cert | {'peak MB':>7} | plane")
    start = time.perf_counter()
    for name, load in cases:
        clock = time.perf_counter()
        observations = load()
        inputs = affine_input(observations)
        prepared = time.perf_counter() - clock
        rows = {}
        for relaxation in ("paper", "residual"):
            result, root, after_100 = search(inputs, relaxation, args.max_seconds)
            peak = peak_memory(inputs, relaxation, min(result.nodes, args.memory_nodes))
            rows[relaxation] = result
            angle = plane_angle_deg(result.plane_at_infinity_input)
            print(f"{name:<34} {relaxation:<9} | {root:10.3e} {after_100.lower_bound:10.3e} {result.upper_bound:10.3e} | "
                  f"{result.nodes:6d} {result.seconds:6.2f} {result.conic_solves:6d} {'yes' if result.certified else 'NO ':<4}"
                  f"| {peak / 2**20:7.1f} | {angle:.4f} deg from (0,0,0,1)", flush=True)
        old, new = rows["paper"], rows["residual"]
        same = np.linalg.norm(old.plane_at_infinity_input - new.plane_at_infinity_input)
        print(f"{'':<34} {'ratio':<9} | nodes {new.nodes / old.nodes:.3f}, seconds {new.seconds / old.seconds:.3f}, "
              f"solves {new.conic_solves / old.conic_solves:.3f}; upper bounds differ by "
              f"{new.upper_bound - old.upper_bound:+.2e}, planes by {same:.1e} (inputs {prepared:.1f} s)", flush=True)
    print(f"\n(total {time.perf_counter() - start:.0f} s; 2 shared cores: times are upper figures)")


if __name__ == "__main__":
    main()

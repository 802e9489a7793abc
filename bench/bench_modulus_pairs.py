"""The affine objective over the paper's view pairs (each with the first) against every pair, on synthetic scenes.

    nice python bench/bench_modulus_pairs.py [--seeds 8] [--views 10] [--noise 0.1]

Wrong-intrinsics models (truth f 1000 px, principal point (530, 400), 150 points in every
view, noise in percent of the image), upgraded with ``modulus_pairs`` "first" and "all" in
the same run: the certified K's focal error (the larger of fx's and fy's, percent) and
principal point distance (px), the affine stage's seconds and nodes, per seed and as means
and medians, with the time ratio.  About 1 min for 8 seeds on 2 shared cores.
"""

from __future__ import annotations

import argparse

import numpy as np

from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.stratified.upgrade import UpgradeOptions, upgrade_observations
from colmap_autocal.testing.synthetic import wrong_intrinsics_model

CHOICES = ("first", "all")


def errors(K: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(focal error %, principal point distance px) of K against the truth."""
    focal = 100 * max(abs(K[0, 0] / truth[0, 0] - 1), abs(K[1, 1] / truth[1, 1] - 1))
    return focal, float(np.hypot(*(K[:2, 2] - truth[:2, 2])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--noise", type=float, default=0.1, help="noise, percent of the image")
    args = parser.parse_args()
    rows: dict[str, list] = {which: [] for which in CHOICES}
    for seed in range(args.seeds):
        model, scene = wrong_intrinsics_model(args.views, args.noise, seed=seed, num_points=150,
                                              principal_point_true=(530, 400))
        observations = observations_from_reconstruction(model)
        for which in CHOICES:
            result = upgrade_observations(observations, UpgradeOptions(modulus_pairs=which, affine_max_seconds=60))
            focal, pp = errors(result.K_certified, scene.K)
            rows[which].append((focal, pp, result.affine.seconds, result.affine.nodes, result.affine.certified))
            print(f"seed {seed} {which:5s}: focal {focal:.3f} %  pp {pp:5.2f} px  affine {result.affine.seconds:5.2f} s "
                  f"{result.affine.nodes} nodes  certified {result.affine.certified}", flush=True)
    for which in CHOICES:
        v = np.array(rows[which], float)
        print(f"{which:5s}: focal mean {v[:, 0].mean():.3f} % median {np.median(v[:, 0]):.3f} %; pp mean {v[:, 1].mean():.2f} "
              f"median {np.median(v[:, 1]):.2f} px; affine mean {v[:, 2].mean():.2f} s, {v[:, 3].mean():.1f} nodes; "
              f"certified {int(v[:, 4].sum())}/{len(v)}")
    ratio = np.mean([r[2] for r in rows["all"]]) / np.mean([r[2] for r in rows["first"]])
    print(f"affine time, all pairs / the paper's: {ratio:.2f}x")


if __name__ == "__main__":
    main()

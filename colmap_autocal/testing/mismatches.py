"""Wrong two-view matches of repeated structure, for the track selection's tests (projective/tracks.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from colmap_autocal.io.model import Observations, observations_from_reconstruction
from colmap_autocal.testing.synthetic import SyntheticScene, project, wrong_intrinsics_model


def with_repeated_structure_matches(
    num_views: int, noise_percent: float, seed: int, num_points: int, num_pairs: int, shift: np.ndarray,
) -> tuple[Observations, Observations, SyntheticScene]:
    """(observations with wrong two-view tracks, the same without them, the true scene).

    A :func:`wrong_intrinsics_model` of ``num_points + num_pairs`` points; each of the last
    ``num_pairs`` keeps two of its views, chosen at random, and the second one sees the
    true point moved by ``shift`` (3,) (world units: the next window of a facade), with the
    scene's pixel noise.  The clean observations are the first ``num_points`` tracks alone.
    """
    model, scene = wrong_intrinsics_model(num_views, noise_percent, seed=seed, num_points=num_points + num_pairs)
    observations = observations_from_reconstruction(model)
    rng = np.random.default_rng(seed + 1000)
    keep = np.ones(len(observations.obs_image), bool)
    xy = observations.obs_xy.copy()
    for j in range(num_points, num_points + num_pairs):
        rows = np.flatnonzero(observations.obs_point == j)
        first, second = rng.choice(rows, 2, replace=False)
        keep[np.setdiff1d(rows, [first, second])] = False
        moved = (scene.points[j] + np.asarray(shift, float))[None]
        xy[second] = project(scene.K, scene.cam_from_world[observations.obs_image[second]], moved)[0][0]
        xy[second] += rng.normal(0.0, scene.noise_pixels, 2)
    mismatched = replace(observations, obs_image=observations.obs_image[keep], obs_point=observations.obs_point[keep],
                         obs_xy=xy[keep])
    clean_rows = observations.obs_point < num_points
    clean = replace(
        observations, point_ids=observations.point_ids[:num_points], points_xyz=observations.points_xyz[:num_points],
        obs_image=observations.obs_image[clean_rows], obs_point=observations.obs_point[clean_rows],
        obs_xy=observations.obs_xy[clean_rows])
    return mismatched, clean, scene

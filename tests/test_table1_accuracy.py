"""Issue 4: at 0.1 % noise and 10 views the whole pipeline stays within 3x of Table 1's row.

Ten seeded Table 1 scenes (seeds 0..9, as bench/bench_tables.py), each upgraded by the
whole pipeline at the paper's epsilons, no bundle adjustment, and bundle-adjusted from
the truth for the maximum-likelihood (ML) K, the floor of what the data allow.

Noise convention.  The paper gives its noise as a "percentage in image coordinates" with
K = I.  Of the readings in colmap_autocal.testing.synthetic.noise_scale, only "rms" (std = sigma %
of the RMS of the exact image coordinates) gives an ML floor at the paper's row (ML / paper
about 0.8 for Delta f, 1.0 for Delta uv on these scenes); with "image" (half the image
side) the paper's row lies 5.7x / 7.1x below the ML floor and with "projections" (their
half extent) 2.5x / 3.1x below, which no estimator reaches on average.  The Table 1 check
uses "rms"; the ML check is convention-free (both errors scale with the noise).  Table 2
would rather point to "projections" (bench/bench_tables.py docstring): the paper's scenes
differ from ours in more than the noise definition.  Measured here (seeds 0..9): Delta f,
Delta uv, Delta s 1.7x, 2.9x, 0.7x the paper's row; Delta f, Delta uv 2.1x, 2.7x the ML
floor.  With unit-norm cameras in (13) (the previous default) Delta uv was ~3.6x the row.
"""

import numpy as np
import pycolmap
import pytest

from colmap_autocal.stratified.upgrade import UpgradeOptions, bundle_adjust_model, upgrade_observations
from colmap_autocal.testing.metrics import delta_f, delta_s, delta_uv, normalized_intrinsics
from colmap_autocal.testing.synthetic import random_scene

SIGMA, VIEWS, TRIALS = 0.1, 10, 10
PAPER_ROW = {"df": 3.07e-4, "duv": 2.73e-4, "ds": 2.91e-4}  # Table 1, sigma 0.1 %, m = 10
FACTOR = 3.0  # the "within 3x"


@pytest.fixture(scope="module")
def trials():
    rows = []
    for seed in range(TRIALS):
        scene = random_scene(VIEWS, SIGMA, seed=seed, noise_reference="rms")
        result = upgrade_observations(scene.observations, UpgradeOptions(bundle_adjust=False, camera_model="free"))  # Table 1
        K = normalized_intrinsics(result.K_certified, scene.image_size)
        ml = bundle_adjust_model(pycolmap.Reconstruction(scene.reconstruction), refine_distortion=False)
        K_ml = normalized_intrinsics(ml.K_after, scene.image_size)
        rows.append(
            {
                "certified": result.certified,
                "df": delta_f(K, scene.K_normalized),
                "duv": delta_uv(K, scene.K_normalized),
                "ds": delta_s(K, scene.K_normalized),
                "ml_df": delta_f(K_ml, scene.K_normalized),
                "ml_duv": delta_uv(K_ml, scene.K_normalized),
            }
        )
    return {key: np.array([row[key] for row in rows]) for key in rows[0]}


def test_every_trial_is_certified(trials):
    assert np.all(trials["certified"])


def test_rms_convention_puts_the_ml_floor_at_the_papers_row(trials):
    """Why "rms": the data's floor must not lie above the paper's figures."""
    for key in ("df", "duv"):
        ratio = trials[f"ml_{key}"].mean() / PAPER_ROW[key]
        assert 0.5 <= ratio <= 2.0, (key, ratio)


@pytest.mark.parametrize("key", ["df", "duv", "ds"])
def test_within_3x_of_table1(trials, key):
    mean = trials[key].mean()
    assert mean <= FACTOR * PAPER_ROW[key], f"mean {key} {mean:.3g} is {mean / PAPER_ROW[key]:.2f}x the paper's row"


@pytest.mark.parametrize("key", ["df", "duv"])
def test_within_3x_of_maximum_likelihood(trials, key):
    """Convention-free: the same scenes' ML K (skew fixed at zero, so no Delta s floor)."""
    mean, floor = trials[key].mean(), trials[f"ml_{key}"].mean()
    assert mean <= FACTOR * floor, f"mean {key} {mean:.3g} is {mean / floor:.2f}x the ML floor {floor:.3g}"


@pytest.mark.parametrize("reference", ["projections", "rms"])
def test_noise_reference_only_rescales_the_noise(reference):
    base = random_scene(VIEWS, 1.0, seed=3)
    scene = random_scene(VIEWS, 1.0, seed=3, noise_reference=reference)
    exact = random_scene(VIEWS, 0.0, seed=3).observations_normalized
    scale = np.max(np.abs(exact)) if reference == "projections" else np.sqrt(np.mean(exact**2))
    assert np.allclose(scene.cam_from_world, base.cam_from_world) and np.allclose(scene.points, base.points)
    assert scene.noise_normalized == pytest.approx(0.01 * scale)
    # same random draws, scaled: the noise itself is the default's times the scale
    assert np.allclose(scene.observations_normalized - exact, scale * (base.observations_normalized - exact))
    with pytest.raises(ValueError, match="noise_reference"):
        random_scene(VIEWS, 1.0, seed=3, noise_reference="pixels")

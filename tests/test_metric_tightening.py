"""Root bound tightening of the metric stage on a subset of the views first (stratified/metric.py, tightening_stages)."""

import numpy as np
from test_metric import IMAGE, K_TRUE, feasible_samples, homographies, random_box

from colmap_autocal.stratified import metric
from colmap_autocal.stratified.diac_relaxation import DiacRelaxation
from colmap_autocal.stratified.intrinsics import (
    IntrinsicsBounds,
    diac_box,
    diac_matrix,
    diac_min_eigenvalue,
    diac_vector,
    normalize_intrinsics,
)
from colmap_autocal.stratified.metric import diac_objective, metric_upgrade, normalize_homographies, tightening_stages


def test_stages_are_a_spread_subset_then_all_views():
    first, whole = tightening_stages(400, 25)
    assert len(first) == 25 and np.all(np.diff(first) > 0) and first[0] == 0 and first[-1] == 399
    assert np.array_equal(whole, np.arange(400))
    assert [len(s) for s in tightening_stages(49, 25)] == [49]
    assert [len(s) for s in tightening_stages(50, 25)] == [25, 50]
    assert [len(s) for s in tightening_stages(1000, 25)] == [25, 250, 1000]
    assert [len(s) for s in tightening_stages(499, 25)] == [25, 499]


def test_subset_tightening_keeps_every_point_of_the_whole_objective_below_the_cap():
    """f_S <= f: a box tightened over 8 of 40 views, capped on the whole (24), keeps every omega under the cap."""
    rng = np.random.default_rng(3)
    bounds = IntrinsicsBounds(fx=(500, 3000), fy=(500, 3000))
    lower, upper = diac_box(bounds, IMAGE)
    eps = diac_min_eigenvalue(bounds, IMAGE)
    H = normalize_homographies(homographies(rng, 40, noise=1e-2))
    Kn = normalize_intrinsics(K_TRUE, IMAGE)
    lo, hi = random_box(rng, diac_vector(Kn @ Kn.T), lower, upper, 0.05)
    samples = feasible_samples(rng, lo, hi, eps, 400)
    values = np.array([diac_objective(diac_matrix(w), H) for w in samples])
    cap = np.quantile(values, 0.2)
    subset = tightening_stages(40, 8)[0]
    new_lo, new_hi, _ = DiacRelaxation(H[subset], eps).tighten(lo, hi, cap)
    assert np.any(new_hi - new_lo < 0.9 * (hi - lo)), "tightening did nothing"
    kept = samples[values <= cap]
    assert len(kept) > 50
    assert np.all(kept >= new_lo) and np.all(kept <= new_hi)


def test_the_subset_stage_finds_the_same_certified_optimum(monkeypatch):
    rng = np.random.default_rng(5)
    K = np.array([[1000.0, 0.0, 540.0], [0.0, 1000.0, 370.0], [0.0, 0.0, 1.0]])
    H = homographies(rng, 60, K=K, noise=1e-3)
    staged = metric_upgrade(H, IMAGE, max_nodes=50)
    monkeypatch.setattr(metric, "TIGHTENING_FIRST_VIEWS", 10**6)  # every round over all 60 views
    whole = metric_upgrade(H, IMAGE, max_nodes=50)
    assert staged.certified and whole.certified
    assert abs(staged.upper_bound - whole.upper_bound) <= 1e-5
    assert staged.lower_bound <= whole.upper_bound and whole.lower_bound <= staged.upper_bound
    np.testing.assert_allclose(staged.K, whole.K, atol=0.05)
    assert abs(staged.K[0, 0] / 1000.0 - 1.0) < 0.01

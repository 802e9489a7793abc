"""The hand-eye branch and bound on synthetic ball scenes with known X (Sect. 7.1 protocol, reduced)."""

import numpy as np
import pytest

from colmap_autocal.handeye.algorithms import FeasibilityProblem
from colmap_autocal.handeye.baselines import opencv_baselines, solution_residual
from colmap_autocal.handeye.calibrate import calibrate_hand_eye
from colmap_autocal.handeye.geometry import rotation_from_vector, vector_from_rotation
from colmap_autocal.handeye.motions import build_handeye_data
from colmap_autocal.handeye.search import projected_seconds_left, solve_branch_and_bound
from colmap_autocal.testing.handeye_scenes import MOTION_OFFSET, ball_scene


def _data(scene, **options):
    return build_handeye_data(
        scene.base_from_gripper, scene.cam_from_world, scene.K, scene.obs_pose, scene.obs_point, scene.obs_xy,
        consecutive=True, **options,
    )


def _at_the_truth(fov_level, noise, n_points, seed):
    """A ball scene's data and feasibility problem, with the true X as (R_X, alpha, t') and its residual."""
    scene = ball_scene(fov_level, noise, n_points=n_points, seed=seed)
    data = _data(scene)
    problem = FeasibilityProblem(data)
    truth = scene.cam_from_gripper
    eps, _ = solution_residual(data, truth)
    alpha = vector_from_rotation(truth[:3, :3])
    t_prime = -truth[:3, :3].T @ truth[:3, 3] / problem.unit
    return data, problem, truth, eps, alpha, t_prime


def _errors(x, truth):
    cos = (np.trace(x[:3, :3].T @ truth[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1))), float(np.linalg.norm(x[:3, 3] - truth[:3, 3]))


@pytest.mark.parametrize("noise", [1e-3, 5e-4])
def test_relaxation_never_rejects_a_cube_holding_the_true_rotation(noise):
    """Problem 5 is a relaxation: at eps = the true X's residual, every cube containing R_X is feasible."""
    _, problem, _, eps, alpha, t_prime = _at_the_truth(1, noise, 60, seed=11)
    rng = np.random.default_rng(0)
    decided = 0
    for sigma in (0.1, 0.03, 0.01, 3e-3, 1e-3):
        offsets = rng.uniform(-sigma, sigma, size=(12, 3))
        outcomes = problem.test_batch(alpha + offsets, sigma, eps * (1 + 1e-9), np.tile(t_prime, (12, 1)))
        assert all(o.feasible for o in outcomes), sigma
        decided += sum(o.constraints > 0 for o in outcomes)
        # A cube far from R_X is rejected once the cubes are small.
        if sigma <= 0.01:
            far = problem.test_batch(alpha[None] + 20 * sigma, sigma, eps)
            assert not far[0].feasible
    assert decided > 30  # the LPs were built, not skipped


def test_relaxation_keeps_every_cube_holding_any_chiral_point_at_its_residual():
    """For (R, t') anywhere in a cube (R off-centre), the cube is feasible at eps = residual(R, t')."""
    _, problem, _, _, alpha, t_true = _at_the_truth(2, 5e-4, 50, seed=12)
    rng = np.random.default_rng(1)
    tested = 0
    for sigma in (0.05, 0.01, 2e-3):
        for _ in range(8):
            point = alpha + rng.normal(scale=2 * sigma, size=3)
            t_prime = t_true + rng.normal(scale=0.02, size=3)
            eps, chiral = problem.residuals(rotation_from_vector(point), t_prime)
            if not chiral or eps >= np.pi / 2:
                continue
            center = point + rng.uniform(-sigma, sigma, 3)
            assert problem.test(center, sigma, eps * (1 + 1e-9), t_prime).feasible
            assert problem.test(center, sigma, eps * (1 + 1e-9)).feasible  # through the LP, no hint
            tested += 1
    assert tested >= 16


def _best_baseline(data):
    return min(opencv_baselines(data), key=lambda b: b.residual_linf_rad).cam_from_gripper


@pytest.mark.parametrize("noise, seed", [(1e-3, 21), (1e-4, 22), (0.0, 23)])
def test_search_in_a_prior_cube_matches_the_ground_truth(noise, seed):
    """Paper's ball scene (100 points, 10 poses, 9 motions); the search covers a cube of half-side 0.1 rad
    holding R_X off-centre, so that the test stays fast.

    At every noise level the solution's residual is at most the true X's (it is the optimum of
    Problem 1, the truth is one feasible point).  The accuracy targets (0.1 degree, 1% of the
    500 mm motions) are checked at noise 1e-4: at 1e-3 the L-inf optimum itself lies 0.1-0.5
    degree from the truth in this scene (bench/bench_handeye.py prints the figures).
    """
    scene = ball_scene(0, noise, seed=seed)
    data = _data(scene)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    rng = np.random.default_rng(seed)
    center = vector_from_rotation(truth[:3, :3]) + rng.uniform(-0.05, 0.05, 3)
    result = solve_branch_and_bound(
        data, initial=_best_baseline(data), sigma_min=0.0125, workers=1, root_center=center, root_half_side=0.1,
        lower_bound=False,
    )
    # Without the lower bound nothing is proven but for noise-free data (residual below the 1e-6 floor).
    assert result.stopped_by == "sigma_min" and result.certified == (noise == 0)
    rotation_error, translation_error = _errors(result.cam_from_gripper, truth)
    residual, chiral = solution_residual(data, result.cam_from_gripper)
    assert chiral
    assert residual == pytest.approx(result.residual_linf_rad, abs=1e-12)
    assert residual <= true_residual + 1e-9
    if noise == 0:
        assert residual < 1e-9
        assert rotation_error < 1e-5 and translation_error < 1e-6 * MOTION_OFFSET
    elif noise <= 1e-4:
        assert rotation_error < 0.1
        assert translation_error < 0.01 * MOTION_OFFSET


def test_search_without_a_starting_point_finds_candidates_itself():
    scene = ball_scene(0, 3e-4, n_points=30, n_poses=5, seed=24)
    data = _data(scene)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    center = vector_from_rotation(truth[:3, :3]) + 0.03
    result = solve_branch_and_bound(
        data, initial=None, sigma_min=0.02, workers=1, root_center=center, root_half_side=0.1, lower_bound=False
    )
    assert result.initial_residual_rad == pytest.approx(np.pi / 2)
    assert result.residual_linf_rad <= true_residual + 1e-9


def test_full_search_from_all_rotations_reaches_sigma_min_and_lower_bound_is_valid():
    """Algorithm 3 over [-pi, pi]^3 with a very coarse sigma_min (speed): levels pi .. pi/8, the cubes
    meeting the ball B_pi only; the proven lower bound is below the optimum.  Cubes of half-side pi/8
    cannot refute any eps (lower bound 0), so the gap is not closed and the result is not certified."""
    scene = ball_scene(0, 5e-4, n_points=30, n_poses=5, seed=31)
    data = _data(scene)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    result = calibrate_hand_eye(data, sigma_min=0.3, workers=1, baselines=True)
    assert result.stopped_by == "sigma_min" and not result.certified
    assert "gap not closed" in result.stop_reason
    assert len(result.baselines) == 5
    assert result.residual_linf_rad <= true_residual + 1e-9
    assert result.residual_linf_rad <= min(b.residual_linf_rad for b in result.baselines) + 1e-12
    assert 0.0 <= result.lower_bound_rad <= result.residual_linf_rad
    # Algorithm 3 tests the levels above sigma_min only: pi/16 < 0.3 is where it stops.
    assert [level.sigma for level in result.levels] == pytest.approx([np.pi / 2**k for k in range(4)])
    assert [level.cubes for level in result.levels] == [1, 8, 64, 408]
    assert result.nodes == sum(level.cubes for level in result.levels)
    assert _errors(result.cam_from_gripper, truth)[0] < 0.5


def test_limits_give_an_uncertified_result():
    scene = ball_scene(0, 5e-4, n_points=20, n_poses=4, seed=41)
    data = _data(scene)
    result = calibrate_hand_eye(data, workers=1, max_nodes=200)
    assert not result.certified and result.stopped_by == "node_limit"
    assert result.lower_bound_rad == 0.0
    assert "node_limit" in result.stop_reason


def test_batch_verdicts_do_not_depend_on_hints_or_batching():
    """Skipping LPs (a hint or a neighbour's t' satisfying all rows) never changes a verdict; the vectorized
    geometry (cross maps, per-motion residuals) matches epipolar_residuals at the centres."""
    _, problem, _, eps, alpha, t_true = _at_the_truth(1, 5e-4, 60, seed=13)
    rng = np.random.default_rng(2)
    lps_saved = 0
    for sigma in (0.02, 4e-3, 1e-3):
        centers = alpha + rng.uniform(-6 * sigma, 6 * sigma, size=(24, 3))
        alone = [problem.test(c, sigma, eps) for c in centers]
        batch = problem.test_batch(centers, sigma, eps, np.tile(t_true, (len(centers), 1)))
        assert [o.feasible for o in alone] == [o.feasible for o in batch]
        assert [o.pretest_rejected for o in alone] == [o.pretest_rejected for o in batch]
        lps_saved += sum(o.lp_solved for o in alone) - sum(o.lp_solved for o in batch)
        for center, outcome in zip(centers, batch):
            if outcome.t_prime is not None and np.isfinite(outcome.residual):
                residual, chiral = problem.residuals(rotation_from_vector(center), outcome.t_prime)
                assert chiral and residual == pytest.approx(outcome.residual, abs=1e-12)
    assert lps_saved > 0


@pytest.mark.parametrize("sigma_min, stop", [(0.008, "sigma_min"), (0.002, "no_cube_left")])
def test_lower_bound_is_below_the_optimum_of_a_small_full_search(sigma_min, stop):
    """The certificate's lower bound (cubes refuted at an eps are not retested below it) stays below the optimum,
    itself at most the true X's residual; a search with the true X as the start cannot end above it.  Stopped at
    sigma_min the bound comes from lower_bound.py's subdivision; with the queue emptied (cubes are pruned at the
    residual less the tolerance) it is that pruning eps, without a lower-bound LP."""
    scene = ball_scene(0, 5e-3, n_points=30, n_poses=5, seed=32)
    data = _data(scene)
    truth = scene.cam_from_gripper
    true_residual, _ = solution_residual(data, truth)
    center = vector_from_rotation(truth[:3, :3]) + 0.01
    result = solve_branch_and_bound(
        data, initial=truth, sigma_min=sigma_min, workers=1, root_center=center, root_half_side=0.03
    )
    assert result.stopped_by == stop
    assert 0.0 < result.lower_bound_rad <= result.residual_linf_rad <= true_residual + 1e-12
    assert result.certified == (result.gap_rad <= result.gap_tolerance_rad)
    assert (result.lower_bound_lps > 0) == (stop == "sigma_min")
    if stop == "no_cube_left":
        assert result.residual_linf_rad - result.lower_bound_rad == pytest.approx(result.gap_tolerance_rad, rel=1e-6)


def _pairs_from_base(c_hat, delta, base):
    """Partners k of base j meeting Inequalities 2-3: angle(c_j, +-c_k) > d_j + d_k (computed here from scratch)."""
    angle = np.arccos(np.clip(np.abs(c_hat @ c_hat[base]), 0.0, 1.0))
    ok = angle > delta[base] + delta
    ok[base] = False
    return int(ok.sum())


def test_narrow_fov_fan_end_bases_add_constraints_and_keep_the_true_rotation():
    """With a 24 degree field of view the widest-aperture base of Sect. 5.3 can sit inside the narrow fan
    of epipolar normals and meet no partner although pairs exist; the fan-end bases give the LP rows
    there, and no cube holding the true R_X is rejected at its residual."""
    from colmap_autocal.handeye.geometry import camera_motions, gamma_bound

    data, problem, truth, eps, alpha, t_prime = _at_the_truth(6, 5e-4, 60, seed=21)  # FOV level 6: 24 degrees
    r_a = camera_motions(truth[:3, :3], data.rotation_b)
    starved = None
    for sigma in (0.1, 0.07, 0.05, 0.035, 0.025, 0.018):
        widest, ends = 0, 0
        for i in range(data.num_motions):
            m = data.motion == i
            c = np.cross(data.v[m], data.u[m] @ r_a[i].T)
            sin_phi = np.linalg.norm(c, axis=1)
            delta = eps + gamma_bound(np.arcsin(np.clip(sin_phi, 0, 1)), data.beta_norm[i], sigma)
            delta = np.where(delta < np.pi / 2, delta, np.inf)  # unusable: no band
            c_hat = c / sin_phi[:, None]
            widest += _pairs_from_base(c_hat, delta, int(np.argmax(np.where(np.isfinite(delta), sin_phi, -1))))
            ends += max(_pairs_from_base(c_hat, delta, k) for k in np.flatnonzero(np.isfinite(delta))) if np.isfinite(delta).any() else 0
        if widest == 0 and ends > 0:
            starved = sigma
            break
    assert starved is not None, "the scene should have a cube size where only off-centre bases meet partners"
    outcome = problem.test(alpha, starved, eps * (1 + 1e-9), t_prime)
    assert outcome.feasible and outcome.constraints > 0
    rng = np.random.default_rng(3)
    for sigma in (starved, starved / 2, starved / 8, 2e-3):
        offsets = rng.uniform(-sigma, sigma, size=(16, 3))
        outcomes = problem.test_batch(alpha + offsets, sigma, eps * (1 + 1e-9), np.full((16, 3), np.nan))
        assert all(o.feasible for o in outcomes), sigma


def test_progress_follows_each_level_and_its_projection_ends_at_zero():
    """The progress callback sees every level in order, every cube of it, a non-increasing eps; at the last
    cube of the last level the projected time left is 0."""
    scene = ball_scene(0, 5e-4, n_points=30, n_poses=5, seed=31)
    data = _data(scene)
    states = []
    result = solve_branch_and_bound(data, initial=_best_baseline(data), sigma_min=0.3, workers=1, lower_bound=False,
                                    progress=states.append)
    last_of_level = {}
    for state in states:
        last_of_level[state.sigma] = state
    assert list(last_of_level) == [level.sigma for level in result.levels]
    assert [s.level_done for s in last_of_level.values()] == [level.cubes for level in result.levels]
    assert all(s.level_cubes == level.cubes for s, level in zip(last_of_level.values(), result.levels))
    eps = [s.eps for s in states]
    assert all(a >= b for a, b in zip(eps, eps[1:])) and eps[-1] >= result.residual_linf_rad - 1e-12
    seconds = [s.seconds for s in states]
    assert all(a <= b for a, b in zip(seconds, seconds[1:]))
    assert states[-1].projected_seconds == 0.0


def test_projected_time_left_grows_each_level_by_eight_times_the_survival_rate():
    # 10 of 20 cubes in 2 s (0.2 s each), half feasible: 10 cubes left (2 s), then 80 cubes at half-side 0.5
    # (16 s), 320 at 0.25 (64 s); 0.125 is below sigma_min 0.2, not tested.
    assert projected_seconds_left(2.0, 10, 20, 5, 1.0, 0.2) == pytest.approx(82.0)
    assert projected_seconds_left(2.0, 20, 20, 0, 1.0, 0.2) == 0.0
    assert projected_seconds_left(0.0, 0, 20, 0, 1.0, 0.2) == float("inf")

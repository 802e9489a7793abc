"""Chirality: signs, quasi-affine frames and the box on the plane at infinity vs known truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from colmap_autocal.errors import AutocalError
from colmap_autocal.io.model import observations_from_reconstruction
from colmap_autocal.projective.chirality import (
    depth_signs,
    input_frame_delta,
    quasi_affine_frames,
    select_points,
    signed_centres,
)
from colmap_autocal.projective.reconstruction import point_homography, projective_reconstruction
from colmap_autocal.testing.synthetic import grid_scene, random_scene, wrong_intrinsics_model


def true_plane(reconstruction, scene) -> np.ndarray:
    """The true plane at infinity in the reconstruction's frame: H^-T (0,0,0,1), H fitted on the points."""
    X_true = np.hstack([scene.points, np.ones((scene.num_points, 1))])
    H = point_homography(X_true, reconstruction.points)
    return np.linalg.solve(H.T, [0.0, 0.0, 0.0, 1.0])


def frames_containing(frames, pi) -> list[int]:
    return [f.delta for f in frames if f.contains(f.plane_in_frame(pi))]


def test_signed_centres_are_the_4x4_minors():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(6, 3, 4))
    C = signed_centres(P)
    np.testing.assert_allclose(np.einsum("mij,mj->mi", P, C), 0.0, atol=1e-12)
    for _ in range(5):
        a = rng.normal(size=4)
        dets = [np.linalg.det(np.vstack([P[i], a])) for i in range(6)]
        np.testing.assert_allclose(C @ a, dets, rtol=1e-10)
    # A metric camera K[R|t] (det K > 0): last entry det(KR) > 0, centre -R^T t.
    scene = random_scene(3, 0.0, seed=1)
    pose = scene.cam_from_world[2]
    C = signed_centres((scene.K_normalized @ pose)[None])[0]
    assert C[3] > 0
    np.testing.assert_allclose(C[:3] / C[3], -pose[:, :3].T @ pose[:, 3], atol=1e-9)


def test_depth_signs_undo_random_sign_flips():
    scene = random_scene(6, 0.1, seed=2)
    rec = projective_reconstruction(scene.observations)
    rng = np.random.default_rng(3)
    cam_flip = rng.choice([-1.0, 1.0], size=rec.num_images)
    pt_flip = rng.choice([-1.0, 1.0], size=rec.num_points)
    flipped = dataclasses.replace(
        rec, cameras=rec.cameras * cam_flip[:, None, None], points=rec.points * pt_flip[:, None]
    )
    s, t = depth_signs(flipped)
    # Up to the one global sign, the flips are undone (the model's depths were positive).
    np.testing.assert_array_equal(s * cam_flip, np.full(rec.num_images, s[0] * cam_flip[0]))
    np.testing.assert_array_equal(t * pt_flip, np.full(rec.num_points, s[0] * cam_flip[0]))
    # The frames do not depend on the flips: the true plane stays inside.
    pi = true_plane(rec, scene)
    assert frames_containing(quasi_affine_frames(flipped), pi) == frames_containing(quasi_affine_frames(rec), pi)
    assert len(frames_containing(quasi_affine_frames(rec), pi)) == 1


SETTINGS = [  # (generator, views, noise %, seeds); bench/bench_projective.py sweeps 50 seeds of all
    (random_scene, 5, 1.0, 50),  # few views: both deltas often feasible
    (grid_scene, 10, 1.0, 10),
    (random_scene, 10, 0.0, 3),
]


@pytest.mark.parametrize("generator, num_views, noise_percent, num_seeds", SETTINGS)
def test_true_plane_inside_the_chirality_box(generator, num_views, noise_percent, num_seeds):
    both_feasible = 0
    for seed in range(num_seeds):
        scene = generator(num_views, noise_percent, seed)
        rec = projective_reconstruction(scene.observations)
        pi = true_plane(rec, scene)
        frames = quasi_affine_frames(rec)
        both_feasible += len(frames) == 2
        inside = frames_containing(frames, pi)
        # Exactly one delta's polytope holds the truth, and it is the one the
        # quasi-affine input frame (a COLMAP-like model) designates.
        assert inside == [input_frame_delta(rec)], f"seed {seed}"
        for frame in frames:
            widths = frame.box_upper - frame.box_lower
            assert np.all(np.isfinite(widths)) and np.all(widths > 0)
            # The centring keeps the plane off the origin: v_4 > 0 on the whole polytope.
            assert np.all(frame.inequalities[:, 3] == 1.0)
            np.testing.assert_allclose(frame.inequalities[:, :3].mean(axis=0), 0.0, atol=1e-9)
    if generator is grid_scene:
        # Grid cameras all sit in one octant: the opposite sign is feasible too.
        assert both_feasible > num_seeds // 2


def test_point_subsets_and_the_camera_centres_alone():
    scene = random_scene(10, 1.0, seed=5)
    rec = projective_reconstruction(scene.observations)
    pi = true_plane(rec, scene)
    subset = select_points(rec, 12)
    assert len(subset) == 12 and len(np.unique(subset)) == 12
    np.testing.assert_array_equal(select_points(rec, "all"), np.arange(rec.num_points))
    assert len(select_points(rec, None)) == 0
    for point_subset in ("all", None, 12, np.arange(0, 100, 7)):
        frames = quasi_affine_frames(rec, point_subset=point_subset)
        delta = input_frame_delta(rec)
        (frame,) = [f for f in frames if f.delta == delta]
        assert frame.contains(frame.plane_in_frame(pi)), point_subset
        assert len(frame.inequalities) == rec.num_images + len(select_points(rec, point_subset))
    # Fewer constraints, larger polytope: planes inside the all-points polytope
    # (sampled in its box) lie inside the centres-only one, compared in the projective frame.
    full = [f for f in quasi_affine_frames(rec, point_subset="all") if f.delta == delta][0]
    centres_only = [f for f in quasi_affine_frames(rec, point_subset=None) if f.delta == delta][0]
    rng = np.random.default_rng(0)
    samples = rng.uniform(full.box_lower, full.box_upper, size=(2000, 3))
    inside = samples[np.all(np.hstack([samples, np.ones((2000, 1))]) @ full.inequalities.T > 0, axis=1)]
    assert len(inside) > 20
    for v in inside:
        plane = full.H_qa.T @ np.append(v, 1.0)
        assert centres_only.contains(centres_only.plane_in_frame(plane), tolerance=1e-9)
    assert np.prod(centres_only.box_upper - centres_only.box_lower) > 0


def test_plane_maps_round_trip():
    scene = random_scene(6, 0.1, seed=8)
    rec = projective_reconstruction(scene.observations)
    frame = quasi_affine_frames(rec)[0]
    v = 0.5 * (frame.box_lower + frame.box_upper)
    p = frame.plane_in_projective_frame(v)
    np.testing.assert_allclose(frame.plane_in_frame(np.append(p, 1.0)), v, atol=1e-10)
    # Sect. 6.4: p_i = h_i^T v / h_4^T v with h_i the columns of H_qa.
    h = frame.H_qa
    vv = np.append(v, 1.0)
    np.testing.assert_allclose(p, [h[:, i] @ vv / (h[:, 3] @ vv) for i in range(3)], atol=1e-12)


def test_too_few_constraints_give_an_unbounded_box():
    scene = random_scene(3, 0.1, seed=0)
    rec = projective_reconstruction(scene.observations)
    # Three camera centres span a plane: the polytope is a slab, unbounded.
    with pytest.raises(AutocalError, match="unbounded"):
        quasi_affine_frames(rec, point_subset=None)
    assert quasi_affine_frames(rec, point_subset="all")


def test_corrupted_reconstruction_has_no_quasi_affine_frame():
    scene = random_scene(6, 0.1, seed=4)
    rec = projective_reconstruction(scene.observations)
    points = rec.points.copy()
    # Slide point 0 along camera 0's ray (its image there is unchanged) until it
    # lies behind camera 1: no signs make all its depths positive.
    c0 = np.linalg.svd(rec.cameras[0])[2][-1]
    w1 = rec.cameras[1, 2] @ points[0]
    points[0] = points[0] - 2.0 * w1 / (rec.cameras[1, 2] @ c0) * c0
    corrupted = dataclasses.replace(rec, points=points)
    with pytest.raises(AutocalError, match="no quasi-affine frame"):
        quasi_affine_frames(corrupted)


def test_input_frame_delta_of_a_wrong_intrinsics_colmap_model():
    model, scene = wrong_intrinsics_model(8, 0.1, seed=2)
    rec = projective_reconstruction(observations_from_reconstruction(model))
    pi = true_plane(rec, scene)
    delta = input_frame_delta(rec)
    frames = quasi_affine_frames(rec)
    assert frames_containing(frames, pi) == [delta]
    (frame,) = quasi_affine_frames(rec, delta=delta)
    assert frame.delta == delta
    # The COLMAP frame's own plane (0,0,0,1) lies in the polytope too.
    own = np.linalg.solve(rec.from_input.T, [0.0, 0.0, 0.0, 1.0])
    assert frame.contains(frame.plane_in_frame(own))


def test_centres_alone_give_one_frame():
    """Without points delta is void: -pi satisfies the delta = -1 centre inequalities iff pi the +1 ones."""
    scene = random_scene(10, 0.1, seed=0)
    rec = projective_reconstruction(scene.observations)
    pi = true_plane(rec, scene)
    frames = quasi_affine_frames(rec, point_subset=None)
    assert [f.delta for f in frames] == [1]
    assert frames[0].contains(frames[0].plane_in_frame(pi))
    (negative,) = quasi_affine_frames(rec, point_subset=None, delta=-1)
    v = negative.plane_in_frame(pi)  # pi mapped and divided by its (negative) last entry: -pi
    assert negative.contains(v)

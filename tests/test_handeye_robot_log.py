"""Robot logs: every format gives the same poses; bad logs give one clear AutocalError naming file and line."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.calibrate import match_log_to_model
from colmap_autocal.handeye.robot_log import read_robot_log, timestamp_from_name

HEADER = "image_name,tx,ty,tz,qw,qx,qy,qz\n"


def _poses(n=4, seed=0):
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    out[:, :3, 3] = rng.normal(scale=500, size=(n, 3))
    return out


def _csv_rows(names, poses):
    rows = []
    for name, m in zip(names, poses):
        x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
        rows.append(f"{name},{m[0, 3]:.17g},{m[1, 3]:.17g},{m[2, 3]:.17g},{w:.17g},{x:.17g},{y:.17g},{z:.17g}\n")
    return rows


NAMES = ("a.png", "b.png", "c.png", "d.png")


def test_csv_json_and_tum_give_the_same_poses(tmp_path):
    poses = _poses()
    csv_path = tmp_path / "log.csv"
    csv_path.write_text(HEADER + "# a comment\n" + "".join(_csv_rows(NAMES, poses)))
    json_path = tmp_path / "log.json"
    json_path.write_text(json.dumps({n: m.tolist() for n, m in zip(NAMES, poses)}))
    json_list = tmp_path / "list.json"
    json_list.write_text(json.dumps([{"image_name": n, "base_from_gripper": m.tolist()} for n, m in zip(NAMES, poses)]))
    stamps = (100.0, 100.5, 101.0, 101.5)
    tum = tmp_path / "traj.tum"
    lines = []
    for s, m in zip(stamps, poses):
        x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
        lines.append(f"{s + 0.004} {m[0, 3]:.17g} {m[1, 3]:.17g} {m[2, 3]:.17g} {x:.17g} {y:.17g} {z:.17g} {w:.17g}\n")
    tum.write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(reversed(lines)))
    image_names = tuple(f"{s:.6f}.png" for s in stamps) + ("999.0.png",)
    for log in (read_robot_log(csv_path), read_robot_log(json_path), read_robot_log(json_list)):
        assert log.image_names == NAMES
        assert np.allclose(log.base_from_gripper, poses, atol=1e-9)
    log = read_robot_log(tum, image_names=image_names)
    assert log.image_names == image_names[:4]  # the image far from every row gets no pose
    assert np.allclose(log.base_from_gripper, poses, atol=1e-9)


def test_timestamps_from_names():
    assert timestamp_from_name("1305031102.175304.png") == pytest.approx(1305031102.175304)
    assert timestamp_from_name("images/1700000000123456789.jpg") == pytest.approx(1700000000.123456789)
    assert timestamp_from_name("frame_0001.png") is None


def test_small_quaternion_error_is_normalized_large_one_is_refused(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text(HEADER + "a.png,1,2,3,1.0004,0,0,0\n")
    assert np.allclose(read_robot_log(path).base_from_gripper[0][:3, :3], np.eye(3))
    path.write_text(HEADER + "a.png,1,2,3,1,0,0,0\nb.png,1,2,3,0.9,0.1,0,0\n")
    with pytest.raises(AutocalError, match=r"log\.csv: line 3: quaternion norm"):
        read_robot_log(path)


@pytest.mark.parametrize(
    "body, message",
    [
        ("a.png,1,2,3,1,0,0\n", r"line 2: malformed row, 7 fields"),
        ("a.png,1,2,x,1,0,0,0\n", r"line 2: malformed row, expected numbers"),
        ("a.png,1,2,nan,1,0,0,0\n", r"line 2: malformed row, non-finite"),
        ("a.png,1,2,3,1,0,0,0\nb.png,0,0,0,1,0,0,0\na.png,1,2,3,1,0,0,0\n", r"'a.png' appears twice \(line 2 and line 4\)"),
    ],
)
def test_bad_csv_rows(tmp_path, body, message):
    path = tmp_path / "log.csv"
    path.write_text(HEADER + body)
    with pytest.raises(AutocalError, match=message) as info:
        read_robot_log(path)
    assert str(path) in str(info.value)


def test_bad_header_bad_matrix_unknown_format(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("name,x,y,z,qw,qx,qy,qz\n")
    with pytest.raises(AutocalError, match="line 1: expected the header"):
        read_robot_log(path)
    bad = tmp_path / "log.json"
    m = np.eye(4)
    m[0, 0] = 2
    bad.write_text(json.dumps({"a.png": m.tolist()}))
    with pytest.raises(AutocalError, match="entry 'a.png': the rotation block is not a rotation"):
        read_robot_log(bad)
    other = tmp_path / "log.xml"
    other.write_text("<x/>")
    with pytest.raises(AutocalError, match="unknown robot log format"):
        read_robot_log(other)
    with pytest.raises(AutocalError, match="no such robot log"):
        read_robot_log(tmp_path / "missing.csv")


def test_log_image_missing_from_the_model_and_too_few_matches(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text(HEADER + "".join(_csv_rows(NAMES, _poses())))
    log = read_robot_log(path)
    with pytest.raises(AutocalError, match=r"1 image\(s\) of the robot log are not in the model: 'd.png' \(line 5\)"):
        match_log_to_model(log, ("a.png", "b.png", "c.png", "e.png"))
    rows, images = match_log_to_model(log, ("c.png", "b.png", "a.png", "e.png"), skip_unknown=True)
    assert rows.tolist() == [0, 1, 2] and images.tolist() == [2, 1, 0]
    with pytest.raises(AutocalError, match=r"only 2 image\(s\) have both"):
        match_log_to_model(log, ("a.png", "b.png"), skip_unknown=True)


def test_yaml_log_needs_pyyaml_or_reads_like_json(tmp_path):
    path = tmp_path / "log.yaml"
    path.write_text("a.png: [[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]\n")
    try:
        import yaml  # noqa: F401
    except ImportError:
        with pytest.raises(AutocalError, match="reading YAML needs PyYAML"):
            read_robot_log(path)
    else:
        log = read_robot_log(path)
        assert log.image_names == ("a.png",) and np.allclose(log.base_from_gripper[0][:3, 3], [1, 2, 3])


def _transform_yaml(m, indent):
    x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
    pad = " " * indent
    return (f"{pad}translation:\n{pad}  x: {m[0, 3]:.17g}\n{pad}  y: {m[1, 3]:.17g}\n{pad}  z: {m[2, 3]:.17g}\n"
            f"{pad}rotation:\n{pad}  x: {x:.17g}\n{pad}  y: {y:.17g}\n{pad}  z: {z:.17g}\n{pad}  w: {w:.17g}\n")


def test_easy_handeye_and_moveit_samples_give_the_poses_of_the_csv(tmp_path):
    poses = _poses()
    csv_path = tmp_path / "log.csv"
    csv_path.write_text(HEADER + "".join(_csv_rows(NAMES, poses)))
    expected = read_robot_log(csv_path)
    tracking = _poses(seed=1)
    # easy_handeye2 (.samples, "tracking") under its parameters; easy_handeye (ROS 1, "optical") as a bare list.
    eh2 = "parameters:\n  name: demo\n  calibration_type: eye_in_hand\nsamples:\n" + "".join(
        "- robot:\n" + _transform_yaml(m, 4) + "  tracking:\n" + _transform_yaml(t, 4) for m, t in zip(poses, tracking)
    )
    eh1 = "".join("- robot:\n" + _transform_yaml(m, 4) + "  optical:\n" + _transform_yaml(t, 4) for m, t in zip(poses, tracking))
    moveit = "".join(
        f"- effector_wrt_world: [{', '.join(f'{v:.17g}' for v in m.ravel())}]\n"
        f"  object_wrt_sensor: [{', '.join(f'{v:.17g}' for v in t.ravel())}]\n"
        for m, t in zip(poses, tracking)
    )
    shuffled = (NAMES[2], NAMES[0], NAMES[3], NAMES[1])  # sample k is the k-th image in name order
    for name, text in (("easy_handeye2.samples.yaml", eh2), ("easy_handeye.yaml", eh1), ("moveit_samples.yaml", moveit)):
        path = tmp_path / name
        path.write_text(text)
        log = read_robot_log(path, image_names=shuffled)
        assert log.image_names == expected.image_names
        np.testing.assert_allclose(log.base_from_gripper, expected.base_from_gripper, atol=1e-12)
    with pytest.raises(AutocalError, match="4 samples but 3 images"):
        read_robot_log(path, image_names=NAMES[:3])
    with pytest.raises(AutocalError, match="the image names are needed"):
        read_robot_log(path)


def test_duplicate_yaml_keys_are_refused_naming_the_key(tmp_path):
    path = tmp_path / "log.yaml"
    eye = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"
    path.write_text(f"a.png: {eye}\nb.png: {eye}\na.png: {eye}\n")
    with pytest.raises(AutocalError, match=r"log\.yaml: line 3: the key 'a.png' appears twice"):
        read_robot_log(path)
    twice = "    translation: {x: 1, y: 2, z: 3, x: 4}\n    rotation: {x: 0, y: 0, z: 0, w: 1}\n"
    path.write_text("- robot:\n" + twice + "  optical:\n" + _transform_yaml(np.eye(4), 4))
    with pytest.raises(AutocalError, match="the key 'x' appears twice"):
        read_robot_log(path, image_names=("a.png",))


def _moving_capture(shift: float, seed: int = 0):
    """A robot moving smoothly through a hand-eye scene's poses (1 s apart), logged at 100 Hz on a clock
    ``shift`` ahead of the camera's, and images at ~4 Hz: (trajectory stamps, poses, image times,
    true robot poses at the images, model cam_from_world (scale 0.01, moved))."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import RotationSpline

    from colmap_autocal.testing.handeye_scenes import ball_scene

    scene = ball_scene(n_poses=10, seed=seed)
    keys = np.arange(10.0)
    rotation = RotationSpline(keys, Rotation.from_matrix(scene.base_from_gripper[:, :3, :3]))
    translation = CubicSpline(keys, scene.base_from_gripper[:, :3, 3])

    def gripper(t):
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = rotation(t).as_matrix()
        out[:, :3, 3] = translation(t)
        return out

    rng = np.random.default_rng(seed)
    log_times = np.arange(0.0, 9.0, 0.01)
    image_times = np.sort(rng.uniform(0.6, 8.4, size=30))
    truth = gripper(image_times)
    world_from_model = np.eye(4)
    world_from_model[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    cams = scene.cam_from_gripper @ np.linalg.inv(truth) @ world_from_model
    cams[:, :3, 3] *= 0.01
    return log_times + shift, gripper(log_times), image_times, truth, cams[:, :3, :]


def _write_tum(path, stamps, poses):
    rows = []
    for s, m in zip(stamps, poses):
        x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
        rows.append(f"{s:.6f} {m[0, 3]:.17g} {m[1, 3]:.17g} {m[2, 3]:.17g} {x:.17g} {y:.17g} {z:.17g} {w:.17g}\n")
    path.write_text("".join(rows))


def test_time_offset_of_a_shifted_log_is_recovered(tmp_path):
    from colmap_autocal.handeye.time_offset import read_synchronized_log

    stamps, poses, image_times, truth, cams = _moving_capture(shift=0.040)
    tum = tmp_path / "traj.tum"
    _write_tum(tum, stamps, poses)
    names = tuple(f"{t:.6f}.png" for t in image_times)
    synced = read_synchronized_log(tum, names, cams)
    estimate = synced.estimate
    assert abs(estimate.offset - 0.040) < 0.005
    assert estimate.residual < estimate.residual_at_zero / 10  # the effect, as reported
    assert synced.log.image_names == names
    np.testing.assert_allclose(synced.log.base_from_gripper[:, :3, 3], truth[:, :3, 3], atol=1.0)  # mm, of ~500 mm/s
    fixed = read_synchronized_log(tum, names, cams, time_offset=0.040)
    assert fixed.estimate is None and fixed.time_offset == 0.040
    assert not fixed.direction.looks_inverted


def test_an_inverted_log_is_detected_and_invert_reads_it(tmp_path, caplog):
    from colmap_autocal.handeye.time_offset import read_synchronized_log
    from colmap_autocal.testing.handeye_scenes import ball_scene

    scene = ball_scene(n_poses=8, seed=2, noise_rad=1e-3)
    path = tmp_path / "log.csv"
    path.write_text(HEADER + "".join(_csv_rows(scene.names, np.linalg.inv(scene.base_from_gripper))))
    synced = read_synchronized_log(path, scene.names, scene.cam_from_world)
    assert synced.direction.looks_inverted and "looks inverted" in caplog.text
    caplog.clear()
    fixed = read_synchronized_log(path, scene.names, scene.cam_from_world, invert=True)
    assert not fixed.direction.looks_inverted and "looks inverted" not in caplog.text
    np.testing.assert_allclose(fixed.log.base_from_gripper, scene.base_from_gripper, atol=1e-6)
    assert fixed.direction.residual < 1e-2 < fixed.direction.residual_inverted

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

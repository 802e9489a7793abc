"""ROS 2 bags written here with rosbags' writer read back to the poses they were written from."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.robot_log import read_robot_log
from colmap_autocal.handeye.rosbag_log import BagTopics, extract_images

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
START_NS = 1_700_000_000_000_000_000


def _header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)


def _transform(m: np.ndarray):
    x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
    return T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
        rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


def _stamped(ns, parent, child, m):
    return T["geometry_msgs/msg/TransformStamped"](header=_header(ns, parent), child_frame_id=child, transform=_transform(m))


def _pose_msg(ns, frame, m):
    x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )
    return T["geometry_msgs/msg/PoseStamped"](header=_header(ns, frame), pose=pose)


def _matrix(rng, scale=1.0):
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.normal(scale=scale, size=3)
    return m


def _write(bag, connections, messages):
    with Writer(bag, version=8) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=TS) for topic, msgtype in connections}
        for topic, ns, msg in messages:
            writer.write(conns[topic], ns, TS.serialize_cdr(msg, dict(connections)[topic]))


@pytest.fixture
def bag(tmp_path):
    """base_link -> link1 static (/tf_static), link1 -> tool0 moving (/tf, with an unrelated frame), the
    composed pose on /pose, three RGB images on /camera; returns (bag, stamps ns, base_from_tool, images)."""
    rng = np.random.default_rng(3)
    static = _matrix(rng, 0.3)
    stamps = [START_NS + k * 50_000_000 for k in range(12)]
    moving = [_matrix(rng, 0.5) for _ in stamps]
    truth = np.array([static @ m for m in moving])
    images = [rng.integers(0, 255, size=(4, 6, 3), dtype=np.uint8) for _ in range(3)]
    tf, tfm = "/tf", "tf2_msgs/msg/TFMessage"
    messages = [("/tf_static", stamps[0], T[tfm](transforms=[_stamped(stamps[0], "base_link", "link1", static)]))]
    for ns, m in zip(stamps, moving):
        other = _stamped(ns, "odom", "base_footprint", np.eye(4))
        messages.append((tf, ns, T[tfm](transforms=[other, _stamped(ns, "link1", "/tool0", m)])))
        messages.append(("/pose", ns, _pose_msg(ns, "base_link", static @ m)))
    for k, image in enumerate(images):
        ns = stamps[2 + 3 * k]
        msg = T["sensor_msgs/msg/Image"](header=_header(ns, "camera"), height=4, width=6, encoding="rgb8",
                                          is_bigendian=0, step=18, data=image.reshape(-1))
        messages.append(("/camera", ns, msg))
    connections = [("/tf", tfm), ("/tf_static", tfm), ("/pose", "geometry_msgs/msg/PoseStamped"),
                   ("/camera", "sensor_msgs/msg/Image")]
    path = tmp_path / "capture"
    _write(path, connections, messages)
    return path, stamps, truth, images


def test_tf_chain_and_pose_topic_read_back_to_the_written_poses(bag):
    path, stamps, truth, _ = bag
    names = tuple(f"{ns}.png" for ns in stamps)  # nanosecond names, as extract_images writes them
    for topics in (BagTopics(base_frame="base_link", gripper_frame="tool0"), BagTopics(pose_topic="/pose")):
        log = read_robot_log(path, image_names=names, bag=topics)
        assert log.image_names == names
        np.testing.assert_allclose(log.base_from_gripper, truth, atol=1e-9)
    # Between two messages the pose is interpolated: the midpoint of the translations.
    mid = (stamps[4] + stamps[5]) // 2
    log = read_robot_log(path, image_names=(f"{mid}.png",), bag=BagTopics(pose_topic="/pose"), max_time_offset=0.05)
    # Seconds since 1970 as floats carry ~0.2 us: the weight is 1/2 to a few 1e-6.
    np.testing.assert_allclose(log.base_from_gripper[0][:3, 3], (truth[4, :3, 3] + truth[5, :3, 3]) / 2, atol=1e-5)
    # The reverse chain is the inverse.
    back = read_robot_log(path, image_names=names, bag=BagTopics(base_frame="tool0", gripper_frame="base_link"))
    np.testing.assert_allclose(back.base_from_gripper, np.linalg.inv(truth), atol=1e-9)


def test_images_written_with_timestamp_names(bag, tmp_path):
    path, stamps, _, images = bag
    folder = tmp_path / "images"
    written = extract_images(path, "/camera", folder)
    assert sorted(written) == [f"{stamps[2 + 3 * k]}.png" for k in range(3)]
    for k, image in enumerate(images):
        got = cv2.imread(str(folder / f"{stamps[2 + 3 * k]}.png"))
        np.testing.assert_array_equal(got[:, :, ::-1], image)  # rgb8 in, OpenCV's BGR on disk
    log = read_robot_log(path, image_names=tuple(written), bag=BagTopics(base_frame="base_link", gripper_frame="tool0"))
    assert len(log) == 3


@pytest.mark.parametrize(
    "topics, message",
    [
        (BagTopics(pose_topic="/gripper_pose"), "topic '/gripper_pose' is not in the bag"),
        (BagTopics(base_frame="base_link", gripper_frame="flange"), "frame 'flange' is not in /tf or /tf_static"),
        (BagTopics(base_frame="base_link", gripper_frame="odom"), "no chain of /tf transforms joins"),
        (BagTopics(), "a bag needs a pose topic"),
    ],
)
def test_missing_topic_or_frame_is_one_named_line(bag, topics, message):
    path, stamps, _, _ = bag
    with pytest.raises(AutocalError, match=message) as info:
        read_robot_log(path, image_names=(f"{stamps[0]}.png",), bag=topics)
    assert "\n" not in str(info.value) and str(path) in str(info.value)

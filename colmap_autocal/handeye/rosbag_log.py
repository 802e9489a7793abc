"""Robot poses and images from ROS 1 (``.bag``) and ROS 2 (bag folder, ``.db3``/``.mcap``) bags, through rosbags.

No ROS install is needed.  Poses come either from a ``geometry_msgs/PoseStamped``
topic (the pose in its header frame: base_from_gripper) or from ``/tf`` and
``/tf_static`` between two named frames: the chain of transforms joining them is
composed, each moving link interpolated (trajectory.py) at the stamps of the moving
links, over the span all of them cover.  Times are the messages' header stamps.
Frame names lose a leading '/' (the tf1 habit).  Images of a ``sensor_msgs/Image``
or ``CompressedImage`` topic can be written out, named by their stamp in
nanoseconds, which robot_log.timestamp_from_name reads back.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.log_values import pose
from colmap_autocal.handeye.trajectory import Trajectory, interpolate_poses, sorted_trajectory

logger = logging.getLogger(__name__)

TF_TOPICS = ("/tf", "/tf_static")
ROS2_STORAGE_SUFFIXES = (".db3", ".mcap")
LISTED_NAMES = 8  # frames or topics named in an error message


@dataclass(frozen=True)
class BagTopics:
    """Where the poses (and images) are in a bag: a PoseStamped topic, or two tf frames."""

    pose_topic: str | None = None
    base_frame: str | None = None
    gripper_frame: str | None = None
    image_topic: str | None = None


def is_bag(path: Path) -> bool:
    """A ROS 1 bag file, a ROS 2 bag folder (metadata.yaml) or a ROS 2 storage file."""
    return path.suffix.lower() == ".bag" or (path.is_dir() and (path / "metadata.yaml").is_file()) or (
        path.suffix.lower() in ROS2_STORAGE_SUFFIXES
    )


def _bag_root(path: Path) -> Path:
    """What AnyReader opens: a ROS 2 storage file is read through its folder."""
    if not path.exists():
        raise AutocalError("no such bag", path)
    if path.suffix.lower() in ROS2_STORAGE_SUFFIXES and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def _messages(path: Path, topics: tuple[str, ...], required: tuple[str, ...]) -> Iterator[tuple[str, object]]:
    """(topic, message) of the bag's ``topics`` in bag order; a missing ``required`` topic named."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    root = _bag_root(path)
    try:
        # Older ROS 2 bags carry no message definitions: the standard ones are assumed.
        with AnyReader([root], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            present = {c.topic for c in reader.connections}
            for topic in required:
                if topic not in present:
                    listed = ", ".join(sorted(present)[:LISTED_NAMES]) or "none"
                    raise AutocalError(f"topic '{topic}' is not in the bag (its topics: {listed})", path)
            connections = [c for c in reader.connections if c.topic in topics]
            for connection, _, raw in reader.messages(connections=connections):
                yield connection.topic, reader.deserialize(raw, connection.msgtype)
    except AutocalError:
        raise
    except Exception as error:  # rosbags raises its own errors and plain ones for damaged files
        raise AutocalError(f"cannot read the bag ({type(error).__name__}: {' '.join(str(error).split())})", path) from None


def _stamp(header: object) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _stamp_ns(header: object) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _from_message(position: object, orientation: object, path: Path, where: str) -> np.ndarray:
    q = orientation
    return pose([position.x, position.y, position.z], [q.w, q.x, q.y, q.z], path, where)


def _pose_topic_trajectory(path: Path, topic: str) -> Trajectory:
    stamps, poses, where = [], [], []
    for k, (_, msg) in enumerate(_messages(path, (topic,), (topic,))):
        w = f"message {k} of {topic}"
        stamps.append(_stamp(msg.header))
        poses.append(_from_message(msg.pose.position, msg.pose.orientation, path, w))
        where.append(w)
    if not stamps:
        raise AutocalError(f"topic '{topic}' holds no messages", path)
    return sorted_trajectory(np.array(stamps), np.array(poses), where, path)


def _frame(name: str) -> str:
    return name.lstrip("/")


def _tf_edges(path: Path) -> dict[tuple[str, str], tuple[list[float], list[np.ndarray], bool]]:
    """(parent, child) -> (stamps, parent_from_child, static) over /tf and /tf_static."""
    edges: dict[tuple[str, str], tuple[list[float], list[np.ndarray], bool]] = {}
    for topic, msg in _messages(path, TF_TOPICS, ()):
        for t in msg.transforms:
            key = (_frame(t.header.frame_id), _frame(t.child_frame_id))
            where = f"{topic} {key[0]} -> {key[1]}"
            stamps, poses, _ = edges.setdefault(key, ([], [], topic == "/tf_static"))
            stamps.append(_stamp(t.header))
            poses.append(_from_message(t.transform.translation, t.transform.rotation, path, where))
    return edges


def _chain(edges: dict, base: str, gripper: str, path: Path) -> list[tuple[tuple[str, str], bool]]:
    """The edges from base to gripper, each with whether it is walked child -> parent (breadth first)."""
    neighbours: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for parent, child in edges:
        neighbours.setdefault(parent, []).append((child, (parent, child), False))
        neighbours.setdefault(child, []).append((parent, (parent, child), True))
    for frame in (base, gripper):
        if frame not in neighbours:
            listed = ", ".join(sorted(neighbours)[:LISTED_NAMES]) or "none"
            raise AutocalError(f"frame '{frame}' is not in /tf or /tf_static of the bag (its frames: {listed})", path)
    came: dict[str, tuple[str, tuple[str, str], bool] | None] = {base: None}
    queue = deque([base])
    while queue:
        frame = queue.popleft()
        for other, edge, backwards in neighbours[frame]:
            if other not in came:
                came[other] = (frame, edge, backwards)
                queue.append(other)
    if gripper not in came:
        raise AutocalError(f"no chain of /tf transforms joins the frames '{base}' and '{gripper}'", path)
    out = []
    frame = gripper
    while came[frame] is not None:
        previous, edge, backwards = came[frame]
        out.append((edge, backwards))
        frame = previous
    return out[::-1]


def _tf_trajectory(path: Path, base: str, gripper: str) -> Trajectory:
    edges = _tf_edges(path)
    chain = _chain(edges, _frame(base), _frame(gripper), path)
    moving = [np.unique(edges[e][0]) for e, _ in chain if not edges[e][2]]
    if not moving:
        raise AutocalError(f"the chain from '{base}' to '{gripper}' is all static: no trajectory", path)
    start, end = max(m[0] for m in moving), min(m[-1] for m in moving)
    times = np.unique(np.concatenate(moving))
    times = times[(times >= start) & (times <= end)]
    out = np.tile(np.eye(4), (len(times), 1, 1))
    for edge, backwards in chain:
        stamps, poses, static = edges[edge]
        if static:
            link = np.broadcast_to(poses[-1], out.shape)
        else:
            stamps_arr, first = np.unique(stamps, return_index=True)  # a transform sent twice at one stamp
            link, _, _ = interpolate_poses(stamps_arr, np.array(poses)[first], times)
        out = out @ (np.linalg.inv(link) if backwards else link)
    where = [f"/tf at {t:.9f} s" for t in times]
    logger.info("bag %s: %s -> %s through %d transforms, %d poses", path, base, gripper, len(chain), len(times))
    return sorted_trajectory(times, out, where, path)


def read_bag_trajectory(path: Path, topics: BagTopics) -> Trajectory:
    """base_from_gripper over time from a PoseStamped topic or the /tf chain of two frames (module doc)."""
    if topics.pose_topic:
        return _pose_topic_trajectory(path, topics.pose_topic)
    if topics.base_frame and topics.gripper_frame:
        return _tf_trajectory(path, topics.base_frame, topics.gripper_frame)
    raise AutocalError("a bag needs a pose topic (--pose-topic) or two tf frames (--tf-frames BASE GRIPPER)", path)


def _decode_raw(msg: object, where: str, path: Path) -> np.ndarray:
    """A sensor_msgs/Image as an 8- or 16-bit array in OpenCV's channel order (BGR)."""
    import cv2

    encoding = msg.encoding.lower()
    depth = np.uint16 if "16" in encoding else np.uint8
    channels = {"mono8": 1, "mono16": 1, "8uc1": 1, "16uc1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4,
                "8uc3": 3, "rgb16": 3, "bgr16": 3}
    if encoding not in channels:
        raise AutocalError(f"{where}: image encoding '{msg.encoding}' is not supported", path)
    dtype = np.dtype(depth).newbyteorder(">" if msg.is_bigendian else "<")
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
    pixels = rows[:, : msg.width * channels[encoding] * dtype.itemsize].copy().view(dtype)
    image = pixels.reshape(msg.height, msg.width, channels[encoding]).astype(depth)
    conversion = {"rgb8": cv2.COLOR_RGB2BGR, "rgb16": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR,
                  "bgra8": cv2.COLOR_BGRA2BGR}.get(encoding)
    return cv2.cvtColor(image, conversion) if conversion is not None else image


def extract_images(path: Path, topic: str, folder: Path) -> dict[str, float]:
    """Write the images of ``topic`` into ``folder`` as ``<stamp ns>.png`` (``.jpg`` when sent as JPEG).

    Returns image name -> stamp (seconds).  An existing file of that name is kept (a
    rerun writes nothing).
    """
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, float] = {}
    for k, (_, msg) in enumerate(_messages(path, (topic,), (topic,))):
        where = f"message {k} of {topic}"
        compressed = hasattr(msg, "format")
        data = bytes(msg.data)
        suffix = ".jpg" if compressed and data[:2] == b"\xff\xd8" else ".png"
        name = f"{_stamp_ns(msg.header)}{suffix}"
        target = folder / name
        if name in out:
            raise AutocalError(f"{where}: two images with the stamp {name[:-len(suffix)]} ns", path)
        out[name] = _stamp(msg.header)
        if target.exists():
            continue
        if compressed and suffix == ".jpg" or compressed and data[:4] == b"\x89PNG":
            target.write_bytes(data)
        elif compressed:
            raise AutocalError(f"{where}: compressed image format '{msg.format}' is neither JPEG nor PNG", path)
        elif not cv2.imwrite(str(target), _decode_raw(msg, where, path)):
            raise AutocalError(f"cannot write the image {name}", folder)
    logger.info("bag %s: %d images of %s in %s", path, len(out), topic, folder)
    return out

"""Sample files of ROS hand-eye tools, read as YAML (PyYAML), to base_from_gripper per sample.

* easy_handeye / easy_handeye2 (``.samples`` or saved YAML): a mapping with a
  ``samples`` list (or the list itself) of ``{robot: T, optical|tracking: T}``, each T
  ``{translation: {x, y, z}, rotation: {x, y, z, w}}`` (geometry_msgs/Transform); the
  ``robot`` transform is the effector in the robot base frame, base_from_gripper.
* MoveIt Calibration (``Save Samples``): a list of ``{effector_wrt_world: [16 numbers],
  object_wrt_sensor: [16 numbers]}``, row-major 4x4; ``effector_wrt_world`` is
  base_from_gripper.

These files carry no image names: sample k is the k-th image (module doc of
robot_log).  A YAML mapping with a key twice is refused naming the key, as PyYAML
would silently keep the last value.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye.log_values import check_transform, parse_floats, pose

EASY_HANDEYE_TRACKING_KEYS = ("optical", "tracking")
MOVEIT_ROBOT_KEY = "effector_wrt_world"


def load_yaml(text: str, path: Path) -> object:
    """PyYAML's safe load, refusing a mapping key given twice; every failure an AutocalError."""
    try:
        import yaml
    except ImportError:
        raise AutocalError("reading YAML needs PyYAML (pip install pyyaml); or give the log as CSV or JSON", path) from None

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):  # noqa: ANN001, ANN202 - PyYAML's signature
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                if isinstance(key, (str, int, float, bool)) and key in seen:
                    line = key_node.start_mark.line + 1
                    raise AutocalError(f"line {line}: the key '{key}' appears twice in one YAML mapping", path)
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as error:
        raise AutocalError(f"not valid YAML ({' '.join(str(error).split())})", path) from None
    except RecursionError:
        raise AutocalError("not a robot log: YAML nested too deeply", path) from None


def _sample_list(data: object) -> list | None:
    """The samples of a file in one of the formats of the module doc, or None."""
    samples = data.get("samples") if isinstance(data, Mapping) else data
    if not isinstance(samples, list) or not samples or not all(isinstance(s, Mapping) for s in samples):
        return None
    keys = set(samples[0])
    if MOVEIT_ROBOT_KEY in keys or ("robot" in keys and keys & set(EASY_HANDEYE_TRACKING_KEYS)):
        return samples
    return None


def _transform(value: object, path: Path, where: str) -> np.ndarray:
    """A geometry_msgs/Transform dict {translation: {x,y,z}, rotation: {x,y,z,w}} as 4x4."""
    try:
        t, q = value["translation"], value["rotation"]
        fields = [t["x"], t["y"], t["z"], q["w"], q["x"], q["y"], q["z"]]
    except (KeyError, TypeError):
        raise AutocalError(f"{where}: expected {{translation: {{x, y, z}}, rotation: {{x, y, z, w}}}}", path) from None
    values = parse_floats([str(f) for f in fields], path, where)
    return pose(values[:3], values[3:], path, where)


def _moveit_matrix(value: object, path: Path, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 16:
        raise AutocalError(f"{where}: expected {MOVEIT_ROBOT_KEY} as 16 numbers (a row-major 4x4)", path)
    return check_transform(np.reshape(parse_floats([str(v) for v in value], path, where), (4, 4)), path, where)


def sample_poses(data: object, path: Path) -> list[tuple[str, np.ndarray]] | None:
    """(where, base_from_gripper) of each sample in file order, or None when ``data`` is no sample file."""
    samples = _sample_list(data)
    if samples is None:
        return None
    out = []
    for k, sample in enumerate(samples):
        where = f"sample {k}"
        if MOVEIT_ROBOT_KEY in sample:
            out.append((where, _moveit_matrix(sample[MOVEIT_ROBOT_KEY], path, f"{where} {MOVEIT_ROBOT_KEY}")))
        elif "robot" in sample:
            out.append((where, _transform(sample["robot"], path, f"{where} robot")))
        else:
            raise AutocalError(f"{where}: no robot pose ('robot' or '{MOVEIT_ROBOT_KEY}')", path)
    return out

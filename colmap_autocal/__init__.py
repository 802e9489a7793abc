"""colmap-autocal: globally optimal stratified self-calibration and hand-eye calibration for COLMAP models.

>>> import pycolmap, colmap_autocal
>>> result = colmap_autocal.upgrade(pycolmap.Reconstruction("sparse/0"))  # doctest: +SKIP
>>> result.K, result.affine.certified, result.metric.certified  # doctest: +SKIP
"""

import importlib.metadata

from colmap_autocal.api import calibrate_hand_eye, run_scene, upgrade
from colmap_autocal.errors import AutocalError
from colmap_autocal.handeye import CalibrationResult
from colmap_autocal.pipeline.scene import SceneOptions, SceneResult
from colmap_autocal.stratified.intrinsics import IntrinsicsBounds
from colmap_autocal.stratified.upgrade import UpgradeOptions, UpgradeResult

__version__ = importlib.metadata.version("colmap-autocal")

__all__ = [
    "AutocalError",
    "CalibrationResult",
    "IntrinsicsBounds",
    "SceneOptions",
    "SceneResult",
    "UpgradeOptions",
    "UpgradeResult",
    "calibrate_hand_eye",
    "run_scene",
    "upgrade",
]

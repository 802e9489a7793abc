"""Globally optimal hand-eye calibration (Heller, Havlena and Pajdla) from a COLMAP model and a robot log."""

from colmap_autocal.handeye.baselines import BaselineResult, opencv_baselines
from colmap_autocal.handeye.calibrate import (
    CalibrationResult,
    ModelHandEyeData,
    calibrate_hand_eye,
    handeye_data_from_model,
    match_log_to_model,
    report,
    tracks_from_observations,
)
from colmap_autocal.handeye.motions import HandEyeData, build_handeye_data
from colmap_autocal.handeye.refine import RefinedResult, Tracks, bundle_refine_hand_eye, refine_hand_eye
from colmap_autocal.handeye.robot_log import RobotLog, read_robot_log, read_timestamps
from colmap_autocal.handeye.search import HandEyeResult, solve_branch_and_bound

__all__ = [
    "BaselineResult",
    "CalibrationResult",
    "HandEyeData",
    "HandEyeResult",
    "ModelHandEyeData",
    "RefinedResult",
    "RobotLog",
    "Tracks",
    "build_handeye_data",
    "bundle_refine_hand_eye",
    "calibrate_hand_eye",
    "handeye_data_from_model",
    "match_log_to_model",
    "opencv_baselines",
    "read_robot_log",
    "read_timestamps",
    "refine_hand_eye",
    "report",
    "solve_branch_and_bound",
    "tracks_from_observations",
]

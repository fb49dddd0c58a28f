"""Camera-to-robot calibration on any camera and robot (Thesis 3.3, 4.3.5, 5.5.2, 7.2).

:mod:`~flexfence.calibration.procedure` holds the procedures, which take a frame
source and a :class:`~flexfence.calibration.interfaces.CalibrationRobot`;
:mod:`~flexfence.calibration.simulated` and :mod:`~flexfence.calibration.tcp` are
implementations of the robot side.
"""

from flexfence.calibration.interfaces import CalibrationRobot
from flexfence.calibration.procedure import (
    AUTO_FRAMES_PER_POSE,
    CALIBRATION_POSITIONS_M,
    CANDIDATE_POSITIONS_M,
    HOME_JOINTS_DEG,
    MAX_RESIDUAL_M,
    MIN_AUTO_POSES,
    REFINE_POSES,
    TOOL_MARKER_RADIUS_M,
    CalibrationResult,
    Method,
    PoseCandidate,
    auto,
    base_circle_px,
    calibration_poses,
    finish,
    marker_visibility,
    refinement_poses,
    three_point,
)

__all__ = [
    "AUTO_FRAMES_PER_POSE",
    "CALIBRATION_POSITIONS_M",
    "CANDIDATE_POSITIONS_M",
    "HOME_JOINTS_DEG",
    "MAX_RESIDUAL_M",
    "MIN_AUTO_POSES",
    "REFINE_POSES",
    "TOOL_MARKER_RADIUS_M",
    "CalibrationResult",
    "CalibrationRobot",
    "Method",
    "PoseCandidate",
    "auto",
    "base_circle_px",
    "calibration_poses",
    "finish",
    "marker_visibility",
    "refinement_poses",
    "three_point",
]

"""How far a calibration is from the simulated cell's true transform (scoring, not calibrating)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.calibration.procedure import CalibrationResult, Method, base_circle_px
from flexfence.calibration.simulated import calibrate_simulated_cell
from flexfence.geometry.calibration_file import save_calibration, workspace_grid_m
from flexfence.geometry.transforms import apply_transform, invert_transform, transform_error
from flexfence.robot import kinematics

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CalibrationScore:
    """A calibration against the truth.

    Attributes
    ----------
    error_mm: distance of the solved camera origin from the true one.
    error_deg: rotation angle between the solved and the true transform.
    workspace_error_mm: largest error of a mapped point in the work space
        (floor to 2 m, x -1.5..1.8 m, y -1.9..1.9 m); the calibration's own
        ``predicted_error_m`` bounds it without the truth.
    true_base_centre_rc, true_base_radius_px: the base circle from the true transform.
    base_centre_error_px, base_radius_error_px: the solved base circle against it.
    """

    error_mm: float
    error_deg: float
    workspace_error_mm: float
    true_base_centre_rc: tuple[float, float]
    true_base_radius_px: float
    base_centre_error_px: float
    base_radius_error_px: float


def score_calibration(
    result: CalibrationResult, T_robot_camera_true: FloatArray, arm: kinematics.ArmModel
) -> CalibrationScore:
    """Compare ``result`` with the true transform (4, 4) of the simulated camera."""
    error_m, error_deg = transform_error(result.T_robot_camera, T_robot_camera_true)
    centre, radius = base_circle_px(result.camera, T_robot_camera_true, arm)
    return CalibrationScore(
        error_mm=error_m * 1e3,
        error_deg=error_deg,
        workspace_error_mm=workspace_error_m(result.T_robot_camera, T_robot_camera_true) * 1e3,
        true_base_centre_rc=centre,
        true_base_radius_px=radius,
        base_centre_error_px=float(np.hypot(*np.subtract(result.base_centre_rc, centre))),
        base_radius_error_px=abs(result.base_radius_px - radius),
    )


def workspace_error_m(T_estimate: FloatArray, T_true: FloatArray) -> float:
    """Largest distance (m) between where the two transforms put the same camera point,
    over the work-space grid the calibration's predicted error covers
    (:func:`~flexfence.geometry.calibration_file.workspace_grid_m`: the cell's floor,
    x -1.5..1.8 m, y -1.9..1.9 m, up to 2 m)."""
    robot_points = workspace_grid_m()
    camera_points = apply_transform(invert_transform(T_true), robot_points)
    mapped = apply_transform(T_estimate, camera_points)
    return float(np.max(np.linalg.norm(mapped - robot_points, axis=1)))


@dataclass(frozen=True)
class SimulatedCalibration:
    """A calibration of the simulated cell, its score, and where it was written."""

    result: CalibrationResult
    score: CalibrationScore
    out_path: Path | None

    def to_json(self) -> dict[str, object]:
        """The keys of ``flexfence calibrate --json``: the result's, ``true_*`` and ``out_path``."""
        score = self.score
        return {
            **self.result.to_json(),
            "true_error_mm": score.error_mm,
            "true_error_deg": score.error_deg,
            "true_workspace_error_mm": score.workspace_error_mm,
            "true_base_centre_rc": list(score.true_base_centre_rc),
            "true_base_radius_px": score.true_base_radius_px,
            "base_centre_error_px": score.base_centre_error_px,
            "base_radius_error_px": score.base_radius_error_px,
            "out_path": None if self.out_path is None else str(self.out_path),
        }


def calibrate_and_score(
    method: Method,
    *,
    out_path: str | Path | None = None,
    **options: Any,
) -> SimulatedCalibration:
    """Calibrate the simulated cell (options of
    :func:`~flexfence.calibration.simulated.calibrate_simulated_cell`), score the result
    against the camera's true pose and, given ``out_path``, write the calibration file."""
    result, world = calibrate_simulated_cell(method, **options)
    camera = world.cameras[int(options.get("camera_index", 0))]
    score = score_calibration(result, camera.T_world_camera, world.arm)
    log.info(
        "truth: camera origin off by %.2f mm, rotation by %.3f deg, base centre by %.2f px",
        score.error_mm,
        score.error_deg,
        score.base_centre_error_px,
    )
    written = None
    if out_path is not None:
        written = save_calibration(result.to_record(), out_path)
        log.info("calibration written to %s", written)
    return SimulatedCalibration(result, score, written)

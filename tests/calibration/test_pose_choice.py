"""The automated calibration's second pass: poses chosen for each camera (Thesis 7.2).

Every camera of the default cell meets perception's 10 mm calibration tolerance
(``perception.calibration_error_m``) against the simulation's truth, and its own
predicted error says so without the truth. The first pass alone (tool pointing up
at generic poses, what the calibration did before it had a second pass) leaves the
oblique back-corner camera above the tolerance, and the tolerance check refuses it.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from flexfence.calibration import (
    REFINE_POSES,
    TOOL_MARKER_RADIUS_M,
    marker_visibility,
    refinement_poses,
)
from flexfence.calibration.procedure import MIN_VISIBLE_FRACTION, tool_axis_pose
from flexfence.config import CellConfig
from flexfence.evaluation.calibration_score import SimulatedCalibration, calibrate_and_score
from flexfence.frames import CameraModel
from flexfence.geometry.transforms import invert_transform
from flexfence.robot import kinematics
from flexfence.sim.camera import camera_model_from_config, look_at

TOLERANCE_M = CellConfig().perception.calibration_error_m
ARM = kinematics.default_arm()


def calibrate(camera_index: int, seed: int, **options: object) -> SimulatedCalibration:
    logging.getLogger("flexfence.calibration").setLevel(logging.ERROR)
    return calibrate_and_score(
        "auto",
        config=CellConfig(),
        seed=seed,
        camera_index=camera_index,
        **options,  # type: ignore[arg-type]
    )


def true_pose(camera_index: int) -> tuple[CameraModel, np.ndarray]:
    config = CellConfig().cameras[camera_index]
    camera = camera_model_from_config(config)
    return camera, look_at(config.position_m, config.look_at_m, config.image_up_m)


@pytest.mark.parametrize(("camera_index", "seed"), [(0, 0), (1, 0), (1, 3)])
def test_every_default_camera_meets_the_tolerance(camera_index: int, seed: int) -> None:
    calibration = calibrate(camera_index, seed)
    score, result = calibration.score, calibration.result
    assert len(result.observations) >= REFINE_POSES - 2
    assert score.error_mm < TOLERANCE_M * 1e3
    assert score.error_deg < 0.1
    assert score.workspace_error_mm < TOLERANCE_M * 1e3
    # the figure the fence checks, from the fit alone, bounds the true error and passes
    predicted_mm = result.predicted_error_m * 1e3
    assert score.workspace_error_mm <= predicted_mm < TOLERANCE_M * 1e3
    assert result.to_record().check_tolerance(TOLERANCE_M) is None


def test_the_first_pass_alone_leaves_the_oblique_camera_above_the_tolerance() -> None:
    calibration = calibrate(1, 0, refine=False)
    assert calibration.score.workspace_error_mm > TOLERANCE_M * 1e3
    record = calibration.result.to_record()
    reason = record.check_tolerance(TOLERANCE_M)
    assert reason is not None
    assert reason.startswith(
        f"calibration of cam1 refused: predicted error {record.predicted_error_m * 1e3:.1f} mm"
    )


def test_a_ball_beneath_the_wrist_is_predicted_hidden_from_above() -> None:
    camera, T_robot_camera = true_pose(0)
    T_camera_robot = invert_transform(T_robot_camera)
    position = (1.0, 0.0, 1.0)
    up = tool_axis_pose(ARM, position, (0.0, 0.0, 1.0))
    down = tool_axis_pose(ARM, position, (0.0, 0.0, -1.0))
    assert up is not None and down is not None
    seen = marker_visibility(camera, T_camera_robot, ARM, up, TOOL_MARKER_RADIUS_M)
    hidden = marker_visibility(camera, T_camera_robot, ARM, down, TOOL_MARKER_RADIUS_M)
    assert seen == pytest.approx(1.0)
    assert hidden < 0.5
    # out of the image, or too near the camera (the ball wider than the detector allows)
    behind = tool_axis_pose(ARM, (-0.9, 0.0, 1.0), (0.0, 0.0, 1.0))
    assert behind is not None
    assert marker_visibility(camera, T_camera_robot, ARM, behind, TOOL_MARKER_RADIUS_M) == 0.0
    assert marker_visibility(camera, T_camera_robot, ARM, up, 0.4) == 0.0


def test_second_pass_poses_point_the_tool_at_the_camera_and_spread() -> None:
    camera, T_robot_camera = true_pose(1)
    chosen = refinement_poses(camera, T_robot_camera, ARM, TOOL_MARKER_RADIUS_M)
    assert len(chosen) == REFINE_POSES
    centre = T_robot_camera[:3, 3]
    for pose in chosen:
        assert pose.visible_fraction >= MIN_VISIBLE_FRACTION
        T = kinematics.forward(ARM, pose.q_rad)
        np.testing.assert_allclose(T[:3, 3], pose.position_m, atol=1e-9)
        towards = (centre - pose.position_m) / np.linalg.norm(centre - pose.position_m)
        assert float(T[:3, 2] @ towards) > 0.3  # tilted towards the camera: wrist behind
    positions = np.array([p.position_m for p in chosen])
    assert np.ptp(positions[:, 2]) >= 1.0  # low and high
    assert np.ptp(positions[:, 1]) >= 1.0  # left and right
    assert np.all(np.diff([p.q_rad[0] for p in chosen]) >= 0)  # visited around the base


def test_calibrate_prints_the_predicted_error_and_says_when_it_is_too_large() -> None:
    import json

    from typer.testing import CliRunner

    from flexfence.cli import app

    runner = CliRunner()
    # three floor balls leave three degrees of freedom to judge the noise by: their
    # residuals cannot show 10 mm
    args = ["calibrate", "--method", "three-point", "--frames", "5"]
    report = json.loads(runner.invoke(app, [*args, "--json"]).stdout)
    assert report["tolerance_mm"] == pytest.approx(TOLERANCE_M * 1e3)
    assert report["predicted_error_mm"] > report["tolerance_mm"]
    assert report["within_tolerance"] is False
    text = runner.invoke(app, args).stdout
    assert "predicted error anywhere in the work space" in text
    assert "ABOVE THE TOLERANCE: calibration of cam0 refused: predicted error" in text

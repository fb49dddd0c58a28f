"""Both calibrations end to end on the simulated cell, at their default frame counts.

Done-when of issue 5: with the camera's realistic default noise, the automated
calibration (thesis 7.2) recovers the true transform within 10 mm and 0.5 deg
and the base centre within 1 px; the three-point method (thesis 5.5.2) is
reported beside it. Each run takes about 1.5 s.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flexfence.calibration import (
    CALIBRATION_POSITIONS_M,
    REFINE_POSES,
    base_circle_px,
    calibration_poses,
)
from flexfence.config import CellConfig
from flexfence.errors import CalibrationError
from flexfence.evaluation.calibration_score import calibrate_and_score
from flexfence.geometry.calibration_file import load_calibration
from flexfence.robot import kinematics
from flexfence.sim.camera import camera_model_from_config, look_at
from flexfence.sim.layout import REFERENCE_MARKERS

REQUIRED = ("rms_residual_mm", "max_residual_mm", "true_error_mm", "true_error_deg")


def run_calibration(method: str, **options: Any) -> dict[str, Any]:
    """A simulated-cell calibration, scored, as the JSON `flexfence calibrate` prints."""
    return calibrate_and_score(method, **options).to_json()  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    out = tmp_path_factory.mktemp("calibration")
    return {
        method: run_calibration(method, seed=0, out_path=out / f"{method}.json")
        for method in ("three-point", "auto")
    }


def test_auto_meets_the_done_when_figures(results: dict[str, dict[str, Any]]) -> None:
    auto = results["auto"]
    assert auto["n_points"] == REFINE_POSES
    assert auto["frames_per_point"] == 50
    assert auto["true_error_mm"] < 10.0
    assert auto["true_error_deg"] < 0.5
    assert auto["base_centre_error_px"] < 1.0
    assert auto["rms_residual_mm"] < 5.0


def test_three_point_is_reported_beside_it(results: dict[str, dict[str, Any]]) -> None:
    three = results["three-point"]
    assert three["n_points"] == 3 and three["frames_per_point"] == 500
    for key in (*REQUIRED, "base_centre_error_px", "base_radius_px"):
        assert isinstance(three[key], float)
    assert three["true_error_mm"] < 10.0
    assert three["true_error_deg"] < 0.5
    assert three["residuals_mm"][0] == pytest.approx(0.0, abs=1e-9)
    json.dumps(three)  # JSON-ready for `flexfence calibrate --json`


def test_written_file_is_what_the_runtime_loads(results: dict[str, dict[str, Any]]) -> None:
    camera = camera_model_from_config(CellConfig().cameras[0])
    for result in results.values():
        loaded = load_calibration(Path(str(result["out_path"])), camera)
        np.testing.assert_allclose(loaded.T_robot_camera, result["T_robot_camera"], atol=1e-12)
        assert list(loaded.base_centre_rc) == result["base_centre_rc"]


def test_base_circle_from_the_robot_model() -> None:
    config = CellConfig().cameras[0]
    camera = camera_model_from_config(config)
    T = look_at(config.position_m, config.look_at_m, config.image_up_m)
    arm = kinematics.default_arm()
    (_row, col), radius = base_circle_px(camera, T, arm)
    assert col == pytest.approx(88.0)  # the camera looks along the robot's x axis
    # radius: about f * r / (distance of the base top from the camera)
    distance = np.linalg.norm(np.array(config.position_m) - [0, 0, arm.base_height_m])
    assert radius == pytest.approx(camera.fx * arm.base_radius_m / distance, rel=0.1)


def test_auto_is_good_for_other_noise_seeds() -> None:
    result = run_calibration("auto", seed=7, frames=20)
    assert result["true_error_mm"] < 10.0
    assert result["true_error_deg"] < 0.5
    assert result["base_centre_error_px"] < 1.0


def test_manual_pixel_entry_of_the_reference_balls() -> None:
    """The thesis's manual aiming: the user types the pixels of the white dots."""
    config = CellConfig().cameras[0]
    camera = camera_model_from_config(config)
    T_camera_robot = np.linalg.inv(look_at(config.position_m, config.look_at_m, config.image_up_m))
    centres = np.array([m.centre_m for m in REFERENCE_MARKERS])
    nearest = centres @ T_camera_robot[:3, :3].T + T_camera_robot[:3, 3]
    pixels = [tuple(int(v) for v in camera.project(p)) for p in nearest]
    result = run_calibration("three-point", frames=50, marker_pixels=pixels)
    assert result["true_error_mm"] < 60.0  # as good as a pixel's aim allows
    with pytest.raises(CalibrationError, match="needs 3, in marker order"):
        run_calibration("three-point", frames=5, marker_pixels=pixels[:2])


def test_bad_input_is_refused_with_what_to_fix(caplog: pytest.LogCaptureFixture) -> None:
    # collinear poses: all on one line
    line = [(0.7 + 0.1 * k, 0.0, 1.4) for k in range(4)]
    with pytest.raises(CalibrationError, match=r"collinear.*span a triangle"):
        run_calibration("auto", frames=3, positions_m=line, min_poses=3)
    # too few poses where the marker is seen: the first pass needs 4, one pass alone 6
    with pytest.raises(
        CalibrationError, match=r"first pass: .*found at only 3 of 3 poses \(need 4\)"
    ):
        run_calibration("auto", frames=3, positions_m=CALIBRATION_POSITIONS_M[:3])
    with pytest.raises(CalibrationError, match=r"found at only 3 of 3 poses \(need 6\)"):
        run_calibration("auto", frames=3, positions_m=CALIBRATION_POSITIONS_M[:3], refine=False)
    with pytest.raises(CalibrationError, match="out of the robot's reach"):
        calibration_poses(kinematics.default_arm(), [(5.0, 0.0, 1.0)])
    # a marker behind the robot's own column is not found: logged and skipped
    hidden = [*CALIBRATION_POSITIONS_M[:6], (-0.7, 0.0, 1.4)]
    with caplog.at_level(logging.INFO, logger="flexfence.calibration.procedure"):
        result = run_calibration("auto", frames=3, positions_m=hidden)
    assert result["n_points"] == REFINE_POSES  # the second pass's
    assert "first pass, pose 7: tool marker not found" in caplog.text

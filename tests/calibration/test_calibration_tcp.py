"""The automated calibration against a controller it does not share state with (over TCP).

The simulated camera renders the robot where the controller on 127.0.0.1 reports
it, so the procedure sees only what a real cell would give it: frames and the
joints the controller reports after each move.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from flexfence.calibration import CALIBRATION_POSITIONS_M, CANDIDATE_POSITIONS_M, MIN_AUTO_POSES
from flexfence.calibration.tcp import ControllerRobot
from flexfence.config import RobotConfig
from flexfence.errors import CalibrationError
from flexfence.evaluation.calibration_score import calibrate_and_score
from flexfence.robot import kinematics
from flexfence.robot.client import RobotClient
from flexfence.runtime.controller_thread import ControllerThread


@pytest.fixture
def controller() -> Iterator[ControllerThread]:
    ctl = ControllerThread(robot=RobotConfig(watchdog_s=5.0, reduced_speed=False)).start()
    yield ctl
    ctl.stop()


def test_auto_calibration_over_tcp_recovers_the_camera(controller: ControllerThread) -> None:
    positions = CALIBRATION_POSITIONS_M[:6]
    with RobotClient("127.0.0.1", controller.port, control=True, reconnect=False) as client:
        calibration = calibrate_and_score(
            "auto", frames=5, positions_m=positions, robot=ControllerRobot(client)
        )
        q_end = client.read_state().q_rad
    assert len(calibration.result.observations) >= MIN_AUTO_POSES
    assert calibration.score.error_mm < 10.0
    assert calibration.score.error_deg < 0.5
    # the controller really went there: its last pose is the last calibration pose, one of
    # the second pass's candidates
    tcp_end = calibration.result.fit.points_robot_m[-1]
    np.testing.assert_allclose(
        kinematics.forward(kinematics.default_arm(), q_end)[:3, 3], tcp_end, atol=1e-6
    )
    assert np.min(np.linalg.norm(np.array(CANDIDATE_POSITIONS_M) - tcp_end, axis=1)) < 1e-3


def test_a_stop_during_calibration_aborts_it(controller: ControllerThread) -> None:
    with RobotClient("127.0.0.1", controller.port, control=True, reconnect=False) as client:
        robot = ControllerRobot(client)
        robot.move_joints(np.radians([60.0, 10.0, 0.0, 0.0, 30.0, 0.0]))
        client.stop()
        with pytest.raises(CalibrationError, match="stopped during calibration"):
            robot.wait_until_still(timeout_s=2.0)

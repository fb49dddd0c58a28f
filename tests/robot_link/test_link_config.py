"""The controller's network settings come from the cell config's robot section."""

from flexfence.config import RobotConfig
from flexfence.robot.controller_sim import ControllerSimConfig


def test_from_robot_takes_watchdog_and_client_lists() -> None:
    robot = RobotConfig(
        watchdog_ms=250.0, allowed_clients=("10.0.0.0/24",), monitor_clients=("127.0.0.2",)
    )
    config = ControllerSimConfig.from_robot(robot)
    assert config.watchdog_s == 0.25
    assert config.allowed_clients == ("10.0.0.0/24",)
    assert config.monitor_clients == ("127.0.0.2",)
    assert config.cycle_s == robot.loop_period_ms / 1000.0
    assert ControllerSimConfig.from_robot(robot, watchdog_s=1.0).watchdog_s == 1.0

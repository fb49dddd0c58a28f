"""The replay's camera, robot and clock on small recordings made in the test."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.errors import ConfigError, DataFileError, DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.robot.state import RobotState
from flexfence.sensors.devices import camera_source_kind
from flexfence.sensors.replay import (
    RecordedRobot,
    ReplayCamera,
    ReplayClock,
    ReplayData,
    load_replay,
    same_value,
)

CAMERA = CameraModel(8, 6, 5.0, 5.0, 4.0, 3.0, "cam0")


def _data(times: list[float]) -> ReplayData:
    frames = [
        Frame(np.full((6, 8), 2.0, np.float32), np.zeros((6, 8), np.uint16), t, i, "cam0")
        for i, t in enumerate(times)
    ]
    return ReplayData(cameras=[CAMERA], captures=frames)


def test_each_capture_comes_at_its_time_plus_the_latency_then_the_end_is_an_error() -> None:
    clock = ReplayClock(9.95)
    camera = ReplayCamera(_data([10.0, 10.1, 10.2]), clock, latency_s=0.05)
    assert camera.period_s == pytest.approx(0.1)
    with camera:
        for k, t in enumerate((10.0, 10.1, 10.2)):
            frame = camera.read(timeout_s=1.0)
            assert frame.seq == k
            assert clock.now() >= t + 0.05  # never before its delivery time
        assert not camera.finished.is_set()
        with pytest.raises(DeviceError, match="end of the recording after 3 frames"):
            camera.read()
    assert camera.finished.is_set() and camera.skipped == 0


def test_captures_the_replay_fell_behind_on_are_skipped() -> None:
    clock = ReplayClock(10.5)  # 0.3 s after the last capture: all of them more than a period late
    camera = ReplayCamera(_data([10.0, 10.1, 10.2]), clock, latency_s=0.05)
    with camera, pytest.raises(DeviceError, match="end of the recording after 0 frames"):
        camera.read()
    assert camera.skipped == 3


def test_a_gap_longer_than_the_timeout_is_an_error_not_a_wait() -> None:
    clock = ReplayClock(10.0)
    camera = ReplayCamera(_data([10.0, 15.0]), clock, latency_s=0.0)
    with camera:
        camera.read()
        with pytest.raises(DeviceError, match=r"no frame within 0\.05 s"):
            camera.read(timeout_s=0.05)


def _state(t_s: float) -> RobotState:
    return RobotState(t_s=t_s, q_rad=np.full(6, t_s), T_base_tcp=np.eye(4))


def test_the_recorded_robot_gives_each_state_once_at_its_time_and_keeps_the_commands() -> None:
    clock = ReplayClock(0.99)
    robot = RecordedRobot([_state(1.0), _state(1.02), _state(1.04)], clock)
    assert robot.is_connected and robot.last_error_code is None
    read = [robot.read_state() for _ in range(3)]
    assert [s.t_s for s in read] == [1.0, 1.02, 1.04]
    assert clock.now() >= 1.04
    assert read[1].q_rad.tolist() == [1.02] * 6 and read[1].phase == "IDLE"
    with pytest.raises(DeviceError, match="robot states have ended"):
        robot.read_state()
    assert not robot.is_connected
    robot.move(np.eye(4), mode="LINEAR", speed_fraction=0.5)
    robot.stop()
    assert [(c.kind, c.speed_fraction) for c in robot.sent] == [("move", 0.5), ("stop", 0.0)]
    assert robot.sent[0].mode == "LINEAR"


def test_a_gap_in_the_robot_states_is_a_lost_link_until_they_resume() -> None:
    clock = ReplayClock(1.0)
    robot = RecordedRobot([_state(1.0), _state(1.3)], clock, max_wait_s=0.1)
    robot.read_state()
    with pytest.raises(DeviceError, match="no robot state recorded for"):
        robot.read_state()
    assert not robot.is_connected
    while True:  # the loop polls again; the state comes once its time has come
        try:
            state = robot.read_state()
            break
        except DeviceError:
            continue
    assert state.t_s == 1.3 and robot.is_connected


def test_no_robot_state_in_the_recording_says_what_to_do() -> None:
    robot = RecordedRobot([], ReplayClock(0.0))
    with pytest.raises(DeviceError, match="give --robot HOST:PORT"):
        robot.read_state()


def test_unusable_recordings_are_refused_with_the_reason(tmp_path: Path) -> None:
    npz = tmp_path / "run.npz"
    npz.write_bytes(b"")
    with pytest.raises(DataFileError, match=r"needs an MCAP recording \(.mcap\)"):
        load_replay(npz)
    from mcap.writer import Writer

    empty = tmp_path / "empty.mcap"
    with open(empty, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    with pytest.raises(DataFileError, match="no camera frames"):
        load_replay(empty)


def test_every_camera_type_runs_or_is_refused_with_the_key() -> None:
    cfg = CellConfig()
    assert camera_source_kind(cfg, None) == ("simulated", None)
    assert camera_source_kind(cfg, Path("x.mcap")) == ("replay", Path("x.mcap"))
    mixed = CellConfig.model_validate(
        {"cameras": [{"id": "cam0", "type": "replay", "replay_file": "a.mcap"}, {"id": "cam1"}]}
    )
    with pytest.raises(ConfigError, match="same type, got cam0 replay, cam1 simulated"):
        camera_source_kind(mixed, None)
    both = CellConfig.model_validate(
        {
            "cameras": [
                {"id": "cam0", "type": "replay", "replay_file": "a.mcap"},
                {"id": "cam1", "type": "replay", "replay_file": "a.mcap"},
            ]
        }
    )
    assert camera_source_kind(both, None) == ("replay", Path("a.mcap"))


def test_an_unknown_camera_type_is_refused_naming_the_key(tmp_path: Path) -> None:
    from flexfence.config import load_config

    path = tmp_path / "cell.toml"
    path.write_text('[[cameras]]\nid = "cam0"\ntype = "kinect"\n')
    with pytest.raises(ConfigError, match=r"cameras.*type.*'realsense', 'ifm' or 'orbbec'"):
        load_config(path)


def test_same_value_is_exact() -> None:
    a = np.array([1.0, np.nan], np.float32)
    assert same_value(a, a.copy())
    assert not same_value(a, a.astype(np.float64))
    assert not same_value(a, np.array([1.0, 2.0], np.float32))
    assert same_value({"x": [1, float("nan")]}, {"x": [1, float("nan")]})
    assert not same_value({"x": 1}, {"y": 1})

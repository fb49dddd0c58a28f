"""The threaded runtime on the simulated cell over TCP on 127.0.0.1.

Waits here are bounded waits for an event (a fault, a reading), never asserts on
how long something took; the timing claims are tested in lock-step.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flexfence.clock import WallClock
from flexfence.config import CellConfig
from flexfence.errors import DataFileError
from flexfence.geometry.calibration_file import CalibrationRecord, save_calibration
from flexfence.perception.background import Background, save_background
from flexfence.runtime.cell_process import CellProcess
from flexfence.runtime.components import (
    acquire_background_sim,
    truth_calibration,
)
from flexfence.runtime.exchange import Entry, Exchange
from flexfence.runtime.fence import check_data_files
from flexfence.runtime.run import DataFiles, LiveRun, prepare_data_files
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.simcell import SimCell
from flexfence.runtime.watchdog import FaultEvent
from flexfence.sim.camera import camera_model_from_config
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld
from runtime.fakes import RaisingPerception, SlowingPlanner

RELAXED = RuntimeSettings(
    frame_deadline_periods=20.0, perception_deadline_periods=20.0, planner_deadline_s=2.0
)


@pytest.fixture(scope="module")
def calibration(cell: CellConfig, reach: Scenario) -> CalibrationRecord:
    return truth_calibration(SimWorld(reach, cell, seed=1))


@pytest.fixture(scope="module")
def second_camera(cell: CellConfig, reach: Scenario) -> tuple[Background, CalibrationRecord]:
    """The default cell's second camera's background and calibration (fused perception)."""
    calibration = truth_calibration(SimWorld(reach, cell, seed=1), 1)
    background = acquire_background_sim(
        reach, cell, seed=1, n_frames=20, calibration=calibration, camera_index=1
    )
    return background, calibration


@pytest.fixture
def make_run(
    cell: CellConfig,
    reach: Scenario,
    background: Background,
    calibration: CalibrationRecord,
    second_camera: tuple[Background, CalibrationRecord],
) -> Iterator[Callable[..., LiveRun]]:
    runs: list[LiveRun] = []

    def make(**kwargs: Any) -> LiveRun:
        kwargs.setdefault("data", DataFiles(background, calibration, others=[second_camera]))
        # The machine running the tests may be loaded: deadlines far beyond what these
        # tests are about (the deadline watchdogs are tested in lock-step).
        kwargs.setdefault("settings", RELAXED)
        run = LiveRun(cell, reach, seed=3, mode="off", **kwargs)
        runs.append(run)
        return run

    yield make
    for run in runs:
        run.stop()


def _sim(run: LiveRun) -> SimCell:
    """The run's simulated cell, in this process (the tests reach into it)."""
    assert isinstance(run.cell, SimCell)
    return run.cell


def _wait_for(
    exchange: Exchange, name: str, predicate: Callable[[Entry[Any]], bool], timeout_s: float
) -> Entry[Any] | None:
    """The first publication of ``name`` that satisfies ``predicate`` within ``timeout_s``."""
    found: list[Entry[Any]] = []
    event = threading.Event()

    def check(entry: Entry[Any]) -> None:
        if not found and predicate(entry):
            found.append(entry)
            event.set()

    unsubscribe = exchange.subscribe(name, check)
    latest = exchange.latest(name)
    if latest is not None:
        check(latest)
    event.wait(timeout_s)
    unsubscribe()
    return found[0] if found else None


def _fault(key: str) -> Callable[[Entry[Any]], bool]:
    def match(entry: Entry[Any]) -> bool:
        value = entry.value
        return isinstance(value, FaultEvent) and value.raised and value.key == key

    return match


def _robot_moving(run: LiveRun) -> bool:
    entry = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.moving), 10.0)
    return entry is not None


def test_runs_and_the_world_follows_the_controller(make_run: Callable[..., LiveRun]) -> None:
    run = make_run()
    run.start()
    assert _robot_moving(run)
    frame = _wait_for(run.exchange, "frame", lambda e: e.value.frame.seq >= 5, 10.0)
    assert frame is not None
    command = _wait_for(run.exchange, "command", lambda e: True, 10.0)
    assert command is not None and not command.value.stop
    assert _sim(run).core is not None
    # The camera's world shows the controller's robot: the joints it rendered are ones
    # the controller reported (within one 20 ms reading of the moving robot).
    truth = run.cell.camera.last_truth
    assert truth is not None
    readings = np.array([s.q_rad for s in run.fence.link.history()])
    gap = np.min(np.max(np.abs(readings - truth.robot_joints_rad), axis=1))
    assert gap < np.radians(1.0)
    run.stop()
    summary = run.summary()
    assert summary["frames"] >= 6
    assert summary["stop_reason_at_end"] is None
    # Stopped first: the controller got the stop before the stages and itself went down.
    core = _sim(run).core
    assert core is not None
    assert core.state.phase in ("BRAKING", "STOPPED")
    assert core.state.stop_requested_s is not None


def test_stopping_the_camera_stage_stops_the_robot(make_run: Callable[..., LiveRun]) -> None:
    run = make_run()
    run.start()
    assert _robot_moving(run)
    run.runtime.stop_stage("camera")
    entry = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.stopped), 5.0)
    assert entry is not None
    assert run.fence.supervisor.stop_reason() == "camera stage stopped"
    standing = _wait_for(
        run.exchange,
        "robot_state",
        lambda e: bool(e.value.stopped) and not e.value.moving,
        5.0,
    )
    assert standing is not None
    run.runtime.start_stage("camera")
    resumed = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.moving), 10.0)
    assert resumed is not None
    assert run.fence.supervisor.stop_reason() is None


def test_killing_the_controller_is_a_protective_stop(make_run: Callable[..., LiveRun]) -> None:
    run = make_run()
    run.start()
    assert _robot_moving(run)
    controller = _sim(run).controller
    assert controller is not None
    controller.stop()
    event = _wait_for(run.exchange, "event", _fault("link"), 5.0)
    assert event is not None
    assert "robot link lost" in event.value.reason
    assert "robot link lost" in (run.fence.supervisor.stop_reason() or "")
    command = _wait_for(run.exchange, "command", lambda e: bool(e.value.stop), 5.0)
    assert command is not None and "robot link lost" in command.value.reason


def test_a_stage_that_raises_stops_with_its_reason(
    make_run: Callable[..., LiveRun],
    cell: CellConfig,
    background: Background,
    calibration: CalibrationRecord,
) -> None:
    run = make_run()
    assert run.fence.perception is not None
    inner = run.fence.perception.perception  # the default cell's cameras, fused
    run.fence.perception.perception = RaisingPerception(inner, from_seq=8)
    run.start()
    injected = "perception stage raised ValueError: depth image out of range (injected)"
    event = _wait_for(
        run.exchange,
        "event",
        lambda e: _fault("stage:perception")(e) and e.value.reason == injected,
        10.0,
    )
    assert event is not None
    stopped = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.stopped), 5.0)
    assert stopped is not None


def test_a_background_of_another_camera_is_refused_at_start(
    make_run: Callable[..., LiveRun],
    cell: CellConfig,
    reach: Scenario,
    calibration: CalibrationRecord,
    tmp_path: Path,
) -> None:
    camera = camera_model_from_config(cell.cameras[0])
    other = CellConfig.model_validate({"cameras": [{"id": "cam9"}]})
    foreign = acquire_background_sim(reach, other, seed=1, n_frames=5)
    # The runtime refuses it: a protective stop with the reason, and no perception.
    problems = check_data_files(camera, foreign, calibration, calibration_required=False)
    assert "cam9" in problems["background"]
    run = make_run(data=DataFiles(foreign, calibration))
    assert run.fence.perception is None
    assert "background refused" in (run.fence.supervisor.stop_reason() or "")
    run.start()
    stopped = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.stopped), 5.0)
    assert stopped is not None
    assert not run.cell.camera.contacts
    # Loading it through the exchange is refused too; flexfence run then acquires anew.
    save_background(foreign, tmp_path / "background-cam0.npz")
    save_calibration(calibration, tmp_path / "calibration-cam0.json")
    exchange = Exchange()
    with pytest.raises(DataFileError, match="cam9"):
        exchange.load_background(tmp_path / "background-cam0.npz", camera, 0.0)
    small = cell.model_copy(
        update={"perception": cell.perception.model_copy(update={"background_frames": 5})}
    )
    data = prepare_data_files(exchange, small, reach, tmp_path, seed=1, clock=WallClock())
    assert any("background file refused" in n and "cam9" in n for n in data.notes)
    assert any("calibration loaded" in n for n in data.notes)
    data.background.check_camera(camera)
    latest = exchange.latest("background")  # each camera's goes through it, the last last
    assert latest is not None and latest.value is data.backgrounds[-1]


class ListRecorder:
    """A fake recorder: keeps what it is given."""

    def __init__(self) -> None:
        self.items: list[tuple[str, Any]] = []
        self.closed = False

    def write_frame(self, frame: Any) -> None:
        self.items.append(("frame", frame))

    def write_result(self, result: Any) -> None:
        self.items.append(("result", result))

    def write_robot_state(self, state: Any) -> None:
        self.items.append(("robot_state", state))

    def write_command(self, command: Any, t_s: float | None = None) -> None:
        self.items.append(("command", command))

    def write_event(self, t_s: float, kind: str, reason: str, level: Any = "info") -> None:
        self.items.append(("event", (kind, reason, level)))

    def close(self) -> None:
        self.closed = True


def test_the_recorder_stage_writes_every_product(make_run: Callable[..., LiveRun]) -> None:
    recorder = ListRecorder()
    run = make_run(recorder=recorder)
    run.start()
    assert _wait_for(run.exchange, "frame", lambda e: e.value.frame.seq >= 3, 10.0) is not None
    run.runtime.stop_stage("camera")  # a fault: an event to record
    run.stop()
    assert recorder.closed
    kinds = {kind for kind, _ in recorder.items}
    assert kinds == {"frame", "result", "robot_state", "command", "event"}
    frames = [v for kind, v in recorder.items if kind == "frame"]
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    events = [v for kind, v in recorder.items if kind == "event"]
    assert ("stopped:camera", "protective stop: camera stage stopped", "warning") in events


def test_a_person_in_the_path_stops_the_robot_in_the_world_over_tcp(
    make_run: Callable[..., LiveRun], cell: CellConfig, reach: Scenario
) -> None:
    run = make_run()
    run.fence.planner.planner = SlowingPlanner(reach, cell)
    run.start()
    slowed = _wait_for(
        run.exchange,
        "command",
        lambda e: not e.value.stop and e.value.speed_fraction < reach.robot.speed_fraction,
        20.0,
    )
    assert slowed is not None, "the robot was never slowed"
    stop = _wait_for(run.exchange, "command", lambda e: bool(e.value.stop), 20.0)
    assert stop is not None and "person" in stop.value.reason
    standing = _wait_for(
        run.exchange, "robot_state", lambda e: bool(e.value.stopped) and not e.value.moving, 5.0
    )
    assert standing is not None
    # The world's robot (the controller's motion core) stands, and the camera sees it there.
    core = _sim(run).core
    assert core is not None and not core.state.moving
    truth = run.cell.camera.last_truth
    assert truth is not None
    assert np.max(np.abs(truth.robot_joints_rad - core.state.q_rad)) < np.radians(1)
    people = truth.min_distance_robot_person()
    assert people and min(people.values()) > 0.0


def test_an_external_controller_drives_the_world(
    make_run: Callable[..., LiveRun], cell: CellConfig
) -> None:
    from flexfence.runtime.controller_thread import ControllerThread

    with ControllerThread(robot=cell.robot) as controller:
        run = make_run(robot=("127.0.0.1", controller.port))
        assert _sim(run).controller is None
        run.start()
        assert _robot_moving(run)
        assert _wait_for(run.exchange, "frame", lambda e: e.value.frame.seq >= 5, 10.0)
        truth = run.cell.camera.last_truth
        assert truth is not None
        readings = np.array([s.q_rad for s in run.fence.link.history()])
        gap = np.min(np.max(np.abs(readings - truth.robot_joints_rad), axis=1))
        assert gap < np.radians(1.0)
        run.stop()
        assert controller.core.state.stop_requested_s is not None


def test_a_camera_without_its_data_files_keeps_the_robot_stopped(
    make_run: Callable[..., LiveRun], background: Background, calibration: CalibrationRecord
) -> None:
    # The default cell's second camera perceives too: without its files, no perception.
    run = make_run(data=DataFiles(background, calibration))
    assert run.fence.perception is None
    assert "no background" in (run.fence.supervisor.stop_reason() or "")
    run.start()
    stopped = _wait_for(run.exchange, "robot_state", lambda e: bool(e.value.stopped), 5.0)
    assert stopped is not None


def test_the_live_run_fuses_both_cameras(
    make_run: Callable[..., LiveRun],
) -> None:
    from flexfence.perception.fusion import CameraFusion, FusedResult

    run = make_run()
    assert run.fence.perception is not None
    assert isinstance(run.fence.perception.perception, CameraFusion)
    run.start()
    got = _wait_for(run.exchange, "result", lambda e: e.value.result is not None, 10.0)
    assert got is not None and isinstance(got.value.result, FusedResult)
    assert got.value.result.camera_ids == ("cam0", "cam1")


def test_a_cell_in_its_own_process_feeds_the_fence_and_ends_with_it(
    make_run: Callable[..., LiveRun], caplog: pytest.LogCaptureFixture
) -> None:
    """`flexfence run`'s layout: the simulated cell (world, controller, cameras) in a
    child process; frames come through the pipe on the fence's clock, the world follows
    the controller, and stopping the run ends the child and its controller."""
    run = make_run(cell_process=True)
    assert isinstance(run.cell, CellProcess)
    run.start()
    assert _robot_moving(run)
    entry = _wait_for(run.exchange, "frame", lambda e: e.value.frame.seq >= 5, 10.0)
    assert entry is not None
    frame = entry.value.frame
    # Stamped on this process's clock (one monotonic clock for the machine).
    assert 0.0 <= WallClock().now() - frame.timestamp < 5.0
    assert len(frame.companions) == len(run.cell.camera_models) - 1
    truth = run.cell.camera.last_truth
    assert truth is not None
    readings = np.array([s.q_rad for s in run.fence.link.history()])
    gap = np.min(np.max(np.abs(readings - truth.robot_joints_rad), axis=1))
    assert gap < np.radians(1.0)
    port, pid = run.cell.port, run.cell.pid
    run.stop()
    assert run.summary()["stop_reason_at_end"] is None
    assert not _alive(pid)
    assert "killed" not in caplog.text  # it ended when told, not by force
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()


def test_the_cell_process_ends_when_the_fence_is_gone(cell: CellConfig, reach: Scenario) -> None:
    """A fence that dies without a word (its end of the pipe closes): the child ends,
    and its controller with it -- nothing keeps driving a robot nobody watches."""
    process = CellProcess(reach, cell, seed=3)
    process.start()
    pid = process.pid
    assert _alive(pid)
    conn = process._conn
    assert conn is not None
    conn.close()  # as the kernel closes it when the fence's process dies
    process._conn = None
    process._process.join(10.0)
    assert not process._process.is_alive()
    process.stop()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A child that ended but was not yet reaped still answers; ask its state.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False

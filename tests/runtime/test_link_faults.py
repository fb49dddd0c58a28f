"""Robot link faults in the runtime: a frozen or dead controller, no controller at start, a
frozen fence, a stop from another source released, faults that are news only twice
(docs/runtime.md, Watchdogs; docs/safety.md, Faults and reactions)."""

from __future__ import annotations

import logging
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from flexfence.clock import WallClock
from flexfence.config import CellConfig, RobotConfig
from flexfence.errors import DeviceError
from flexfence.frames import Frame
from flexfence.planning.command import Command
from flexfence.planning.inputs import PerceptionSnapshot
from flexfence.robot import kinematics
from flexfence.robot.client import RobotClient
from flexfence.robot.state import RobotState
from flexfence.runtime.control_loop import ControlLoop, MotionCommand
from flexfence.runtime.controller_thread import ControllerThread
from flexfence.runtime.exchange import Entry
from flexfence.runtime.fence import Fence
from flexfence.runtime.priority import request_realtime
from flexfence.runtime.run import fence_watchdog_s
from flexfence.runtime.watchdog import FaultEvent, Supervisor
from flexfence.sim.camera import camera_model_from_config

FRAME_PERIOD_S = 0.1
ARM = kinematics.default_arm()
Q_HOME = np.array([0.0, 0.3, -0.6, 0.0, 0.9, 0.0])
#: A goal 0.6 rad of the first axis away: at 5 % speed a motion of several seconds.
T_FAR = kinematics.forward(ARM, Q_HOME + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0]))


def _wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Perception:
    def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
        return PerceptionSnapshot(timestamp=frame.timestamp)


class _GoalPlanner:
    """Always the far goal at 5 % speed; a stop without a robot state."""

    latched = False
    latch_reason = ""

    def step(self, result: Any, state: RobotState | None, now_s: float) -> Command:
        if state is None or result is None:
            return Command.stop_with("no robot state or no result")
        return Command(goal=T_FAR, speed_fraction=0.05, mode="PTP", reason="work")

    def reset_contact(self, result: Any) -> bool:
        return True


class _Running:
    """A fence on threads of its own: the link's loop and a 10 fps frame source (both
    under SCHED_FIFO where permitted, as in ``flexfence run``)."""

    def __init__(self, cell: CellConfig, client: RobotClient) -> None:
        self.clock = WallClock()
        self.fence = Fence(
            camera=camera_model_from_config(cell.cameras[0]),
            client=client,
            perception=_Perception(),
            planner=_GoalPlanner(),
            clock=self.clock,
            frame_period_s=FRAME_PERIOD_S,
            max_frame_age_s=0.3,
            link_period_s=0.02,
            stop_reaction_s=0.02,
        )
        self.events: list[FaultEvent] = []
        self.fence.exchange.subscribe("event", self._event)
        self.stop_link = threading.Event()
        self.stop_frames = threading.Event()
        self._threads = [
            threading.Thread(target=self._link, daemon=True),
            threading.Thread(target=self._frames, daemon=True),
        ]

    def _event(self, entry: Entry[Any]) -> None:
        self.events.append(entry.value)

    def _link(self) -> None:
        request_realtime(10)
        self.fence.link.loop.run(self.stop_link)

    def _frames(self) -> None:
        request_realtime(10)
        d = np.full((6, 8), 3.0, np.float32)
        a = np.full((6, 8), 900, np.uint16)
        seq = 0
        next_s = self.clock.now()
        while not self.stop_frames.is_set():
            now = self.clock.now()
            seq += 1
            packet = self.fence.camera.accept(Frame(d, a, now, seq, "cam0"), now)
            result = self.fence.perceive(packet)
            if result is not None:
                self.fence.plan(result)
            next_s += FRAME_PERIOD_S
            self.stop_frames.wait(max(0.0, next_s - self.clock.now()))

    def start(self) -> _Running:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self.stop_frames.set()
        self.stop_link.set()
        self.fence.link.loop.wake()
        for t in self._threads:
            t.join(5.0)

    def raised_since(self, t_s: float) -> list[FaultEvent]:
        return [e for e in self.events if e.raised and e.t_s >= t_s]


@pytest.fixture
def robot_sim() -> Iterator[tuple[subprocess.Popen[str], int]]:
    """``flexfence robot-sim`` in a process of its own (it can be frozen and killed)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "flexfence.cli", "robot-sim", "--port", "0"],
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    port = 0
    for line in proc.stderr:
        found = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        if found:
            port = int(found.group(1))
            break
    assert port, "robot-sim did not start"
    # Keep reading its log: a full pipe would block the controller.
    drain = threading.Thread(target=proc.stderr.read, daemon=True)
    drain.start()
    yield proc, port
    if proc.poll() is None:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
    proc.wait(10)
    drain.join(5.0)
    proc.stderr.close()


# ------------------------------------------------------------------ frozen / dead controller


@pytest.mark.slow
def test_a_frozen_then_dead_controller_is_one_quiet_link_fault_within_two_frame_periods(
    cell: CellConfig,
    robot_sim: tuple[subprocess.Popen[str], int],
    caplog: pytest.LogCaptureFixture,
) -> None:
    proc, port = robot_sim
    client = RobotClient("127.0.0.1", port, control=False, reconnect_interval_s=0.1)
    client.connect()
    client.take_control(fence_watchdog_s(RobotConfig(), FRAME_PERIOD_S))
    run = _Running(cell, client).start()
    try:
        assert _wait_for(lambda: (s := run.fence.link.latest()) is not None and s.moving, 10.0)
        assert run.fence.supervisor.stop_reason() is None
        caplog.clear()
        with caplog.at_level(logging.INFO):
            t0 = run.clock.now()
            proc.send_signal(signal.SIGSTOP)  # frozen
            time.sleep(1.5)
            t_kill = run.clock.now()
            proc.send_signal(signal.SIGKILL)  # dead
            time.sleep(2.0)
        raised = run.raised_since(t0)
        lines = [r for r in caplog.records if r.created >= t0 - 1.0]
        print(
            f"\n[report] frozen controller: first fault {raised[0].key if raised else None!r} "
            f"{(raised[0].t_s - t0) * 1e3 if raised else float('nan'):.0f} ms after SIGSTOP; "
            f"{len(raised)} onsets and {len(lines)} log lines in 3.5 s of freeze then death"
        )
        assert [e.key for e in raised] == ["link"], raised  # one fault, the link's
        assert raised[0].t_s - t0 <= 2 * FRAME_PERIOD_S, raised[0].t_s - t0
        assert "robot link" in raised[0].reason
        assert run.fence.supervisor.active("link")
        assert not [e for e in run.events if not e.raised and e.t_s >= t0]  # never cleared
        # The planner's every command since is a stop.
        command = run.fence.planner.last_command
        assert command is not None and command.stop
        # Quiet: no traceback, at most one line a second per kind of message.
        records = [r for r in caplog.records if r.created >= t0 - 1.0]
        assert not any(r.exc_info for r in records)
        by_message: dict[str, int] = {}
        for r in records:
            kind = re.sub(r"[\d.]+", "N", r.getMessage())[:40]
            by_message[kind] = by_message.get(kind, 0) + 1
        assert all(n <= 4 for n in by_message.values()), by_message  # 3.5 s observed
        assert len(records) <= 12, [r.getMessage() for r in records]
        assert run.clock.now() - t_kill > 1.5
    finally:
        run.stop()
        client.close()


# ------------------------------------------------------------------ no controller at start


def test_no_controller_at_start_keeps_the_robot_stopped_and_retries(cell: CellConfig) -> None:
    port = _free_port()
    client = RobotClient("127.0.0.1", port, control=False, reconnect_interval_s=0.05)
    with pytest.raises(DeviceError):
        client.connect()
    client.take_control(fence_watchdog_s(RobotConfig(), FRAME_PERIOD_S))
    run = _Running(cell, client)  # built without a controller: no AttributeError
    assert run.fence.supervisor.active("link")
    run.start()
    try:
        time.sleep(0.5)  # retrying, the fault in force, every command a stop
        assert run.fence.supervisor.active("link")
        assert run.fence.link.loop.goals_sent == 0
        with ControllerThread(port=port, robot=RobotConfig(watchdog_s=0.5)) as ctl:
            assert _wait_for(lambda: not run.fence.supervisor.active("link"), 5.0)
            assert _wait_for(lambda: ctl.core.state.moving, 5.0)
            assert ctl.controller.controlling_peer == client.local_address
            assert ctl.controller.watchdog_s == pytest.approx(0.18)
            run.stop()
            client.close()
    finally:
        run.stop()
        client.close()


# ------------------------------------------------------------------ a frozen fence


def test_the_fences_watchdog_is_two_of_its_frame_periods() -> None:
    robot = RobotConfig()  # 0.5 s, 20 ms cycle
    # Two periods less the controller's cycle (it checks the watchdog once a cycle).
    assert fence_watchdog_s(robot, 0.1) == pytest.approx(0.18)
    assert fence_watchdog_s(robot, 0.05) == pytest.approx(0.08)
    assert fence_watchdog_s(robot, 1.0) == pytest.approx(0.5)  # never above the setting
    assert fence_watchdog_s(robot, 0.005) == pytest.approx(0.04)  # never below two cycles


def test_a_frozen_fence_is_braked_within_two_of_its_frame_periods(cell: CellConfig) -> None:
    with ControllerThread(robot=RobotConfig(watchdog_s=0.5)) as ctl:
        client = RobotClient("127.0.0.1", ctl.port, control=False)
        client.connect()
        client.take_control(fence_watchdog_s(RobotConfig(), FRAME_PERIOD_S))
        run = _Running(cell, client).start()
        try:
            assert _wait_for(lambda: ctl.core.state.moving, 10.0)
            run.stop()  # the fence freezes: no frame, no read, no command
            t0 = time.monotonic()
            assert _wait_for(lambda: ctl.core.state.error_code == 1, 2.0)
            braked_after_s = time.monotonic() - t0
            print(f"\n[report] frozen fence: braked {braked_after_s * 1e3:.0f} ms after it froze")
            assert ctl.core.state.phase in ("BRAKING", "STOPPED")
            # Two periods of silence at most, counted from the last reply (before the
            # freeze); the 50 ms beyond are margin for a loaded machine.
            assert braked_after_s <= 2 * FRAME_PERIOD_S + 0.05, braked_after_s
        finally:
            run.stop()
            client.close()


# ------------------------------------------------------------------ another source's stop


@pytest.fixture
def loop_on_controller() -> Iterator[tuple[ControllerThread, RobotClient, ControlLoop]]:
    with ControllerThread(robot=RobotConfig(watchdog_s=2.0)) as ctl:
        client = RobotClient("127.0.0.1", ctl.port)
        client.connect()
        loop = ControlLoop(client, period_s=0.02)
        stop = threading.Event()
        thread = threading.Thread(target=loop.run, args=(stop,), daemon=True)
        thread.start()
        yield ctl, client, loop
        stop.set()
        loop.wake()
        thread.join(5.0)
        client.close()


def test_the_fence_resumes_after_a_monitor_releases_its_stop(
    loop_on_controller: tuple[ControllerThread, RobotClient, ControlLoop],
) -> None:
    ctl, _, loop = loop_on_controller
    loop.submit(MotionCommand(T_FAR, 0.05))
    assert _wait_for(lambda: ctl.core.state.moving, 5.0)
    monitor = RobotClient("127.0.0.1", ctl.port, control=False)
    monitor.connect()
    try:
        monitor.stop()
        assert _wait_for(lambda: not ctl.core.state.moving, 5.0)
        time.sleep(0.2)  # the planner keeps asking for the same goal: refused, held
        assert not ctl.core.state.moving
        monitor.release_stop()
        assert _wait_for(lambda: ctl.core.state.moving, 2.0), "no resume after the release"
        assert loop.external_stops >= 1
    finally:
        monitor.close()


def test_a_resumed_goal_leaves_no_stop_believed_held(
    loop_on_controller: tuple[ControllerThread, RobotClient, ControlLoop],
) -> None:
    ctl, _, loop = loop_on_controller
    loop.submit(MotionCommand(T_FAR, 0.05))
    assert _wait_for(lambda: ctl.core.state.moving, 5.0)
    loop.submit(MotionCommand(T_FAR, 0.0, stop=True, reason="person near"))
    assert _wait_for(lambda: loop.holding_stop and loop.stops_sent == 1, 2.0)
    time.sleep(0.05)
    loop.submit(MotionCommand(T_FAR, 0.05))  # resume
    assert _wait_for(lambda: ctl.core.state.moving, 5.0)
    assert not loop.holding_stop
    loop.submit(MotionCommand(T_FAR, 0.0, stop=True, reason="person near again"))
    # The second stop is sent, not skipped as one already in force.
    assert _wait_for(lambda: loop.stops_sent == 2, 2.0)
    assert _wait_for(lambda: ctl.core.state.phase in ("BRAKING", "STOPPED"), 2.0)


# ------------------------------------------------------------------ news only twice


def test_a_fault_whose_reason_changes_is_news_only_at_onset_and_clearance(
    cell: CellConfig,
) -> None:
    with ControllerThread(robot=RobotConfig(watchdog_s=2.0)) as ctl:
        client = RobotClient("127.0.0.1", ctl.port)
        client.connect()
        run = _Running(cell, client)
        try:
            sup, loop = run.fence.supervisor, run.fence.link.loop
            for k in range(20):  # the frame-age reason names the frame: new text each time
                sup.raise_fault("frame-age", f"frame {k} of cam0 is {400 + k} ms old", k * 0.1)
            assert [e.key for e in run.events] == ["frame-age"]
            assert loop.stops_sent == 1  # the stop went out once
            assert sup.onsets == {"frame-age": 1}
            assert sup.stop_reason() == "frame 19 of cam0 is 419 ms old"  # up to date
            assert [f.since_s for f in sup.faults()] == [0.0]
            sup.clear("frame-age", 2.0)
            assert [(e.key, e.raised) for e in run.events] == [
                ("frame-age", True),
                ("frame-age", False),
            ]
            assert sup.clearances == {"frame-age": 1}
            assert [e.raised for e in sup.history] == [True, False]
        finally:
            client.close()


def test_a_flapping_fault_logs_at_most_a_line_a_second(caplog: pytest.LogCaptureFixture) -> None:
    sup = Supervisor()
    with caplog.at_level(logging.INFO):
        for k in range(50):
            sup.raise_fault("link", "robot link lost", k * 0.01)
            sup.clear("link", k * 0.01 + 0.005)
        sup.raise_fault("frame-age", "frame 1 is old", 1.0)
    assert sup.onsets == {"link": 50, "frame-age": 1} and sup.clearances == {"link": 50}
    lines = [r.getMessage() for r in caplog.records]
    assert sum("robot link lost" in m for m in lines) == 1, lines
    assert sum("frame 1 is old" in m for m in lines) == 1  # another key has its own line


def test_a_stage_that_keeps_raising_logs_one_traceback(
    cell: CellConfig, caplog: pytest.LogCaptureFixture
) -> None:
    class Raising:
        def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
            raise ValueError("depth image out of range")

    with ControllerThread(robot=RobotConfig(watchdog_s=2.0)) as ctl:
        client = RobotClient("127.0.0.1", ctl.port)
        client.connect()
        run = _Running(cell, client)
        run.fence.perception.perception = Raising()  # type: ignore[union-attr]
        run.fence.link.loop.poll()
        d = np.full((6, 8), 3.0, np.float32)
        a = np.full((6, 8), 900, np.uint16)
        with caplog.at_level(logging.INFO):
            for seq in range(1, 31):
                run.fence.link.loop.poll()
                now = run.clock.now()
                run.fence.perceive(run.fence.camera.accept(Frame(d, a, now, seq, "cam0"), now))
        client.close()
    assert sum(r.exc_info is not None for r in caplog.records) == 1
    assert run.fence.supervisor.onsets.get("stage:perception") == 1

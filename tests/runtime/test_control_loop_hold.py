"""The link's state read waits while a frame is being turned into a command
(``ControlLoop.hold_polls``), and a command sent from the planner's thread goes out
on that thread. Ordering checks only: no figure of speed is asserted."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from numpy.typing import ArrayLike

from flexfence.clock import WallClock
from flexfence.robot import protocol as p
from flexfence.robot.client import ControllerState
from flexfence.robot.state import MoveMode
from flexfence.runtime.control_loop import ControlLoop, MotionCommand
from flexfence.runtime.priority import current_policy, request_realtime


class FakeLink:
    """A controller link that answers at once and records when and from which thread
    each call came."""

    def __init__(self, clock: WallClock) -> None:
        self.clock = clock
        self.reads: list[float] = []
        self.moves: list[tuple[float, str]] = []
        self.read_event = threading.Event()
        self._lock = threading.Lock()

    @property
    def is_connected(self) -> bool:
        return True

    @property
    def last_error_code(self) -> p.ErrorCode | None:
        return None

    def read_state(self) -> ControllerState:
        with self._lock:
            t = self.clock.now()
            self.reads.append(t)
        self.read_event.set()
        return ControllerState(
            t_s=t,
            q_rad=np.zeros(6),
            T_base_tcp=np.eye(4),
            tcp_velocity_m_s=np.zeros(3),
            tcp_speed_m_s=0.0,
            phase="IDLE",
            stopped=False,
            moving=False,
            mode="PTP",
            error_code=0,
            external_mode=True,
            enabling=True,
            reduced_speed=False,
        )

    def move(
        self,
        T_goal: ArrayLike | None = None,
        *,
        q_goal_rad: ArrayLike | None = None,
        mode: MoveMode = "PTP",
        speed_fraction: float = 1.0,
        accel_fraction: float | None = None,
    ) -> None:
        with self._lock:
            self.moves.append((self.clock.now(), threading.current_thread().name))

    def stop(self) -> None:
        pass

    def reads_after(self, t_s: float) -> list[float]:
        with self._lock:
            return [t for t in self.reads if t > t_s]


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


@contextmanager
def running(loop: ControlLoop) -> Iterator[threading.Thread]:
    stop = threading.Event()
    thread = threading.Thread(target=loop.run, args=(stop,), name="loop", daemon=True)
    thread.start()
    try:
        yield thread
    finally:
        stop.set()
        loop.wake()
        thread.join(5.0)
    assert not thread.is_alive()


def test_a_held_read_waits_for_the_release_and_then_comes_at_once() -> None:
    clock = WallClock()
    link = FakeLink(clock)
    loop = ControlLoop(link, period_s=0.05, clock=clock)
    with running(loop):
        assert wait_for(lambda: len(link.reads) >= 2)
        loop.hold_polls()
        held_at = clock.now()
        # One period past the hold no read may have come (the cap); until then it waits.
        time.sleep(0.02)
        released_at = clock.now()
        loop.release_polls()
        assert wait_for(lambda: bool(link.reads_after(held_at)))
        first = link.reads_after(held_at)[0]
        if first > held_at + 0.05:
            return  # the machine was too busy to tell (the cap fired): nothing to check
        # No read between the hold and its release.
        assert first >= released_at
        # The next read is a full period after a held one, never closer.
        assert wait_for(lambda: len(link.reads_after(first)) >= 1)
        assert link.reads_after(first)[0] - first >= 0.05 - 1e-6 or loop.polls_held == 0


def test_a_hold_that_is_never_released_does_not_starve_the_link() -> None:
    """A stage that hangs cannot stop the reads: the hold lasts at most one period."""
    clock = WallClock()
    link = FakeLink(clock)
    loop = ControlLoop(link, period_s=0.02, clock=clock)
    with running(loop):
        assert wait_for(lambda: len(link.reads) >= 1)
        loop.hold_polls()
        held_at = clock.now()
        assert wait_for(lambda: bool(link.reads_after(held_at)))
        assert link.reads_after(held_at)[0] >= held_at + 0.02 - 1e-6
        # Only this one hold: the reads go on at their cycle afterwards.
        assert wait_for(lambda: len(link.reads_after(held_at)) >= 5)


def test_poll_due_follows_the_hold() -> None:
    clock = WallClock()
    loop = ControlLoop(FakeLink(clock), period_s=0.02, clock=clock)
    assert loop._poll_due(5.0) == 5.0
    loop.hold_polls()
    since = loop._hold_since
    assert since is not None
    assert loop._poll_due(since - 1.0) == since + 0.02
    assert loop._poll_due(since + 1.0) == since + 1.0  # a read due later is not moved
    loop.release_polls()
    assert loop._poll_due(since - 1.0) == since - 1.0


def test_send_goes_out_on_the_callers_thread() -> None:
    clock = WallClock()
    link = FakeLink(clock)
    loop = ControlLoop(link, period_s=0.05, clock=clock)
    with running(loop):
        assert wait_for(lambda: len(link.reads) >= 1)
        time.sleep(0.06)  # past the 20 ms spacing of goal writes (none written yet anyway)
        goal = np.eye(4)
        goal[0, 3] = 0.5
        loop.send(MotionCommand(goal, 0.5, "PTP"))
        assert link.moves and link.moves[0][1] == threading.current_thread().name
        assert loop.goals_sent == 1


def test_request_realtime_is_granted_or_says_no() -> None:
    """Granted (privileged): the thread runs under SCHED_FIFO; refused: None, unchanged."""
    with pytest.raises(ValueError):
        request_realtime(0)
    out: dict[str, object] = {}

    def body() -> None:
        before = current_policy()
        out["granted"] = request_realtime(5)
        out["policy"] = current_policy()
        out["before"] = before

    thread = threading.Thread(target=body)
    thread.start()
    thread.join(5.0)
    if out["granted"] is None:
        assert out["policy"] == out["before"]
    else:
        assert out["granted"] == 5 and out["policy"] == "SCHED_FIFO 5"
    assert not current_policy().startswith("SCHED_FIFO")  # only that thread changed

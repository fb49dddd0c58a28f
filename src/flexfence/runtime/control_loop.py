"""The robot control loop (thesis 4.5, fig. 34).

One loop body, :meth:`ControlLoop.run`, meant to be the robot-control thread of
the runtime:

* it reads the controller's state on its own cycle (20 ms by default, the pause
  the thesis's controller needed between commands) and publishes it;
* a planner command is forwarded the moment it is submitted -- a stop never
  waits for the cycle; goal writes are spaced by at least one cycle;
* a speed of zero is sent as a **stop**, never as ``SPEED = 0`` (which still
  creeps, Thesis 4.5), and after a stop the loop resumes only when a non-zero
  speed is asked again;
* an operator jog (a manual goal, PTP mode) overrides the planner's goal
  (Thesis 4.5); the planner's speed and stop still apply, so a jog can never
  move faster than the planner allows or while it demands a stop;
* the link state is published; after a lost link the controller has stopped
  the robot (watchdog / lost connection), so the current goal is sent again
  once the link is back; while it is down only the loop's own thread talks to
  the controller (its reads reconnect), so no other thread waits on a dead link;
* a state read that shows a stop the loop did not send (a monitor's, the
  controller's watchdog) makes the current goal due again: once that stop is
  released the robot resumes;
* the controller is used by one thread at a time; a command from another thread
  waits at most one period for a read in flight, else the loop's thread sends it
  right after that read;
* every command the controller acknowledges is reported with the time of the
  acknowledgement (``on_ack``): the end point of the program reaction time.

The loop talks to anything with the :class:`RobotLink` methods: the TCP
:class:`~flexfence.robot.client.RobotClient`, or in lock-step simulation an
in-process link to the motion core (:mod:`flexfence.runtime.inprocess`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.clock import Clock, WallClock
from flexfence.errors import DeviceError, ProtocolError
from flexfence.robot import protocol as p
from flexfence.robot.client import ControllerState
from flexfence.robot.state import MoveMode

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class RobotLink(Protocol):
    """What the loop needs of a controller link (:class:`~flexfence.robot.client.RobotClient`)."""

    @property
    def is_connected(self) -> bool: ...

    @property
    def last_error_code(self) -> p.ErrorCode | None:
        """Code of the controller's last error reply (``stop-held``: another's stop holds)."""
        ...

    def read_state(self) -> ControllerState: ...

    def move(
        self,
        T_goal: ArrayLike | None = None,
        *,
        q_goal_rad: ArrayLike | None = None,
        mode: MoveMode = "PTP",
        speed_fraction: float = 1.0,
        accel_fraction: float | None = None,
    ) -> None: ...

    def stop(self) -> None: ...


class CommandLike(Protocol):
    """What the loop needs of a planner command (ARCHITECTURE.md, Command)."""

    @property
    def goal(self) -> ArrayLike | None: ...
    @property
    def speed_fraction(self) -> float: ...
    @property
    def mode(self) -> MoveMode: ...
    @property
    def stop(self) -> bool: ...
    @property
    def reason(self) -> str: ...


@dataclass(frozen=True)
class MotionCommand:
    """A planner command: goal TCP pose (4, 4, metres), speed fraction, mode, stop flag."""

    goal: ArrayLike | None
    speed_fraction: float
    mode: MoveMode = "PTP"
    stop: bool = False
    reason: str = ""


@dataclass(frozen=True)
class _Jog:
    T_goal: FloatArray | None
    q_goal_rad: FloatArray | None
    speed_fraction: float


_SendKey = tuple[bytes, str, float]


class ControlLoop:
    """Robot control loop of thesis fig. 34 (module docstring).

    Parameters
    ----------
    client: a connected (or reconnecting) :class:`RobotLink`.
    period_s: polling cycle (Thesis 4.5: 20 ms).
    on_state: called with every state read.
    on_link: called with ``True``/``False`` when the link comes up or goes down.
    on_ack: called with the command and the clock time (s) when the controller
        acknowledged sending it (a goal write or a stop).
    on_cycle: called with the clock time (s) after every poll, read or not (the
        runtime's watchdogs run on this cycle).
    clock: time source for the cycle.
    """

    def __init__(
        self,
        client: RobotLink,
        *,
        period_s: float = 0.020,
        on_state: Callable[[ControllerState], None] | None = None,
        on_link: Callable[[bool], None] | None = None,
        on_ack: Callable[[CommandLike, float], None] | None = None,
        on_cycle: Callable[[float], None] | None = None,
        clock: Clock | None = None,
    ) -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.client = client
        self.period_s = period_s
        self.on_state = on_state
        self.on_link = on_link
        self.on_ack = on_ack
        self.on_cycle = on_cycle
        self.clock: Clock = clock if clock is not None else WallClock()
        self._cond = threading.Condition()
        # Serialises every use of the client: the loop's reads and sends, a caller of send().
        self._send_lock = threading.RLock()
        self._command: CommandLike | None = None
        self._jog: _Jog | None = None
        self._dirty = False
        self._state: ControllerState | None = None
        self._link_up = client.is_connected
        self._stopped = False
        self._sent: _SendKey | None = None
        self._failed: _SendKey | None = None
        # A goal refused because another connection's stop holds: sent again once a state
        # read shows no holder (not given up like a refused goal, or the robot would stay
        # stopped after the holder releases until the planner's goal happened to change).
        self._held: _SendKey | None = None
        self._last_write_s = -float("inf")
        # Set while a frame is being turned into a command (hold_polls): a read falling
        # due then waits for release_polls, at most one period past the hold's start.
        self._hold_since: float | None = None
        self.polls_held = 0
        self.stops_sent = 0
        self.goals_sent = 0
        self.external_stops = 0  # reads that showed a stop this loop had not sent
        self.last_error = ""
        self._undelivered = 0  # stops not delivered since the last one that was

    # ----------------------------------------------------------------- inputs (any thread)

    def submit(self, command: CommandLike) -> None:
        """Hand over the planner's latest command; the loop forwards it at once."""
        with self._cond:
            self._command = command
            self._dirty = True
            self._cond.notify_all()

    def jog(
        self,
        T_goal: ArrayLike | None = None,
        *,
        q_goal_rad: ArrayLike | None = None,
        speed_fraction: float = 0.1,
    ) -> None:
        """Operator jog: a manual goal in PTP mode that overrides the planner's goal."""
        if (T_goal is None) == (q_goal_rad is None):
            raise ValueError("give exactly one of T_goal and q_goal_rad")
        if not 0.0 < speed_fraction <= 1.0:
            raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
        jog = _Jog(
            None if T_goal is None else np.asarray(T_goal, dtype=np.float64),
            None if q_goal_rad is None else np.asarray(q_goal_rad, dtype=np.float64),
            speed_fraction,
        )
        with self._cond:
            self._jog = jog
            self._dirty = True
            self._cond.notify_all()

    def end_jog(self) -> None:
        """Give the goal back to the planner."""
        with self._cond:
            self._jog = None
            self._dirty = True
            self._sent = None
            self._cond.notify_all()

    def hold_polls(self) -> None:
        """A frame is being turned into a command: a state read falling due now waits until
        :meth:`release_polls`, at most one period past this call (a stage that hangs cannot
        starve the link). The read then neither competes with perception and planner for a
        core (and, with the simulated controller in the process, for the interpreter) nor
        holds the connection when the command goes out; it is taken as soon as the command
        was sent. Polls are still spaced by the period, never closer."""
        with self._cond:
            self._hold_since = self.clock.now()

    def release_polls(self) -> None:
        """The command of the frame was handed over (or none will come): a read held back by
        :meth:`hold_polls` is taken now."""
        with self._cond:
            if self._hold_since is None:
                return
            self._hold_since = None
            self._cond.notify_all()

    def _poll_due(self, next_poll: float) -> float:
        """When the next read is due: ``next_poll``, or later while a hold is in force."""
        hold = self._hold_since
        if hold is None:
            return next_poll
        return max(next_poll, hold + self.period_s)

    def wake(self) -> None:
        """Wake :meth:`run` at once (after setting its stop event)."""
        with self._cond:
            self._cond.notify_all()

    # ----------------------------------------------------------------- outputs

    @property
    def state(self) -> ControllerState | None:
        """Latest state read from the controller (None before the first read)."""
        return self._state

    @property
    def link_up(self) -> bool:
        return self._link_up

    @property
    def holding_stop(self) -> bool:
        """True after the loop sent a stop and no non-zero speed was asked since."""
        return self._stopped

    # ----------------------------------------------------------------- the loop

    def run(self, stop_event: threading.Event) -> None:
        """Loop until ``stop_event`` is set (the robot-control thread's body)."""
        next_poll = self.clock.now()
        held = False  # the read now due was held back while a frame became a command
        while not stop_event.is_set():
            with self._cond:
                due = self._poll_due(next_poll)
                timeout = due - self.clock.now()
                if not self._dirty and timeout > 0:
                    held = held or due > next_poll
                    self._cond.wait(timeout)
                dirty = self._dirty
                due = self._poll_due(next_poll)
            if stop_event.is_set():
                break
            now = self.clock.now()
            held = held or due > next_poll
            if now >= due:
                self.poll()
                if self.on_cycle is not None:
                    self.on_cycle(self.clock.now())
                next_poll += self.period_s
                if next_poll < now or held:
                    # Late (load) or held back: the next read a full period after this one.
                    self.polls_held += held
                    next_poll = now + self.period_s
                held = False
                dirty = True  # re-check after every read: a deferred goal, a recovered link
            elif now < next_poll:
                held = False  # woken early (a command, a release before the read was due)
            if dirty:
                self.forward()

    def poll(self) -> ControllerState | None:
        """Read the state once and publish it; returns None if the link is down."""
        with self._send_lock:
            try:
                state = self.client.read_state()
            except DeviceError as exc:
                self._link_locked(False, str(exc))
                return None
            except ProtocolError as exc:
                self.last_error = str(exc)
                log.warning("state read failed: %s", exc)
                return None
            self._link_locked(True, "")
            if state.stopped and not self._stopped and self._sent is not None:
                # A stop this loop did not send (a monitor's, the watchdog's): the goal it
                # sent is no longer being run, so it is due again (refused with stop-held
                # while that stop holds, sent once it is released).
                self._sent = None
                self.external_stops += 1
                log.info("the controller reports a stop this fence did not send")
            self._state = state
        if self.on_state is not None:
            self.on_state(state)
        return state

    def _link(self, up: bool, reason: str) -> None:
        with self._send_lock:
            self._link_locked(up, reason)

    def _link_locked(self, up: bool, reason: str) -> None:
        if up == self._link_up:
            return
        self._link_up = up
        if not up:
            self.last_error = reason
            # The controller stops on a lost link; send the goal again once it is back.
            self._sent = None
            self._stopped = False
        if self.on_link is not None:
            self.on_link(up)

    def send(self, command: CommandLike) -> None:
        """Submit ``command`` and forward it on the caller's thread, at once (the planner's
        thread hands its command to the controller without waking the loop's thread, which
        would only compete with the send; a goal the 20 ms spacing defers goes out from the
        loop after its next read, which re-checks every time)."""
        with self._cond:
            self._command = command
        # A read in flight holds the client: wait for it at most one period, else the
        # loop's thread sends the command right after that read (it is dirty).
        if not self._send_lock.acquire(timeout=self.period_s):
            with self._cond:
                self._dirty = True
                self._cond.notify_all()
            return
        try:
            self._forward()
        finally:
            self._send_lock.release()

    def forward(self) -> None:
        """Send what the latest command and jog ask for, if it differs from what was sent."""
        with self._send_lock:
            self._forward()

    def _forward(self) -> None:
        with self._cond:
            command, jog = self._command, self._jog
            self._dirty = False
        if command is None and jog is None:
            return
        if not self._link_up:
            # Down: the controller stopped the robot when the link went (watchdog, lost
            # connection); the loop's reads reconnect, and every read re-checks this.
            return
        if command is not None and (command.stop or command.speed_fraction <= 0.0):
            # Thesis 4.5: speed 0 still creeps, so a stop is sent instead.
            if not self._stopped:
                self._send_stop(command)
            return
        speed = command.speed_fraction if command is not None else 1.0
        T_goal: FloatArray | None
        q_goal: FloatArray | None = None
        if jog is not None:
            T_goal, q_goal = jog.T_goal, jog.q_goal_rad
            mode: MoveMode = "PTP"
            speed = min(speed, jog.speed_fraction)
        else:
            assert command is not None
            if command.goal is None:
                return
            T_goal = np.asarray(command.goal, dtype=np.float64)
            mode = command.mode
        speed = min(1.0, speed)
        goal_bytes = T_goal if T_goal is not None else q_goal
        assert goal_bytes is not None
        key: _SendKey = (np.round(goal_bytes, 9).tobytes(), mode, round(speed, 6))
        if key == self._sent or key == self._failed:
            return
        if key == self._held:
            state = self._state
            if state is None or state.stop_holders:
                return
            self._held = None
        now = self.clock.now()
        if now - self._last_write_s < self.period_s:
            return  # sent after the next read (Thesis 4.5: 20 ms between writes)
        self._last_write_s = now
        try:
            self.client.move(T_goal, q_goal_rad=q_goal, mode=mode, speed_fraction=speed)
        except DeviceError as exc:
            if not self.client.is_connected:
                self._link(False, str(exc))  # sent again after the next successful read
                return
            if self.client.last_error_code is p.ErrorCode.STOP_HELD:
                self._held = key
                self.last_error = str(exc)
                log.warning("goal refused: %s; sent again once that stop is released", exc)
                return
            self._failed = key
            self.last_error = str(exc)
            log.warning("goal refused by the controller: %s", exc)
            return
        except ProtocolError as exc:
            self._failed = key
            self.last_error = str(exc)
            log.error("goal rejected as malformed: %s", exc)
            return
        self._sent = key
        self._failed = None
        self._held = None
        self._stopped = False
        self.goals_sent += 1
        if self.on_ack is not None and command is not None:
            self.on_ack(command, self.clock.now())

    def _send_stop(self, command: CommandLike) -> None:
        reason = command.reason or "speed 0"
        try:
            self.client.stop()
        except (DeviceError, ProtocolError) as exc:
            # Unsent stop: keep it pending; a lost link stops the robot on the controller.
            self.last_error = str(exc)
            if not self.client.is_connected:
                self._link(False, str(exc))
            self._undelivered += 1
            if self._undelivered == 1:  # once until a stop is delivered again
                log.warning("stop (%s) not delivered: %s", reason, exc)
            return
        if self._undelivered > 1:
            log.info("stop sent: %s (%d attempts failed before)", reason, self._undelivered)
        else:
            log.info("stop sent: %s", reason)
        self._undelivered = 0
        self._stopped = True
        self._sent = None
        self._failed = None
        self.stops_sent += 1
        if self.on_ack is not None:
            self.on_ack(command, self.clock.now())

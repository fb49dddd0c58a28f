"""The runtime's stages: camera, perception, planner, robot link (Thesis 4.1-4.5).

Each stage is plain code with one entry point that handles one item and hands
its product on; none of them owns a thread or waits on a timer. The threaded
:class:`~flexfence.runtime.threaded.Runtime` runs each on its own thread, woken
by its input's publication, and :func:`~flexfence.runtime.lockstep.run_lockstep`
calls the very same objects in order on a simulated clock. Data flow::

    CameraStage.accept(frame) --FramePacket--> PerceptionStage.handle
        --ResultPacket--> PlannerStage.handle --LinkCommand--> RobotLinkStage.submit

The robot link polls the controller on its own 20 ms cycle (Thesis 4.5), keeps
a short history of :class:`~flexfence.robot.state.RobotState` s, and answers
:meth:`RobotLinkStage.state_for` with the state at a frame's capture time. Its
cycle also runs the frame watchdog, so a camera that stops sending still ends
in a stop.

Perception and planner are reached through the small protocols
:class:`PerceptionLike` (:class:`FusingPerception` for several cameras) and
:class:`PlannerLike`; what the stages read of a result is :class:`ResultView`.
"""

from __future__ import annotations

import abc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from flexfence.clock import Clock
from flexfence.frames import Frame
from flexfence.planning.command import Command
from flexfence.planning.inputs import PerceptionView
from flexfence.robot.client import ControllerState
from flexfence.robot.state import MoveMode, RobotState, state_at
from flexfence.runtime.control_loop import CommandLike, ControlLoop, RobotLink
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.timing import FrameTimes, Timing
from flexfence.runtime.watchdog import Supervisor

log = logging.getLogger(__name__)

STALE_PERIODS = 3.0
"""Robot link periods after which the newest robot state is stale (a frozen controller)."""

In = TypeVar("In")
Out = TypeVar("Out")


class ResultView(PerceptionView, Protocol):
    """What the runtime's stages read of a perception result: the planner's view
    (:class:`~flexfence.planning.inputs.PerceptionView`) and the model mismatch's size.
    ``PerceptionResult`` and ``FusedResult`` satisfy it (mypy checks them)."""

    @property
    def model_mismatch_px(self) -> int: ...


class PerceptionLike(Protocol):
    """What the runtime needs of perception (``PerceptionPipeline.process``)."""

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> ResultView: ...


@runtime_checkable
class FusingPerception(Protocol):
    """Perception of several cameras' frames of one capture (``CameraFusion``)."""

    def process_frames(
        self, frames: Sequence[Frame], robot_state: RobotState | None
    ) -> ResultView: ...


class PlannerLike(Protocol):
    """What the runtime needs of the planner (``flexfence.planning.planner.Planner``)."""

    @property
    def latched(self) -> bool: ...

    @property
    def latch_reason(self) -> str: ...

    def step(self, result: Any, state: RobotState | None, now_s: float) -> Command: ...

    def reset_contact(self, result: Any) -> bool: ...


@dataclass(frozen=True)
class FramePacket:
    """A frame as the camera stage hands it on, with its capture and availability times."""

    frame: Frame
    times: FrameTimes


@dataclass(frozen=True)
class ResultPacket:
    """A perception result with the robot state perception got and the frame's times."""

    result: Any
    state: RobotState | None
    times: FrameTimes


@dataclass(frozen=True)
class LinkCommand:
    """A command on its way to the controller, with the times of the frame it came from
    (None for a stop the watchdogs send on their own)."""

    command: Command
    times: FrameTimes | None

    @property
    def goal(self) -> NDArray[np.float64] | None:
        return self.command.goal

    @property
    def speed_fraction(self) -> float:
        return self.command.speed_fraction

    @property
    def mode(self) -> MoveMode:
        return self.command.mode

    @property
    def stop(self) -> bool:
        return self.command.stop

    @property
    def reason(self) -> str:
        return self.command.reason


@dataclass
class StageContext:
    """What every stage shares: exchange, supervisor, timing, clock, settings."""

    exchange: Exchange
    supervisor: Supervisor
    timing: Timing
    clock: Clock
    settings: RuntimeSettings
    frame_period_s: float
    max_frame_age_s: float


class Stage(abc.ABC, Generic[In, Out]):
    """One stage: :meth:`handle` wraps :meth:`process` with timing, deadline and fault
    handling -- an exception is a protective stop with the stage's name and the error,
    cleared by the next clean call."""

    name: str = "stage"

    def __init__(self, ctx: StageContext, deadline_s: float) -> None:
        self.ctx = ctx
        self.deadline_s = deadline_s
        self.calls = 0
        self.last_ms = math.nan

    @abc.abstractmethod
    def process(self, item: In) -> Out:
        """Do the stage's work on one item."""

    def handle(self, item: In) -> Out | None:
        """Process ``item``; None when the stage raised (the fault is in force)."""
        ctx = self.ctx
        start_s = ctx.clock.now()
        wall0 = time.perf_counter()
        try:
            out = self.process(item)
        except Exception as exc:
            onset = ctx.supervisor.raise_fault(
                f"stage:{self.name}",
                f"{self.name} stage raised {type(exc).__name__}: {exc}",
                ctx.clock.now(),
            )
            if onset:  # the traceback once per fault, not once per frame
                log.warning("%s stage raised", self.name, exc_info=True)
            return None
        self.calls += 1
        self.last_ms = (time.perf_counter() - wall0) * 1e3
        ctx.timing.stage(self.name, self.last_ms)
        end_s = ctx.clock.now()
        elapsed_s = end_s - start_s
        if elapsed_s > self.deadline_s:
            ctx.supervisor.raise_fault(
                f"deadline:{self.name}",
                f"{self.name} stage took {elapsed_s * 1e3:.0f} ms "
                f"(deadline {self.deadline_s * 1e3:.0f} ms)",
                end_s,
            )
        else:
            ctx.supervisor.clear(f"deadline:{self.name}", end_s)
        ctx.supervisor.clear(f"stage:{self.name}", end_s)
        return out


def invalid_fraction(frame: Frame) -> float:
    """Fraction of the frame's pixels without a distance (NaN), 0..1."""
    return float(np.isnan(frame.distance).mean())


class CameraStage:
    """Camera acquisition: accepts each frame from the source, stamps its availability,
    checks it and publishes it as ``frame``."""

    name = "camera"

    def __init__(self, ctx: StageContext, on_frame: Callable[[FramePacket], None] | None = None):
        self.ctx = ctx
        self.on_frame = on_frame
        self.frames = 0
        self.last_available_s: float | None = None

    def accept(self, frame: Frame, available_s: float) -> FramePacket:
        times = FrameTimes(frame.seq, frame.timestamp, available_s)
        packet = FramePacket(frame, times)
        self.frames += 1
        self.last_available_s = available_s
        self.ctx.timing.frame(available_s)
        self.ctx.supervisor.clear("frame-deadline", available_s)
        self.ctx.exchange.publish("frame", packet, available_s)
        if self.on_frame is not None:
            self.on_frame(packet)
        return packet

    def check_deadline(self, now_s: float, started_s: float) -> None:
        """Watchdog: no frame for ``frame_deadline_periods`` camera periods is a stop."""
        last = self.last_available_s if self.last_available_s is not None else started_s
        limit = self.ctx.settings.frame_deadline_periods * self.ctx.frame_period_s
        if now_s - last > limit:
            self.ctx.supervisor.raise_fault(
                "frame-deadline",
                f"no camera frame for {(now_s - last) * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms)",
                now_s,
            )


class PerceptionStage(Stage[FramePacket, ResultPacket]):
    """Perception of one frame with the robot state at its capture time (Thesis 4.3).

    Before processing it checks the frame (age, invalid pixels); after, the result
    (robot-model mismatch). Each finding is a fault that clears with the next frame
    that does not show it. A seen contact is the planner's to judge (its contact
    latch, :mod:`flexfence.planning.latch`), not a fault of the perception. A robot state
    that is missing for the capture time or stale is the robot link's fault
    (``link_check``): the frame is not perceived, and its packet has no result.
    """

    name = "perception"

    def __init__(
        self,
        ctx: StageContext,
        perception: PerceptionLike,
        state_for: Callable[[float], RobotState | None],
        link_check: Callable[[float, float, RobotState | None], bool] | None = None,
    ) -> None:
        super().__init__(ctx, ctx.settings.perception_deadline_periods * ctx.frame_period_s)
        self.perception = perception
        self.state_for = state_for
        # (capture_s, now_s, state) -> False when the robot's state is missing or stale: a
        # robot link fault (raised by the check), and no perception without the state.
        self.link_check = link_check
        self.last_result: Any = None

    def process(self, item: FramePacket) -> ResultPacket:
        ctx, frame = self.ctx, item.frame
        now = ctx.clock.now()
        sup = ctx.supervisor
        # Every camera's frame of this capture is checked: one stale or blind camera is
        # a stop, whichever it is.
        frames = (frame, *frame.companions)
        oldest = min(frames, key=lambda f: f.timestamp)
        age = now - oldest.timestamp
        sup.set(
            "frame-age",
            None
            if age <= ctx.max_frame_age_s
            else f"frame {oldest.seq} of {oldest.camera_id} is {age * 1e3:.0f} ms old "
            f"(limit {ctx.max_frame_age_s * 1e3:.0f} ms)",
            now,
        )
        invalid, blind = max((invalid_fraction(f), f.camera_id) for f in frames)
        limit = ctx.settings.max_invalid_fraction
        where = f" of {blind}" if frame.companions else ""
        sup.set(
            "invalid",
            None
            if invalid <= limit
            else f"{invalid:.0%} of the pixels{where} are invalid (limit {limit:.0%})",
            now,
        )
        state = self.state_for(frame.timestamp)
        if self.link_check is not None and not self.link_check(frame.timestamp, now, state):
            if getattr(self.perception, "robot_method", "model") == "model":
                # Not perceived: the planner gets no result and no state, and stops.
                return ResultPacket(None, None, item.times)
            # The thesis method finds the robot in the image, without its state: the frame
            # is perceived (and recorded); the planner, given no state, stops all the same.
            state = None
        result: ResultView
        if frame.companions:
            if not isinstance(self.perception, FusingPerception):
                raise ValueError(
                    f"frames of {len(frames)} cameras, but perception fuses none: "
                    "build it with flexfence.runtime.components.build_cell_perception"
                )
            result = self.perception.process_frames(frames, state)
        else:
            result = self.perception.process(frame, state)
        self.last_result = result
        now = ctx.clock.now()
        sup.set(
            "robot-model",
            f"robot model mismatch: {result.model_mismatch_px} pixels disagree with the "
            "robot's model"
            if result.model_mismatch
            else None,
            now,
        )
        packet = ResultPacket(result, state, item.times)
        ctx.exchange.publish("result", packet, now)
        return packet


class PlannerStage(Stage[ResultPacket, LinkCommand]):
    """The planner on each result (Thesis 4.4); a fault in force turns its command
    into a stop with the fault's reasons. Publishes ``command`` and hands it to the link."""

    name = "planner"

    def __init__(
        self,
        ctx: StageContext,
        planner: PlannerLike,
        submit: Callable[[LinkCommand], None],
    ) -> None:
        super().__init__(ctx, ctx.settings.planner_deadline_s)
        self.planner = planner
        self.submit = submit
        self.last_command: Command | None = None

    def process(self, item: ResultPacket) -> LinkCommand:
        ctx = self.ctx
        now = ctx.clock.now()
        command = self.planner.step(item.result, item.state, now)
        reason = ctx.supervisor.stop_reason()
        if reason is not None:
            command = Command.stop_with(reason)
        self.last_command = command
        out = LinkCommand(command, item.times)
        ctx.timing.commanded(item.times, ctx.clock.now())
        ctx.exchange.publish("command", out, ctx.clock.now())
        self.submit(out)
        return out


class RobotLinkStage:
    """The robot link around a :class:`ControlLoop` (Thesis 4.5, fig. 34).

    Converts each controller read into a :class:`RobotState` (TCP and joint velocities by
    finite difference of the last two reads), keeps ``settings.history_s`` of them,
    publishes ``robot_state``, reports link loss and recovery to the supervisor, and
    records the program and system reaction time of every acknowledged command.
    ``on_cycle`` hooks (the frame watchdog) run after every poll.
    """

    name = "link"

    def __init__(self, ctx: StageContext, client: RobotLink, period_s: float) -> None:
        self.ctx = ctx
        self.client = client
        self.period_s = period_s
        self._lock = threading.Lock()
        self._history: deque[RobotState] = deque()
        self.cycle_hooks: list[Callable[[float], None]] = []
        self.acks = 0
        self.loop = ControlLoop(
            client,
            period_s=period_s,
            on_state=self._on_state,
            on_link=self._on_link,
            on_ack=self._on_ack,
            on_cycle=self.run_cycle_hooks,
            clock=ctx.clock,
        )
        #: The newest reading older than this when a frame is perceived: a link fault
        #: (a frozen controller answers nothing; the link's own call timeout is longer).
        self.state_max_age_s = min(ctx.settings.state_max_gap_s, STALE_PERIODS * period_s)

    def check_connected(self) -> None:
        """A link that is down when the fence is built is a fault until the first read."""
        if not self.client.is_connected:
            self.ctx.supervisor.raise_fault(
                "link", "robot link down: no controller reachable", self.ctx.clock.now()
            )

    # ------------------------------------------------------------------ callbacks

    def _on_state(self, cs: ControllerState) -> None:
        with self._lock:
            velocity = np.zeros(3)
            qd = np.zeros(6)
            if self._history:
                prev = self._history[-1]
                dt = cs.t_s - prev.t_s
                if dt > 0:
                    velocity = (cs.T_base_tcp[:3, 3] - prev.T_base_tcp[:3, 3]) / dt
                    qd = (np.asarray(cs.q_rad, np.float64) - prev.q_rad) / dt
            state = RobotState(
                t_s=cs.t_s,
                q_rad=cs.q_rad,
                T_base_tcp=cs.T_base_tcp,
                tcp_velocity_m_s=velocity,
                qd_rad_s=qd,
                mode=cs.mode,
                stopped=cs.stopped,
                moving=cs.moving,
                error_code=cs.error_code,
            )
            self._history.append(state)
            while self._history and self._history[0].t_s < cs.t_s - self.ctx.settings.history_s:
                self._history.popleft()
        self.ctx.supervisor.clear("link", cs.t_s)  # the controller answered: the link works
        self.ctx.exchange.publish("robot_state", state, cs.t_s)

    def _on_link(self, up: bool) -> None:
        now = self.ctx.clock.now()
        if up:
            self.ctx.supervisor.clear("link", now)
        else:
            self.ctx.supervisor.raise_fault(
                "link", f"robot link lost: {self.loop.last_error or 'no reply'}", now
            )

    def _on_ack(self, command: CommandLike, t_s: float) -> None:
        self.acks += 1
        if isinstance(command, LinkCommand) and command.times is not None:
            self.ctx.timing.acknowledged(command.times, t_s)
        self.ctx.exchange.publish("ack", command, t_s)

    def run_cycle_hooks(self, now_s: float) -> None:
        for hook in self.cycle_hooks:
            hook(now_s)

    # ------------------------------------------------------------------ inputs

    def submit(self, command: LinkCommand) -> None:
        """Hand a command to the link and send it at once, on the caller's thread."""
        self.loop.send(command)

    def stop_now(self, reason: str, times: FrameTimes | None = None) -> None:
        """Send a protective stop at once (the supervisor raised a fault)."""
        self.loop.send(LinkCommand(Command.stop_with(reason), times))

    # ------------------------------------------------------------------ outputs

    def history(self) -> list[RobotState]:
        with self._lock:
            return list(self._history)

    def state_for(self, t_s: float) -> RobotState | None:
        """The robot state at capture time ``t_s``: interpolated between the two reads
        around it, or the newest read if ``t_s`` is after it by at most
        ``settings.state_max_gap_s``; None otherwise (the planner then stops)."""
        gap = self.ctx.settings.state_max_gap_s
        with self._lock:
            history = list(self._history)
        state = state_at(history, t_s, gap)
        if state is None and history and 0.0 <= t_s - history[-1].t_s <= gap:
            return history[-1]
        return state

    def check_frame_state(self, capture_s: float, now_s: float, state: RobotState | None) -> bool:
        """Whether a frame captured at ``capture_s`` may be perceived now: False (and the
        ``link`` fault raised) when the newest reading is older than ``state_max_age_s``
        or there is no state for the capture time. The next reading clears the fault."""
        if not self.loop.link_up:
            return False  # the link fault is in force with the reason the link gave
        newest = self.latest()
        age_s = math.inf if newest is None else now_s - newest.t_s
        if age_s > self.state_max_age_s:
            reason = (
                "robot link: no robot state read yet"
                if newest is None
                else f"robot link: newest robot state {age_s * 1e3:.0f} ms old "
                f"(limit {self.state_max_age_s * 1e3:.0f} ms)"
            )
        elif state is None:
            reason = "robot link: no robot state for the frame's capture time"
        else:
            return True
        self.ctx.supervisor.raise_fault("link", reason, now_s)
        return False

    def latest(self) -> RobotState | None:
        with self._lock:
            return self._history[-1] if self._history else None

"""The runtime's own stages in lock-step on a simulated clock (ARCHITECTURE.md, Time).

:func:`run_lockstep` runs the same :class:`~flexfence.runtime.fence.Fence` -- camera,
perception, planner and robot-link stages, watchdogs, timing -- that ``flexfence run``
runs on threads, but as a discrete-event simulation on a
:class:`~flexfence.clock.SimClock`:

* the robot link polls the simulated controller's motion core every robot cycle
  (Thesis 4.5: 20 ms) through an in-process link (no TCP);
* the camera captures the :class:`~flexfence.sim.world.SimWorld` every camera period;
  the world's robot is the motion core's (``SimWorld.joint_source``), so what the
  planner commands is what the camera sees;
* the camera's timing model (``cameras.timing``: latency, default one frame period,
  jitter, drops; :class:`~flexfence.sensors.simulated.FrameSchedule`) says when each
  frame is captured and when it is available; the world is rendered at the capture
  time, perception and planner run when it is available, and the command reaches the
  controller ``settings.processing_latency_s`` later; the controller's stop reaction
  is the motion core's (cell config);
* a run longer than the scenario repeats its people every ``duration_s`` (scenario
  time ``t mod duration_s``) while the robot's routine goes on, as the live cell
  loops (:mod:`flexfence.runtime.simcell`);
* at equal times a poll comes first, so a frame captured on a poll gets the state
  read at its capture time exactly.

Nothing depends on the wall clock, so a run is reproducible from its seed; it
runs as fast as the perception computes. One :class:`LockstepStep` is yielded per
camera frame, when the command made from it has been sent.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from flexfence.clock import SimClock
from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.planning.command import Command
from flexfence.robot import kinematics
from flexfence.robot.motion import MotionConfig, MotionCore, MotionState, Phase
from flexfence.robot.state import RobotState
from flexfence.runtime.builder import build_fence
from flexfence.runtime.components import (
    GoalCounter,
    acquire_background_sim,
    cell_calibrations,
    perceiving_cameras,
)
from flexfence.runtime.inprocess import InProcessLink
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.stages import LinkCommand
from flexfence.sensors.simulated import FrameSchedule
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth, SimWorld


@dataclass(frozen=True)
class LockstepStep:
    """One camera frame of a lock-step run.

    Attributes
    ----------
    t_s: capture time, seconds.
    frame: the frame, None when the camera model dropped it.
    result: perception's result, None when dropped or perception did not run / raised.
    state: the robot state the planner got (at the capture time), or None.
    command: the command sent for this frame (a watchdog stop replaces the planner's).
    truth: the world at capture time (``truth.min_distance_robot_person()``).
    robot_truth: the motion core's actual state at capture time.
    goals_reached: work-routine goals reached so far (the planner's count; else the
        motion core's arrivals).
    latched: a contact stop is latched (the planner's contact latch).
    processing_ms: wall time of perception + planner on this frame (informative only).
    stop_reason: the supervisor's reasons in force after this frame, or None.
    """

    t_s: float
    frame: Frame | None
    result: Any
    state: RobotState | None
    command: Command | None
    truth: GroundTruth
    robot_truth: RobotState
    goals_reached: int
    latched: bool
    processing_ms: float
    stop_reason: str | None = None


def core_state(arm: kinematics.ArmModel, s: MotionState) -> RobotState:
    """The motion core's snapshot as a :class:`RobotState` (TCP velocity from the Jacobian)."""
    velocity = (kinematics.jacobian(arm, s.q_rad) @ s.qd_rad_s)[:3]
    return RobotState(
        t_s=s.t_s,
        q_rad=s.q_rad,
        T_base_tcp=s.T_base_tcp,
        tcp_velocity_m_s=np.asarray(velocity, dtype=np.float64),
        qd_rad_s=np.asarray(s.qd_rad_s, dtype=np.float64).copy(),
        mode=s.mode,
        stopped=s.stop_requested_s is not None,
        moving=s.moving,
        error_code=s.error_code,
    )


@dataclass
class _Pending:
    seq: int
    t_s: float
    frame: Frame
    truth: GroundTruth
    robot_truth: RobotState
    result: Any = None
    state: RobotState | None = None
    command: LinkCommand | None = None
    processing_ms: float = float("nan")


class Lockstep:
    """A lock-step run, step by step (:func:`run_lockstep` iterates it).

    Built from the same parts as :func:`run_lockstep`; ``fence``, ``core``,
    ``world`` and ``link`` are open for tests (e.g. ``link.disconnect()``).
    ``truth_sink``: filled with each frame's ground truth by sequence number, for a
    perception stand-in that reads it (:mod:`flexfence.evaluation.oracle`); a perception
    given without backgrounds needs no data files.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: CellConfig,
        *,
        seed: int,
        seconds: float,
        mode: str,
        robot_method: str = "thesis",
        background: Background | Sequence[Background] | None = None,
        calibration: CalibrationRecord | Sequence[CalibrationRecord] | None = None,
        settings: RuntimeSettings | None = None,
        perception: Any = None,
        planner: Any = None,
        truth_sink: dict[int, GroundTruth] | None = None,
        exact_calibration: bool = False,
        loop: bool = True,
    ) -> None:
        if seconds <= 0:
            raise ValueError(f"seconds must be positive, got {seconds}")
        self.settings = settings if settings is not None else RuntimeSettings()
        self.clock = SimClock(0.0)
        self.world = SimWorld(scenario, config, seed=seed)
        # As the live cell (runtime.simcell): the people repeat the scenario every
        # duration_s while the robot's routine goes on, so a run longer than the
        # scenario meets its people again, as `flexfence run` does.
        self.loop_s = scenario.duration_s if loop else None
        self._capture_s = 0.0  # run time of the step the world renders (its robot's pose)
        cam = self.world.cameras[0]
        self.period_s = 1.0 / cam.config.frame_rate_hz
        self.n_frames = max(1, round(seconds / self.period_s))
        # Every camera perception uses, the primary first; one given background or
        # calibration is the primary's, the others' are made as for the primary.
        self.camera_indices = perceiving_cameras(config, robot_method)
        # As `flexfence run` makes them: the automated calibration, then the background.
        calibrations = cell_calibrations(
            config,
            self.camera_indices,
            seed=seed,
            source="exact" if exact_calibration else "acquired",
            given=_per_camera(calibration, len(self.camera_indices)),
            world=self.world,
        )
        backgrounds = _per_camera(background, len(self.camera_indices))
        # A perception given without backgrounds brings its own (a stand-in of the truth).
        own_data = perception is not None and background is None
        for j, k in enumerate(self.camera_indices):
            if backgrounds[j] is None and not own_data:
                backgrounds[j] = acquire_background_sim(
                    scenario, config, seed=seed, calibration=calibrations[j], camera_index=k
                )
        self.core = MotionCore(
            arm=self.world.arm,
            config=MotionConfig.from_robot(config.robot),
            clock=self.clock,
            q0_rad=self.world.routine.start_q,
        )
        core = self.core
        self.world.joint_source = lambda _t: core.sync(self._capture_s).q_rad
        self.link = InProcessLink(core, self.clock)
        self.link_period_s = config.robot.loop_period_ms / 1000.0
        self.fence = build_fence(
            config,
            scenario,
            mode=mode,
            robot_method=robot_method,
            cameras=[self.world.cameras[k].model for k in self.camera_indices],
            backgrounds=backgrounds,
            calibrations=calibrations,
            client=self.link,
            clock=self.clock,
            frame_period_s=self.period_s,
            settings=self.settings,
            perception=perception,
            planner=planner,
            own_data=own_data,
        )
        self.planner = self.fence.planner_impl
        self.truth_sink = truth_sink
        self._held: list[LinkCommand] = []
        self.fence.planner.submit = self._held.append
        self.arrivals = 0
        self.goals = GoalCounter(self.planner)
        self._last_phase = core.state.phase
        self.camera_running = True

    def stop_stage(self, name: str) -> None:
        """Switch a stage off as the threaded runtime does (only ``camera`` here)."""
        if name != "camera":
            raise ValueError(f"lock-step runs can switch off the camera only, not {name!r}")
        self.camera_running = False
        self.fence.stage_stopped(name)
        self.fence.link.loop.forward()  # the stop goes out now, not at the next event

    def start_stage(self, name: str) -> None:
        if name != "camera":
            raise ValueError(f"lock-step runs can switch on the camera only, not {name!r}")
        self.camera_running = True
        self.fence.stage_started(name)

    def scenario_time(self, t_s: float) -> float:
        """Scenario time (s) of run time ``t_s``: ``t_s mod duration_s`` when looping."""
        return t_s % self.loop_s if self.loop_s else t_s

    def _world_time(self, t_s: float) -> float:
        """Pose the world's robot at run time ``t_s``; the scenario time to render."""
        self._capture_s = t_s
        return self.scenario_time(t_s)

    def _goals_reached(self) -> int:
        """The planner's work-routine goals reached, else the motion core's arrivals."""
        return self.goals.update() if self.goals.known else self.arrivals

    def _latched(self) -> bool:
        return bool(self.planner.latched)

    def _step(self, p: _Pending) -> LockstepStep:
        return LockstepStep(
            t_s=p.t_s,
            frame=p.frame,
            result=p.result,
            state=p.state,
            command=None if p.command is None else p.command.command,
            truth=p.truth,
            robot_truth=p.robot_truth,
            goals_reached=self._goals_reached(),
            latched=self._latched(),
            processing_ms=p.processing_ms,
            stop_reason=self.fence.supervisor.stop_reason(),
        )

    def _dropped(self, seq: int, t_s: float) -> LockstepStep:
        truth = self.world.step(self._world_time(t_s))
        return LockstepStep(
            t_s=t_s,
            frame=None,
            result=None,
            state=None,
            command=None,
            truth=truth,
            robot_truth=core_state(self.world.arm, self.core.sync(t_s)),
            goals_reached=self._goals_reached(),
            latched=self._latched(),
            processing_ms=float("nan"),
            stop_reason=self.fence.supervisor.stop_reason(),
        )

    def __iter__(self) -> Iterator[LockstepStep]:
        s = self.settings
        order = itertools.count()
        cam = self.world.cameras[0]
        schedule = FrameSchedule(
            self.period_s, cam.config.latency_s, cam.config.timing, self.world.timing_rngs[0]
        )
        # (time, priority, order, kind, payload): polls first at equal times.
        events: list[tuple[float, int, int, str, Any]] = [(0.0, 0, next(order), "poll", None)]
        next_seq = 0  # the next sequence number whose capture is not yet scheduled

        def schedule_next() -> None:
            nonlocal next_seq
            if next_seq >= self.n_frames:
                return
            due = schedule.next()
            for seq in range(next_seq, min(due.seq, self.n_frames)):  # dropped frames
                heapq.heappush(events, (seq * self.period_s, 2, next(order), "dropped", seq))
            next_seq = due.seq + 1
            if due.seq < self.n_frames:
                heapq.heappush(events, (due.capture_s, 2, next(order), "capture", due))

        schedule_next()
        end_s = self.n_frames * self.period_s + cam.config.latency_s + s.processing_latency_s
        loop = self.fence.link.loop
        while events:
            t, _, _, kind, payload = heapq.heappop(events)
            if t > self.clock.now():
                self.clock.advance(t - self.clock.now())
            state = self.core.sync(t)
            if kind == "poll":
                self._count_arrival(state.phase)
                loop.poll()
                self.fence.link.run_cycle_hooks(t)
                if t + self.link_period_s < end_s + 1e-9:
                    heapq.heappush(events, (t + self.link_period_s, 0, next(order), "poll", None))
            elif kind == "dropped":
                yield self._dropped(int(payload), t)
            elif kind == "capture":
                due = payload
                schedule_next()
                # One trigger for every camera perception uses: their frames of this
                # capture travel with the primary's (Frame.companions).
                t_world = self._world_time(t)
                views = [
                    (self.world.cameras[k], self.world.camera_render(k, t_world, due.seq))
                    for k in self.camera_indices
                ]
                truth = self.world.step(t_world)
                truth = replace(
                    truth,
                    labels={c.config.id: r.labels for c, r in views},
                    contact_seen=SimWorld.contact_seen(truth, views),
                )
                # Stamped with the run's capture time, as the live camera stamps them.
                frames = [replace(r.frame, timestamp=t) for _, r in views]
                frame = frames[0]
                if len(frames) > 1:
                    frame = replace(frame, companions=tuple(frames[1:]))
                if self.truth_sink is not None:
                    self.truth_sink[due.seq] = truth
                pending = _Pending(due.seq, t, frame, truth, core_state(self.world.arm, state))
                if not self.camera_running:
                    yield replace(self._dropped(due.seq, t), truth=truth)
                    continue
                heapq.heappush(events, (due.delivery_s, 1, next(order), "available", pending))
            elif kind == "available":
                pending = payload
                packet = self.fence.camera.accept(pending.frame, t)
                wall0 = time.perf_counter()
                result = self.fence.perceive(packet)
                command = None if result is None else self.fence.plan(result)
                pending.processing_ms = (time.perf_counter() - wall0) * 1e3
                if result is not None:
                    pending.result, pending.state = result.result, result.state
                pending.command = command
                held = list(self._held)
                self._held.clear()
                if s.processing_latency_s > 0:
                    heapq.heappush(
                        events,
                        (t + s.processing_latency_s, 3, next(order), "send", (pending, held)),
                    )
                    continue
                for c in held:
                    loop.submit(c)
                loop.forward()
                self._check_pose(pending)
                yield self._step(pending)
                continue
            elif kind == "send":
                pending, held = payload
                for c in held:
                    loop.submit(c)
                loop.forward()
                self._check_pose(pending)
                yield self._step(pending)
                continue
            loop.forward()

    def _check_pose(self, pending: _Pending) -> None:
        """The camera-pose check after the frame's command went out, as the live run."""
        if self.camera_running:
            self.fence.check_camera_pose(pending.frame)
            self.fence.link.loop.forward()  # a new fault's stop goes out now

    def _count_arrival(self, phase: Phase) -> None:
        if phase == "IDLE" and self._last_phase == "MOVING":
            self.arrivals += 1
        self._last_phase = phase


def _per_camera(value: Any, n: int) -> list[Any]:
    """``value`` as a list of ``n``: a sequence as it is, one item as the first, None as none."""
    if value is None:
        return [None] * n
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{n} cameras perceive, got {len(value)} data files")
        return list(value)
    return [value] + [None] * (n - 1)


def run_lockstep(
    scenario: Scenario,
    config: CellConfig,
    *,
    seed: int,
    seconds: float,
    mode: str,
    robot_method: str = "thesis",
    background: Background | Sequence[Background] | None = None,
    calibration: CalibrationRecord | Sequence[CalibrationRecord] | None = None,
    settings: RuntimeSettings | None = None,
    perception: Any = None,
    planner: Any = None,
    exact_calibration: bool = False,
) -> Iterator[LockstepStep]:
    """Run ``scenario`` for ``seconds`` in lock-step; one :class:`LockstepStep` per frame.

    Parameters
    ----------
    scenario, config, seed: the simulated cell (the seed overrides the scenario's).
    seconds: simulated length; ``round(seconds * frame_rate)`` frames.
    mode: planner mode (``flexfence.runtime.components.PLANNER_MODES``).
    robot_method: perception's robot method, ``thesis`` or ``model``.
    background: one per camera perception uses
        (:func:`~flexfence.runtime.components.perceiving_cameras`: every camera with
        the ``model`` method, the first with the thesis's), or one for the first; a
        missing one is acquired in the empty simulated cell with the robot working and
        its model's pixels left out
        (:func:`~flexfence.runtime.components.acquire_background_sim`; pass them to
        save the 500 renders each when running many seeds).
    calibration: likewise; a missing one is the automated calibration as ``flexfence
        run`` makes it (:func:`~flexfence.runtime.components.acquire_calibration_sim`,
        made once per cell, seed and camera in a process).
    settings: deadlines and the lock-step latency model.
    perception, planner: replace the built ones (tests, other implementations).
    exact_calibration: a missing calibration is the simulation's exact one instead (an
        idealisation: the live run never has it).
    """
    return iter(
        Lockstep(
            scenario,
            config,
            seed=seed,
            seconds=seconds,
            mode=mode,
            robot_method=robot_method,
            background=background,
            calibration=calibration,
            settings=settings,
            perception=perception,
            planner=planner,
            exact_calibration=exact_calibration,
        )
    )

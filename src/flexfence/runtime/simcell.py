"""The simulated cell as a real system: world, TCP controller and camera in real time.

:class:`SimCell` starts

* the :class:`~flexfence.sim.world.SimWorld` of a scenario, looping: the world's
  people live on scenario time ``(t - t_start) mod duration``;
* the simulated controller as a real TCP server on 127.0.0.1
  (:class:`~flexfence.runtime.controller_thread.ControllerThread`) whose motion core
  is the world's robot (``SimWorld.joint_source``), so what the planner commands is
  what the camera sees;
* :class:`RealTimeSimCamera`, the world's camera on the wall clock with the camera's
  timing model (``cameras.timing``: latency, default one frame period, jitter, drops):
  each frame is rendered at its capture time and returned at its delivery time; a
  frame whose capture the process missed by more than a period is skipped.

With an external controller (``robot`` given to :class:`SimCell`) no controller
is started and the world's robot shows the robot state the runtime last read.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from flexfence.clock import Clock
from flexfence.config import CellConfig
from flexfence.errors import DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.robot.motion import MotionConfig, MotionCore
from flexfence.runtime.components import perceiving_cameras
from flexfence.runtime.controller_thread import ControllerThread
from flexfence.sensors.base import FrameSource
from flexfence.sensors.simulated import FrameSchedule, ScheduledFrame
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth, SimWorld

log = logging.getLogger(__name__)


class RealTimeSimCamera(FrameSource):
    """Camera ``camera_index`` of ``world`` in real time on ``clock`` (module docstring).

    Frames are stamped with the capture time on ``clock``; the world is rendered at
    scenario time ``(t - start_s) mod loop_s`` (no wrap when ``loop_s`` is None).
    The cameras ``companion_indices`` are triggered with it: their frames of the same
    capture come in the frame's ``companions`` (fused perception).
    Counts contacts in the world's truth (a person's distance to the robot dropping
    to zero or below) in :attr:`contacts`.
    """

    def __init__(
        self,
        world: SimWorld,
        clock: Clock,
        *,
        camera_index: int = 0,
        loop_s: float | None = None,
        companion_indices: Sequence[int] = (),
    ) -> None:
        self.world = world
        self.clock = clock
        self.camera_index = camera_index
        self.companion_indices = tuple(companion_indices)
        self.camera_indices = (camera_index, *self.companion_indices)
        self.loop_s = loop_s
        self._sim_camera = world.cameras[camera_index]
        self.period_s = 1.0 / self._sim_camera.config.frame_rate_hz
        self._schedule: FrameSchedule | None = None
        self._due: ScheduledFrame | None = None
        self._frame: Frame | None = None
        self.start_s = 0.0
        self._connected = False
        self.capture_s = 0.0
        self.last_truth: GroundTruth | None = None
        self.contacts = 0
        self.closest_m = math.inf
        self._touching: set[str] = set()
        self.skipped = 0
        self.on_truth: Callable[[GroundTruth], None] | None = None

    @property
    def camera(self) -> CameraModel:
        return self._sim_camera.model

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self.start_s = self.clock.now()
        config = self._sim_camera.config
        self._schedule = FrameSchedule(
            self.period_s,
            config.latency_s,
            config.timing,
            self.world.timing_rngs[self.camera_index],
            start_s=self.start_s,
        )
        self._due = None
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def scenario_time(self, t_s: float) -> float:
        t = t_s - self.start_s
        return t % self.loop_s if self.loop_s else t

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame: rendered at its capture time, returned at its delivery time
        (the camera's timing model); frames whose capture passed more than a period ago
        (the process fell behind) are skipped and counted in :attr:`skipped`."""
        self._require_connected()
        assert self._schedule is not None
        if self._due is None:
            self._due = self._schedule.next()
            while self.clock.now() - self._due.capture_s > self.period_s:
                self.skipped += 1
                self._due = self._schedule.next()
            wait = self._due.capture_s - self.clock.now()
            if wait > timeout_s:
                self.clock.sleep(timeout_s)
                raise DeviceError(f"camera {self.camera.camera_id}: no frame within {timeout_s} s")
            if wait > 0:
                self.clock.sleep(wait)  # the capture instant (mid-exposure)
            due = self._due
            self.capture_s = due.capture_s
            t_scenario = self.scenario_time(due.capture_s)
            frames = [
                dataclasses.replace(
                    self.world.camera_render(k, t_scenario, due.seq).frame,
                    timestamp=due.capture_s,
                )
                for k in self.camera_indices
            ]
            truth = self.world.step(t_scenario)
            self._note_truth(truth)
            self._frame = frames[0]
            if len(frames) > 1:
                self._frame = dataclasses.replace(frames[0], companions=tuple(frames[1:]))
        due = self._due
        wait = due.delivery_s - self.clock.now()
        if wait > timeout_s:
            self.clock.sleep(timeout_s)
            raise DeviceError(f"camera {self.camera.camera_id}: no frame within {timeout_s} s")
        if wait > 0:
            self.clock.sleep(wait)  # the camera's latency: readout and transfer
        self._due = None
        frame = self._frame
        assert frame is not None
        return frame

    def _note_truth(self, truth: GroundTruth) -> None:
        self.last_truth = truth
        if self.on_truth is not None:
            self.on_truth(truth)
        for name, distance in truth.min_distance_robot_person().items():
            self.closest_m = min(self.closest_m, distance)
            if distance <= 0.0 and name not in self._touching:
                self.contacts += 1
                self._touching.add(name)
                log.warning("ground truth: contact robot - %s", name)
            elif distance > 0.0:
                self._touching.discard(name)


class SimCell:
    """World, simulated TCP controller and real-time camera (module docstring).

    Parameters
    ----------
    scenario, config, seed: the simulated cell.
    clock: the wall clock shared with the runtime (frames and robot states compare).
    external_robot: a function giving the robot joints (6,) rad to show when an
        external controller drives the robot; None starts the simulated controller.
    loop: repeat the scenario endlessly.
    realtime_priority: SCHED_FIFO priority of the simulated controller's thread, where
        permitted (:mod:`flexfence.runtime.priority`); None: ordinary scheduling.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: CellConfig,
        *,
        seed: int,
        clock: Clock,
        external_robot: Callable[[], NDArray[np.float64] | None] | None = None,
        loop: bool = True,
        realtime_priority: int | None = None,
    ) -> None:
        self.scenario = scenario
        self.config = config
        self.clock = clock
        self.world = SimWorld(scenario, config, seed=seed)
        self.core: MotionCore | None = None
        self.controller: ControllerThread | None = None
        start_q = self.world.routine.start_q
        # Every camera perception uses is triggered together (perceiving_cameras).
        indices = perceiving_cameras(config, None)
        self.camera = RealTimeSimCamera(
            self.world,
            clock,
            loop_s=scenario.duration_s if loop else None,
            companion_indices=indices[1:],
        )
        camera = self.camera
        if external_robot is None:
            core = MotionCore(
                arm=self.world.arm,
                config=MotionConfig.from_robot(config.robot),
                clock=clock,
                q0_rad=start_q,
            )
            self.core = core
            self.controller = ControllerThread(
                "127.0.0.1",
                0,
                core=core,
                robot=config.robot,
                clock=clock,
                realtime_priority=realtime_priority,
            )
            self.world.joint_source = lambda _t: core.sync(camera.capture_s).q_rad
        else:
            read = external_robot

            def shown(_t: float) -> NDArray[np.float64]:
                q = read()
                return start_q if q is None else q

            self.world.joint_source = shown

    @property
    def camera_models(self) -> list[CameraModel]:
        """The perceiving cameras' models, the primary first."""
        return [self.world.cameras[k].model for k in self.camera.camera_indices]

    @property
    def port(self) -> int:
        if self.controller is None:
            raise ValueError("no simulated controller in this cell (external robot)")
        return self.controller.port

    def start(self) -> None:
        if self.controller is not None:
            self.controller.start()
            log.info("simulated controller on 127.0.0.1:%d", self.controller.port)

    def stop(self) -> None:
        if self.controller is not None:
            self.controller.stop()

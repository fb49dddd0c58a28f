"""The simulated ToF camera as a frame source: renders the :class:`SimWorld` on a clock."""

from __future__ import annotations

from flexfence.clock import Clock, SimClock
from flexfence.frames import CameraModel, Frame
from flexfence.sensors.base import FrameSource
from flexfence.sim.world import GroundTruth, SimWorld


class SimulatedCamera(FrameSource):
    """Camera ``camera_index`` of ``world``, one frame per camera period.

    On a :class:`SimClock`, ``read`` advances the clock by one period (lock-step
    simulation); on a wall clock it sleeps until the next frame is due.
    """

    def __init__(self, world: SimWorld, clock: Clock, camera_index: int = 0) -> None:
        self.world = world
        self.clock = clock
        self.camera_index = camera_index
        self._sim_camera = world.cameras[camera_index]
        self.period_s = 1.0 / self._sim_camera.config.frame_rate_hz
        self._seq = 0
        self._next_s = 0.0
        self._connected = False
        self.last_truth: GroundTruth | None = None

    @property
    def camera(self) -> CameraModel:
        return self._sim_camera.model

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._next_s = self.clock.now()
        self._connected = True

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        wait = self._next_s - self.clock.now()
        if wait > 0:
            self.clock.sleep(wait)
        t = self.clock.now()
        renders, truth = self.world.render(t, self._seq)
        self.last_truth = truth
        self._seq += 1
        self._next_s = t + self.period_s
        if isinstance(self.clock, SimClock):
            self.clock.advance(self.period_s)
        return renders[self.camera_index].frame

    def disconnect(self) -> None:
        self._connected = False

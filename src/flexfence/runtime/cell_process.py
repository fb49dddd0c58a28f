"""The simulated cell in a process of its own, as a real cell is outside the fence's.

:class:`CellProcess` runs a :class:`~flexfence.runtime.simcell.SimCell` -- the world,
the simulated TCP controller whose motion core is the world's robot, and the camera
in real time -- in a child process, and hands its frames to the fence through a
pipe (:class:`ProcessSimCamera`). The fence reaches the controller over TCP as
before. Why: rendering the cameras costs about 5 ms per camera and frame in
Python and MuJoCo; in the fence's process it competed with the perception for the
interpreter lock on every frame (a frame is rendered at its capture, when the
frame before it is perceived). In a process of its own the simulated cell takes
the other core, as the cameras and the controller of a real cell do.

Both processes stamp time with ``time.monotonic`` (CLOCK_MONOTONIC, one clock for
the whole machine), so the frames' capture times are on the fence's clock.

The child ignores SIGINT: Ctrl-C reaches the fence, which stops the robot first and
then ends the cell (:meth:`CellProcess.stop`). The child ends by itself when the
fence's end of the pipe closes (the fence died): its controller stops with it, and
a robot that loses its controller stands.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from flexfence.clock import WallClock
from flexfence.config import CellConfig
from flexfence.errors import DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.sensors.base import FrameSource
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0  # a spawned interpreter imports MuJoCo and builds the world
_PAUSED = "paused"  # the child's answer to "disconnect" and "stop": no frame follows it


@dataclass(frozen=True)
class _Hello:
    """What the child tells the fence once its cell runs."""

    port: int
    cameras: list[CameraModel]
    camera_indices: tuple[int, ...]
    period_s: float


@dataclass(frozen=True)
class _Delivery:
    """One capture: its frame (companions inside), its truth and the camera's counts."""

    frame: Frame
    capture_s: float
    truth: GroundTruth | None
    contacts: int
    closest_m: float
    skipped: int


def _serve(
    conn: Connection,
    scenario: Scenario,
    config: CellConfig,
    seed: int,
    realtime_priority: int | None,
    level: int,
) -> None:
    """The child: run the cell, send its frames while connected, end on "stop" or EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the fence stops the robot first
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from flexfence.runtime.simcell import SimCell

    cell = SimCell(
        scenario, config, seed=seed, clock=WallClock(), realtime_priority=realtime_priority
    )
    cell.start()
    camera = cell.camera
    try:
        conn.send(_Hello(cell.port, cell.camera_models, camera.camera_indices, camera.period_s))
        while True:
            message = conn.recv()
            if message == "stop":
                conn.send(_PAUSED)
                return
            if message != "connect":
                conn.send(_PAUSED)
                continue
            camera.connect()
            while not conn.poll():
                try:
                    frame = camera.read(timeout_s=1.0)
                except DeviceError as exc:
                    log.warning("simulated camera: %s", exc)
                    continue
                conn.send(
                    _Delivery(
                        frame,
                        camera.capture_s,
                        camera.last_truth,
                        camera.contacts,
                        camera.closest_m,
                        camera.skipped,
                    )
                )
            camera.disconnect()
            message = conn.recv()
            conn.send(_PAUSED)  # nothing more follows: the fence stops draining here
            if message == "stop":
                return
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return  # the fence is gone: end the controller with it
    finally:
        cell.stop()


def _drain(conn: Connection, timeout_s: float) -> None:
    """Read and drop what the child sends until it says no frame follows: a child
    blocked sending a frame into a full pipe finishes that send and sees the request."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0 and conn.poll(left):
        if conn.recv() == _PAUSED:
            return


class ProcessSimCamera(FrameSource):
    """The child's camera as the fence sees it: frames from the pipe.

    The same figures as :class:`~flexfence.runtime.simcell.RealTimeSimCamera`:
    ``capture_s``, ``contacts``, ``closest_m``, ``skipped`` (frames the cell's camera
    skipped, plus those that waited in the pipe behind a newer one), ``last_truth``
    and ``on_truth`` (called in the fence's camera thread, with each frame).
    """

    def __init__(self, conn: Connection, hello: _Hello) -> None:
        self._conn = conn
        self._models = hello.cameras
        self.camera_indices = hello.camera_indices
        self.period_s = hello.period_s
        self.capture_s = 0.0
        self.contacts = 0
        self.closest_m = math.inf
        self.last_truth: GroundTruth | None = None
        self.on_truth: Callable[[GroundTruth], None] | None = None
        self._skipped_by_cell = 0
        self._skipped_here = 0
        self._connected = False

    @property
    def camera(self) -> CameraModel:
        return self._models[0]

    @property
    def skipped(self) -> int:
        return self._skipped_by_cell + self._skipped_here

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if not self._connected:
            self._conn.send("connect")
            self._connected = True

    def disconnect(self) -> None:
        if self._connected:
            self._connected = False
            try:
                self._conn.send("disconnect")
                _drain(self._conn, timeout_s=5.0)
            except (BrokenPipeError, EOFError, OSError):
                pass

    def read(self, timeout_s: float = 1.0) -> Frame:
        """The newest frame the cell delivered, waiting up to ``timeout_s`` for one."""
        self._require_connected()
        try:
            if not self._conn.poll(timeout_s):
                raise DeviceError(f"camera {self.camera.camera_id}: no frame within {timeout_s} s")
            delivery = self._conn.recv()
            while self._conn.poll(0):  # fell behind: the newest counts, the rest are skipped
                delivery = self._conn.recv()
                self._skipped_here += 1
        except (EOFError, OSError) as exc:
            raise DeviceError(f"camera {self.camera.camera_id}: the simulated cell ended") from exc
        if not isinstance(delivery, _Delivery):
            raise DeviceError(f"camera {self.camera.camera_id}: unexpected {delivery!r}")
        self.capture_s = delivery.capture_s
        self.contacts = delivery.contacts
        self.closest_m = delivery.closest_m
        self._skipped_by_cell = delivery.skipped
        if delivery.truth is not None:
            self.last_truth = delivery.truth
            if self.on_truth is not None:
                self.on_truth(delivery.truth)
        return delivery.frame

    def _require_connected(self) -> None:
        if not self._connected:
            raise DeviceError(f"camera {self.camera.camera_id} is not connected")


class CellProcess:
    """:class:`~flexfence.runtime.simcell.SimCell` in a child process (module docstring).

    ``camera`` is the fence's :class:`ProcessSimCamera`, ``port`` the simulated
    controller's TCP port on 127.0.0.1, ``camera_models`` the perceiving cameras'
    models (the primary first). Start the child with :meth:`start`; :meth:`stop`
    ends it (its controller with it).
    """

    def __init__(
        self,
        scenario: Scenario,
        config: CellConfig,
        *,
        seed: int,
        realtime_priority: int | None = None,
    ) -> None:
        self._args: tuple[Any, ...] = (scenario, config, seed, realtime_priority)
        self._process: Any = None
        self._conn: Connection | None = None
        self._hello: _Hello | None = None
        self._camera: ProcessSimCamera | None = None

    def start(self) -> None:
        """Spawn the child and wait until its controller listens (DeviceError if not)."""
        context = multiprocessing.get_context("spawn")  # no threads or locks inherited
        conn, child_conn = context.Pipe()
        level = logging.getLogger("flexfence").getEffectiveLevel()
        self._process = context.Process(
            target=_serve,
            args=(child_conn, *self._args, level),
            name="flexfence-sim-cell",
            daemon=True,
        )
        self._process.start()
        child_conn.close()
        self._conn = conn
        if not conn.poll(START_TIMEOUT_S):
            self.stop()
            raise DeviceError(f"the simulated cell did not start within {START_TIMEOUT_S:g} s")
        try:
            self._hello = conn.recv()
        except EOFError:
            self.stop()
            raise DeviceError("the simulated cell ended while starting") from None
        assert self._hello is not None
        self._camera = ProcessSimCamera(conn, self._hello)
        log.info("simulated cell in process %d, controller on 127.0.0.1:%d", self.pid, self.port)

    @property
    def pid(self) -> int:
        return int(self._process.pid) if self._process is not None else -1

    @property
    def camera(self) -> ProcessSimCamera:
        if self._camera is None:
            raise ValueError("the simulated cell has not started")
        return self._camera

    @property
    def port(self) -> int:
        if self._hello is None:
            raise ValueError("the simulated cell has not started")
        return self._hello.port

    @property
    def camera_models(self) -> list[CameraModel]:
        if self._hello is None:
            raise ValueError("the simulated cell has not started")
        return list(self._hello.cameras)

    def stop(self, timeout_s: float = 5.0) -> None:
        """End the child (its controller stops with it); kill it if it hangs."""
        if self._conn is not None:
            try:
                self._conn.send("stop")
                _drain(self._conn, timeout_s)
            except (BrokenPipeError, EOFError, OSError):
                pass
        if self._process is not None:
            self._process.join(timeout_s)
            if self._process.is_alive():
                log.warning("simulated cell did not end within %.0f s: killed", timeout_s)
                self._process.kill()
                self._process.join(timeout_s)
        if self._conn is not None:
            self._conn.close()
            self._conn = None

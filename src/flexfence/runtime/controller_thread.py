"""The simulated controller on its own thread and event loop (tests, benchmarks, the sim cell).

Threads live in :mod:`flexfence.runtime` (ARCHITECTURE.md); this moved here from
``robot/controller_sim.py``.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from types import TracebackType
from typing import TypeVar

from flexfence.clock import Clock
from flexfence.config import RobotConfig
from flexfence.errors import DeviceError, FlexfenceError
from flexfence.robot.controller_sim import IDLE_TIMEOUT_S, SimController
from flexfence.robot.motion import MotionCore
from flexfence.runtime.priority import request_realtime

T = TypeVar("T")


async def _call(fn: Callable[[], T]) -> T:
    return fn()


class ControllerThread:
    """A :class:`SimController` on its own thread and event loop (tests, benchmarks, sim cell).

    >>> with ControllerThread() as ctl:
    ...     ctl.port > 0
    True
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        robot: RobotConfig | None = None,
        core: MotionCore | None = None,
        clock: Clock | None = None,
        start_timeout_s: float = 5.0,
        realtime_priority: int | None = None,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
    ) -> None:
        self.host = host
        self.realtime_priority = realtime_priority
        #: What the system granted the server's thread (None: ordinary scheduling).
        self.realtime_granted: int | None = None
        self._requested_port = port
        self._robot = robot
        self._core = core
        self._clock = clock
        self._idle_timeout_s = idle_timeout_s
        self._start_timeout_s = start_timeout_s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._controller: SimController | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._port = 0

    @property
    def controller(self) -> SimController:
        if self._controller is None:
            raise DeviceError("the controller thread is not running")
        return self._controller

    @property
    def core(self) -> MotionCore:
        return self.controller.core

    @property
    def port(self) -> int:
        return self._port

    def start(self) -> ControllerThread:
        self._started.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="controller-sim", daemon=True)
        self._thread.start()
        if not self._started.wait(self._start_timeout_s):
            raise DeviceError("the simulated controller did not start in time")
        if isinstance(self._error, FlexfenceError):
            raise self._error  # a bad setting or address says so itself
        if self._error is not None:
            raise DeviceError(f"the simulated controller failed to start: {self._error}")
        return self

    def _run(self) -> None:
        if self.realtime_priority is not None:
            # The controller a real cell has is a real-time device of its own; the simulated
            # one shares the machine, so its replies get the same scheduling as the runtime.
            self.realtime_granted = request_realtime(self.realtime_priority)
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        try:
            controller = SimController(
                self._robot, core=self._core, clock=self._clock, idle_timeout_s=self._idle_timeout_s
            )
            await controller.start(self.host, self._requested_port)
        except BaseException as exc:
            self._error = exc
            self._started.set()
            return
        self._controller = controller
        self._port = controller.port
        self._started.set()
        try:
            await self._stop.wait()
        finally:
            await controller.close()

    def call(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on the server's loop thread, wait for it and return its result."""
        loop = self._loop
        if loop is None:
            raise DeviceError("the controller thread is not running")
        future = asyncio.run_coroutine_threadsafe(_call(fn), loop)
        return future.result(self._start_timeout_s)

    def operator_reset(self) -> tuple[str, ...]:
        """The panel's operator reset (see :meth:`SimController.operator_reset`)."""
        return self.call(self.controller.operator_reset)

    def stop(self) -> None:
        """Close the server and every connection (a server killed mid-motion) and join."""
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            loop.call_soon_threadsafe(self._stop.set)
            thread.join(self._start_timeout_s)
        self._thread = None
        self._loop = None

    def __enter__(self) -> ControllerThread:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

"""The live dashboard in a process of its own: the fence's interpreter only hands over,
at the page's pace, the latest frame's products.

Encoding a frame for the page (images, masks, the 3-D scene, JSON) takes tens of
milliseconds of interpreter time. On a thread of the fence's process that thread
holds the interpreter lock while the operating system may deschedule it, and the
stages wait (measured: docs/dashboard.md). So :class:`DashboardProcess` runs the
server in a child process (``spawn``); the fence's process keeps the
:class:`~flexfence.dashboard.publisher.Publisher` and one :class:`Bridge` thread
that answers the child's requests over a pipe: the latest view (pickled: a copy
of its arrays, about a millisecond), the status, the static scene, a control.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time
import types
from multiprocessing.reduction import ForkingPickler
from typing import Any

from flexfence.dashboard.sources import ControlError, Controls, LiveSource
from flexfence.dashboard.views import FrameView
from flexfence.errors import ConfigError

log = logging.getLogger(__name__)


def read_only(values: dict[Any, Any]) -> types.MappingProxyType[Any, Any]:
    """A read-only mapping of ``values`` (how the pipe rebuilds a result's mappings)."""
    return types.MappingProxyType(values)


def _mappingproxy(m: types.MappingProxyType[Any, Any]) -> tuple[Any, tuple[dict[Any, Any]]]:
    return read_only, (dict(m),)


# Results carry read-only mappings (``timings_ms``); the pipe's pickler learns them.
ForkingPickler.register(types.MappingProxyType, _mappingproxy)

WAIT_S = 0.5
"""Longest a request for a new frame waits in the fence's process, s."""
POLL_S = 0.02


class Bridge:
    """The fence's side: answers the dashboard process's requests on one thread."""

    def __init__(self, source: LiveSource, conn: Any) -> None:
        self.source = source
        self.conn = conn
        self.thread = threading.Thread(
            target=self._serve, name="flexfence-dashboard-bridge", daemon=True
        )

    def start(self) -> Bridge:
        self.thread.start()
        return self

    def _answer(self, request: tuple[Any, ...]) -> tuple[Any, ...]:
        kind = request[0]
        source = self.source
        if kind == "view":
            # The newest frame the page has not had, waiting a little for one.
            end = time.monotonic() + WAIT_S
            while source.seq == request[1] and time.monotonic() < end:
                time.sleep(POLL_S)
            seq = source.seq
            return ("view", seq, source.view() if seq != request[1] else None)
        if kind == "status":
            return ("status", source.status())
        if kind == "static":
            return ("static", source.static())
        if kind == "control":
            _, name, args = request
            try:
                return ("ok", getattr(source.controls, name)(*args))
            except ControlError as exc:
                return ("refused", exc.status, exc.reason)
        return ("refused", 400, f"unknown request {kind!r}")

    def _serve(self) -> None:
        while True:
            try:
                request = self.conn.recv()
            except (EOFError, OSError):
                return
            try:
                answer = self._answer(request)
            except Exception as exc:  # the page shows it; the fence does not depend on it
                log.exception("dashboard request %r failed", request[0])
                answer = ("refused", 500, f"{type(exc).__name__}: {exc}")
            try:
                self.conn.send(answer)
            except (EOFError, OSError):
                return
            except Exception as exc:  # not picklable: say so rather than fall silent
                log.exception("dashboard answer to %r could not be sent", request[0])
                self.conn.send(("refused", 500, f"{type(exc).__name__}: {exc}"))


class _ProxyControls(Controls):
    def __init__(self, proxy: ProxySource) -> None:
        self.proxy = proxy

    def _call(self, name: str, *args: Any) -> str:
        answer = self.proxy.ask(("control", name, args))
        if answer[0] == "ok":
            return str(answer[1])
        raise ControlError(int(answer[1]), str(answer[2]))

    def reset_contact(self) -> str:
        return self._call("reset_contact")

    def set_mode(self, mode: str) -> str:
        return self._call("set_mode", mode)

    def set_stage(self, name: str, running: bool) -> str:
        return self._call("set_stage", name, running)

    def acquire_background(self) -> str:
        return self._call("acquire_background")

    def calibrate(self) -> str:
        return self._call("calibrate")

    def jog(self, axis: int, step_rad: float) -> str:
        return self._call("jog", axis, step_rad)


class ProxySource:
    """The dashboard process's view of the live run: every call a request over the pipe
    (one at a time)."""

    kind = "live"

    def __init__(self, conn: Any, config: Any, geometries: Any, arm: Any) -> None:
        self.conn = conn
        self.config = config
        self.geometries = geometries
        self.arm = arm
        self.controls: Controls = _ProxyControls(self)
        self._lock = threading.Lock()
        self._seq = 0
        self._view: FrameView | None = None
        self._static: dict[str, Any] | None = None

    def ask(self, request: tuple[Any, ...]) -> tuple[Any, ...]:
        with self._lock:
            self.conn.send(request)
            answer: tuple[Any, ...] = self.conn.recv()
            return answer

    @property
    def seq(self) -> int:
        """Results published so far; asks for the newest frame (waits up to WAIT_S)."""
        answer = self.ask(("view", self._seq))
        if answer[0] != "view":
            log.warning("no frame from the fence's process: %s", answer[-1])
            return self._seq
        _, seq, view = answer
        if view is not None:
            self._seq, self._view = int(seq), view
        return self._seq

    def view(self) -> FrameView | None:
        return self._view

    def status(self) -> dict[str, Any]:
        answer = self.ask(("status",))
        return dict(answer[1]) if answer[0] == "status" else {}

    def static(self) -> dict[str, Any]:
        if self._static is not None:
            return self._static
        static = dict(self.ask(("static",))[1])
        if not static.get("starting"):
            self._static = static
        return static


def _child(conn: Any, ready: Any, config: Any, geometries: Any, arm: Any, token: str,
           host: str, port: int) -> None:  # fmt: skip
    """The dashboard process: the server over a :class:`ProxySource`."""
    import os
    import signal

    from flexfence.dashboard.server import Dashboard, DashboardServer

    # Ctrl-C is the fence's to handle (the robot first); it ends this process after.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def orphaned() -> None:  # the fence's process gone without ending this one
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=orphaned, daemon=True).start()
    # As the command line's: warnings (a binding beyond loopback) on stderr.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    source = ProxySource(conn, config, geometries, arm)
    try:
        server = DashboardServer(Dashboard(source, token=token), host, port).start()
    except ConfigError as exc:
        ready.send(("error", str(exc)))
        return
    ready.send(("ready", server.port, server.url))
    assert server._thread is not None
    server._thread.join()


class DashboardProcess:
    """The live dashboard served by a child process (module docstring).

    Same interface as :class:`~flexfence.dashboard.server.DashboardServer` for
    ``flexfence run``: :meth:`start`, :attr:`url`, :attr:`port`, :attr:`token`,
    :meth:`stop`.
    """

    def __init__(self, source: LiveSource, host: str, port: int, token: str) -> None:
        self.source = source
        self.host = host
        self.port = port
        self.token = token
        self.url = ""
        self._process: Any = None
        self._bridge: Bridge | None = None

    def start(self, timeout_s: float = 120.0) -> DashboardProcess:
        ctx = mp.get_context("spawn")
        mine, theirs = ctx.Pipe()
        ready_mine, ready_theirs = ctx.Pipe(duplex=False)
        self._bridge = Bridge(self.source, mine).start()
        self._process = ctx.Process(
            target=_child,
            args=(theirs, ready_theirs, self.source.config, self.source.geometries,
                  self.source.arm, self.token, self.host, self.port),
            name="flexfence-dashboard",
            daemon=True,
        )  # fmt: skip
        self._process.start()
        if not ready_mine.poll(timeout_s):
            self.stop()
            raise ConfigError(f"the dashboard did not start on {self.host}:{self.port}")
        answer = ready_mine.recv()
        if answer[0] != "ready":
            self.stop()
            raise ConfigError(answer[1])
        _, self.port, self.url = answer
        return self

    def stop(self, timeout_s: float = 3.0) -> None:
        if self._process is not None:
            self._process.terminate()
            self._process.join(timeout_s)
            self._process = None

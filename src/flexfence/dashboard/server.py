"""The dashboard's web server: the page, a WebSocket of frames, the operator's controls.

A Starlette application served by uvicorn on a thread of its own
(:class:`DashboardServer`); for ``flexfence run`` that thread is in the dashboard's
own process (:mod:`flexfence.dashboard.process`). Routes:

* ``GET /`` -- the page; ``/static/...`` its scripts (three.js vendored, no CDN);
* ``WS /ws`` -- the page asks ``{"want": "frame"}`` (live: the next new frame;
  review: ``"index": k``) and gets one ``frame`` message per request, so frames go
  at the browser's pace and a slow or stalled browser is sent only the latest;
  the first message is ``static`` (zones, monitored space, the review's timeline);
* ``GET /api/status`` -- the status alone;
* ``POST /api/reset``, ``/api/mode``, ``/api/stage``, ``/api/background``,
  ``/api/calibration``, ``/api/jog`` -- the controls. Each needs the operator
  token (header ``X-Operator-Token``), random per run and printed at start; a
  request without it, or with another, gets 403 and changes nothing.

Encoding runs on one worker thread, at most :data:`MIN_PERIOD_S` apart per page.
The static scene (zones, monitored space) is made once (:meth:`Dashboard.prepare`).
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import threading
import time
from collections.abc import Collection
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from typing import Any

import numpy as np

from flexfence.dashboard.sources import ControlError, ReviewSource
from flexfence.dashboard.views import LAYERS, camera_layers, scene
from flexfence.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TOKEN_HEADER = "X-Operator-Token"
POLL_S = 0.02
"""How often a waiting live request looks for a new frame, s."""
MIN_PERIOD_S = 0.25
"""Live frames go to a browser at most this often (4 per second), s."""
STATUS_PERIOD_S = 0.5
"""The live status (percentiles over every sample) is recomputed at most this often, s."""

Source = Any
"""A :class:`LiveSource`, :class:`ReviewSource` or the dashboard process's proxy
(:class:`~flexfence.dashboard.process.ProxySource`): ``kind``, ``config``,
``geometries``, ``arm``, ``controls``, ``static()``, ``view()``, ``status()``."""


def is_loopback(host: str) -> bool:
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def new_token() -> str:
    """A fresh operator token (random per run)."""
    return secrets.token_urlsafe(18)


class Dashboard:
    """The application over one source (live or review) and one operator token."""

    def __init__(self, source: Source, token: str | None = None) -> None:
        self.source = source
        self.token = token or new_token()
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flexfence-dashboard")
        self._status: tuple[float, dict[str, Any]] | None = None
        self.frames_sent = 0
        self.app = self._build()

    def prepare(self) -> Dashboard:
        """Make the static scene now (it is sent to every page that connects)."""
        self.source.static()
        return self

    def warm_up(self) -> None:
        """Run the layers and scene once on the cameras' backgrounds (first calls of
        numpy's, OpenCV's and the robot model's code paths), before the fence starts."""
        from flexfence.dashboard.views import FrameView
        from flexfence.frames import Frame
        from flexfence.robot import kinematics
        from flexfence.robot.state import RobotState

        geometries = [g for g in self.source.geometries if g.background_m is not None]
        if not geometries:
            return
        frames = [
            Frame(
                distance=np.ascontiguousarray(g.background_m, np.float32),
                amplitude=np.zeros(g.camera.shape, np.uint16),
                timestamp=0.0,
                camera_id=g.camera.camera_id,
            )
            for g in geometries
        ]
        q = np.zeros(kinematics.N_AXES)
        state = RobotState(t_s=0.0, q_rad=q, T_base_tcp=kinematics.forward(self.source.arm, q))
        view = FrameView(seq=0, t_s=0.0, frames=frames, results=[None] * len(frames), state=state)
        try:
            for k, g in enumerate(geometries):
                camera_layers(view, k, g, self.source.config, self.source.arm)
            json.dumps(scene(view, geometries, self.source.arm))
        except Exception:  # a warm-up is no test of the data
            log.debug("dashboard warm-up raised", exc_info=True)

    # -- messages ----------------------------------------------------------------

    def _status_now(self, index: int | None) -> dict[str, Any]:
        if isinstance(self.source, ReviewSource):
            return self.source.status(index)
        now = time.monotonic()
        if self._status is None or now - self._status[0] > STATUS_PERIOD_S:
            self._status = (now, self.source.status())
        return self._status[1]

    def _seq(self) -> int:
        return int(self.source.seq)

    def frame_message(
        self, index: int | None = None, layers: Collection[str] = LAYERS
    ) -> dict[str, Any] | None:
        """The ``frame`` message of the latest frame (live) or frame ``index`` (review),
        with the camera layers in ``layers`` (the ones the page shows)."""
        source = self.source
        view = source.view(index) if isinstance(source, ReviewSource) else source.view()
        if view is None:
            return None
        cameras = [
            camera_layers(view, k, g, source.config, source.arm, layers)
            for k, g in enumerate(source.geometries[: len(view.frames)])
        ]
        return {
            "type": "frame",
            "seq": view.seq,
            "index": view.extra.get("index"),
            "t_s": view.t_s,
            "cameras": cameras,
            "scene": scene(view, source.geometries, source.arm),
            "status": self._status_now(index),
        }

    # -- app -----------------------------------------------------------------------

    def _build(self) -> Any:
        from starlette.applications import Starlette
        from starlette.requests import Request
        from starlette.responses import HTMLResponse, JSONResponse, Response
        from starlette.routing import Mount, Route, WebSocketRoute
        from starlette.staticfiles import StaticFiles
        from starlette.websockets import WebSocket, WebSocketDisconnect

        static_dir = resources.files("flexfence.dashboard") / "static"
        page = (static_dir / "index.html").read_text(encoding="utf-8")

        async def index(request: Request) -> Response:
            return HTMLResponse(page, headers={"Cache-Control": "no-store"})

        async def status(request: Request) -> Response:
            loop = asyncio.get_running_loop()
            body = await loop.run_in_executor(self.executor, self._status_now, None)
            return JSONResponse(body)

        async def info(request: Request) -> Response:
            return JSONResponse({"kind": self.source.kind, "layers": list(LAYERS)})

        def authorised(request: Request) -> bool:
            given = request.headers.get(TOKEN_HEADER, "")
            return secrets.compare_digest(given.encode(), self.token.encode())

        async def body_of(request: Request) -> dict[str, Any]:
            try:
                data = await request.json()
            except ValueError:
                raise ControlError(400, "the request body must be a JSON object") from None
            if not isinstance(data, dict):
                raise ControlError(400, "the request body must be a JSON object")
            return data

        def control(action: str) -> Any:
            async def endpoint(request: Request) -> Response:
                if not authorised(request):
                    return JSONResponse(
                        {"ok": False, "error": f"operator token missing or wrong ({TOKEN_HEADER})"},
                        status_code=403,
                    )
                controls = self.source.controls
                try:
                    data = await body_of(request) if action in ("mode", "stage", "jog") else {}
                    if action == "reset":
                        message = controls.reset_contact()
                    elif action == "mode":
                        message = controls.set_mode(str(data.get("mode", "")))
                    elif action == "stage":
                        running = data.get("running")
                        if not isinstance(running, bool):
                            raise ControlError(400, "'running' must be true or false")
                        message = controls.set_stage(str(data.get("stage", "")), running)
                    elif action == "background":
                        message = controls.acquire_background()
                    elif action == "calibration":
                        message = controls.calibrate()
                    else:
                        message = controls.jog(
                            int(data.get("axis", 0)), float(data.get("step_rad", 0))
                        )
                except ControlError as exc:
                    return JSONResponse({"ok": False, "error": exc.reason}, status_code=exc.status)
                except (TypeError, ValueError) as exc:
                    return JSONResponse({"ok": False, "error": str(exc)}, status_code=400)
                self._status = None  # the next status shows the change
                return JSONResponse({"ok": True, "message": message})

            return endpoint

        async def ws(websocket: WebSocket) -> None:
            await websocket.accept()
            loop = asyncio.get_running_loop()
            await websocket.send_text(
                json.dumps({"type": "static", "kind": self.source.kind, **self.source.static()})
            )
            sent, last = -1, 0.0
            try:
                while True:
                    request = json.loads(await websocket.receive_text())
                    if request.get("want") != "frame":
                        continue
                    index = request.get("index")
                    wanted = request.get("layers")
                    layers = (
                        LAYERS
                        if not isinstance(wanted, list)
                        else [name for name in LAYERS if name in wanted]
                    )
                    if self.source.kind == "live":
                        # The browser asked: the newest frame it has not had yet, at most
                        # one per MIN_PERIOD_S (a source in another process answers seq
                        # after a wait of its own: asked off the event loop).
                        wait = last + MIN_PERIOD_S - time.monotonic()
                        if wait > 0:
                            await asyncio.sleep(wait)
                        while (seq := await loop.run_in_executor(self.executor, self._seq)) == sent:
                            await asyncio.sleep(POLL_S)
                        sent = seq
                        last = time.monotonic()
                    message = await loop.run_in_executor(
                        self.executor, self.frame_message, index, layers
                    )
                    if message is None:
                        await asyncio.sleep(POLL_S)
                        sent = -1
                        await websocket.send_text(json.dumps({"type": "waiting"}))
                        continue
                    await websocket.send_text(json.dumps(message))
                    self.frames_sent += 1
            except WebSocketDisconnect:
                return

        routes = [
            Route("/", index),
            Route("/api/status", status),
            Route("/api/info", info),
            *(
                Route(f"/api/{name}", control(name), methods=["POST"])
                for name in ("reset", "mode", "stage", "background", "calibration", "jog")
            ),
            WebSocketRoute("/ws", ws),
            Mount("/static", StaticFiles(directory=str(static_dir)), name="static"),
        ]
        return Starlette(routes=routes)


class DashboardServer:
    """The dashboard served by uvicorn on a daemon thread.

    ``port`` 0 picks a free one (:attr:`port` tells which once started). A host that
    is not a loopback address is served with a warning: anyone on that network sees
    the cell, and the token is all that guards the controls.
    """

    def __init__(self, dashboard: Dashboard, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        if not 0 <= port < 65536:
            raise ConfigError(f"--dashboard-port must be 0-65535, got {port}")
        self.dashboard = dashboard
        self.host = host
        self.requested_port = port
        self.port = port
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self, timeout_s: float = 10.0) -> DashboardServer:
        import socket

        import uvicorn

        if not is_loopback(self.host):
            log.warning(
                "dashboard bound to %s, not a loopback address: anyone who reaches it sees "
                "the cell; the controls still need the operator token",
                self.host,
            )
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.requested_port))
        except OSError as exc:
            sock.close()
            raise ConfigError(
                f"--dashboard-host/--dashboard-port: cannot listen on "
                f"{self.host}:{self.requested_port}: {exc.strerror or exc}"
            ) from None
        self.port = int(sock.getsockname()[1])
        config = uvicorn.Config(
            self.dashboard.app,
            log_level="warning",
            access_log=False,
            lifespan="off",
            ws="auto",
        )
        self._server = uvicorn.Server(config)

        def serve() -> None:
            try:
                self._server.run(sockets=[sock])
            except BaseException as exc:  # reported by stop(); the fence does not depend on it
                self._error = exc
                log.exception("dashboard server failed")

        self._thread = threading.Thread(target=serve, name="flexfence-dashboard", daemon=True)
        self._thread.start()
        end = time.monotonic() + timeout_s
        while not self._server.started and self._thread.is_alive() and time.monotonic() < end:
            time.sleep(0.02)
        if not self._server.started:
            raise ConfigError(f"the dashboard did not start on {self.host}:{self.port}")
        self._warm_up()
        return self

    def _warm_up(self) -> None:
        """One WebSocket connection of our own before the fence starts: the server's lazy
        imports and first calls (hundreds of milliseconds, holding the interpreter) are
        paid now, not by the first frames of the run when a page connects."""
        from websockets.sync.client import connect

        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        host = "[::1]" if host == "::" else f"[{host}]" if ":" in host else host
        try:
            with connect(f"ws://{host}:{self.port}/ws", max_size=None, open_timeout=10) as ws:
                ws.recv(timeout=10)
        except Exception:  # the page will show what is wrong; the fence does not depend on it
            log.debug("dashboard warm-up connection failed", exc_info=True)
        self.dashboard.warm_up()

    def stop(self, timeout_s: float = 3.0) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.dashboard.executor.shutdown(wait=False, cancel_futures=True)

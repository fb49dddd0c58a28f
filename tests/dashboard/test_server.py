"""The server's routes: the page and its assets offline, the token, the controls, the
WebSocket's pace, the binding."""

from __future__ import annotations

import json
import logging
import socket
from importlib import resources
from types import SimpleNamespace
from typing import Any

import pytest
from starlette.testclient import TestClient

from dashboard.recorded import Run
from flexfence.dashboard import server as server_module
from flexfence.dashboard.publisher import Publisher
from flexfence.dashboard.server import TOKEN_HEADER, Dashboard, DashboardServer, is_loopback
from flexfence.dashboard.sources import LiveRunControls, LiveSource, ReviewSource, _geometries
from flexfence.errors import ConfigError
from flexfence.planning.planner import Planner
from flexfence.runtime.exchange import Exchange

TOKEN = "operator-secret"


class Cell:
    """A real planner behind :class:`LiveRunControls`; the stage switches are noted."""

    def __init__(self, run: Run) -> None:
        self.planner = Planner(run.config)
        self.mode: str = self.planner.mode
        self.fence = SimpleNamespace(reset_contact=lambda: self.planner.reset_contact(None))
        self.calls: list[tuple[str, str]] = []
        self.runtime = SimpleNamespace(
            recorder=None,
            start_stage=lambda name: self.calls.append(("start", name)),
            stop_stage=lambda name: self.calls.append(("stop", name)),
        )

    def set_mode(self, mode: str) -> None:
        planner: Any = self.planner  # LiveRunControls checked the name
        planner.mode = self.mode = mode


def _live(run: Run, cell: Cell) -> tuple[Dashboard, Exchange]:
    exchange = Exchange()
    source = LiveSource(
        Publisher().attach(exchange),
        run.config,
        _geometries(run.cameras, run.calibrations, run.backgrounds),
        status=lambda: {"mode": cell.mode},
        controls=LiveRunControls(cell),
    )
    return Dashboard(source, token=TOKEN), exchange


def test_the_page_and_every_asset_are_served_from_the_package(run: Run) -> None:
    dashboard, _ = _live(run, Cell(run))
    client = TestClient(dashboard.app)
    page = client.get("/")
    assert page.status_code == 200
    assert '"three": "/static/vendor/three.module.min.js"' in page.text
    for path in (
        "/static/app.js",
        "/static/style.css",
        "/static/vendor/three.module.min.js",
        "/static/vendor/OrbitControls.js",
    ):
        assert client.get(path).status_code == 200, path
    # Nothing is loaded from elsewhere (closed factory networks).
    static = resources.files("flexfence.dashboard") / "static"
    for name in ("index.html", "app.js", "style.css"):
        text = (static / name).read_text()
        assert "http://" not in text.replace("ws://${location.host}", "")
        assert "https://" not in text, name


@pytest.mark.parametrize("headers", [{}, {TOKEN_HEADER: "wrong"}, {TOKEN_HEADER: ""}])
def test_without_the_token_nothing_changes(run: Run, headers: dict[str, str]) -> None:
    cell = Cell(run)
    client = TestClient(_live(run, cell)[0].app)
    requests = [
        ("mode", {"mode": "off"}),
        ("stage", {"stage": "camera", "running": False}),
        ("reset", {}),
        ("background", {}),
        ("calibration", {}),
        ("jog", {"axis": 1, "step_rad": 0.1}),
    ]
    for action, body in requests:
        answer = client.post(f"/api/{action}", json=body, headers=headers)
        assert answer.status_code == 403, action
        assert "operator token" in answer.json()["error"]
    assert cell.planner.mode == "combined" and cell.calls == []


def test_controls_with_the_token(run: Run) -> None:
    cell = Cell(run)
    client = TestClient(_live(run, cell)[0].app)
    auth = {TOKEN_HEADER: TOKEN}
    assert client.post("/api/mode", json={"mode": "speed"}, headers=auth).status_code == 200
    assert cell.planner.mode == "speed"
    bad = client.post("/api/mode", json={"mode": "fast"}, headers=auth)
    assert bad.status_code == 400 and "off, static-zones" in bad.json()["error"]
    assert cell.planner.mode == "speed"
    answer = client.post("/api/stage", json={"stage": "camera", "running": False}, headers=auth)
    assert answer.status_code == 200 and cell.calls == [("stop", "camera")]
    for body in ({"stage": "lens", "running": True}, {"stage": "camera", "running": "yes"}):
        assert client.post("/api/stage", json=body, headers=auth).status_code == 400
    assert client.post("/api/stage", content=b"{", headers=auth).status_code == 400
    assert cell.calls == [("stop", "camera")]
    recorder = client.post("/api/stage", json={"stage": "recorder", "running": True}, headers=auth)
    assert recorder.status_code == 409 and "--record" in recorder.json()["error"]
    # Nothing latched: nothing to reset.
    reset = client.post("/api/reset", headers=auth)
    assert reset.status_code == 200 and "nothing to reset" in reset.json()["message"]
    for action in ("background", "calibration", "jog"):
        answer = client.post(f"/api/{action}", json={"axis": 1, "step_rad": 0.02}, headers=auth)
        assert answer.status_code == 501
        assert "not available in this build" in answer.json()["error"]


def test_live_frames_go_at_the_browsers_pace(run: Run) -> None:
    dashboard, exchange = _live(run, Cell(run))
    client = TestClient(dashboard.app)
    results = run.of("result")
    with client.websocket_connect("/ws") as ws:
        static = json.loads(ws.receive_text())
        assert static["type"] == "static" and static["kind"] == "live"
        ws.send_text(json.dumps({"want": "frame"}))
        assert json.loads(ws.receive_text())["type"] == "waiting"  # nothing published yet
        # The whole run published while the page asks for nothing: nothing is queued for
        # it; its next request gets the newest frame.
        for entry in run.entries:
            exchange.publish(entry.name, entry.value, entry.t_s)
        ws.send_text(json.dumps({"want": "frame", "layers": ["intrusion"]}))
        frame = json.loads(ws.receive_text())
        assert frame["type"] == "frame"
        assert frame["seq"] == results[-1].value.result.primary.seq
        assert [c["id"] for c in frame["cameras"]] == ["cam0", "cam1"]
        assert frame["cameras"][0]["images"] == {}  # only what the page shows
        assert frame["status"]["mode"] == "combined"
    assert dashboard.frames_sent == 1


def test_review_frames_by_index(run: Run) -> None:
    source = ReviewSource(run.recording, run.config, data_dir=run.data_dir)
    client = TestClient(Dashboard(source).app)
    with client.websocket_connect("/ws") as ws:
        static = json.loads(ws.receive_text())
        assert static["kind"] == "review" and static["review"]["frames"] == len(source.frames)
        for k in (3, 4, 3):
            ws.send_text(json.dumps({"want": "frame", "index": k}))
            frame = json.loads(ws.receive_text())
            assert frame["index"] == k and frame["seq"] == source.frames[k].seq
    # A recording has no controls to act on.
    answer = client.post("/api/reset", headers={TOKEN_HEADER: Dashboard(source).token})
    assert answer.status_code == 403  # another run's token
    dashboard = Dashboard(source)
    answer = TestClient(dashboard.app).post("/api/reset", headers={TOKEN_HEADER: dashboard.token})
    assert answer.status_code == 409 and "recording" in answer.json()["error"]


def test_tokens_are_random_per_run(run: Run) -> None:
    tokens = {Dashboard(_live(run, Cell(run))[0].source).token for _ in range(3)}
    assert len(tokens) == 3 and all(len(t) >= 20 for t in tokens)


def test_binding(
    run: Run, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1")
    dashboard, _ = _live(run, Cell(run))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(ConfigError, match="--dashboard-port"):
            DashboardServer(dashboard, "127.0.0.1", port).start()
    with pytest.raises(ConfigError, match="0-65535"):
        DashboardServer(dashboard, "127.0.0.1", 70000)
    # Bound where others can reach it: a warning (the address itself stays loopback here).
    monkeypatch.setattr(server_module, "is_loopback", lambda host: False)
    with caplog.at_level(logging.WARNING, logger="flexfence.dashboard.server"):
        started = DashboardServer(dashboard, "127.0.0.1", 0).start()
    try:
        assert "not a loopback address" in caplog.text
        assert started.port > 0 and started.url == f"http://127.0.0.1:{started.port}/"
    finally:
        started.stop()

"""The dashboard driven in headless Chromium (the distribution's, ``make browser``) with
Playwright: live frames, layers, the token, the contact reset, a recording's review.

Screenshots of each view go to ``test-artifacts/`` under pytest's temporary directory
(the path is printed), or to ``$FLEXFENCE_TEST_ARTIFACTS`` when set.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from dashboard.recorded import Run
from flexfence.dashboard.publisher import Publisher
from flexfence.dashboard.server import Dashboard, DashboardServer
from flexfence.dashboard.sources import LiveRunControls, LiveSource, ReviewSource, _geometries
from flexfence.planning.inputs import PerceptionSnapshot
from flexfence.planning.planner import Planner
from flexfence.robot.state import RobotState
from flexfence.runtime.exchange import Exchange

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TIMEOUT_MS = 30_000
"""Longest wait for the page (generous: the machine is shared)."""


class Cell:
    """What the live controls act on, around a real planner and its contact latch: the
    reset is judged, as the fence judges it, by the latest perception result."""

    def __init__(self, run: Run) -> None:
        self.planner = Planner(run.config)
        self.mode: str = self.planner.mode
        self.current: Any = None
        self.fence = SimpleNamespace(reset_contact=lambda: self.planner.reset_contact(self.current))
        self.runtime = SimpleNamespace(recorder=None)

    def set_mode(self, mode: str) -> None:
        planner: Any = self.planner  # LiveRunControls checked the name
        planner.mode = self.mode = mode

    def touch(self) -> None:
        """A contact with the moving robot, still seen: the latch closes."""
        moving = RobotState(t_s=1.0, q_rad=np.zeros(6), T_base_tcp=np.eye(4), moving=True)
        self.current = PerceptionSnapshot(timestamp=1.0, contact=True)
        assert self.planner.latch.update(self.current, moving, clear=False) is not None
        assert self.planner.latched


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: 'make browser' installs the distribution's Chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    given = os.environ.get("FLEXFENCE_TEST_ARTIFACTS")
    path = Path(given) if given else tmp_path_factory.mktemp("dashboard") / "test-artifacts"
    path.mkdir(parents=True, exist_ok=True)
    print(f"dashboard screenshots in {path}")
    return path


def _live_server(run: Run, cell: Cell) -> tuple[DashboardServer, threading.Event]:
    exchange = Exchange()
    publisher = Publisher().attach(exchange)

    def status() -> dict[str, Any]:
        return {
            "mode": cell.mode,
            "latched": cell.planner.latched,
            "latch_reason": cell.planner.latch_reason,
            "stop_reason": cell.planner.latch_reason or None,
            "fps": 10.0,
        }

    source = LiveSource(
        publisher,
        run.config,
        _geometries(run.cameras, run.calibrations, run.backgrounds),
        status=status,
        controls=LiveRunControls(cell),
    )
    server = DashboardServer(Dashboard(source, token="operator-secret"), port=0).start()
    stop = threading.Event()

    def replay() -> None:  # the run's publications again and again, at about 10 frames a second
        while not stop.is_set():
            for entry in run.entries:
                if stop.is_set():
                    return
                exchange.publish(entry.name, entry.value, entry.t_s)
                if entry.name == "result":
                    time.sleep(0.1)

    threading.Thread(target=replay, daemon=True).start()
    return server, stop


def _post(page: Any, action: str, body: dict[str, Any], token: str | None) -> Any:
    return page.evaluate(
        """async ([action, body, token]) => {
            const headers = {"Content-Type": "application/json"};
            if (token) headers["X-Operator-Token"] = token;
            const r = await fetch(
                "/api/" + action, {method: "POST", headers, body: JSON.stringify(body)});
            return {status: r.status, body: await r.json()};
        }""",
        [action, body, token],
    )


def test_live_page(run: Run, browser: Any, artifacts: Path) -> None:
    cell = Cell(run)
    server, stop = _live_server(run, cell)
    page = browser.new_page(viewport={"width": 1500, "height": 1150})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(server.url, timeout=TIMEOUT_MS)
        # Images and the 3-D view update.
        page.wait_for_function("window.flexfence.frames >= 3", timeout=TIMEOUT_MS)
        first = page.evaluate("document.querySelector('#cam-0 img').src")
        seq = page.evaluate("window.flexfence.lastSeq")
        page.wait_for_function(f"window.flexfence.lastSeq !== {seq}", timeout=TIMEOUT_MS)
        assert page.evaluate("document.querySelector('#cam-0 img').naturalWidth") == 176
        assert page.evaluate("document.querySelectorAll('.camera').length") == 2
        assert page.evaluate("window.flexfence.sceneUpdates") >= 3
        assert page.evaluate("window.flexfence.capsules") == 6
        assert page.evaluate("window.flexfence.points") > 1000
        page.wait_for_function(
            f"document.querySelector('#cam-0 img').src !== {first!r}", timeout=TIMEOUT_MS
        )
        page.screenshot(path=str(artifacts / "live.png"))

        # A layer switch: the amplitude image hides, the distance image shows.
        assert not page.evaluate(
            "document.querySelector('#cam-0 img[data-layer=amplitude]').hidden"
        )
        page.uncheck("#layer-amplitude")
        page.check("#layer-distance")
        assert page.evaluate("document.querySelector('#cam-0 img[data-layer=amplitude]').hidden")
        page.wait_for_function(
            "document.querySelector('#cam-0 img[data-layer=distance]').naturalWidth === 176",
            timeout=TIMEOUT_MS,
        )
        assert not page.evaluate("document.querySelector('#cam-0 img[data-layer=distance]').hidden")
        page.screenshot(path=str(artifacts / "live-distance-layer.png"))

        # Without the token a state-changing request is refused and changes nothing.
        cell.touch()
        for action, body in (("mode", {"mode": "off"}), ("reset", {})):
            for token in (None, "wrong"):
                answer = _post(page, action, body, token)
                assert answer["status"] == 403, answer
        assert cell.planner.mode == "combined" and cell.planner.latched

        # With the token: refused while the contact is seen, with the reason shown ...
        page.fill("#token", "operator-secret")
        page.click("#btn-reset")
        page.wait_for_function(
            "document.querySelector('#control-message').textContent.includes('409')",
            timeout=TIMEOUT_MS,
        )
        assert "the contact is still seen" in page.inner_text("#control-message")
        assert cell.planner.latched
        page.screenshot(path=str(artifacts / "live-reset-refused.png"))
        # ... and accepted once it is not.
        cell.current = PerceptionSnapshot(timestamp=2.0, contact=False)
        page.click("#btn-reset")
        page.wait_for_function(
            "document.querySelector('#control-message').textContent"
            ".includes('reset by the operator')",
            timeout=TIMEOUT_MS,
        )
        assert not cell.planner.latched
        # A control the build does not have says so.
        answer = _post(page, "background", {}, "operator-secret")
        assert answer["status"] == 501 and "not available in this build" in answer["body"]["error"]
        assert errors == []
    finally:
        page.close()
        stop.set()
        server.stop()


def test_review_page(run: Run, browser: Any, artifacts: Path) -> None:
    source = ReviewSource(run.recording, run.config, data_dir=run.data_dir)
    server = DashboardServer(Dashboard(source), port=0).start()
    page = browser.new_page(viewport={"width": 1500, "height": 1250})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    frames = source.timeline()["frames"]
    try:
        page.goto(server.url, timeout=TIMEOUT_MS)
        page.wait_for_function("window.flexfence.frames >= 1", timeout=TIMEOUT_MS)
        assert page.is_visible("#timeline")
        # The timeline marks every stop of the recording.
        marks = source.timeline()["marks"]
        stops = [m for m in marks if m["kind"] == "stop"]
        assert stops
        assert page.evaluate("document.querySelectorAll('#timeline .mark.stop').length") == len(
            stops
        )
        assert page.inner_text("#frame-index").startswith(f"frame 1 of {frames}")
        page.screenshot(path=str(artifacts / "review.png"))

        # Play, then pause.
        page.click("#btn-play")
        page.wait_for_function("window.flexfence.index >= 5", timeout=TIMEOUT_MS)
        page.click("#btn-play")
        # Paused: the frame shown stays (a frame already on its way may still arrive).
        paused = -1
        for _ in range(20):
            page.wait_for_timeout(500)
            now = page.evaluate("window.flexfence.index")
            if now == paused:
                break
            paused = now
        assert paused >= 5
        page.wait_for_timeout(1000)
        assert page.evaluate("window.flexfence.index") == paused
        assert page.inner_text("#btn-play") == "play"
        # Step frame by frame.
        page.click("#btn-next")
        page.wait_for_function(f"window.flexfence.index === {paused + 1}", timeout=TIMEOUT_MS)
        page.click("#btn-prev")
        page.click("#btn-prev")
        page.wait_for_function(f"window.flexfence.index === {paused - 1}", timeout=TIMEOUT_MS)
        assert page.inner_text("#frame-index").startswith(f"frame {paused} of {frames}")

        # A mark takes the page to its frame, whose status names the stop.
        fault = next(m for m in stops if m["key"] != "command")
        page.evaluate(
            "(t) => [...document.querySelectorAll('#timeline .mark.stop')]"
            ".find((m) => m.title.startsWith(t)).click()",
            f"{fault['t_s']:.2f} s {fault['key']}",
        )
        page.wait_for_function(f"window.flexfence.index === {fault['index']}", timeout=TIMEOUT_MS)

        # A layer switch on a paused frame redraws it: the robot's green goes.
        green = """() => { const c = document.querySelector('#cam-0 canvas');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i+1] > 150 && d[i] < 80 && d[i+3] > 0) n++;
            return n; }"""
        page.uncheck("#layer-silhouette")
        with_regions = page.evaluate(green)
        assert with_regions > 100
        page.uncheck("#layer-regions")
        assert page.evaluate(green) == 0
        page.check("#layer-regions")
        page.check("#layer-silhouette")
        page.screenshot(path=str(artifacts / "review-at-stop.png"))
        assert errors == []
    finally:
        page.close()
        server.stop()

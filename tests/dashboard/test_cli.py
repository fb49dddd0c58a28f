"""``flexfence run`` with its dashboard and ``flexfence review``, as a user starts them."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from dashboard.recorded import Run


def _flexfence(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        check=False,
    )


def _post(url: str, action: str, token: str | None) -> int:
    request = urllib.request.Request(url.split("#")[0] + f"api/{action}", data=b"{}", method="POST")
    request.add_header("Content-Type", "application/json")
    if token is not None:
        request.add_header("X-Operator-Token", token)
    try:
        with urllib.request.urlopen(request, timeout=30) as answer:
            return int(answer.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def test_run_serves_the_dashboard_and_prints_url_and_token(run: Run, tmp_path: Path) -> None:
    from websockets.sync.client import connect

    proc = subprocess.Popen(
        [
            sys.executable, "-m", "flexfence.cli", "run", "--headless", "--dashboard",
            "--dashboard-port", "0", "--seconds", "8", "--json",
            "--data-dir", str(run.data_dir), "--scenario", "reach",
        ],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stderr is not None
    lines = []
    url = token = None
    for line in proc.stderr:  # the URL, then the token
        lines.append(line)
        if m := re.match(r"dashboard: (http://127\.0\.0\.1:\d+/)#token=(\S+)", line):
            url = m.group(1)
        if m := re.match(r"operator token: (\S+)", line):
            token = m.group(1)
            break
    assert url is not None and token is not None, "".join(lines)
    ws_url = url.replace("http://", "ws://") + "ws"
    for _ in range(120):  # while the run is being built the page is told to come back
        with connect(ws_url, max_size=None) as ws:
            static = json.loads(ws.recv(timeout=60))
        if not static.get("starting"):
            break
        time.sleep(0.5)
    assert static["type"] == "static" and static["kind"] == "live"
    assert static["voxel_m"] > 0  # the monitored-space model of the live run
    with connect(ws_url, max_size=None) as ws:
        ws.recv(timeout=60)
        frame = None
        for _ in range(50):
            ws.send(json.dumps({"want": "frame"}))
            message = json.loads(ws.recv(timeout=60))
            if message["type"] == "frame":
                frame = message
                break
        assert frame is not None
        assert [c["id"] for c in frame["cameras"]] == ["cam0", "cam1"]
        status = frame["status"]
        assert status["mode"] == "combined" and status["stages"]["camera"] is True
        assert len(frame["scene"]["capsules"]) == 6
    assert _post(url, "mode", None) == 403
    assert _post(url, "reset", "not-the-token") == 403
    assert _post(url, "reset", token) == 200  # nothing latched: nothing to reset
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["mode"] == "combined"  # the refused mode change changed nothing
    assert summary["frames"] > 0


def test_headless_has_no_dashboard_and_bad_options_exit_2(tmp_path: Path, run: Run) -> None:
    out = _flexfence("run", "--headless", "--dashboard-port", "70000", cwd=tmp_path)
    assert out.returncode == 2 and "--dashboard-port must be 0-65535" in out.stderr
    assert "Traceback" not in out.stderr


def test_review_of_a_bad_file_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\nbroken")
    out = _flexfence("review", str(bad), "--seconds", "1", cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "broken.mcap" in out.stderr and "Traceback" not in out.stderr
    missing = _flexfence("review", str(tmp_path / "none.mcap"), cwd=tmp_path)
    assert missing.returncode == 2 and "no such file" in missing.stderr


def test_review_serves_a_recording(run: Run, tmp_path: Path) -> None:
    out = _flexfence(
        "review", str(run.recording), "--data-dir", str(run.data_dir),
        "--dashboard-port", "0", "--seconds", "1", cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert re.search(r"reviewing .*run\.mcap: \d+ frames, \d+ marks", out.stderr)
    assert "operator token: " in out.stderr

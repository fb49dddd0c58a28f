"""What the live dashboard costs the fence: program reaction time with and without it.

Runs ``flexfence run --headless --seconds N --json`` in pairs, alternating: once
without the dashboard, once with ``--dashboard --dashboard-port 0`` and a
WebSocket client that asks for every frame as a browser does (each layer, the 3-D
scene, the status). Prints each run's program reaction time (median / p99 / max,
count), the frames the client got, and the pooled figures per arm.

    python benchmarks/dashboard_cost.py --pairs 3 --seconds 30 --data-dir .flexfence

The data directory must hold the cameras' background and calibration (a
``flexfence run`` made them), so every run starts at once.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from flexfence.dashboard.views import LAYERS


def _client(url: str, stop: threading.Event, got: list[int]) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    ws_url = url.replace("http://", "ws://").split("#")[0] + "ws"
    try:
        with connect(ws_url, max_size=None) as ws:
            ws.recv()  # the static scene
            while not stop.is_set():
                ws.send(json.dumps({"want": "frame", "layers": list(LAYERS)}))
                try:
                    message = json.loads(ws.recv(timeout=2.0))
                except TimeoutError:
                    continue
                if message.get("type") == "frame":
                    got.append(int(message["seq"]))
    except ConnectionClosed:  # the run ended
        return


def one_run(seconds: float, data_dir: Path, dashboard: bool) -> tuple[dict[str, Any], int]:
    """One run's ``--json`` summary and the frames a connected client received."""
    args = ["run", "--headless", "--json", "--seconds", str(seconds), "--data-dir", str(data_dir)]
    if dashboard:
        args += ["--dashboard", "--dashboard-port", "0"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "flexfence.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None and proc.stdout is not None
    got: list[int] = []
    stop = threading.Event()
    client = None
    err_lines: list[str] = []
    if dashboard:
        for line in proc.stderr:
            err_lines.append(line)
            match = re.match(r"dashboard: (\S+)", line)
            if match:
                client = threading.Thread(target=_client, args=(match.group(1), stop, got))
                client.start()
                break
    out, err = proc.communicate(timeout=seconds + 600)
    stop.set()
    if client is not None:
        client.join(5.0)
    if proc.returncode != 0:
        raise SystemExit(f"flexfence run failed ({proc.returncode}):\n{''.join(err_lines)}{err}")
    return json.loads(out), len(got)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--data-dir", type=Path, default=Path(".flexfence"))
    ns = parser.parse_args()
    pooled: dict[str, list[float]] = {}
    for pair in range(ns.pairs):
        for dashboard in (False, True):
            arm = "with" if dashboard else "without"
            t0 = time.monotonic()
            summary, frames = one_run(ns.seconds, ns.data_dir, dashboard)
            r = summary["reaction_ms"]
            print(
                f"pair {pair + 1} {arm:7s} dashboard: reaction median {r['median']} p99 {r['p99']} "
                f"max {r['max']} ms (n {r['count']}); command p99 "
                f"{summary['command_ms']['p99']} ms; faults {summary['faults']}; "
                f"kinds {summary['fault_kinds']}; frames {summary['frames']}; "
                f"client got {frames} frames "
                f"({time.monotonic() - t0:.0f} s)",
                flush=True,
            )
            pooled.setdefault(f"{arm}-p99", []).append(float(r["p99"] or np.nan))
            pooled.setdefault(f"{arm}-max", []).append(float(r["max"] or np.nan))
    for arm in ("without", "with"):
        p99 = pooled[f"{arm}-p99"]
        worst = max(pooled[f"{arm}-max"])
        print(
            f"{arm:7s}: p99 per run {p99}; median of the runs' p99 {np.median(p99):.2f} ms; "
            f"largest of all {worst:.2f} ms"
        )


if __name__ == "__main__":
    main()

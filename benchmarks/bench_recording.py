"""What recording and the live Foxglove stream cost the fence, and what a kill loses.

Run: ``PYTHONPATH=src python benchmarks/bench_recording.py [SECONDS] [DATA_DIR]``.
Runs ``flexfence run --headless --json`` on the default cell for SECONDS (default 20)
three ways -- plain, with ``--record``, with ``--foxglove`` and a client subscribed to
every topic -- and prints each run's program reaction time and frame-to-command time
(median, p99) and fps;
then SIGKILLs a recording run and prints how many seconds before the kill its last
readable frame was captured. DATA_DIR keeps the background and calibration files
between calls (default ``.flexfence``; the first call acquires them).
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any


def _command(seconds: float, data_dir: Path, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "flexfence.cli", "run", "--headless", "--json",
        "--seconds", str(seconds), "--data-dir", str(data_dir), *extra,
    ]  # fmt: skip


async def _subscribe_all(url: str, until: threading.Event) -> int:
    """A Foxglove client subscribed to every topic, reading as fast as it can; messages."""
    import websockets
    from websockets.typing import Subprotocol

    count, next_id = 0, 1
    async with websockets.connect(url, subprotocols=[Subprotocol("foxglove.sdk.v1")]) as ws:
        while not until.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(raw, str):
                op = json.loads(raw)
                if op.get("op") == "advertise":
                    subs = []
                    for channel in op["channels"]:
                        subs.append({"id": next_id, "channelId": channel["id"]})
                        next_id += 1
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                count += 1
    return count


def _run(seconds: float, data_dir: Path, *extra: str, client: bool = False) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        err_path = Path(tmp) / "stderr.txt"
        with open(err_path, "w") as err:
            proc = subprocess.Popen(
                _command(seconds, data_dir, *extra),
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
                cwd=tmp,
            )
        received = 0
        if client:
            while (found := re.search(r"ws://[\d.]+:\d+", err_path.read_text())) is None:
                if proc.poll() is not None:
                    raise SystemExit(err_path.read_text())
                time.sleep(0.1)
            until = threading.Event()
            box: list[int] = []
            thread = threading.Thread(
                target=lambda: box.append(asyncio.run(_subscribe_all(found.group(0), until)))
            )
            thread.start()
        out, _ = proc.communicate(timeout=seconds + 600)
        if client:
            until.set()
            thread.join()
            received = box[0] if box else 0
        if proc.returncode != 0:
            raise SystemExit(err_path.read_text())
    summary = json.loads(out)
    summary["client_messages"] = received
    return summary


def _kill_loss_s(data_dir: Path) -> float:
    """Seconds between a SIGKILL and the capture of the last frame readable after it."""
    from flexfence.sensors.mcap_recording import read_mcap

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        proc = subprocess.Popen(
            _command(60, data_dir, "--record", str(path)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=tmp,
        )
        while not (path.exists() and path.stat().st_size > 2_000_000):
            time.sleep(0.05)
        time.sleep(2.0)
        proc.send_signal(signal.SIGKILL)
        killed_s = time.time()
        proc.wait()
        contents = read_mcap(path)
        offset = float(contents.metadata["flexfence.clock"]["epoch_offset_s"])
        return killed_s - (contents.frames["cam0"][-1].timestamp + offset)


def main() -> int:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
    data_dir = Path(sys.argv[2] if len(sys.argv) > 2 else ".flexfence").resolve()
    figures: dict[str, Any] = {}
    for name, extra, client in (
        ("plain", (), False),
        ("record", ("--record", "run.mcap"), False),
        ("foxglove_client", ("--foxglove", "0"), True),
    ):
        summary = _run(seconds, data_dir, *extra, client=client)
        reaction, command = summary["reaction_ms"], summary["command_ms"]
        figures[name] = {
            "reaction_median_ms": reaction["median"],
            "reaction_p99_ms": reaction["p99"],
            "samples": reaction["count"],
            "command_median_ms": command["median"],
            "command_p99_ms": command["p99"],
            "fps": summary["fps"],
            "client_messages": summary["client_messages"],
        }
        print(
            f"{name:<16} reaction median {reaction['median']:.2f} ms, p99 {reaction['p99']:.2f} "
            f"ms ({reaction['count']} samples); frame to command median {command['median']:.2f}, "
            f"p99 {command['p99']:.2f} ms; {summary['fps']:.1f} fps"
            + (f", client got {summary['client_messages']} messages" if client else "")
        )
    figures["sigkill_loss_s"] = _kill_loss_s(data_dir)
    print(f"SIGKILL: last readable frame captured {figures['sigkill_loss_s']:.2f} s before")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

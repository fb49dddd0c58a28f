"""A stop's round trip while another connection floods the controller (docs/protocol.md,
"Fair service, idle connections, room for stop sources").

Four processes, as in a cell: the simulated controller; a flooding client that sends
bursts of pipelined requests (1,400 reads in one write, about 80 KB) as fast as the
controller answers them; the controlling client, reading the state every 20 ms like
the fence's control loop (its watchdog must not trip); and, here, a monitor that stops
the robot, times the stop's round trip and releases its stop again.

The controller, the controlling client and the monitor run under ``SCHED_FIFO``
where the system permits (as a cell's controller is a real-time device and the
fence runs so, docs/runtime.md, Scheduling), at priority 20, above the fence's
own 10 so that fences running on the same machine do not preempt them; the
flooding client does not. Then the figure is the controller's fairness, not the
machine's other load.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import socket
import threading
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from typing import Any

import numpy as np
from numpy.typing import NDArray

BURST = 1400
"""Requests the flooding client sends in one write."""


@dataclass(frozen=True)
class StopDuringFlood:
    """What :func:`stop_during_flood` saw.

    Attributes
    ----------
    stop_ms: round trip of every monitor stop, (N,) float64, milliseconds.
    flood_replies: replies the flooding client got while the stops were measured.
    controller_errors: ``ERROR`` values other than 0 the controlling client read.
    controller_reads: state reads of the controlling client.
    controller_max_rtt_ms: the longest round trip of its reads.
    controller_max_gap_ms: the longest time between two of its requests (its own lateness,
        e.g. its process not scheduled, plus a round trip).
    realtime: controller, controlling client and monitor all got ``SCHED_FIFO``.
    """

    stop_ms: NDArray[np.float64]
    flood_replies: int
    controller_errors: tuple[int, ...]
    controller_reads: int
    controller_max_rtt_ms: float
    controller_max_gap_ms: float
    realtime: bool


def _realtime(priority: int | None) -> bool:
    from flexfence.runtime.priority import request_realtime

    return priority is not None and request_realtime(priority) is not None


def _serve_process(robot_json: str, ports: Queue[int], priority: int | None) -> None:
    import asyncio

    from flexfence.config import RobotConfig
    from flexfence.robot.controller_sim import serve

    if not _realtime(priority):
        priority = None
    ports.put(-1 if priority is None else 0)

    robot = RobotConfig.model_validate_json(robot_json)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve("127.0.0.1", 0, robot=robot, ready=lambda c: ports.put(c.port)))


def _flood_process(port: int, done: Event, ready: Event, results: Queue[int]) -> None:
    """Bursts of pipelined reads, as fast as the controller answers; counts the replies."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    replies = 0
    lock = threading.Lock()

    def drain() -> None:
        nonlocal replies
        sock.settimeout(0.5)
        while True:
            try:
                data = sock.recv(1 << 16)
            except TimeoutError:
                if done.is_set():
                    return
                continue
            except OSError:
                return
            if not data:
                return
            with lock:
                replies += data.count(b"</RSVCMD>")

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    burst = b"".join(
        b'<RSVCMD><clientStamp>%d</clientStamp><symbolApi><read name="POSE" />'
        b"</symbolApi></RSVCMD>\n" % (k + 1)
        for k in range(BURST)
    )
    sent = 0
    while not done.is_set():
        with lock:
            behind = sent - replies
        if behind > 2 * BURST:  # keep two bursts in flight: a flood, not an unread pile
            time.sleep(0.0005)
            continue
        try:
            sock.sendall(burst)
        except OSError:
            break
        sent += BURST
        ready.set()
    with lock:
        results.put(replies)
    with contextlib.suppress(OSError):
        sock.close()


def _control_process(
    port: int,
    done: Event,
    ready: Event,
    results: Queue[tuple[int, list[int], bool, float, float]],
    priority: int | None,
) -> None:
    """The controlling client: a state read every 20 ms, as the control loop does."""
    from flexfence.robot.client import RobotClient

    realtime = _realtime(priority)
    client = RobotClient("127.0.0.1", port, call_timeout_s=2.0)
    client.connect()
    ready.set()
    reads = 0
    errors: list[int] = []
    next_s = time.monotonic()
    last_s, gap_s = next_s, 0.0
    while not done.is_set():
        now_s = time.monotonic()
        gap_s, last_s = max(gap_s, now_s - last_s), now_s
        state = client.read_state()
        reads += 1
        if state.error_code:
            errors.append(state.error_code)
        next_s += 0.02
        time.sleep(max(0.0, next_s - time.monotonic()))
    rtt_ms = 1000.0 * max(client.rtt_samples_s("read_state"), default=0.0)
    client.close()
    results.put((reads, errors[:20], realtime, rtt_ms, 1000.0 * gap_s))


def _monitor(
    port: int, stops: int, gap_s: float, rng: np.random.Generator, out: dict[str, Any]
) -> None:
    """The monitor's stops, on a thread of its own (its scheduling is its own)."""
    from flexfence.robot.client import RobotClient

    out["realtime"] = _realtime(out.pop("priority"))
    monitor = RobotClient("127.0.0.1", port, control=False, call_timeout_s=2.0)
    monitor.connect()
    stop_ms = np.empty(stops)
    for k in range(stops):
        time.sleep(float(rng.uniform(0.0, gap_s)))
        t0 = time.perf_counter()
        monitor.stop()
        stop_ms[k] = (time.perf_counter() - t0) * 1000.0
        monitor.release_stop()
    monitor.close()
    out["stop_ms"] = stop_ms


def stop_during_flood(
    stops: int = 300,
    *,
    gap_s: float = 0.01,
    rng: np.random.Generator | None = None,
    realtime_priority: int | None = 20,
) -> StopDuringFlood:
    """Monitor stops while a second connection floods the controller (module docstring).

    The monitor stops the robot, times the stop's round trip, releases its stop
    (``STOP = 0``) and waits 0..``gap_s`` seconds (from ``rng``), so stops land at
    random moments of the flood. ``realtime_priority``: the ``SCHED_FIFO`` priority of
    controller, controlling client and monitor (None: ordinary scheduling).
    """
    from flexfence.config import RobotConfig

    rng = rng if rng is not None else np.random.default_rng(0)
    ctx = mp.get_context("spawn")
    ports: Queue[int] = ctx.Queue()
    flood_results: Queue[int] = ctx.Queue()
    control_results: Queue[tuple[int, list[int], bool, float, float]] = ctx.Queue()
    done = ctx.Event()
    control_ready, flood_ready = ctx.Event(), ctx.Event()
    robot = RobotConfig()  # the default watchdog (0.5 s): a flood must not trip it
    server = ctx.Process(
        target=_serve_process, args=(robot.model_dump_json(), ports, realtime_priority)
    )
    server.start()
    children = []
    try:
        server_realtime = ports.get(timeout=60.0) == 0
        port = ports.get(timeout=60.0)
        controller = ctx.Process(
            target=_control_process,
            args=(port, done, control_ready, control_results, realtime_priority),
        )
        flooder = ctx.Process(target=_flood_process, args=(port, done, flood_ready, flood_results))
        children = [controller, flooder]
        for child in children:
            child.start()
        if not (control_ready.wait(60.0) and flood_ready.wait(60.0)):
            raise RuntimeError("the controlling or the flooding client did not start")
        time.sleep(0.5)  # both under way
        seen: dict[str, Any] = {"priority": realtime_priority}
        thread = threading.Thread(target=_monitor, args=(port, stops, gap_s, rng, seen))
        thread.start()
        thread.join()
        if "stop_ms" not in seen:
            raise RuntimeError("the monitor's stops failed (its thread logged why)")
        stop_ms = seen["stop_ms"]
        done.set()
        reads, errors, control_realtime, rtt_ms, gap_ms = control_results.get(timeout=30.0)
        replies = flood_results.get(timeout=30.0)
    finally:
        done.set()
        for child in children:
            child.join(10.0)
            if child.is_alive():
                child.terminate()
        server.terminate()
        server.join(10.0)
    realtime = server_realtime and control_realtime and bool(seen["realtime"])
    return StopDuringFlood(stop_ms, replies, tuple(errors), reads, rtt_ms, gap_ms, realtime)


def run() -> dict[str, float]:
    """The 99th percentile and the median of the stop's round trip under a flood, in ms."""
    seen = stop_during_flood()
    return {
        "protocol_stop_during_flood_ms": float(np.percentile(seen.stop_ms, 99)),
        "protocol_stop_during_flood_median_ms": float(np.median(seen.stop_ms)),
        "protocol_flood_replies": float(seen.flood_replies),
    }

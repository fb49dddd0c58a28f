"""Round trips of the XML protocol on loopback (docs/protocol.md).

A simulated controller runs on its own thread on 127.0.0.1.

* ``pose_read`` / ``goal_write``: one client measures each call from sending the
  request to parsing its reply. The goal write sends speed, mode and a joint goal
  in one message (what the control loop sends); goals alternate between two nearby
  poses so every write starts a motion.
* ``stop_during_linear``: the controlling client writes LINEAR goals back to back
  (each one planned by the controller when it arrives) while a second, monitor
  connection stops the robot, measures the stop's round trip, checks the robot
  brakes, and releases its stop again (docs/protocol.md, "Stops").
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import time
from dataclasses import dataclass
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event

import numpy as np
from numpy.typing import NDArray

log = logging.getLogger(__name__)


def measure(samples: int = 1000, warmup: int = 50) -> dict[str, NDArray[np.float64]]:
    """Round-trip times in milliseconds of ``samples`` pose reads and goal writes."""
    from flexfence.config import RobotConfig
    from flexfence.robot.client import RobotClient
    from flexfence.runtime.controller_thread import ControllerThread

    with ControllerThread(robot=RobotConfig(watchdog_s=5.0)) as ctl:
        client = RobotClient("127.0.0.1", ctl.port, call_timeout_s=1.0)
        client.connect()
        try:
            q0 = np.radians([0.0, 17.0, -34.0, 0.0, 51.0, 0.0])
            goals = [q0, q0 + np.radians([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])]
            for i in range(warmup):
                client.read_pose()
                client.move(q_goal_rad=goals[i % 2], speed_fraction=0.1)
            n_read = len(client.rtt_samples_s("read_pose"))
            n_move = len(client.rtt_samples_s("move"))
            for i in range(samples):
                client.read_pose()
                client.move(q_goal_rad=goals[i % 2], speed_fraction=0.1)
            reads = np.array(client.rtt_samples_s("read_pose")[n_read:]) * 1000.0
            writes = np.array(client.rtt_samples_s("move")[n_move:]) * 1000.0
        finally:
            client.close()
    return {"pose_read": reads, "goal_write": writes}


@dataclass(frozen=True)
class StopDuringLinear:
    """What :func:`stop_during_linear` saw.

    Attributes
    ----------
    stop_ms: round trip of every monitor stop, (N,) float64, milliseconds.
    braking_after: per stop, the monitor's next read found the stop in force (``STOP = 1``),
        the robot braking or stopped, and the monitor itself holding the stop, (N,) bool.
    goals_accepted, goals_refused_held: LINEAR goals accepted / refused with stop-held.
    other_errors: messages of any other error the controlling client got.
    """

    stop_ms: NDArray[np.float64]
    braking_after: NDArray[np.bool_]
    goals_accepted: int
    goals_refused_held: int
    other_errors: tuple[str, ...]


def _serve_process(robot_json: str, ports: Queue[int]) -> None:
    """Child process: the simulated controller alone, as a real one would run."""
    import asyncio

    from flexfence.config import RobotConfig
    from flexfence.robot.controller_sim import serve

    robot = RobotConfig.model_validate_json(robot_json)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(serve("127.0.0.1", 0, robot=robot, ready=lambda c: ports.put(c.port)))


def _drive_process(port: int, done: Event, results: Queue[tuple[int, int, list[str]]]) -> None:
    """Child process: the controlling client, LINEAR goals back to back until ``done``."""
    from flexfence.errors import DeviceError
    from flexfence.robot.client import RobotClient

    client = RobotClient("127.0.0.1", port, call_timeout_s=2.0)
    client.connect()
    T_home = client.read_pose()
    goals = [T_home.copy(), T_home.copy()]
    goals[0][:3, 3] += [-0.1, 0.3, -0.2]
    goals[1][:3, 3] += [-0.1, -0.3, -0.2]
    accepted = refused = 0
    errors: list[str] = []
    i = 0
    while not done.is_set():
        try:
            client.move(goals[i % 2], mode="LINEAR", speed_fraction=1.0)
        except DeviceError as exc:
            if "stop-held" in str(exc):
                refused += 1
            else:
                errors.append(str(exc))
        else:
            accepted += 1
        i += 1
    with contextlib.suppress(DeviceError):
        client.stop()  # and at rest before releasing control (not a release mid-motion)
        deadline = time.monotonic() + 2.0
        while client.read("STATE")["STATE"] != "STOPPED" and time.monotonic() < deadline:
            time.sleep(0.01)
    client.close()
    results.put((accepted, refused, errors[:10]))


def stop_during_linear(
    stops: int = 300, *, gap_s: float = 0.01, rng: np.random.Generator | None = None
) -> StopDuringLinear:
    """Monitor stops while the controlling client writes LINEAR goals back to back.

    Three processes, as in a cell: the simulated controller, the controlling client
    (LINEAR goals alternating between two poses 0.6 m apart in front of the robot,
    each planned by the controller when it arrives) and, here, a monitor connection.
    The monitor stops the robot, times the stop's round trip, reads ``STOP``,
    ``STATE`` and ``STOP_HOLDERS``, releases its stop (``STOP = 0``) and waits
    0..``gap_s`` seconds (from ``rng``), so stops land at random moments of the
    planning and the motion.
    """
    from flexfence.config import RobotConfig
    from flexfence.robot.client import RobotClient

    rng = rng if rng is not None else np.random.default_rng(0)
    ctx = mp.get_context("spawn")
    ports: Queue[int] = ctx.Queue()
    results: Queue[tuple[int, int, list[str]]] = ctx.Queue()
    done = ctx.Event()
    robot = RobotConfig(watchdog_s=5.0, reduced_speed=False)
    server = ctx.Process(target=_serve_process, args=(robot.model_dump_json(), ports))
    server.start()
    driver = None
    try:
        port = ports.get(timeout=60.0)
        driver = ctx.Process(target=_drive_process, args=(port, done, results))
        driver.start()
        monitor = RobotClient("127.0.0.1", port, control=False, call_timeout_s=2.0)
        monitor.connect()
        me = monitor.local_address
        while monitor.read("STATE")["STATE"] == "IDLE":  # the driver has started moving
            time.sleep(0.01)
        stop_ms = np.empty(stops)
        braking = np.zeros(stops, dtype=bool)
        for k in range(stops):
            time.sleep(float(rng.uniform(0.0, gap_s)))
            t0 = time.perf_counter()
            monitor.stop()
            stop_ms[k] = (time.perf_counter() - t0) * 1000.0
            seen = monitor.read("STOP", "STATE", "STOP_HOLDERS")
            braking[k] = (
                seen["STOP"] is True
                and seen["STATE"] in ("BRAKING", "STOPPED")
                and seen["STOP_HOLDERS"] == me
            )
            monitor.release_stop()
        monitor.close()
        done.set()
        accepted, refused, errors = results.get(timeout=30.0)
    finally:
        done.set()
        if driver is not None:
            driver.join(10.0)
        server.terminate()
        server.join(10.0)
    return StopDuringLinear(stop_ms, braking, accepted, refused, tuple(errors))


def linear_plan_cpu_ms(repeats: int = 50) -> NDArray[np.float64]:
    """CPU time (ms, this thread) the controller spends planning one LINEAR goal.

    The goal of :func:`stop_during_linear` (0.6 m across the front, from the robot
    moving on the opposite one): what a stop can wait behind at most, in CPU time,
    so the figure holds on a loaded machine where wall times do not.
    """
    from flexfence.config import RobotConfig
    from flexfence.robot.motion import MotionConfig, MotionCore

    core = MotionCore(config=MotionConfig.from_robot(RobotConfig(reduced_speed=False)))
    T_home = core.state.T_base_tcp
    goals = [T_home.copy(), T_home.copy()]
    goals[0][:3, 3] += [-0.1, 0.3, -0.2]
    goals[1][:3, 3] += [-0.1, -0.3, -0.2]
    core.stage(mode="LINEAR")
    core.set_goal_pose(goals[1])
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.thread_time()
        core.prepare_pose(goals[i % 2])
        times[i] = (time.thread_time() - t0) * 1000.0
    return times


def run() -> dict[str, float]:
    """Medians (and 99th percentiles) in ms; ``protocol_rtt_ms`` is the pose read median."""
    times = measure()
    out: dict[str, float] = {}
    for name, ms in times.items():
        out[f"protocol_{name}_median_ms"] = float(np.median(ms))
        out[f"protocol_{name}_p99_ms"] = float(np.percentile(ms, 99))
        log.info(
            "protocol %s round trip: median %.3f ms, p99 %.3f ms",
            name,
            np.median(ms),
            np.percentile(ms, 99),
        )
    out["protocol_rtt_ms"] = out["protocol_pose_read_median_ms"]
    seen = stop_during_linear()
    out["protocol_stop_during_linear_ms"] = float(np.percentile(seen.stop_ms, 99))
    out["protocol_stop_during_linear_median_ms"] = float(np.median(seen.stop_ms))
    cpu = linear_plan_cpu_ms()
    out["protocol_linear_plan_cpu_median_ms"] = float(np.median(cpu))
    out["protocol_linear_plan_cpu_max_ms"] = float(np.max(cpu))
    log.info(
        "stop during LINEAR planning: median %.3f ms, p99 %.3f ms (%d stops, %d goals)",
        out["protocol_stop_during_linear_median_ms"],
        out["protocol_stop_during_linear_ms"],
        seen.stop_ms.size,
        seen.goals_accepted,
    )
    return out

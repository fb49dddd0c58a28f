"""Fair service, idle connections, binding and the client-set watchdog (docs/protocol.md,
"Fair service, idle connections, room for stop sources", "Binding and what the controller
protects against", the watchdog of "Control and safety rules")."""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from flexfence.benchmarking.flood import stop_during_flood
from flexfence.config import RobotConfig
from flexfence.errors import ConfigError, DeviceError, ProtocolError
from flexfence.robot import protocol as p
from flexfence.robot.client import RobotClient
from flexfence.robot.controller_sim import EVICTABLE_IDLE_S, SimController, check_binding
from robot_link.server import ControllerThread
from robot_link.wire import req

POSE_READ = '<symbolApi><read name="POSE" /></symbolApi>'


def _wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ------------------------------------------------------------------ flood


@pytest.mark.slow
def test_a_stop_is_answered_within_5_ms_p99_while_another_connection_floods(
    record_property: Callable[[str, object], None],
) -> None:
    seen = stop_during_flood(stops=300, rng=np.random.default_rng(2))
    p99 = float(np.percentile(seen.stop_ms, 99))
    record_property("stop_during_flood_p99_ms", p99)
    print(
        f"\n[report] stop during a flood: median {np.median(seen.stop_ms):.2f} ms, p99 "
        f"{p99:.2f} ms over {seen.stop_ms.size} stops; {seen.flood_replies} flood replies; "
        f"controlling client: {seen.controller_reads} reads, longest "
        f"{seen.controller_max_rtt_ms:.1f} ms, longest gap {seen.controller_max_gap_ms:.0f} ms; "
        f"SCHED_FIFO {seen.realtime}"
    )
    assert seen.flood_replies > 10 * seen.stop_ms.size  # it was a flood
    # The controlling client's replies stayed on time, and its watchdog (0.5 s) never fired
    # while the client itself asked on time (a client whose own process went unscheduled
    # for most of the watchdog time is silent through no fault of the controller's).
    assert seen.controller_max_rtt_ms < 100.0
    if seen.controller_max_gap_ms < 400.0:
        assert seen.controller_errors == ()
    assert seen.controller_reads > 50
    if not seen.realtime:
        pytest.skip(
            "SCHED_FIFO refused here: the stop's wall time is then the machine's load, not "
            "the controller's fairness (the watchdog part above held)"
        )
    assert p99 <= 5.0


def test_a_pipelined_burst_is_answered_a_request_at_a_time_between_other_connections() -> None:
    """Deterministic half of the flood test (one event loop): a burst of 400 pipelined
    requests and a monitor's stop arrive together; the stop waits for a few of the
    burst's requests, not for all the controller read of it."""

    async def one_stop(ctl: SimController, stamp: int) -> int:
        _, flood_w = await asyncio.open_connection("127.0.0.1", ctl.port)
        mon_r, mon_w = await asyncio.open_connection("127.0.0.1", ctl.port)
        await asyncio.sleep(0.05)  # both accepted, their handlers waiting for bytes
        before = ctl.requests_served
        # Both in the kernel's buffers before the controller's loop runs again.
        flood_w.write(b"".join(req(k + 1, POSE_READ) for k in range(400)))
        mon_w.write(req(stamp, "<stop />"))
        reply = await mon_r.readuntil(b"</RSVCMD>")
        assert b'<written name="STOP" />' in reply
        waited = ctl.requests_served - before - 1
        for w in (flood_w, mon_w):
            w.close()
        return waited

    async def main() -> list[int]:
        ctl = SimController(RobotConfig(watchdog_s=5.0))
        await ctl.start("127.0.0.1", 0)
        try:
            return [await one_stop(ctl, k + 1) for k in range(3)]
        finally:
            await ctl.close()

    waited = asyncio.run(main())
    # One request per step: the stop waits behind a few of the burst's (one per event-loop
    # hop on its way); a whole read answered in one step made it wait for dozens.
    assert max(waited) <= 10, waited


def test_a_monitors_traffic_does_not_feed_the_controlling_clients_watchdog(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(watchdog_s=2.0)
    controlling = make_client(ctl.port)
    controlling.take_control(0.1)
    monitor = make_client(ctl.port, control=False)
    t0 = time.monotonic()
    fired_s = None
    while time.monotonic() - t0 < 1.5:  # the monitor reads busily; the controller is silent
        if monitor.read("ERROR")["ERROR"] == 1:
            fired_s = time.monotonic() - t0
            break
        time.sleep(0.002)
    assert fired_s is not None, "the controlling client's silence was never caught"
    assert fired_s < 0.1 + 0.5  # 100 ms watchdog, a generous margin for a loaded machine


# ------------------------------------------------------------------ idle connections


def test_idle_connections_are_closed_after_the_idle_timeout() -> None:
    with ControllerThread(robot=RobotConfig(watchdog_s=2.0), idle_timeout_s=0.3) as ctl:
        idle = socket.create_connection(("127.0.0.1", ctl.port))
        idle.settimeout(3.0)
        t0 = time.monotonic()
        assert idle.recv(100) == b""  # closed by the controller
        assert 0.25 <= time.monotonic() - t0 < 2.0
        idle.close()


def test_an_idle_stop_source_still_stops_and_the_controller_is_never_closed_idle() -> None:
    with ControllerThread(robot=RobotConfig(watchdog_s=5.0), idle_timeout_s=0.3) as ctl:
        controlling = RobotClient("127.0.0.1", ctl.port)
        panel = RobotClient("127.0.0.1", ctl.port, control=False)
        controlling.connect()
        panel.connect()
        try:
            time.sleep(0.8)  # both idle past the timeout: the panel's connection is closed
            t0 = time.perf_counter()
            panel.stop()  # connects again at once and stops; the controller never saw it
            assert time.perf_counter() - t0 < 1.0
            assert ctl.controller.stop_holders == (panel.local_address,)
            # The controlling connection was kept (its silence is the watchdog's to judge).
            assert ctl.controller.controlling_peer == controlling.local_address
            time.sleep(0.8)  # a stop holder is not closed for being idle either
            assert panel.local_address in ctl.controller.stop_holders
            assert len(ctl.controller._connections) == 2
        finally:
            controlling.close()
            panel.close()


def test_a_full_table_of_idle_connections_never_keeps_a_stop_source_out(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(max_connections=4)
    controlling = make_client(ctl.port)
    idle = [socket.create_connection(("127.0.0.1", ctl.port)) for _ in range(3)]
    assert _wait_for(lambda: len(ctl.controller._connections) == 4, 2.0)
    time.sleep(EVICTABLE_IDLE_S + 0.1)
    panel = make_client(ctl.port, control=False)  # the table is full: the longest idle goes
    t0 = time.perf_counter()
    panel.stop()
    assert time.perf_counter() - t0 < 1.0
    assert ctl.controller.stop_holders == (panel.local_address,)
    # The controlling connection and the panel (a stop holder) are never the ones closed.
    late = socket.create_connection(("127.0.0.1", ctl.port))
    time.sleep(EVICTABLE_IDLE_S + 0.1)
    late2 = make_client(ctl.port, control=False)
    assert late2.read("STATE")
    assert controlling.read("STATE") and panel.read("STATE")
    for s in (*idle, late):
        s.close()


def test_a_table_of_busy_connections_refuses_a_newcomer(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(max_connections=2)
    a, b = make_client(ctl.port, control=False), make_client(ctl.port, control=False)
    with pytest.raises(DeviceError, match="too many connections"):
        make_client(ctl.port, control=False)
    assert a.read("STATE") and b.read("STATE")


# ------------------------------------------------------------------ binding


def _nets(*entries: str) -> list[ipaddress.IPv4Network | ipaddress.IPv6Network]:
    return [ipaddress.ip_network(e) for e in entries]


def test_non_loopback_binds_need_an_allow_list_naming_outside_clients() -> None:
    with pytest.raises(ConfigError, match=r"refusing to listen on 0.0.0.0"):
        check_binding("0.0.0.0", _nets("127.0.0.1"), [])
    with pytest.raises(ConfigError, match=r"refusing to listen on 192.168.0.5"):
        check_binding("192.168.0.5", _nets("127.0.0.1"), _nets("::1"))
    assert check_binding("0.0.0.0", _nets("192.168.0.20"), []) == []
    assert check_binding("127.0.0.1", _nets("127.0.0.1"), []) == []
    assert check_binding("localhost", _nets("127.0.0.1"), []) == []


def test_an_allow_list_wider_than_one_host_is_warned_about(
    caplog: pytest.LogCaptureFixture,
) -> None:
    warnings = check_binding("0.0.0.0", _nets("0.0.0.0/0"), [])
    assert len(warnings) == 1 and "0.0.0.0/0 admits 4294967296 addresses" in warnings[0]
    assert "no authentication" in warnings[0]
    assert len(check_binding("0.0.0.0", _nets("192.168.0.20"), _nets("10.0.0.0/24"))) == 1
    with (
        caplog.at_level(logging.WARNING),
        ControllerThread(robot=RobotConfig(allowed_clients=("0.0.0.0/0",))),
    ):
        pass
    assert any("admits 4294967296 addresses" in r.getMessage() for r in caplog.records)


def test_the_controller_refuses_a_non_loopback_bind_without_waiting() -> None:
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"refusing to listen on 0.0.0.0"):
        ControllerThread("0.0.0.0", robot=RobotConfig()).start()
    assert time.monotonic() - t0 < 2.0  # the error itself, not the start timeout


def test_an_allow_list_entry_that_is_no_address_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"robot.allowed_clients: 'cell-pc' is not an IP"):
        # The config refuses it too; a config built without validation meets the controller's
        # own check.
        SimController(RobotConfig().model_copy(update={"allowed_clients": ("cell-pc",)}))
    with pytest.raises(ConfigError, match=r"robot.monitor_clients: '10.0.0.300'"):
        SimController(RobotConfig().model_copy(update={"monitor_clients": ("10.0.0.300",)}))


# ------------------------------------------------------------------ the client-set watchdog


def test_the_controlling_client_may_shorten_the_watchdog_within_the_range(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(watchdog_s=0.5)
    client = make_client(ctl.port, control=False)
    with pytest.raises(DeviceError, match="needs control"):
        client.write({"WATCHDOG_MS": 200.0})
    client.take_control(0.2)
    assert client.read("WATCHDOG_MS")["WATCHDOG_MS"] == 200.0
    assert ctl.controller.watchdog_s == pytest.approx(0.2)
    for ms in (39.0, 501.0):  # below two cycles (40 ms), above the controller's setting
        with pytest.raises(ProtocolError, match=r"outside 40 .. 500 ms"):
            client.write({"WATCHDOG_MS": ms})
    assert client.read("WATCHDOG_MS")["WATCHDOG_MS"] == 200.0
    client.call((p.Control("release"),))
    # Released: the setting is back, for the next controller too.
    assert client.read("WATCHDOG_MS")["WATCHDOG_MS"] == 500.0


def test_a_frozen_client_is_braked_within_the_watchdog_it_set(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(watchdog_s=0.5)
    client = make_client(ctl.port)
    client.take_control(0.2)
    client.read_state()
    t0 = time.monotonic()  # the client freezes: no more requests
    assert _wait_for(lambda: ctl.core.state.error_code == 1, 2.0)
    silent_s = time.monotonic() - t0
    assert 0.2 <= silent_s < 0.2 + 0.2  # two cycles' jitter and a loaded machine's margin
    assert ctl.core.state.stop_requested_s is not None


def test_a_reconnecting_client_sets_its_watchdog_again(
    make_controller: Callable[..., ControllerThread],
    make_client: Callable[..., RobotClient],
) -> None:
    ctl = make_controller(watchdog_s=0.5)
    client = make_client(ctl.port, reconnect_interval_s=0.0)
    client.take_control(0.1)
    client.close()
    client.reconnect = True
    client.connect()
    assert client.read("WATCHDOG_MS")["WATCHDOG_MS"] == 100.0

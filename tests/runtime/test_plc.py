"""The PLC output against pymodbus's own Modbus/TCP server, read back by its client."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.datastore import ModbusDeviceContext, ModbusSequentialDataBlock, ModbusServerContext
from pymodbus.server import ModbusTcpServer

from flexfence.clock import SimClock
from flexfence.config import CellConfig, PlcConfig
from flexfence.planning.command import Command
from flexfence.robot.motion import MotionCore
from flexfence.runtime.fence import Fence
from flexfence.runtime.inprocess import InProcessLink
from flexfence.runtime.plc import (
    FAULT_KEY,
    REGISTERS,
    ModbusWriter,
    PlcOutput,
    PlcThread,
    ReasonClass,
    fence_verdict,
)
from flexfence.sim.camera import camera_model_from_config

ADDRESS = 40  # not 0: the map may start anywhere


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PlcServer:
    """pymodbus's Modbus/TCP server on a thread of its own: the PLC's side."""

    port: int
    loop: asyncio.AbstractEventLoop
    server: ModbusTcpServer
    thread: threading.Thread

    def read(self) -> dict[str, int]:
        client = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2)
        assert client.connect()
        try:
            reply = client.read_holding_registers(ADDRESS, count=len(REGISTERS), device_id=1)
            assert not reply.isError(), reply
            return dict(zip(REGISTERS, reply.registers, strict=True))
        finally:
            client.close()

    def stop(self) -> None:
        asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop).result(timeout=5)
        self.thread.join(timeout=5)


def _start_server(port: int) -> PlcServer:
    context = ModbusServerContext(
        devices={1: ModbusDeviceContext(hr=ModbusSequentialDataBlock(1, [0] * 100))}, single=False
    )
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    holder: dict[str, ModbusTcpServer] = {}

    async def main() -> None:
        holder["server"] = ModbusTcpServer(context, address=("127.0.0.1", port))
        ready.set()
        await holder["server"].serve_forever()

    def serve() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(main())
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(5)
    server = PlcServer(port, loop, holder["server"], thread)
    for _ in range(100):  # listening once a client connects
        probe = ModbusTcpClient("127.0.0.1", port=port, timeout=0.2, retries=0)
        if probe.connect():
            probe.close()
            return server
        probe.close()
        threading.Event().wait(0.05)
    raise AssertionError("the Modbus server did not start")


@pytest.fixture
def plc_server() -> Iterator[PlcServer]:
    server = _start_server(_free_port())
    yield server
    server.stop()


class _Planner:
    """The planner's part the fence and the verdict read: the latch."""

    latched = False
    latch_reason = ""

    def step(self, result: object, state: object, now_s: float) -> Command:
        raise AssertionError("not planning here")

    def reset_contact(self, result: object) -> bool:
        self.latched = False
        return True


def _fence(clock: SimClock, planner: _Planner) -> Fence:
    fence = Fence(
        camera=camera_model_from_config(CellConfig().cameras[0]),
        client=InProcessLink(MotionCore(clock=clock), clock),
        perception=None,
        planner=planner,
        clock=clock,
        frame_period_s=0.1,
        max_frame_age_s=0.3,
        link_period_s=0.02,
        stop_reaction_s=0.02,
        problems={"background": "no background (test)"},
    )
    fence.supervisor.clear("background", clock.now())
    return fence


def _plc(fence: Fence, port: int, clock: SimClock) -> PlcThread:
    config = PlcConfig(enabled=True, port=port, address=ADDRESS, period_ms=10.0)
    return PlcThread.for_fence(fence, config, clock)


def test_speed_stop_latch_and_heartbeat_read_back(plc_server: PlcServer) -> None:
    clock = SimClock()
    planner = _Planner()
    fence = _fence(clock, planner)
    plc = _plc(fence, plc_server.port, clock)
    out = plc.output

    # Nothing planned yet: stopped, not running.
    fence.link.run_cycle_hooks(clock.now())
    assert out.write_once()
    regs = plc_server.read()
    assert regs["stop"] == 1 and regs["reason_class"] == ReasonClass.NOT_RUNNING
    assert regs["heartbeat"] == 1 and regs["map_version"] == 1

    # The planner's command: 62.5 % speed.
    fence.planner.last_command = Command(goal=np.eye(4), speed_fraction=0.625)
    fence.link.run_cycle_hooks(clock.now())
    assert out.write_once()
    regs = plc_server.read()
    assert regs == {
        "heartbeat": 2,
        "speed_permille": 625,
        "stop": 0,
        "reason_class": ReasonClass.NONE,
        "contact_latched": 0,
        "map_version": 1,
    }

    # A planner stop (a person within S_p).
    fence.planner.last_command = Command.stop_with("person 0.4 m away")
    fence.link.run_cycle_hooks(clock.now())
    out.write_once()
    regs = plc_server.read()
    assert (regs["stop"], regs["reason_class"], regs["speed_permille"]) == (1, 1, 0)
    assert regs["heartbeat"] == 3

    # A fault (a stale frame): the supervisor's stop wins over the planner's speed.
    fence.planner.last_command = Command(goal=np.eye(4), speed_fraction=1.0)
    fence.supervisor.raise_fault("frame", "no frame for 0.3 s", clock.now())
    fence.link.run_cycle_hooks(clock.now())
    out.write_once()
    regs = plc_server.read()
    assert (regs["stop"], regs["reason_class"]) == (1, ReasonClass.FAULT)
    fence.supervisor.clear("frame", clock.now())

    # A latched contact.
    planner.latched = True
    fence.link.run_cycle_hooks(clock.now())
    out.write_once()
    regs = plc_server.read()
    assert (regs["stop"], regs["reason_class"], regs["contact_latched"]) == (1, 2, 1)
    assert regs["heartbeat"] == 5
    planner.latched = False

    # The link's cycle does not run (the fence froze): the heartbeat stays.
    out.write_once()
    out.write_once()
    assert plc_server.read()["heartbeat"] == 5
    fence.link.run_cycle_hooks(clock.now())
    out.write_once()
    regs = plc_server.read()
    assert regs["heartbeat"] == 6 and regs["speed_permille"] == 1000 and regs["stop"] == 0

    # The fence stops: a last verdict, stop and not running, the heartbeat left as it was.
    plc.stop()
    fence.link.run_cycle_hooks(clock.now())
    assert not out.write_once()
    regs = plc_server.read()
    assert (regs["heartbeat"], regs["stop"], regs["reason_class"]) == (6, 1, 4)


def test_heartbeat_advances_on_its_thread_and_stops_with_the_fence(
    plc_server: PlcServer,
) -> None:
    clock = SimClock()
    fence = _fence(clock, _Planner())
    fence.planner.last_command = Command(goal=np.eye(4), speed_fraction=0.5)
    plc = _plc(fence, plc_server.port, clock)
    beating = threading.Event()

    def cycles() -> None:  # the robot link's cycle, every 5 ms
        while not beating.wait(0.005):
            fence.link.run_cycle_hooks(clock.now())

    cycler = threading.Thread(target=cycles, daemon=True)
    cycler.start()
    plc.start()
    try:
        seen = {plc_server.read()["heartbeat"]}
        for _ in range(200):  # generous: a loaded machine still writes within seconds
            seen.add(plc_server.read()["heartbeat"])
            if len(seen) >= 4:
                break
            threading.Event().wait(0.02)
        assert len(seen) >= 4, seen
        assert plc_server.read()["speed_permille"] == 500
    finally:
        beating.set()
        cycler.join()
        plc.stop()
    last = plc_server.read()
    assert last["stop"] == 1 and last["reason_class"] == ReasonClass.NOT_RUNNING
    threading.Event().wait(0.05)
    assert plc_server.read()["heartbeat"] == last["heartbeat"]


def test_lost_plc_is_a_fault_that_stops_the_robot_and_clears() -> None:
    clock = SimClock()
    fence = _fence(clock, _Planner())
    fence.planner.last_command = Command(goal=np.eye(4), speed_fraction=0.5)
    port = _free_port()  # nothing listens yet
    plc = _plc(fence, port, clock)
    assert not plc.output.write_once()
    assert fence.supervisor.active(FAULT_KEY)
    assert "PLC output" in (fence.supervisor.stop_reason() or "")
    assert fence.link.loop.holding_stop or fence.supervisor.stop_reason() is not None
    server = _start_server(port)
    try:
        assert plc.output.write_once()
        assert not fence.supervisor.active(FAULT_KEY)
        assert fence_verdict(fence).speed_fraction == 0.5
    finally:
        plc.stop()
        server.stop()


def test_verdict_registers_clip_and_zero_the_speed_on_stop() -> None:
    clock = SimClock()
    fence = _fence(clock, _Planner())
    fence.planner.last_command = Command(goal=np.eye(4), speed_fraction=0.0004)
    assert fence_verdict(fence).registers(70000)[:3] == [70000 & 0xFFFF, 0, 0]
    fence.planner.last_command = Command.stop_with("stop")
    assert fence_verdict(fence).registers(1)[1:4] == [0, 1, int(ReasonClass.PLANNER)]


def test_writer_without_a_server_raises_connection_error() -> None:
    writer = ModbusWriter("127.0.0.1", _free_port(), 1, 0.2)
    with pytest.raises(ConnectionError, match="not reachable"):
        writer.write(0, [1])
    writer.close()


def test_plc_output_refuses_a_bad_period() -> None:
    with pytest.raises(ValueError, match="period_s must be positive"):
        PlcOutput(object(), lambda: None, address=0, period_s=0.0, clock=SimClock())  # type: ignore[arg-type,return-value]

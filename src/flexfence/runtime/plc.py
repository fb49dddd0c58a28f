"""The fence's verdict for a safety PLC, over Modbus/TCP (docs/plc.md).

Beside the robot link, the fence writes its verdict into holding registers of a Modbus
server (the PLC, or a gateway in front of it) with ``pymodbus``: the heartbeat, the
speed fraction, the stop and its reason class, the contact latch. All six registers go
in one *write multiple registers* request, so the PLC never reads half of a verdict.

The heartbeat counts the writes of a live fence. It advances only when the robot
link's cycle has run since the last write (the cycle also runs the frame watchdog, so a
live cycle is a fence that still watches), so it stops advancing when the fence stops,
freezes or loses its PLC connection; a PLC that sees it unchanged for longer than its
own timeout must stop the robot (docs/plc.md, What the PLC must do). On shutdown the
fence writes a last verdict: stop, reason class ``NOT_RUNNING``, the heartbeat left as
it was.

A write that fails is a fault of the fence (key ``plc``): the robot link stops the
robot with the reason until a write succeeds again.
"""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from flexfence.clock import Clock

log = logging.getLogger(__name__)

#: The register map's version, register 5: a PLC program checks it once.
REGISTER_MAP_VERSION = 1
#: Registers written from the configured start address, in this order (docs/plc.md).
REGISTERS = (
    "heartbeat",
    "speed_permille",
    "stop",
    "reason_class",
    "contact_latched",
    "map_version",
)
FAULT_KEY = "plc"


class ReasonClass(enum.IntEnum):
    """Why the robot may not run at full speed, register 3 (docs/plc.md)."""

    NONE = 0
    """No stop: the robot may move at ``speed_permille``."""
    PLANNER = 1
    """The planner stops the robot: a person or object within the separation distance,
    an intrusion, or no robot state for the frame."""
    CONTACT = 2
    """A contact with the moving robot is latched until the operator's reset."""
    FAULT = 3
    """A fault of the fence: a stale or missing frame, a lost robot link, a perception
    or planner exception, a missing data file, a stopped stage."""
    NOT_RUNNING = 4
    """The fence has not started planning yet, or has shut down."""


@dataclass(frozen=True)
class Verdict:
    """What the fence says about the robot now.

    Attributes
    ----------
    speed_fraction: allowed speed, 0..1 of the programmed speed (0 whenever ``stop``).
    stop: a protective stop is in force.
    reason_class: the stop's class (``NONE`` when not stopped).
    contact_latched: a contact is latched (Thesis 4.4.3).
    """

    speed_fraction: float
    stop: bool
    reason_class: ReasonClass
    contact_latched: bool

    def registers(self, heartbeat: int) -> list[int]:
        """The six register values (uint16) of :data:`REGISTERS` with ``heartbeat``."""
        permille = 0 if self.stop else round(1000.0 * min(1.0, max(0.0, self.speed_fraction)))
        return [
            heartbeat & 0xFFFF,
            permille,
            int(self.stop),
            int(self.reason_class),
            int(self.contact_latched),
            REGISTER_MAP_VERSION,
        ]


NOT_RUNNING = Verdict(0.0, True, ReasonClass.NOT_RUNNING, False)


class FenceLike(Protocol):
    """What :func:`fence_verdict` reads of a :class:`~flexfence.runtime.fence.Fence`."""

    supervisor: Any
    planner: Any
    planner_impl: Any


def fence_verdict(fence: FenceLike) -> Verdict:
    """The verdict of ``fence`` now: a latched contact first, then a fault, then the
    planner's latest command (none yet: ``NOT_RUNNING``)."""
    latched = bool(getattr(fence.planner_impl, "latched", False))
    if latched:
        return Verdict(0.0, True, ReasonClass.CONTACT, True)
    if fence.supervisor.stop_reason() is not None:
        return Verdict(0.0, True, ReasonClass.FAULT, False)
    command = fence.planner.last_command
    if command is None:
        return Verdict(0.0, True, ReasonClass.NOT_RUNNING, False)
    if command.stop:
        return Verdict(0.0, True, ReasonClass.PLANNER, False)
    return Verdict(float(command.speed_fraction), False, ReasonClass.NONE, False)


class ModbusWriter:
    """Writes register values to a Modbus/TCP server with ``pymodbus``'s client."""

    def __init__(self, host: str, port: int, device_id: int, timeout_s: float) -> None:
        try:
            from pymodbus.client import ModbusTcpClient
        except ImportError:
            raise RuntimeError(
                "the PLC output needs pymodbus: pip install 'flexfence[plc]'"
            ) from None
        # retries=0: a failed write is reported at once (the next period tries again).
        self._client = ModbusTcpClient(host, port=port, timeout=timeout_s, retries=0)
        self.device_id = device_id
        self.where = f"{host}:{port}"

    def write(self, address: int, values: list[int]) -> None:
        """Write ``values`` from ``address``; raises ``ConnectionError`` on any failure."""
        from pymodbus.exceptions import ModbusException

        try:
            if not self._client.connected and not self._client.connect():
                raise ConnectionError(f"PLC {self.where} not reachable")
            reply = self._client.write_registers(address, values, device_id=self.device_id)
        except ModbusException as exc:
            self._client.close()
            raise ConnectionError(f"PLC {self.where}: {exc}") from None
        if reply.isError():
            raise ConnectionError(f"PLC {self.where} refused the write: {reply}")

    def close(self) -> None:
        self._client.close()


class PlcOutput:
    """The verdict sink (module docstring).

    Parameters
    ----------
    writer: where the registers go (:class:`ModbusWriter`, or a fake in tests).
    verdict: the fence's verdict now (:func:`fence_verdict`).
    address: the first holding register.
    period_s: time between writes.
    clock: for the fault times.
    on_fault: called with a reason when a write fails, with None when one succeeds
        again (the fence raises and clears its ``plc`` fault).
    """

    def __init__(
        self,
        writer: Any,
        verdict: Callable[[], Verdict],
        *,
        address: int,
        period_s: float,
        clock: Clock,
        on_fault: Callable[[str | None], None] | None = None,
    ) -> None:
        if period_s <= 0.0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.writer = writer
        self.verdict = verdict
        self.address = address
        self.period_s = period_s
        self.clock = clock
        self.on_fault = on_fault
        self.heartbeat = 0
        self.writes = 0
        self.failed = False
        self._cycles = 0  # robot-link cycles seen (beat); read and written under _lock
        self._cycles_written = 0
        self._lock = threading.Lock()
        self._closed = False

    def beat(self, now_s: float = 0.0) -> None:
        """One robot-link cycle ran (a cycle hook of the fence's link stage)."""
        with self._lock:
            self._cycles += 1

    def write_once(self) -> bool:
        """Write the verdict now; the heartbeat advances if the link cycled since the last
        write. False when the write failed (reported to ``on_fault``)."""
        with self._lock:
            if self._closed:
                return False
            alive = self._cycles != self._cycles_written
            self._cycles_written = self._cycles
        heartbeat = (self.heartbeat + 1) & 0xFFFF if alive else self.heartbeat
        return self._write(self.verdict(), heartbeat)

    def _write(self, verdict: Verdict, heartbeat: int) -> bool:
        try:
            self.writer.write(self.address, verdict.registers(heartbeat))
        except ConnectionError as exc:
            if not self.failed:
                log.warning("PLC output: %s", exc)
            self.failed = True
            if self.on_fault is not None:
                self.on_fault(f"PLC output: {exc}")
            return False
        self.heartbeat = heartbeat
        self.writes += 1
        if self.failed and self.on_fault is not None:
            self.on_fault(None)
        self.failed = False
        return True

    def run(self, stop_event: threading.Event) -> None:
        """Write every ``period_s`` until ``stop_event`` is set (a thread's target)."""
        while not stop_event.is_set():
            self.write_once()
            stop_event.wait(self.period_s)

    def close(self) -> None:
        """The last verdict (stop, ``NOT_RUNNING``, heartbeat unchanged), then no more."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._write(NOT_RUNNING, self.heartbeat)
        close = getattr(self.writer, "close", None)
        if close is not None:
            close()


class PlcThread:
    """A :class:`PlcOutput` on a thread of its own, attached to a fence.

    ``attach`` hooks the output's :meth:`PlcOutput.beat` into the fence's link cycle and
    its failures into the fence's supervisor (fault key ``plc``).
    """

    def __init__(self, output: PlcOutput) -> None:
        self.output = output
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def for_fence(cls, fence: Any, config: Any, clock: Clock) -> PlcThread:
        """The output of the ``[plc]`` section ``config`` for ``fence``."""
        writer = ModbusWriter(config.host, config.port, config.device_id, config.timeout_s)

        def on_fault(reason: str | None) -> None:
            now = clock.now()
            if reason is None:
                fence.supervisor.clear(FAULT_KEY, now)
            else:
                fence.supervisor.raise_fault(FAULT_KEY, reason, now)

        output = PlcOutput(
            writer,
            lambda: fence_verdict(fence),
            address=config.address,
            period_s=config.period_ms / 1000.0,
            clock=clock,
            on_fault=on_fault,
        )
        fence.link.cycle_hooks.append(output.beat)
        return cls(output)

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self.output.run, args=(self._stop,), name="plc-output", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop writing and send the last verdict (call after the robot is stopped)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.output.close()

"""Simulated robot controller: an asyncio TCP server speaking the XML protocol (thesis 3.5, 3.6).

The server wraps a :class:`~flexfence.robot.motion.MotionCore` and, like the
thesis's controller, answers ``<RSVCMD>`` requests on TCP (``docs/protocol.md``):

* control only from configured client addresses (Thesis 3.5), one controlling
  connection at a time; read-only (monitor) connections may read and stop;
* a 20 ms controller cycle integrates the motion (Thesis 4.5);
* stops latch by source: the controlling connection's own stop is cleared by
  its next goal (Thesis 4.5), a stop from any other connection holds (goals get
  ``stop-held``) until that connection writes ``STOP = 0`` or an operator reset;
* a ``symbolApi`` request is all or nothing: every item is validated, goals
  planned, before any takes effect;
* a watchdog stops the robot when the controlling client is silent for longer
  than ``watchdog_s`` after the last reply to it (the controlling client may
  shorten it, ``WATCHDOG_MS``); losing or releasing the controlling connection
  mid-motion stops it too, with ``ERROR`` set;
* every malformed, truncated, oversized or unknown message gets an error reply
  and the connection carries on;
* no connection can starve another: each answers at most
  :data:`REQUESTS_PER_STEP` requests before the event loop serves the others and
  the controller cycle; an idle connection is closed after ``idle_timeout_s``
  (not the controlling one, nor a stop holder), and a full connection table
  makes room for a newcomer by closing the connection idle the longest (never
  the controlling one or a stop holder);
* it listens on a non-loopback address only with an allow-list that names
  non-loopback clients, and warns for entries wider than one host.

Every setting comes from the cell config's robot section
(:class:`~flexfence.config.RobotConfig`). Entry points: :func:`serve`
(``flexfence robot-sim``) and :class:`SimController` (inside a running event
loop); :class:`flexfence.runtime.controller_thread.ControllerThread` runs one on
its own thread (threads live in the runtime).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from flexfence.clock import Clock, WallClock
from flexfence.config import RobotConfig
from flexfence.errors import ConfigError, DeviceError
from flexfence.robot import kinematics as kin
from flexfence.robot import protocol as p
from flexfence.robot.motion import ErrorState, GoalPlan, MotionConfig, MotionCore, MotionError
from flexfence.robot.state import MoveMode

log = logging.getLogger(__name__)

REQUESTS_PER_STEP = 1
"""Requests one connection has answered before the event loop serves the others."""

READ_BYTES = p.MAX_MESSAGE_BYTES
"""Bytes read from one connection in one step (a few frames' worth)."""

IDLE_TIMEOUT_S = 10.0
"""A connection that sends nothing for this long is closed (not the controlling one, whose
silence the watchdog judges, nor one whose stop holds)."""

EVICTABLE_IDLE_S = 1.0
"""A full table closes the connection idle the longest if it is idle at least this long."""


@dataclass(frozen=True)
class ControllerSimConfig:
    """Network side of the simulated controller: a view of ``CellConfig.robot``.

    Built only by :meth:`from_robot` so the tree stays the one source of the values
    (:class:`~flexfence.config.RobotConfig`; docs/protocol.md, "Controller settings").

    >>> ControllerSimConfig.from_robot(RobotConfig(watchdog_s=0.25)).watchdog_s
    0.25
    """

    allowed_clients: tuple[str, ...]
    monitor_clients: tuple[str, ...]
    cycle_s: float
    watchdog_s: float
    frame_timeout_s: float
    max_connections: int

    @classmethod
    def from_robot(cls, robot: RobotConfig | None = None) -> ControllerSimConfig:
        """The view of a cell's robot section (the defaults of the tree if None)."""
        r = robot if robot is not None else RobotConfig()
        return cls(
            allowed_clients=tuple(r.allowed_clients),
            monitor_clients=tuple(r.monitor_clients),
            cycle_s=r.loop_period_ms / 1000.0,
            watchdog_s=r.watchdog_s,
            frame_timeout_s=r.frame_timeout_s,
            max_connections=r.max_connections,
        )


Network = ipaddress.IPv4Network | ipaddress.IPv6Network


def _networks(entries: Iterable[str], key: str) -> list[Network]:
    """The networks of a client list; a :class:`ConfigError` naming ``key`` for a bad entry."""
    nets = []
    for entry in entries:
        try:
            nets.append(ipaddress.ip_network(str(entry).strip(), strict=False))
        except ValueError:
            raise ConfigError(
                f"{key}: {entry!r} is not an IP address or network (e.g. 192.168.0.10 or "
                "192.168.0.0/24)"
            ) from None
    return nets


def _is_loopback_host(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: judged as what it may resolve to, not loopback


def check_binding(host: str, control: list[Network], monitor: list[Network]) -> list[str]:
    """Refuse to listen on ``host`` unprotected; returns warnings (docs/protocol.md, Binding).

    Listening on a non-loopback address needs an allow-list (control or monitor) naming at
    least one non-loopback client: the default list (loopback only) would let nobody in
    but says nobody chose it. An entry wider than one host is allowed with a warning.

    >>> check_binding("127.0.0.1", [ipaddress.ip_network("127.0.0.1")], [])
    []
    >>> check_binding("0.0.0.0", [ipaddress.ip_network("0.0.0.0/0")], [])[0][:38]
    'client network 0.0.0.0/0 admits 429496'
    """
    warnings = []
    for net in (*control, *monitor):
        if net.num_addresses > 1:
            warnings.append(
                f"client network {net} admits {net.num_addresses} addresses, not one host: "
                "anyone on it may connect (the protocol has no authentication)"
            )
    if not _is_loopback_host(host) and not any(not n.is_loopback for n in (*control, *monitor)):
        raise ConfigError(
            f"refusing to listen on {host}: robot.allowed_clients / robot.monitor_clients name "
            "no client outside this machine; give the addresses that may connect "
            "(--allow ADDRESS), or listen on 127.0.0.1"
        )
    return warnings


def _matches(host: str, nets: list[Network]) -> bool:
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return any(addr.version == net.version and addr in net for net in nets)


@dataclass(eq=False)
class _Connection:
    peer: str
    may_control: bool
    writer: asyncio.StreamWriter
    last_reply_s: float
    watchdog_fired: bool = False
    last_heard_s: float = 0.0  # the last bytes from the client (idle time)


_STAGING = ("SPEED", "ACCEL", "MOVE_MODE")
_GOALS = ("GOAL", "GOAL_JOINTS")


@dataclass(frozen=True)
class _Action:
    """One validated item of a symbolApi request, applied in the second pass."""

    kind: str  # read, stop, release-stop, stage, ack, goal
    name: str
    value: p.Value | None = None
    plan: GoalPlan | None = None


class SimController:
    """The simulated controller's server; use inside a running asyncio loop.

    Parameters
    ----------
    robot:
        The cell's robot section, the one source of every setting (defaults if None).
    core:
        The motion core to drive (one built from ``robot`` if None).
    clock:
        Time of the watchdog and the motion (wall time if None).
    idle_timeout_s:
        A connection silent for this long is closed (:data:`IDLE_TIMEOUT_S`).

    >>> async def demo() -> int:
    ...     ctl = SimController()
    ...     await ctl.start("127.0.0.1", 0)
    ...     port = ctl.port
    ...     await ctl.close()
    ...     return port
    >>> asyncio.run(demo()) > 0
    True
    """

    def __init__(
        self,
        robot: RobotConfig | None = None,
        *,
        core: MotionCore | None = None,
        clock: Clock | None = None,
        idle_timeout_s: float = IDLE_TIMEOUT_S,
    ) -> None:
        if not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s must be positive, got {idle_timeout_s}")
        self.robot = robot if robot is not None else RobotConfig()
        self.clock: Clock = clock if clock is not None else WallClock()
        self.core = (
            core
            if core is not None
            else MotionCore(config=MotionConfig.from_robot(self.robot), clock=self.clock)
        )
        self.config = ControllerSimConfig.from_robot(self.robot)
        self.idle_timeout_s = idle_timeout_s
        self._control_nets = _networks(self.config.allowed_clients, "robot.allowed_clients")
        self._monitor_nets = _networks(self.config.monitor_clients, "robot.monitor_clients")
        # The watchdog in force: the configured one, or shorter as the controlling client set.
        self.watchdog_s = self.config.watchdog_s
        self._server: asyncio.Server | None = None
        self._cycle_task: asyncio.Task[None] | None = None
        self._handlers: set[asyncio.Task[None]] = set()
        self._connections: set[_Connection] = set()
        self._controller: _Connection | None = None
        self._goal_pose: p.Vec6 | None = None
        self._goal_joints: p.Vec6 | None = None
        # Stops from connections other than the controlling one, by peer ("ip:port"):
        # they hold until that connection releases them (STOP = 0) or an operator reset.
        self._holds: dict[str, str] = {}
        self._pose_cache: tuple[bytes, p.Vec6] | None = None
        self.requests_served = 0

    # ----------------------------------------------------------------- lifecycle

    @property
    def port(self) -> int:
        if self._server is None or not self._server.sockets:
            raise DeviceError("the simulated controller is not listening")
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def controlling_peer(self) -> str | None:
        return None if self._controller is None else self._controller.peer

    @property
    def stop_holders(self) -> tuple[str, ...]:
        """Peers ("ip:port") whose stops are in force and block goals, sorted."""
        return tuple(sorted(self._holds))

    async def start(self, host: str = "127.0.0.1", port: int = 7070) -> None:
        """Listen on ``host:port`` (0 = an ephemeral port) and start the controller cycle.

        Raises :class:`ConfigError` for a non-loopback ``host`` without an allow-list
        (:func:`check_binding`), :class:`DeviceError` if the address cannot be bound.
        """
        for warning in check_binding(host, self._control_nets, self._monitor_nets):
            log.warning("%s", warning)
        try:
            self._server = await asyncio.start_server(self._handle, host, port)
        except OSError as exc:
            raise DeviceError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
        self._cycle_task = asyncio.create_task(self._cycle())
        log.info("simulated controller listening on %s:%d", host, self.port)

    async def close(self) -> None:
        """Stop listening and drop every connection at once (also a 'server killed' fault)."""
        if self._server is not None:
            self._server.close()
        for conn in list(self._connections):
            conn.writer.transport.abort()
        if self._handlers:
            # Aborted connections end their handlers; cancel only what is still stuck.
            _, pending = await asyncio.wait(set(self._handlers), timeout=1.0)
            for task in pending:
                task.cancel()
            if pending:
                await asyncio.gather(*pending, return_exceptions=True)
        if self._cycle_task is not None:
            self._cycle_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._cycle_task
            self._cycle_task = None
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    async def _cycle(self) -> None:
        period = self.config.cycle_s
        next_tick = self.clock.now()
        while True:
            next_tick += period
            await asyncio.sleep(max(0.0, next_tick - self.clock.now()))
            now = self.clock.now()
            if now - next_tick > 5 * period:  # fell behind (debugger, load): do not race
                next_tick = now
            try:
                self.core.sync(now)
                self.check_watchdog(now)
            except Exception:  # a fault in the motion core is a stop with a reason
                log.exception("controller cycle failed; stopping the robot")
                self.core.fault(ErrorState.PATH, "internal error in the controller cycle")

    def check_watchdog(self, now_s: float) -> bool:
        """Stop the robot with ``ERROR = 1`` if the controlling client has been silent.

        Silence is counted from the controller's last reply to that client (so a slow
        reply does not eat the client's margin) and the watchdog fires whether the
        robot moves or not, once per silence; the client's next request re-arms it.
        Called every controller cycle. Returns True when it fired now.
        """
        conn = self._controller
        if conn is None or conn.watchdog_fired:
            return False
        silent_s = now_s - conn.last_reply_s
        if silent_s <= self.watchdog_s:
            return False
        conn.watchdog_fired = True
        self.core.fault(
            ErrorState.WATCHDOG,
            f"watchdog: controlling client {conn.peer} silent for {silent_s * 1000:.0f} ms "
            f"(limit {self.watchdog_s * 1000:.0f} ms)",
        )
        return True

    def operator_reset(self) -> tuple[str, ...]:
        """Operator reset on the panel: release every held stop; returns the peers released.

        The robot stays where it is; the controlling client's next goal moves it.
        """
        released = self.stop_holders
        if released:
            log.warning("operator reset: stops of %s released", ", ".join(released))
        self._holds.clear()
        return released

    # ----------------------------------------------------------------- connections

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        peername = writer.get_extra_info("peername")
        host = str(peername[0]) if peername else "?"
        peer = f"{host}:{peername[1]}" if peername else "?"
        conn = _Connection(peer, _matches(host, self._control_nets), writer, self.clock.now())
        try:
            if not conn.may_control and not _matches(host, self._monitor_nets):
                log.warning("refused connection from %s (not an allowed client)", peer)
                reply = p.error_reply(
                    0, p.ErrorCode.REFUSED, f"client address {host} is not allowed"
                )
                writer.write(p.encode_reply(reply))
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
                    # Read what the client sent already, so closing sends FIN, not RST
                    # (an RST could discard the refusal before the client reads it).
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(reader.read(65536), 0.2)
                return
            if len(self._connections) >= self.config.max_connections and not self._evict_idle():
                writer.write(
                    p.encode_reply(p.error_reply(0, p.ErrorCode.REFUSED, "too many connections"))
                )
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(reader.read(65536), 0.2)
                return
            self._connections.add(conn)
            log.info("connection from %s (%s)", peer, "control" if conn.may_control else "monitor")
            await self._serve_connection(conn, reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except asyncio.CancelledError:
            # Only close() cancels handlers; ending normally keeps asyncio's stream callback
            # from reporting the cancellation as an error.
            pass
        finally:
            self._connections.discard(conn)
            if self._controller is conn:
                self._lose_controller(
                    conn, ErrorState.CONNECTION_LOST, f"controlling client {peer} disconnected"
                )
            writer.close()
            with contextlib.suppress(ConnectionError, asyncio.CancelledError, OSError):
                await writer.wait_closed()
            self._handlers.discard(task)

    def _evict_idle(self) -> bool:
        """Make room for a new connection: close the one idle the longest, if it is idle at
        least :data:`EVICTABLE_IDLE_S` and neither controls the robot nor holds a stop."""
        now = self.clock.now()
        candidates = [
            c
            for c in self._connections
            if c is not self._controller
            and c.peer not in self._holds
            and now - c.last_heard_s >= EVICTABLE_IDLE_S
        ]
        if not candidates:
            return False
        idle = min(candidates, key=lambda c: c.last_heard_s)
        log.info(
            "closing %s, idle for %.1f s, to make room for a new connection",
            idle.peer,
            now - idle.last_heard_s,
        )
        self._connections.discard(idle)
        idle.writer.transport.abort()
        return True

    def _lose_controller(self, conn: _Connection, code: int, message: str) -> None:
        """No controlling client any more: a motion still under way stops with ``code``."""
        self._controller = None
        self.watchdog_s = self.config.watchdog_s
        self.core.sync(self.clock.now())
        if self.core.state.phase in ("MOVING", "BRAKING"):
            self.core.fault(code, message)
        log.info("%s no longer controls the robot", conn.peer)

    async def _serve_connection(
        self, conn: _Connection, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        framer = p.Framer(p.MAX_MESSAGE_BYTES)
        conn.last_heard_s = self.clock.now()
        while True:
            partial = framer.pending
            timeout = self.config.frame_timeout_s if partial else self.idle_timeout_s
            try:
                data = await asyncio.wait_for(reader.read(READ_BYTES), timeout)
            except TimeoutError:
                if not partial:
                    if conn is self._controller or conn.peer in self._holds:
                        continue  # the watchdog judges a silent controller; a holder stays
                    log.info("closing %s: idle for %.0f s", conn.peer, self.idle_timeout_s)
                    return
                events = framer.expire()
            else:
                if not data:
                    return
                conn.last_heard_s = self.clock.now()
                events = framer.feed(data)
            # At most REQUESTS_PER_STEP answers, then the other connections and the cycle
            # get the loop: a flood from one client delays no other's stop.
            for start in range(0, len(events), REQUESTS_PER_STEP):
                if start:
                    await asyncio.sleep(0)
                out = bytearray()
                for event in events[start : start + REQUESTS_PER_STEP]:
                    out += p.encode_reply(self._answer(conn, event))
                if conn is self._controller:
                    # The watchdog counts the client's silence from this reply, sent now.
                    conn.last_reply_s = self.clock.now()
                    conn.watchdog_fired = False
                writer.write(bytes(out))
                await writer.drain()

    # ----------------------------------------------------------------- requests

    def _answer(self, conn: _Connection, event: p.FrameEvent) -> p.Reply:
        now = self.clock.now()
        if isinstance(event, p.FrameError):
            return p.error_reply(event.stamp, event.code, event.message)
        try:
            request = p.parse_request(event)
        except p.CommandError as exc:
            return p.error_reply(p.guess_stamp(event), exc.code, str(exc))
        self.requests_served += 1
        try:
            self.core.sync(now)
            return self._execute(conn, request)
        except p.CommandError as exc:
            return p.error_reply(request.stamp, exc.code, str(exc))
        except MotionError as exc:
            code = p.ErrorCode.NOT_READY if exc.not_ready else p.ErrorCode.UNREACHABLE
            return p.error_reply(request.stamp, code, str(exc))
        except Exception as exc:  # never let one request take the server down
            log.exception("internal error answering %r", request)
            self.core.fault(ErrorState.PATH, f"internal error: {exc}")
            return p.error_reply(request.stamp, p.ErrorCode.INTERNAL, f"internal error: {exc}")

    def _require_control(self, conn: _Connection, name: str) -> None:
        if self._controller is not conn:
            holder = f" (held by {self._controller.peer})" if self._controller else ""
            raise p.CommandError(
                p.ErrorCode.NOT_CONTROLLING,
                f"writing {name} needs control; this connection does not control the "
                f"robot{holder}; claim control first",
            )

    def _stop(self, conn: _Connection, what: str) -> None:
        reason = f"{what} from {conn.peer}"
        self.core.stop(reason)
        if conn is not self._controller:
            # A stop from a monitor, panel or safety channel latches by its source.
            self._holds[conn.peer] = reason

    def _execute(self, conn: _Connection, request: p.Request) -> p.Reply:
        first = request.commands[0]
        if isinstance(first, p.Stop):
            # Any connection may stop the robot, as any operator may press a stop button.
            self._stop(conn, "stop command")
            return p.Reply(request.stamp, written=("STOP",))
        if isinstance(first, p.Status):
            names = [n for n in p.SYMBOLS]
            return p.Reply(request.stamp, values=tuple((n, self._read(n)) for n in names))
        if isinstance(first, p.Control):
            return self._control(conn, request.stamp, first.action)
        actions = self._validate(conn, request.commands)
        # Every item is valid: apply them all, in order (nothing above has changed anything).
        values: list[tuple[str, p.Value]] = []
        written: list[str] = []
        for action in actions:
            if action.kind == "read":
                values.append((action.name, self._read(action.name)))
                continue
            written.append(action.name)
            if action.kind == "stop":
                self._stop(conn, "STOP = 1 written")
            elif action.kind == "release-stop":
                if self._holds.pop(conn.peer, None) is not None:
                    log.info("%s released its stop", conn.peer)
            elif action.kind == "stage":
                self._stage(action.name, action.value)
            elif action.kind == "ack":
                self.core.acknowledge_error()
            elif action.kind == "watchdog":
                assert isinstance(action.value, float)
                self.watchdog_s = action.value / 1000.0
                log.info("%s set the watchdog to %.0f ms", conn.peer, action.value)
            else:
                assert action.plan is not None and isinstance(action.value, tuple)
                self._holds.pop(conn.peer, None)  # the same connection's goal clears its stop
                self.core.start(action.plan)
                if action.name == "GOAL":
                    self._goal_pose, self._goal_joints = action.value, None
                else:
                    self._goal_joints, self._goal_pose = action.value, None
        return p.Reply(request.stamp, values=tuple(values), written=tuple(written))

    def _validate(self, conn: _Connection, commands: Iterable[p.Command]) -> list[_Action]:
        """Check every item of a symbolApi request before any takes effect (all or nothing).

        Goals are planned here, with the staged values as the items before them leave
        them; raises :class:`~flexfence.robot.protocol.CommandError` or
        :class:`MotionError` for the first item that fails.
        """
        state = self.core.state
        speed, accel = state.staged_speed_fraction, state.staged_accel_fraction
        mode: MoveMode = state.staged_mode
        actions: list[_Action] = []
        for cmd in commands:
            if isinstance(cmd, p.ReadSymbol):
                actions.append(_Action("read", cmd.name))
                continue
            assert isinstance(cmd, p.WriteSymbol)
            name, value = cmd.name, cmd.value
            if name == "STOP":
                actions.append(_Action("stop" if value else "release-stop", name, value))
                continue
            self._require_control(conn, name)
            if name in _STAGING:
                if name == "SPEED":
                    assert isinstance(value, float)
                    speed = value / 100.0
                elif name == "ACCEL":
                    assert isinstance(value, float)
                    accel = value / 100.0
                else:
                    mode = "LINEAR" if value == "LINEAR" else "PTP"
                actions.append(_Action("stage", name, value))
            elif name == "ERROR":
                actions.append(_Action("ack", name, value))
            elif name == "WATCHDOG_MS":
                assert isinstance(value, float)
                lo_ms, hi_ms = 2000.0 * self.config.cycle_s, 1000.0 * self.config.watchdog_s
                if not lo_ms <= value <= hi_ms:
                    raise p.CommandError(
                        p.ErrorCode.BAD_VALUE,
                        f"WATCHDOG_MS {value:g} outside {lo_ms:g} .. {hi_ms:g} ms (two "
                        "controller cycles .. the controller's own watchdog time)",
                    )
                actions.append(_Action("watchdog", name, value))
            elif name in _GOALS:
                others = [peer for peer in sorted(self._holds) if peer != conn.peer]
                if others:
                    raise p.CommandError(
                        p.ErrorCode.STOP_HELD,
                        f"goal refused: a stop from {', '.join(others)} is in force "
                        f"({self._holds[others[0]]}); it holds until that connection writes "
                        "STOP = 0 or an operator reset",
                    )
                assert isinstance(value, tuple)
                params = {"speed_fraction": speed, "accel_fraction": accel, "mode": mode}
                if name == "GOAL":
                    plan = self.core.prepare_pose(p.pose_to_matrix(value), **params)  # type: ignore[arg-type]
                else:
                    q = np.radians(np.asarray(value, dtype=np.float64))
                    plan = self.core.prepare_joints(q, **params)  # type: ignore[arg-type]
                actions.append(_Action("goal", name, value, plan))
            else:  # pragma: no cover - the symbol table marks everything else read only
                raise p.CommandError(p.ErrorCode.READ_ONLY, f"symbol {name} is read only")
        return actions

    def _stage(self, name: str, value: p.Value | None) -> None:
        if name == "SPEED":
            assert isinstance(value, float)
            self.core.stage(speed_fraction=value / 100.0)
        elif name == "ACCEL":
            assert isinstance(value, float)
            self.core.stage(accel_fraction=value / 100.0)
        else:
            self.core.stage(mode="LINEAR" if value == "LINEAR" else "PTP")

    def _control(self, conn: _Connection, stamp: int, action: str) -> p.Reply:
        if action == "release":
            if self._controller is conn:
                self._lose_controller(
                    conn,
                    ErrorState.CONTROL_RELEASED,
                    f"controlling client {conn.peer} released control mid-motion",
                )
            return p.Reply(stamp, written=())
        if not conn.may_control:
            raise p.CommandError(
                p.ErrorCode.REFUSED, f"client {conn.peer} may only read (not an allowed client)"
            )
        if self._controller is not None and self._controller is not conn:
            raise p.CommandError(
                p.ErrorCode.CONTROL_HELD,
                f"robot is controlled by {self._controller.peer}; one controlling client at a time",
            )
        if self._controller is not conn:
            self.watchdog_s = self.config.watchdog_s  # a new controller starts from the setting
        self._controller = conn
        conn.watchdog_fired = False
        conn.last_reply_s = self.clock.now()
        log.info("%s controls the robot", conn.peer)
        return p.Reply(stamp)

    def _pose(self, T_base_tcp: np.ndarray) -> p.Vec6:
        """:func:`~flexfence.robot.protocol.matrix_to_pose`, kept while the robot stands (the
        conversion is most of a pose read's CPU time, and reads come back to back)."""
        key = T_base_tcp.tobytes()
        if self._pose_cache is None or self._pose_cache[0] != key:
            self._pose_cache = (key, p.matrix_to_pose(T_base_tcp))
        return self._pose_cache[1]

    def _read(self, name: str) -> p.Value:
        s = self.core.state
        if name == "POSE":
            return self._pose(s.T_base_tcp)
        if name == "JOINTS":
            return _vec6(np.degrees(s.q_rad))
        if name == "TCP_SPEED":
            return s.tcp_speed_m_s * 1000.0
        if name == "TCP_VELOCITY":
            twist = kin.jacobian(self.core.arm, s.q_rad) @ s.qd_rad_s
            return _vec6(np.concatenate([twist[:3] * 1000.0, np.degrees(twist[3:])]))
        if name == "GOAL":
            return self._goal_pose if self._goal_pose is not None else self._pose(s.T_base_tcp)
        if name == "GOAL_JOINTS":
            return (
                self._goal_joints if self._goal_joints is not None else _vec6(np.degrees(s.q_rad))
            )
        if name == "SPEED":
            return s.staged_speed_fraction * 100.0
        if name == "ACCEL":
            return s.staged_accel_fraction * 100.0
        if name == "MOVE_MODE":
            return s.staged_mode
        if name == "STOP":
            return s.stop_requested_s is not None
        if name == "STOP_HOLDERS":
            return " ".join(self.stop_holders)
        if name == "STATE":
            return s.phase
        if name == "MOVING":
            return s.moving
        if name == "REDUCED_SPEED":
            return s.reduced_speed
        if name == "EXTERNAL_MODE":
            return s.external_mode
        if name == "ENABLING":
            return s.enabling
        if name == "ERROR":
            return s.error_code
        if name == "ERROR_MSG":
            return s.error_message
        if name == "CYCLE_MS":
            return self.config.cycle_s * 1000.0
        if name == "WATCHDOG_MS":
            return self.watchdog_s * 1000.0
        raise p.CommandError(p.ErrorCode.UNKNOWN_SYMBOL, f"no symbol {name!r}")


def _vec6(values: Iterable[float]) -> p.Vec6:
    a, b, c, d, e, f = (float(v) for v in values)
    return (a, b, c, d, e, f)


def robot_with(robot: RobotConfig, **given: object) -> RobotConfig:
    """``robot`` with the keys in ``given`` that are not None replaced (validated again).

    How the CLI lets an option override only what the user typed:

    >>> robot_with(RobotConfig(), port=7071, host=None).port
    7071
    """
    updates = {key: value for key, value in given.items() if value is not None}
    return RobotConfig.model_validate({**robot.model_dump(), **updates})


async def serve(
    host: str = "127.0.0.1",
    port: int = 7070,
    *,
    robot: RobotConfig | None = None,
    ready: Callable[[SimController], None] | None = None,
) -> None:
    """Run the simulated controller until cancelled (``flexfence robot-sim``).

    Parameters
    ----------
    host, port:
        Address to listen on (port 0 = ephemeral; ``ready`` gets the controller).
    robot:
        The cell's robot section: every controller setting (docs/protocol.md).
    ready:
        Called once the server listens.
    """
    controller = SimController(robot)
    await controller.start(host, port)
    try:
        if ready is not None:
            ready(controller)
        await asyncio.Event().wait()
    finally:
        await controller.close()

"""Client of the controller's XML protocol (thesis 3.5, 4.5; docs/protocol.md).

:class:`RobotClient` is a blocking, thread-safe client: every call has a
timeout, the round-trip time of every call is recorded, an error reply raises
:class:`~flexfence.errors.ProtocolError` (the request was wrong) or
:class:`~flexfence.errors.DeviceError` (the controller refused it) with the
controller's message, and a lost connection marks the link down at once
(:attr:`RobotClient.link_state`, ``on_link_change``) and raises
:class:`DeviceError`. With ``reconnect`` the next call after
``reconnect_interval_s`` connects again; calls in between fail fast.

Values cross this boundary in SI units (metres, radians, fractions); the wire
says mm, degrees and percent.
"""

from __future__ import annotations

import contextlib
import enum
import itertools
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.clock import Clock, WallClock
from flexfence.errors import DeviceError, ProtocolError
from flexfence.robot import protocol as p
from flexfence.robot.state import MoveMode, RobotState

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class LinkState(enum.Enum):
    """State of the link to the controller."""

    DOWN = "down"
    UP = "up"


@dataclass(frozen=True)
class ControllerState:
    """What the controller reports in one read, with its protocol-level detail.

    The rest of flexfence takes :meth:`to_robot_state` (the shared
    :class:`~flexfence.robot.state.RobotState`); this type keeps what only the link
    needs: motion phase, panel flags, who holds a stop.

    Attributes
    ----------
    t_s: client clock when the reply arrived, seconds.
    q_rad: joint angles (6,) float64, rad.
    T_base_tcp: TCP pose (4, 4) float64, base frame, metres.
    tcp_velocity_m_s: TCP linear velocity (3,) float64, base frame, m/s.
    tcp_speed_m_s: TCP speed, m/s.
    phase: IDLE, MOVING, BRAKING or STOPPED.
    stopped: a stop is in force (braking or at rest after a stop).
    moving: any joint moves.
    mode: movement mode staged on the controller.
    error_code: latched error (0 none; docs/protocol.md, ERROR).
    external_mode, enabling, reduced_speed: panel and controller flags.
    stop_holders: connections ("ip:port") whose stops hold and block goals.
    """

    t_s: float
    q_rad: FloatArray
    T_base_tcp: FloatArray
    tcp_velocity_m_s: FloatArray
    tcp_speed_m_s: float
    phase: str
    stopped: bool
    moving: bool
    mode: MoveMode
    error_code: int
    external_mode: bool
    enabling: bool
    reduced_speed: bool
    stop_holders: tuple[str, ...] = ()

    def to_robot_state(self) -> RobotState:
        """The shared :class:`RobotState` of this reading (same time, joints, pose, flags)."""
        return RobotState(
            t_s=self.t_s,
            q_rad=self.q_rad,
            T_base_tcp=self.T_base_tcp,
            tcp_velocity_m_s=self.tcp_velocity_m_s,
            mode=self.mode,
            stopped=self.stopped,
            moving=self.moving,
            error_code=self.error_code,
        )


_STATE_SYMBOLS = (
    "POSE",
    "JOINTS",
    "TCP_VELOCITY",
    "TCP_SPEED",
    "STATE",
    "STOP",
    "STOP_HOLDERS",
    "MOVING",
    "MOVE_MODE",
    "ERROR",
    "EXTERNAL_MODE",
    "ENABLING",
    "REDUCED_SPEED",
)


class RobotClient:
    """Blocking client of the simulated or real controller (module docstring).

    Parameters
    ----------
    host, port: controller address.
    control: claim the controlling role on connect (else read-only).
    connect_timeout_s: timeout of a connection attempt.
    call_timeout_s: default timeout of one request/reply round trip.
    reconnect: connect again automatically after the link went down.
    reconnect_interval_s: least time between two connection attempts.
    on_link_change: called with ``(state, reason)`` when the link goes up or down.
    rtt_history: round-trip times kept per call kind.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        control: bool = True,
        connect_timeout_s: float = 1.0,
        call_timeout_s: float = 0.5,
        reconnect: bool = True,
        reconnect_interval_s: float = 0.1,
        on_link_change: Callable[[LinkState, str], None] | None = None,
        clock: Clock | None = None,
        rtt_history: int = 10_000,
        source_address: tuple[str, int] | None = None,
    ) -> None:
        if connect_timeout_s <= 0 or call_timeout_s <= 0:
            raise ValueError("timeouts must be positive")
        self.host = host
        self.port = port
        self.control = control
        self.connect_timeout_s = connect_timeout_s
        self.call_timeout_s = call_timeout_s
        self.reconnect = reconnect
        self.reconnect_interval_s = reconnect_interval_s
        self.on_link_change = on_link_change
        self.clock: Clock = clock if clock is not None else WallClock()
        self.source_address = source_address
        self._lock = threading.RLock()
        self._sock: socket.socket | None = None
        self._framer = p.Framer()
        self._stamps = itertools.count(1)
        self._state = LinkState.DOWN
        self._last_attempt_s = -float("inf")
        self._ever_connected = False
        self._rtt_history = rtt_history
        self._rtts: dict[str, deque[float]] = {}
        self.last_error = ""
        self._peer_closed = False  # the last call failed because the controller had closed
        #: Code of the controller's last error reply (e.g. ``ErrorCode.STOP_HELD``), or None.
        self.last_error_code: p.ErrorCode | None = None
        self.controller_cycle_s: float | None = None
        self.controller_watchdog_s: float | None = None
        #: Watchdog time this client asks for when it claims control (None: the controller's).
        self.watchdog_request_s: float | None = None

    # ----------------------------------------------------------------- link

    @property
    def link_state(self) -> LinkState:
        return self._state

    @property
    def local_address(self) -> str | None:
        """This end of the connection as the controller names it ("ip:port"), or None."""
        sock = self._sock
        if sock is None:
            return None
        host, port = sock.getsockname()[:2]
        return f"{host}:{port}"

    @property
    def is_connected(self) -> bool:
        return self._state is LinkState.UP

    def connect(self) -> None:
        """Connect (within ``connect_timeout_s``), learn the cycle, claim control if asked.

        Raises :class:`DeviceError` if the controller cannot be reached or refuses.
        """
        with self._lock:
            self._close_socket()
            self._last_attempt_s = self.clock.now()
            try:
                sock = socket.create_connection(
                    (self.host, self.port),
                    timeout=self.connect_timeout_s,
                    source_address=self.source_address,
                )
            except OSError as exc:
                self.last_error = f"cannot connect to {self.host}:{self.port}: {exc}"
                raise DeviceError(self.last_error) from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
            self._framer = p.Framer()
            try:
                values = self._call_locked(
                    (p.ReadSymbol("CYCLE_MS"), p.ReadSymbol("WATCHDOG_MS")),
                    "connect",
                    self.connect_timeout_s,
                )
                self.controller_cycle_s = float(values["CYCLE_MS"]) / 1000.0  # type: ignore[arg-type]
                self.controller_watchdog_s = float(values["WATCHDOG_MS"]) / 1000.0  # type: ignore[arg-type]
                if self.control:
                    self._claim_locked()
            except (DeviceError, ProtocolError):
                self._close_socket()
                raise
            self._ever_connected = True
            self._set_state(LinkState.UP, f"connected to {self.host}:{self.port}")

    def _claim_locked(self) -> None:
        self._call_locked((p.Control("claim"),), "claim", self.connect_timeout_s)
        if self.watchdog_request_s is not None:
            ms = round(self.watchdog_request_s * 1000.0, 3)
            self._call_locked(
                (p.WriteSymbol("WATCHDOG_MS", ms),), "watchdog", self.connect_timeout_s
            )
            self.controller_watchdog_s = self.watchdog_request_s

    def take_control(self, watchdog_s: float | None = None) -> None:
        """Claim control (now if connected, else on connecting; again after each reconnect)
        and ask the controller to stop the robot after ``watchdog_s`` of silence from this
        client (``WATCHDOG_MS``; None keeps the controller's setting).

        Raises :class:`DeviceError` if the controller refuses (another client controls it,
        a watchdog outside the range it accepts).
        """
        with self._lock:
            self.control = True
            self.watchdog_request_s = watchdog_s
            if self._sock is not None:
                try:
                    self._claim_locked()
                except ProtocolError as exc:
                    raise DeviceError(str(exc)) from None

    def close(self) -> None:
        """Release control (best effort) and close the connection; no reconnect follows."""
        with self._lock:
            if self._sock is not None and self.control and self._state is LinkState.UP:
                with contextlib.suppress(DeviceError, ProtocolError):
                    self._call_locked((p.Control("release"),), "release", 0.2)
            self._close_socket()
            self.reconnect = False
            self._set_state(LinkState.DOWN, "closed")

    def __enter__(self) -> RobotClient:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _close_socket(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _set_state(self, state: LinkState, reason: str) -> None:
        if state is self._state:
            return
        self._state = state
        if state is LinkState.DOWN:
            log.log(
                logging.INFO if reason == "closed" else logging.WARNING,
                "robot link down: %s",
                reason,
            )
        else:
            log.info("robot link up: %s", reason)
        if self.on_link_change is not None:
            try:
                self.on_link_change(state, reason)
            except Exception:  # a broken observer must not break the link
                log.exception("on_link_change callback failed")

    def _link_down(self, reason: str) -> DeviceError:
        self._close_socket()
        self.last_error = reason
        self._set_state(LinkState.DOWN, reason)
        return DeviceError(f"robot link lost: {reason}")

    def _ensure_connected(self) -> None:
        if self._sock is not None:
            return
        if not self.reconnect and self._ever_connected:
            raise DeviceError(f"robot link is down ({self.last_error}); reconnect is off")
        if not self._ever_connected and not self.reconnect:
            raise DeviceError("not connected: call connect() first")
        wait = self._last_attempt_s + self.reconnect_interval_s - self.clock.now()
        if wait > 0:
            raise DeviceError(f"robot link is down ({self.last_error}); retrying in {wait:.2f} s")
        self.connect()

    # ----------------------------------------------------------------- calls

    def rtt_samples_s(self, kind: str | None = None) -> list[float]:
        """Recorded round-trip times in seconds, of one call kind or all."""
        with self._lock:
            if kind is not None:
                return list(self._rtts.get(kind, ()))
            return [x for samples in self._rtts.values() for x in samples]

    def call(
        self, commands: Sequence[p.Command], kind: str = "call", timeout_s: float | None = None
    ) -> dict[str, p.Value]:
        """Send one request and wait for its reply; returns the values read by name.

        A stop or a read that finds the connection closed by the controller (an idle
        connection is closed after a while, docs/protocol.md) connects again at once and
        is sent once more, if ``reconnect`` is on: the controller closed it idle, so it
        never saw the request. Other requests are not repeated.
        """
        request = tuple(commands)
        timeout = self.call_timeout_s if timeout_s is None else timeout_s
        with self._lock:
            self._ensure_connected()
            self._peer_closed = False
            try:
                return self._call_locked(request, kind, timeout)
            except DeviceError as exc:
                repeatable = all(isinstance(c, p.Stop | p.ReadSymbol | p.Status) for c in request)
                if not (self._peer_closed and self.reconnect and repeatable):
                    raise
                lost = exc
            try:
                self.connect()
            except DeviceError:
                raise lost from None  # not an idle close: the controller is gone
            return self._call_locked(request, kind, timeout)

    def _call_locked(
        self, commands: tuple[p.Command, ...], kind: str, timeout_s: float
    ) -> dict[str, p.Value]:
        sock = self._sock
        if sock is None:
            raise DeviceError("not connected")
        stamp = next(self._stamps)
        if stamp > p.MAX_STAMP:
            self._stamps = itertools.count(1)
            stamp = next(self._stamps)
        frame = p.encode_request(p.Request(stamp, commands))
        t0 = time.perf_counter()
        deadline = t0 + timeout_s
        try:
            sock.settimeout(timeout_s)
            sock.sendall(frame)
            reply = self._receive(sock, stamp, deadline)
        except TimeoutError:
            raise self._link_down(f"no reply to {kind} within {timeout_s * 1000:.0f} ms") from None
        except OSError as exc:
            self._peer_closed = isinstance(exc, ConnectionResetError | BrokenPipeError)
            raise self._link_down(f"{kind}: {exc.strerror or exc}") from None
        rtt = time.perf_counter() - t0
        self._rtts.setdefault(kind, deque(maxlen=self._rtt_history)).append(rtt)
        if not reply.ok:
            assert reply.error_code is not None
            message = f"controller error [{reply.error_code.value}]: {reply.error_message}"
            self.last_error = message
            self.last_error_code = reply.error_code
            if reply.error_code in p.PROTOCOL_ERROR_CODES:
                raise ProtocolError(message)
            raise DeviceError(message)
        return dict(reply.values)

    def _receive(self, sock: socket.socket, stamp: int, deadline: float) -> p.Reply:
        while True:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                raise TimeoutError
            sock.settimeout(remaining)
            data = sock.recv(65536)
            if not data:
                raise ConnectionResetError("controller closed the connection")
            for event in self._framer.feed(data):
                reply = self._match(event, stamp)
                if reply is not None:
                    return reply

    def _match(self, event: p.FrameEvent, stamp: int) -> p.Reply | None:
        if isinstance(event, p.FrameError):
            log.warning("garbled data from the controller: %s", event.message)
            return None
        try:
            reply = p.parse_reply(event)
        except ProtocolError as exc:
            if p.guess_stamp(event) == stamp:
                raise  # the answer to this call, but unreadable
            log.warning("%s", exc)
            return None
        if reply.stamp == stamp or (reply.stamp == 0 and not reply.ok):
            return reply
        log.debug("discarding late reply with stamp %d (waiting for %d)", reply.stamp, stamp)
        return None

    # ----------------------------------------------------------------- symbol API

    def read(self, *names: str) -> dict[str, p.Value]:
        """Read symbols by name (wire units, see docs/protocol.md)."""
        return self.call(tuple(p.ReadSymbol(n) for n in names), "read")

    def write(self, values: Mapping[str, p.Value], kind: str = "write") -> None:
        """Write symbols in the given order (wire units)."""
        self.call(tuple(p.WriteSymbol(n, v) for n, v in values.items()), kind)

    def read_pose(self) -> FloatArray:
        """Current TCP pose, (4, 4) transform in metres."""
        pose = self.call((p.ReadSymbol("POSE"),), "read_pose")["POSE"]
        assert isinstance(pose, tuple)
        return p.pose_to_matrix(pose)

    def read_state(self) -> ControllerState:
        """Pose, joints, speed and flags in one round trip."""
        v = self.call(tuple(p.ReadSymbol(n) for n in _STATE_SYMBOLS), "read_state")
        pose, joints, twist = v["POSE"], v["JOINTS"], v["TCP_VELOCITY"]
        assert isinstance(pose, tuple) and isinstance(joints, tuple) and isinstance(twist, tuple)
        return ControllerState(
            t_s=self.clock.now(),
            q_rad=np.radians(np.asarray(joints, dtype=np.float64)),
            T_base_tcp=p.pose_to_matrix(pose),
            tcp_velocity_m_s=np.asarray(twist[:3], dtype=np.float64) / 1000.0,
            tcp_speed_m_s=float(v["TCP_SPEED"]) / 1000.0,  # type: ignore[arg-type]
            phase=str(v["STATE"]),
            stopped=bool(v["STOP"]),
            moving=bool(v["MOVING"]),
            mode="LINEAR" if v["MOVE_MODE"] == "LINEAR" else "PTP",
            error_code=int(v["ERROR"]),  # type: ignore[arg-type]
            external_mode=bool(v["EXTERNAL_MODE"]),
            enabling=bool(v["ENABLING"]),
            reduced_speed=bool(v["REDUCED_SPEED"]),
            stop_holders=tuple(str(v["STOP_HOLDERS"]).split()),
        )

    def read_robot_state(self) -> RobotState:
        """:meth:`read_state` as the shared :class:`RobotState` (what the runtime keeps)."""
        return self.read_state().to_robot_state()

    def move(
        self,
        T_goal: ArrayLike | None = None,
        *,
        q_goal_rad: ArrayLike | None = None,
        mode: MoveMode = "PTP",
        speed_fraction: float = 1.0,
        accel_fraction: float | None = None,
    ) -> None:
        """Write speed, acceleration and mode, then the goal, in one message (Thesis 4.5).

        The parameters only act with the goal write, so they are sent together.
        A ``speed_fraction`` of 0 is refused: the controller would still creep;
        call :meth:`stop` instead (Thesis 4.5).
        """
        if not 0.0 < speed_fraction <= 1.0:
            raise ValueError(
                f"speed_fraction must be in (0, 1], got {speed_fraction}; use stop() for 0"
            )
        if (T_goal is None) == (q_goal_rad is None):
            raise ValueError("give exactly one of T_goal and q_goal_rad")
        values: dict[str, p.Value] = {"SPEED": round(speed_fraction * 100.0, 6)}
        if accel_fraction is not None:
            if not 0.01 <= accel_fraction <= 1.0:
                raise ValueError(f"accel_fraction must be in [0.01, 1], got {accel_fraction}")
            values["ACCEL"] = accel_fraction * 100.0
        values["MOVE_MODE"] = mode
        if T_goal is not None:
            values["GOAL"] = p.matrix_to_pose(np.asarray(T_goal, dtype=np.float64))
        else:
            q = np.degrees(np.asarray(q_goal_rad, dtype=np.float64))
            if q.shape != (6,):
                raise ValueError(f"q_goal_rad must have shape (6,), got {q.shape}")
            a, b, c, d, e, f = (float(x) for x in q)
            values["GOAL_JOINTS"] = (a, b, c, d, e, f)
        self.write(values, "move")

    def stop(self) -> None:
        """Stop the robot (brake); it moves again only with a new goal (Thesis 4.5).

        From a connection that does not control the robot the stop holds: goals are
        refused (``stop-held``) until :meth:`release_stop` or an operator reset.
        """
        self.call((p.Stop(),), "stop")

    def release_stop(self) -> None:
        """Release this connection's held stop (``STOP = 0``); the robot does not move."""
        self.write({"STOP": False}, "release_stop")

    def status(self) -> dict[str, p.Value]:
        """Every readable symbol."""
        return self.call((p.Status(),), "status")

    def acknowledge_error(self) -> None:
        self.write({"ERROR": 0}, "ack")

"""The controller's XML control protocol: messages, symbols, framing (thesis 3.5, 4.5).

Modelled on the REIS "RSV COMMAND XML" interface the thesis used (thesis 3.5):
every message is one ``<RSVCMD>...</RSVCMD>`` element sent as characters over a
TCP stream, carrying a client stamp that pairs a reply with its request; the
*symbol API* reads and writes the controller's global variables (pose, goal,
speed, acceleration, movement mode, ...). flexfence owns this dialect; the
normative description is ``docs/protocol.md``. This module is pure: no sockets,
no clocks. It turns bytes into typed requests and replies and back, and it never
raises anything but :class:`~flexfence.errors.ProtocolError` on bad input.

>>> frame = encode_request(Request(7, (ReadSymbol("SPEED"),)))
>>> frame
b'<RSVCMD><clientStamp>7</clientStamp><symbolApi><read name="SPEED" /></symbolApi></RSVCMD>\\n'
>>> parse_request(frame).stamp
7
>>> reply = Reply(7, values=(("SPEED", 50.0),))
>>> parse_reply(encode_reply(reply)).values
(('SPEED', 50.0),)
"""

from __future__ import annotations

import enum
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeAlias
from xml.sax.saxutils import escape, quoteattr

import defusedxml.ElementTree as DET
import numpy as np
from defusedxml import DefusedXmlException
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from flexfence.errors import ProtocolError

#: Largest frame (request or reply) in bytes, terminator included (docs/protocol.md, Limits).
MAX_MESSAGE_BYTES = 4096
#: Most ``read``/``write`` items in one ``symbolApi`` request.
MAX_SYMBOLS_PER_MESSAGE = 16
#: Client stamps are integers in ``1 .. MAX_STAMP``; a reply with stamp 0 answers a frame
#: whose stamp could not be read (or is sent by the controller on its own, e.g. a refusal).
MAX_STAMP = 2**31 - 1

START_TAG = b"<RSVCMD"
#: An XML declaration (``<?xml ... ?>``) longer than this is not one: it gets unknown-command.
_MAX_DECLARATION_BYTES = 100
END_TAG = b"</RSVCMD>"

Vec6: TypeAlias = tuple[float, float, float, float, float, float]
Value: TypeAlias = float | int | bool | str | Vec6


class Kind(enum.Enum):
    """Wire type of a symbol's value."""

    FLOAT = "float"  # decimal number
    INT = "int"  # decimal integer
    BOOL = "bool"  # 0 or 1
    VEC6 = "vec6"  # six decimal numbers separated by blanks
    MODE = "mode"  # PTP or LINEAR
    TEXT = "text"  # free text (read only)
    STATE = "state"  # IDLE, MOVING, BRAKING, STOPPED (read only)


MOVE_MODES = ("PTP", "LINEAR")
MOTION_STATES = ("IDLE", "MOVING", "BRAKING", "STOPPED")


@dataclass(frozen=True)
class SymbolSpec:
    """One global variable of the controller (docs/protocol.md, Variable table)."""

    name: str
    kind: Kind
    writable: bool
    unit: str
    description: str
    minimum: float | None = None
    maximum: float | None = None


SYMBOLS: dict[str, SymbolSpec] = {
    s.name: s
    for s in (
        SymbolSpec(
            "POSE",
            Kind.VEC6,
            False,
            "mm, deg",
            "Current TCP pose x y z a b c in the base frame; R = Rz(a) Ry(b) Rx(c).",
        ),
        SymbolSpec("JOINTS", Kind.VEC6, False, "deg", "Current joint angles q1..q6."),
        SymbolSpec("TCP_SPEED", Kind.FLOAT, False, "mm/s", "Current TCP speed."),
        SymbolSpec(
            "TCP_VELOCITY",
            Kind.VEC6,
            False,
            "mm/s, deg/s",
            "Current TCP velocity vx vy vz (mm/s) and angular velocity wx wy wz (deg/s), "
            "base frame.",
        ),
        SymbolSpec(
            "GOAL",
            Kind.VEC6,
            True,
            "mm, deg",
            "Goal TCP pose; writing it starts a motion with the staged SPEED, ACCEL, MOVE_MODE.",
        ),
        SymbolSpec(
            "GOAL_JOINTS",
            Kind.VEC6,
            True,
            "deg",
            "Goal joint angles; writing it starts a motion like GOAL (used for jogging).",
        ),
        SymbolSpec(
            "SPEED",
            Kind.FLOAT,
            True,
            "%",
            "Staged speed, percent of the maximum; 0 still creeps (thesis 4.5): use stop.",
            0.0,
            100.0,
        ),
        SymbolSpec(
            "ACCEL",
            Kind.FLOAT,
            True,
            "%",
            "Staged acceleration, percent of the maximum.",
            1.0,
            100.0,
        ),
        SymbolSpec("MOVE_MODE", Kind.MODE, True, "", "Staged movement mode: PTP or LINEAR."),
        SymbolSpec(
            "STOP",
            Kind.BOOL,
            True,
            "",
            "1 while a stop is in force; writing 1 stops (brakes) the robot, writing 0 releases "
            "this connection's own held stop. A goal that starts a motion clears it.",
            0.0,
            1.0,
        ),
        SymbolSpec(
            "STOP_HOLDERS",
            Kind.TEXT,
            False,
            "",
            "Connections (ip:port, blank-separated) whose stops hold and block every goal.",
        ),
        SymbolSpec("STATE", Kind.STATE, False, "", "IDLE, MOVING, BRAKING or STOPPED."),
        SymbolSpec("MOVING", Kind.BOOL, False, "", "1 while any joint moves."),
        SymbolSpec(
            "REDUCED_SPEED",
            Kind.BOOL,
            False,
            "",
            "Reduced-speed mode (TCP <= 250 mm/s, thesis 3.3); set on the controller.",
        ),
        SymbolSpec(
            "EXTERNAL_MODE",
            Kind.BOOL,
            False,
            "",
            "External mode set on the panel; without it no motion is executed (thesis 3.5).",
        ),
        SymbolSpec(
            "ENABLING",
            Kind.BOOL,
            False,
            "",
            "Hold-to-run / enabling button on the panel is held (thesis 3.6).",
        ),
        SymbolSpec(
            "ERROR",
            Kind.INT,
            True,
            "",
            "Latched error code (0 = none); write 0 to acknowledge.",
            0.0,
            0.0,
        ),
        SymbolSpec("ERROR_MSG", Kind.TEXT, False, "", "Text of the latched error."),
        SymbolSpec("CYCLE_MS", Kind.FLOAT, False, "ms", "Controller cycle period (thesis 4.5)."),
        SymbolSpec(
            "WATCHDOG_MS",
            Kind.FLOAT,
            True,
            "ms",
            "Silence of the controlling client after which the robot is stopped; the "
            "controlling client may shorten it (never below two cycles, never above the "
            "controller's setting) until it releases control.",
            1.0,
            600_000.0,
        ),
    )
}


class ErrorCode(enum.StrEnum):
    """Codes of an ``<error>`` reply; the first group are protocol errors, the rest device."""

    MALFORMED = "malformed"
    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    UNKNOWN_COMMAND = "unknown-command"
    UNKNOWN_SYMBOL = "unknown-symbol"
    BAD_VALUE = "bad-value"
    READ_ONLY = "read-only"
    TOO_MANY_SYMBOLS = "too-many-symbols"
    REFUSED = "refused"
    NOT_CONTROLLING = "not-controlling"
    CONTROL_HELD = "control-held"
    NOT_READY = "not-ready"
    UNREACHABLE = "unreachable"
    STOP_HELD = "stop-held"
    INTERNAL = "internal"


PROTOCOL_ERROR_CODES = frozenset(
    {
        ErrorCode.MALFORMED,
        ErrorCode.TRUNCATED,
        ErrorCode.OVERSIZED,
        ErrorCode.UNKNOWN_COMMAND,
        ErrorCode.UNKNOWN_SYMBOL,
        ErrorCode.BAD_VALUE,
        ErrorCode.READ_ONLY,
        ErrorCode.TOO_MANY_SYMBOLS,
    }
)


class CommandError(ProtocolError):
    """A request that cannot be executed; carries the :class:`ErrorCode` for the reply."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code


# --- requests ---------------------------------------------------------------------


@dataclass(frozen=True)
class ReadSymbol:
    name: str


@dataclass(frozen=True)
class WriteSymbol:
    name: str
    value: Value


@dataclass(frozen=True)
class Stop:
    """Stop (brake) the robot now; it moves again only on a new goal (thesis 4.5)."""


@dataclass(frozen=True)
class Status:
    """Read every readable symbol."""


@dataclass(frozen=True)
class Control:
    """Claim or release the single controlling role of a connection."""

    action: Literal["claim", "release"]


Command: TypeAlias = ReadSymbol | WriteSymbol | Stop | Status | Control


@dataclass(frozen=True)
class Request:
    """One request: a client stamp and its commands.

    ``commands`` is either one :class:`Stop`, :class:`Status` or :class:`Control`, or
    1..``MAX_SYMBOLS_PER_MESSAGE`` symbol reads and writes executed in order.
    """

    stamp: int
    commands: tuple[Command, ...]


@dataclass(frozen=True)
class Reply:
    """Answer to one request: the values read (in request order) or an error."""

    stamp: int
    values: tuple[tuple[str, Value], ...] = ()
    error_code: ErrorCode | None = None
    error_message: str = ""
    written: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return self.error_code is None


# --- values -----------------------------------------------------------------------

_FLOAT = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d{1,3})?$")
_INT = re.compile(r"^[+-]?\d{1,10}$")


def _parse_float(text: str, name: str) -> float:
    if not _FLOAT.match(text):
        raise CommandError(ErrorCode.BAD_VALUE, f"{name}: {text!r} is not a decimal number")
    value = float(text)
    if not math.isfinite(value):
        raise CommandError(ErrorCode.BAD_VALUE, f"{name}: {text!r} is not finite")
    return value


def parse_value(spec: SymbolSpec, text: str, *, write: bool = True) -> Value:
    """Typed value of ``text`` for symbol ``spec``; raises CommandError(BAD_VALUE).

    ``write`` checks the range allowed for writing (a read may report any value).
    """
    text = text.strip()
    name = spec.name
    value: Value
    if spec.kind is Kind.FLOAT:
        value = _parse_float(text, name)
    elif spec.kind is Kind.INT:
        if not _INT.match(text):
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: {text!r} is not an integer")
        value = int(text)
    elif spec.kind is Kind.BOOL:
        if text not in ("0", "1"):
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: expected 0 or 1, got {text!r}")
        value = text == "1"
    elif spec.kind is Kind.VEC6:
        parts = text.split()
        if len(parts) != 6:
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: expected 6 numbers, got {len(parts)}")
        a, b, c, d, e, f = (_parse_float(p, name) for p in parts)
        value = (a, b, c, d, e, f)
    elif spec.kind is Kind.MODE:
        if text not in MOVE_MODES:
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: expected PTP or LINEAR, got {text!r}")
        value = text
    elif spec.kind is Kind.STATE:
        if text not in MOTION_STATES:
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: unknown state {text!r}")
        value = text
    else:
        value = text
    if write and spec.minimum is not None and isinstance(value, int | float):
        lo, hi = spec.minimum, spec.maximum if spec.maximum is not None else math.inf
        if not lo <= float(value) <= hi:
            allowed = f"{lo:g}" if lo == hi else f"{lo:g} .. {hi:g}"
            raise CommandError(ErrorCode.BAD_VALUE, f"{name}: {text} outside {allowed}")
    return value


def format_value(spec: SymbolSpec, value: Value) -> str:
    """Wire text of ``value`` for symbol ``spec``."""
    if spec.kind is Kind.BOOL:
        return "1" if value else "0"
    if spec.kind is Kind.FLOAT:
        return _fmt(float(value))  # type: ignore[arg-type]
    if spec.kind is Kind.INT:
        return str(int(value))  # type: ignore[arg-type]
    if spec.kind is Kind.VEC6:
        if not isinstance(value, tuple | list) or len(value) != 6:
            raise ValueError(f"{spec.name}: expected 6 numbers, got {value!r}")
        return " ".join(_fmt(float(v)) for v in value)
    return str(value)


def _fmt(x: float) -> str:
    """Decimal text with at most 6 decimals, no trailing zeros, never ``-0``.

    >>> _fmt(1442.0148541), _fmt(-0.0000001), _fmt(50.0)
    ('1442.014854', '0', '50')
    """
    if not math.isfinite(x):
        raise ValueError(f"cannot send non-finite number {x}")
    if abs(x) >= 1e12:
        return repr(x)
    text = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


# --- XML --------------------------------------------------------------------------

_STAMP = re.compile(rb"<clientStamp>\s*(\d{1,10})\s*</clientStamp>")


def guess_stamp(frame: bytes) -> int:
    """Best-effort client stamp of a frame that does not parse (0 if none is found)."""
    match = _STAMP.search(frame)
    if match:
        stamp = int(match.group(1))
        if 1 <= stamp <= MAX_STAMP:
            return stamp
    return 0


def _fromstring(frame: bytes) -> ET.Element:
    if len(frame) > MAX_MESSAGE_BYTES:
        raise CommandError(
            ErrorCode.OVERSIZED, f"message of {len(frame)} bytes exceeds {MAX_MESSAGE_BYTES}"
        )
    try:
        frame.decode("utf-8")
        root = DET.fromstring(frame, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except (ET.ParseError, DefusedXmlException, UnicodeDecodeError, ValueError) as exc:
        raise CommandError(ErrorCode.MALFORMED, f"not well-formed XML: {exc}") from None
    if root.tag != "RSVCMD":
        raise CommandError(ErrorCode.MALFORMED, f"root element is <{root.tag}>, not <RSVCMD>")
    return root


def _no_text(el: ET.Element, where: str) -> None:
    if (el.text or "").strip():
        raise CommandError(ErrorCode.MALFORMED, f"unexpected text in <{where}>")
    for child in el:
        if (child.tail or "").strip():
            raise CommandError(ErrorCode.MALFORMED, f"unexpected text after <{child.tag}>")


def _check_attrs(el: ET.Element, allowed: Iterable[str]) -> None:
    extra = set(el.attrib) - set(allowed)
    if extra:
        raise CommandError(
            ErrorCode.MALFORMED, f"<{el.tag}> has unexpected attribute(s) {sorted(extra)}"
        )


def _parse_stamp(root: ET.Element) -> tuple[int, list[ET.Element]]:
    children = list(root)
    if root.attrib:
        raise CommandError(ErrorCode.MALFORMED, "<RSVCMD> takes no attributes")
    _no_text(root, "RSVCMD")
    if not children or children[0].tag != "clientStamp":
        raise CommandError(ErrorCode.MALFORMED, "first element must be <clientStamp>")
    stamp_el = children[0]
    text = (stamp_el.text or "").strip()
    if len(stamp_el) or stamp_el.attrib or not text.isdigit() or len(text) > 10:
        raise CommandError(ErrorCode.MALFORMED, f"client stamp {text!r} is not an integer")
    stamp = int(text)
    if not 0 <= stamp <= MAX_STAMP:
        raise CommandError(ErrorCode.MALFORMED, f"client stamp {stamp} outside 0 .. {MAX_STAMP}")
    return stamp, children[1:]


def _symbol(el: ET.Element) -> SymbolSpec:
    name = el.get("name")
    if name is None:
        raise CommandError(ErrorCode.MALFORMED, f"<{el.tag}> needs a name attribute")
    spec = SYMBOLS.get(name)
    if spec is None:
        raise CommandError(ErrorCode.UNKNOWN_SYMBOL, f"no symbol {name[:40]!r}")
    return spec


def parse_request(frame: bytes) -> Request:
    """Parse one request frame (docs/protocol.md, Requests).

    Raises
    ------
    CommandError
        (a :class:`ProtocolError`) with the code to put in the error reply.
    """
    root = _fromstring(frame)
    stamp, body = _parse_stamp(root)
    if stamp == 0:
        raise CommandError(ErrorCode.MALFORMED, "client stamp 0 is reserved for the controller")
    if len(body) != 1:
        raise CommandError(
            ErrorCode.MALFORMED, f"expected one command after <clientStamp>, got {len(body)}"
        )
    cmd = body[0]
    commands: list[Command] = []
    if cmd.tag in ("stop", "status"):
        _check_attrs(cmd, ())
        _no_text(cmd, cmd.tag)
        if len(cmd):
            raise CommandError(ErrorCode.MALFORMED, f"<{cmd.tag}> takes no children")
        commands.append(Stop() if cmd.tag == "stop" else Status())
    elif cmd.tag == "control":
        _check_attrs(cmd, ("action",))
        _no_text(cmd, cmd.tag)
        action = cmd.get("action")
        if action not in ("claim", "release") or len(cmd):
            raise CommandError(ErrorCode.MALFORMED, "<control> needs action='claim' or 'release'")
        commands.append(Control("claim" if action == "claim" else "release"))
    elif cmd.tag == "symbolApi":
        _check_attrs(cmd, ())
        _no_text(cmd, cmd.tag)
        items = list(cmd)
        if not items:
            raise CommandError(ErrorCode.MALFORMED, "<symbolApi> is empty")
        if len(items) > MAX_SYMBOLS_PER_MESSAGE:
            raise CommandError(
                ErrorCode.TOO_MANY_SYMBOLS,
                f"{len(items)} symbols in one message, at most {MAX_SYMBOLS_PER_MESSAGE}",
            )
        for item in items:
            if item.tag not in ("read", "write"):
                raise CommandError(
                    ErrorCode.UNKNOWN_COMMAND, f"unknown symbol command <{item.tag[:40]}>"
                )
            _check_attrs(item, ("name",))
            if len(item):
                raise CommandError(ErrorCode.MALFORMED, f"<{item.tag}> takes no children")
            spec = _symbol(item)
            if item.tag == "read":
                if (item.text or "").strip():
                    raise CommandError(ErrorCode.MALFORMED, "<read> takes no value")
                commands.append(ReadSymbol(spec.name))
            else:
                if not spec.writable:
                    raise CommandError(ErrorCode.READ_ONLY, f"symbol {spec.name} is read only")
                commands.append(WriteSymbol(spec.name, parse_value(spec, item.text or "")))
    else:
        raise CommandError(ErrorCode.UNKNOWN_COMMAND, f"unknown command <{cmd.tag[:40]}>")
    return Request(stamp, tuple(commands))


def parse_reply(frame: bytes) -> Reply:
    """Parse one reply frame; raises :class:`ProtocolError` if it is not a valid reply."""
    try:
        root = _fromstring(frame)
        stamp, body = _parse_stamp(root)
        if len(body) != 1:
            raise ProtocolError(f"reply must hold one <ok> or <error>, got {len(body)} elements")
        el = body[0]
        if el.tag == "error":
            code_text = el.get("code", "")
            try:
                code = ErrorCode(code_text)
            except ValueError:
                code = ErrorCode.INTERNAL
            return Reply(stamp, error_code=code, error_message=(el.text or "").strip())
        if el.tag != "ok":
            raise ProtocolError(f"reply holds <{el.tag[:40]}>, expected <ok> or <error>")
        values: list[tuple[str, Value]] = []
        written: list[str] = []
        for item in el:
            spec = _symbol(item)
            if item.tag == "symbol":
                values.append((spec.name, parse_value(spec, item.text or "", write=False)))
            elif item.tag == "written":
                written.append(spec.name)
            else:
                raise ProtocolError(f"unexpected <{item.tag[:40]}> in a reply")
        return Reply(stamp, values=tuple(values), written=tuple(written))
    except CommandError as exc:
        raise ProtocolError(f"invalid reply from the controller: {exc}") from None


def _frame(body: str) -> bytes:
    return f"<RSVCMD>{body}</RSVCMD>\n".encode()


def encode_request(request: Request) -> bytes:
    """Frame of ``request`` (UTF-8, one line, newline after ``</RSVCMD>``)."""
    parts = [f"<clientStamp>{request.stamp}</clientStamp>"]
    cmds = request.commands
    if len(cmds) == 1 and isinstance(cmds[0], Stop):
        parts.append("<stop />")
    elif len(cmds) == 1 and isinstance(cmds[0], Status):
        parts.append("<status />")
    elif len(cmds) == 1 and isinstance(cmds[0], Control):
        parts.append(f"<control action={quoteattr(cmds[0].action)} />")
    else:
        items = []
        for cmd in cmds:
            if isinstance(cmd, ReadSymbol):
                items.append(f"<read name={quoteattr(cmd.name)} />")
            elif isinstance(cmd, WriteSymbol):
                spec = SYMBOLS[cmd.name]
                text = escape(format_value(spec, cmd.value))
                items.append(f"<write name={quoteattr(cmd.name)}>{text}</write>")
            else:
                raise ValueError(f"{type(cmd).__name__} cannot be mixed with symbol commands")
        parts.append("<symbolApi>" + "".join(items) + "</symbolApi>")
    return _frame("".join(parts))


def encode_reply(reply: Reply) -> bytes:
    """Frame of ``reply``; an error message is cut so the frame stays below the limit."""
    stamp = f"<clientStamp>{reply.stamp}</clientStamp>"
    if reply.error_code is not None:
        message = escape(reply.error_message[:512])
        return _frame(f'{stamp}<error code="{reply.error_code.value}">{message}</error>')
    items = [f"<written name={quoteattr(n)} />" for n in reply.written]
    for name, value in reply.values:
        text = escape(format_value(SYMBOLS[name], value))
        items.append(f"<symbol name={quoteattr(name)}>{text}</symbol>")
    return _frame(f"{stamp}<ok>{''.join(items)}</ok>")


def error_reply(stamp: int, code: ErrorCode, message: str) -> Reply:
    return Reply(stamp, error_code=code, error_message=message)


# --- framing ----------------------------------------------------------------------


@dataclass(frozen=True)
class FrameError:
    """A framing failure to answer with an error reply."""

    code: ErrorCode
    message: str
    stamp: int = 0


FrameEvent: TypeAlias = bytes | FrameError


class Framer:
    """Cuts a TCP byte stream into ``<RSVCMD>...</RSVCMD>`` frames (docs/protocol.md, Framing).

    A frame starts at ``<RSVCMD`` and ends after the first ``</RSVCMD>``; whitespace
    between frames is ignored. Anything else yields a :class:`FrameError` and the
    framer resynchronises on the next ``<RSVCMD``: bytes that do not start a frame,
    a frame cut short by the start of the next one (truncated), a frame longer than
    ``max_bytes`` (oversized). A partial frame left waiting is reported as truncated
    by :meth:`expire`, which the reader calls after its frame timeout.

    >>> f = Framer()
    >>> f.feed(b"<RSVCMD><clientStamp>1</clientStamp><status /></RSV")
    []
    >>> events = f.feed(b"CMD>\\n junk")
    >>> events[0][-9:]
    b'</RSVCMD>'
    >>> events[1].code.value
    'unknown-command'
    """

    def __init__(self, max_bytes: int = MAX_MESSAGE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._discarding = False

    @property
    def pending(self) -> bool:
        """True while a partial frame waits for more bytes."""
        return bool(self._buf)

    def feed(self, data: bytes) -> list[FrameEvent]:
        self._buf += data
        events: list[FrameEvent] = []
        buf = self._buf
        while True:
            if self._discarding:
                start = buf.find(START_TAG)
                if start < 0:
                    # Keep a tail that may be the beginning of the next start tag.
                    del buf[: max(0, len(buf) - len(START_TAG) + 1)]
                    break
                del buf[:start]
                self._discarding = False
            skip = len(buf) - len(buf.lstrip())
            if skip:
                del buf[:skip]
            if not buf:
                break
            if buf.startswith(b"<?xml") or (len(buf) < 5 and b"<?xml".startswith(bytes(buf))):
                # An XML declaration before a frame is allowed and ignored (no reply).
                end_decl = buf.find(b"?>")
                if end_decl >= 0:
                    del buf[: end_decl + 2]
                    continue
                if len(buf) <= _MAX_DECLARATION_BYTES:
                    break
            head = bytes(buf[: len(START_TAG)])
            if not START_TAG.startswith(head) and not head.startswith(START_TAG):
                start = buf.find(START_TAG)
                cut = start if start >= 0 else len(buf)
                events.append(
                    FrameError(
                        ErrorCode.UNKNOWN_COMMAND,
                        f"{cut} byte(s) that do not start with <RSVCMD> discarded",
                        guess_stamp(bytes(buf[:cut])),
                    )
                )
                del buf[:cut]
                continue
            if len(buf) < len(START_TAG):
                break
            end = buf.find(END_TAG)
            restart = buf.find(START_TAG, 1)
            if restart >= 0 and (end < 0 or restart < end):
                oversized = restart > self.max_bytes
                events.append(
                    FrameError(
                        ErrorCode.OVERSIZED if oversized else ErrorCode.TRUNCATED,
                        f"message longer than {self.max_bytes} bytes discarded"
                        if oversized
                        else "message cut short by the start of the next <RSVCMD>",
                        guess_stamp(bytes(buf[: min(restart, 256)])),
                    )
                )
                del buf[:restart]
                continue
            if end >= 0 and end + len(END_TAG) <= self.max_bytes:
                stop = end + len(END_TAG)
                events.append(bytes(buf[:stop]))
                del buf[:stop]
                continue
            if end >= 0 or len(buf) > self.max_bytes:
                events.append(
                    FrameError(
                        ErrorCode.OVERSIZED,
                        f"message longer than {self.max_bytes} bytes discarded",
                        guess_stamp(bytes(buf[:256])),
                    )
                )
                if end >= 0:
                    del buf[: end + len(END_TAG)]
                else:
                    del buf[:1]
                    self._discarding = True
                continue
            break
        return events

    def expire(self) -> list[FrameEvent]:
        """Report and drop a partial frame (call after the frame timeout without new bytes)."""
        if not self._buf or self._discarding:
            self._buf.clear()
            self._discarding = False
            return []
        stamp = guess_stamp(bytes(self._buf))
        size = len(self._buf)
        self._buf.clear()
        return [FrameError(ErrorCode.TRUNCATED, f"incomplete message of {size} bytes", stamp)]


def build_read(stamp: int, names: Sequence[str]) -> Request:
    return Request(stamp, tuple(ReadSymbol(n) for n in names))


# --- units at the edge --------------------------------------------------------------


def pose_to_matrix(pose: Sequence[float]) -> NDArray[np.float64]:
    """TCP pose ``x y z a b c`` (mm, deg; R = Rz(a) Ry(b) Rx(c)) as a (4, 4) transform in metres.

    >>> T = pose_to_matrix((100.0, 0.0, 500.0, 90.0, 0.0, 0.0))
    >>> np.round(T[:3, 3], 3).tolist(), np.round(T[0, :3], 3).tolist()
    ([0.1, 0.0, 0.5], [0.0, -1.0, 0.0])
    """
    if len(pose) != 6:
        raise ValueError(f"a pose needs 6 values x y z a b c, got {len(pose)}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", pose[3:], degrees=True).as_matrix()
    T[:3, 3] = np.asarray(pose[:3], dtype=np.float64) / 1000.0
    return T


def matrix_to_pose(T_base_tcp: NDArray[np.float64]) -> Vec6:
    """Inverse of :func:`pose_to_matrix`: (4, 4) metres -> ``x y z a b c`` in mm and deg."""
    T = np.asarray(T_base_tcp, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_base_tcp must have shape (4, 4), got {T.shape}")
    a, b, c = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_euler("ZYX", degrees=True))
    x, y, z = (float(v) * 1000.0 for v in T[:3, 3])
    return (x, y, z, a, b, c)

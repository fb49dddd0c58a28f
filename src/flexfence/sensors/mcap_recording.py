"""MCAP recordings of a run: frames, perception results, robot states, commands, events
(docs/recording-format.md, "MCAP recordings").

flexfence's messages are JSON with a JSON schema; frames use the
``foxglove.RawImage`` and ``foxglove.CameraCalibration`` schemas and events
``foxglove.Log``, so a viewer such as Foxglove shows them without a plugin.
Images carry their pixels as raw little-endian bytes (base64 in the JSON), so a
replay gives back the recorded frames bit for bit. Given a
:class:`~flexfence.sensors.foxglove.CellScene`, the recorder also writes the cell
in 3-D in Foxglove's protobuf schemas (transforms, object points, scene), and
``mirrors`` get every message too (a live stream). The file is flushed every
half second, so a killed run leaves a file that the readers take up to its last
flush; a full disk is a :class:`RecordingError`.

Writing::

    with McapRecorder("run.mcap", cameras=[camera]) as rec:
        rec.write_frame(frame)
        rec.write_result(result)
        rec.write_robot_state(state)
        rec.write_command(cmd, t_s=now)
        rec.write_event(now, "protective_stop", "person 0.42 m away")

Reading: :func:`read_mcap` (everything), :func:`read_mcap_recording` (the frames
of one camera as a :class:`~flexfence.sensors.recording.Recording`) and
:class:`McapReplaySource` (a frame source, peer of
:class:`~flexfence.sensors.replay.ReplaySource`).
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import functools
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Literal, NoReturn, Protocol

import numpy as np
from numpy.typing import NDArray

from flexfence.errors import DataFileError, DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.planning.command import Command
from flexfence.robot.state import RobotState
from flexfence.sensors.base import FrameSource
from flexfence.sensors.foxglove import (
    BASE,
    SCENE_TOPIC,
    TF_TOPIC,
    UNMONITORED_TOPIC,
    CellScene,
    point_cloud,
)
from flexfence.sensors.recording import Recording

if TYPE_CHECKING:
    from flexfence.sim.world import GroundTruth, SimWorld

log = logging.getLogger(__name__)

FORMAT = "flexfence-mcap/1"
CALIBRATION_INTERVAL_S = 1.0
"""Longest time between two ``/{camera_id}/calibration`` messages of a camera, s."""
UNMONITORED_INTERVAL_S = 2.0
"""Time between two ``/unmonitored_space`` messages (the model does not change), s."""
LINK_TF_INTERVAL_S = 0.04
"""Shortest time between two writes of the robot links' transforms (``/tf``), s."""
SMALL_ARRAY = 16
"""Arrays up to this many elements are written as JSON lists, larger ones as base64 bytes."""

LogLevel = Literal["debug", "info", "warning", "error", "fatal"]
_LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

# --- schemas --------------------------------------------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_NUMBER = {
    "type": ["number", "string", "null"],
    "description": "a number; NaN as null, infinities as the text 'inf', '-inf'",
}
_ARRAY = {
    "type": "object",
    "description": "an array: dtype (numpy, with byte order), shape, and values or base64 bytes",
    "properties": {
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer"}},
        "values": {"type": "array"},
        "base64": {"type": "string", "contentEncoding": "base64"},
    },
}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.RawImage": {
        "title": "foxglove.RawImage",
        "description": "A raw image (Foxglove schema) with the flexfence frame's seq and time",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string", "description": "camera id"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "encoding": {"type": "string", "description": "32FC1 distance, 16UC1 amplitude"},
            "step": {"type": "integer", "minimum": 0, "description": "bytes per row"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "seq": {"type": "integer", "description": "the frame's sequence number"},
            "timestamp_s": {"type": "number", "description": "capture time, s, exact"},
        },
    },
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration",
        "description": "Pinhole intrinsics (Foxglove schema; K with pixel centres at integers)",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "distortion_model": {"type": "string"},
            "D": {"type": "array", "items": {"type": "number"}},
            "K": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "R": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "P": {"type": "array", "items": {"type": "number"}, "minItems": 12, "maxItems": 12},
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "description": "An event of the run (Foxglove log schema) with its kind and time",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error"},
            "message": {"type": "string", "description": "the reason"},
            "name": {"type": "string", "description": "the event's kind"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
            "t_s": {"type": "number", "description": "event time, s, exact"},
        },
    },
    "flexfence.CameraModel": {
        "title": "flexfence.CameraModel",
        "description": "flexfence.frames.CameraModel; pixel (row, col) looks through "
        "(col + 0.5, row + 0.5)",
        "type": "object",
        "properties": {
            "camera_id": {"type": "string"},
            "width_px": {"type": "integer"},
            "height_px": {"type": "integer"},
            "fx": {"type": "number"},
            "fy": {"type": "number"},
            "cx": {"type": "number"},
            "cy": {"type": "number"},
        },
    },
    "flexfence.PerceptionResult": {
        "title": "flexfence.PerceptionResult",
        "description": "Every field of flexfence.perception.pipeline.PerceptionResult",
        "type": "object",
        "additionalProperties": {"anyOf": [_NUMBER, _ARRAY, {}]},
    },
    "flexfence.FusedResult": {
        "title": "flexfence.FusedResult",
        "description": "The fused fields of flexfence.perception.fusion.FusedResult (every "
        "field but the per-camera results, which go to /perception/{camera_id}) and "
        "camera_ids",
        "type": "object",
        "additionalProperties": {"anyOf": [_NUMBER, _ARRAY, {}]},
    },
    "flexfence.RobotState": {
        "title": "flexfence.RobotState",
        "description": "flexfence.robot.state.RobotState, SI units",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "q_rad": {"type": "array", "items": _NUMBER},
            "T_base_tcp": {"type": "array", "items": _NUMBER, "description": "4x4 row-major, m"},
            "tcp_velocity_m_s": {"type": "array", "items": _NUMBER},
            "tcp_speed_m_s": {"type": "number"},
            "mode": {"type": "string", "enum": ["PTP", "LINEAR"]},
            "stopped": {"type": "boolean"},
            "moving": {"type": "boolean"},
            "error_code": {"type": "integer"},
        },
    },
    "flexfence.Command": {
        "title": "flexfence.Command",
        "description": "flexfence.planning.command.Command, SI units",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "goal": {
                "type": ["array", "null"],
                "items": _NUMBER,
                "description": "4x4 row-major, m; null keeps the goal",
            },
            "speed_fraction": {"type": "number"},
            "mode": {"type": "string", "enum": ["PTP", "LINEAR"]},
            "stop": {"type": "boolean"},
            "reason": {"type": "string"},
            "numbers": {"type": "object", "additionalProperties": _NUMBER},
        },
    },
    "flexfence.GroundTruth": {
        "title": "flexfence.GroundTruth",
        "description": "The simulated cell's exact state at a frame's time",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "robot_joints_rad": {"type": "array", "items": _NUMBER},
            "min_distance_robot_person_m": {"type": "object", "additionalProperties": _NUMBER},
            "contact": {"type": "object", "additionalProperties": {"type": "boolean"}},
            "objects_centre_m": {
                "type": "object",
                "additionalProperties": {"type": "array", "items": _NUMBER},
            },
        },
    },
}


@functools.cache
def _schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name]).encode()


# --- value encoding --------------------------------------------------------------------


def _num(value: float) -> float | str | None:
    """JSON has no NaN nor infinities: NaN is ``null``, infinities ``"inf"``, ``"-inf"``."""
    value = float(value)
    if math.isfinite(value):
        return value
    return None if math.isnan(value) else ("inf" if value > 0 else "-inf")


def _unnum(value: Any) -> Any:
    # "nan" as text: recordings written before NaN became null.
    if isinstance(value, str) and value in ("nan", "inf", "-inf"):
        return float(value)
    return value


def _float(value: Any) -> float:
    """A number field: ``null`` is NaN."""
    return math.nan if value is None else float(_unnum(value))


def encode_value(value: Any) -> Any:
    """A JSON-able form of a result field: arrays keep dtype and shape; NaN as null,
    infinities as text.

    >>> encode_value(np.array([1.5, np.nan], np.float32))
    {'dtype': '<f4', 'shape': [2], 'values': [1.5, None]}
    >>> decode_value(encode_value(np.eye(5)))[4, 4]
    np.float64(1.0)
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.ndarray):
        array = value.astype(value.dtype.newbyteorder("<"), copy=False)
        out: dict[str, Any] = {"dtype": array.dtype.str, "shape": list(array.shape)}
        if array.size <= SMALL_ARRAY and array.dtype.kind in "biuf":
            flat = array.reshape(-1).tolist()
            out["values"] = [_num(v) if isinstance(v, float) else v for v in flat]
        else:
            out["base64"] = base64.b64encode(np.ascontiguousarray(array).tobytes()).decode()
        return out
    if isinstance(value, np.generic):
        return encode_value(value.item())
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return _num(value)
    if isinstance(value, Mapping):
        return {str(k): encode_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [encode_value(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
        out = {k: encode_value(v) for k, v in fields.items()}
        out[NAN_FIELDS] = _nan_fields(fields)  # null is NaN there, not None
        return out
    return {"repr": repr(value), "type": type(value).__name__}


def decode_value(value: Any) -> Any:
    """The inverse of :func:`encode_value` (tuples come back as lists; a NaN number outside
    an array, written as null, comes back as None unless it is a dataclass field, which
    the encoding lists in ``nan_fields``)."""
    if isinstance(value, dict):
        if "dtype" in value and "shape" in value and ("values" in value or "base64" in value):
            dtype = np.dtype(value["dtype"])
            shape = tuple(int(n) for n in value["shape"])
            if "values" in value:
                values = [_unnum(v) for v in value["values"]]
                return np.array(values, dtype=dtype).reshape(shape)
            raw = base64.b64decode(value["base64"])
            return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
        return _with_nan({k: decode_value(v) for k, v in value.items()})
    if isinstance(value, list):
        return [decode_value(v) for v in value]
    return _unnum(value)


def _stamp(t_s: float) -> dict[str, int]:
    ns = _ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _ns(t_s: float) -> int:
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"MCAP times are non-negative seconds, got {t_s!r}")
    return round(t_s * 1e9)


def _image(
    camera_id: str, t_s: float, seq: int, array: NDArray[np.generic], encoding: str
) -> dict[str, Any]:
    rows, cols = array.shape
    little = array.astype(array.dtype.newbyteorder("<"), copy=False)
    return {
        "timestamp": _stamp(t_s),
        "frame_id": camera_id,
        "width": int(cols),
        "height": int(rows),
        "encoding": encoding,
        "step": int(cols * little.dtype.itemsize),
        "data": base64.b64encode(np.ascontiguousarray(little).tobytes()).decode(),
        "seq": int(seq),
        "timestamp_s": float(t_s),
    }


_IMAGE_DTYPES: dict[str, np.dtype[Any]] = {
    "32FC1": np.dtype("<f4"),
    "16UC1": np.dtype("<u2"),
    "mono8": np.dtype("u1"),
}


def _decode_image(message: dict[str, Any], where: str) -> NDArray[np.generic]:
    try:
        dtype = _IMAGE_DTYPES[message["encoding"]]
        rows, cols, step = int(message["height"]), int(message["width"]), int(message["step"])
        raw = base64.b64decode(message["data"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFileError(f"{where}: not a flexfence image message: {exc!r}") from None
    if step != cols * dtype.itemsize or len(raw) != rows * step:
        raise DataFileError(
            f"{where}: image of {rows}x{cols} {message['encoding']} needs {rows * cols} pixels "
            f"of {dtype.itemsize} bytes, has {len(raw)} bytes, step {step}"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(rows, cols)


def _camera_message(camera: CameraModel) -> dict[str, Any]:
    return {
        "camera_id": camera.camera_id,
        "width_px": camera.width_px,
        "height_px": camera.height_px,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
    }


def _calibration_message(camera: CameraModel, t_s: float) -> dict[str, Any]:
    # Foxglove (like ROS) puts pixel centres at integer coordinates; flexfence at +0.5.
    cx, cy = camera.cx - 0.5, camera.cy - 0.5
    fx, fy = camera.fx, camera.fy
    return {
        "timestamp": _stamp(t_s),
        "frame_id": camera.camera_id,
        "width": camera.width_px,
        "height": camera.height_px,
        "distortion_model": "plumb_bob",
        "D": [0.0, 0.0, 0.0, 0.0, 0.0],
        "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "P": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }


def _list(array: NDArray[np.floating]) -> list[float | str | None]:
    return [_num(v) for v in np.asarray(array, dtype=np.float64).reshape(-1)]


# --- the recorder --------------------------------------------------------------------------


class RecordingError(OSError):
    """The recording could not be written (a full disk, a lost device): the file holds what
    was written up to the last flush."""


class MessageSink(Protocol):
    """Where a recorder's messages go besides its file (:class:`~flexfence.sensors.foxglove.
    FoxgloveServer`): each message already encoded, with its schema."""

    def wants(self, topic: str) -> bool: ...
    def write(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        log_time_ns: int,
        data: bytes,
    ) -> None: ...
    def close(self) -> None: ...


class McapRecorder:
    """Write one run to an MCAP file; topics and schemas in docs/recording-format.md.

    Opening the file is :meth:`open` (called by ``with`` and by the first write);
    :meth:`close` finishes it (summary and index). The file is written in place and
    flushed every ``flush_interval_s`` (a chunk closed and handed to the system), so a
    run that dies before :meth:`close` leaves a file that :func:`read_mcap` reads up to
    its last flush. A write the system refuses (a full disk) raises
    :class:`RecordingError`, and so does every later write; :attr:`error` keeps it and
    :meth:`close` then leaves the file as it is. Times must be non-negative seconds (the
    runtime's clock).

    Parameters
    ----------
    path: the ``.mcap`` file to write; None writes no file, only to ``mirrors``.
    compression: "zstd" (default), "lz4" or "none".
    cameras: the models of the cameras whose frames will come; written when the file
        is opened, so ``write_frame(frame)`` needs no model. A camera not given here
        needs its model with its first frame (``write_frame(frame, camera)``).
    viewer_images: also write each frame's distance in millimetres as 16UC1
        (``/{camera_id}/distance_mm``) for viewers, which show 32FC1 as
        brightness 0..1; replay never reads it.
    epoch_offset_s: added to the runtime's times for the messages' log times and
        Foxglove ``timestamp`` fields: ``time.time() - clock.now()`` makes them UNIX epoch
        (wall-clock) times; the exact seconds fields (``t_s``, ``timestamp_s``) stay on the
        runtime's clock. Kept in the ``flexfence.clock`` metadata record.
    flush_interval_s: longest time between two flushes of the file (wall seconds).
    scene: the cell for Foxglove's 3-D topics (:class:`~flexfence.sensors.foxglove.
        CellScene`): transforms, object points and the scene; None writes none of them.
    mirrors: sinks that get every message too (a live stream).

    Writes from several threads are serialised by a lock.
    """

    def __init__(
        self,
        path: str | Path | None,
        compression: str = "zstd",
        viewer_images: bool = True,
        cameras: Sequence[CameraModel] = (),
        *,
        epoch_offset_s: float = 0.0,
        flush_interval_s: float = 0.5,
        scene: CellScene | None = None,
        mirrors: Sequence[MessageSink] = (),
    ) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if not math.isfinite(epoch_offset_s) or epoch_offset_s < 0:
            raise ValueError(f"epoch_offset_s must be a non-negative number, got {epoch_offset_s}")
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be positive, got {flush_interval_s}")
        self.path = None if path is None else Path(path)
        self.compression = compression
        self.viewer_images = viewer_images
        self.epoch_offset_s = float(epoch_offset_s)
        self.flush_interval_s = float(flush_interval_s)
        self.scene = scene
        self.mirrors = tuple(mirrors)
        self.error: RecordingError | None = None
        self._mirror_errors = 0
        self._lock = threading.RLock()
        self._initial_cameras = tuple(cameras)
        self._stream: IO[bytes] | None = None
        self._writer: Any = None
        self._opened = False
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._cameras: dict[str, CameraModel] = {}
        self._sequence: dict[int, int] = {}
        self._last_t_s = 0.0
        self._last_flush_s = time.monotonic()
        self._last_q_rad: NDArray[np.float64] | None = None
        self._last_tf_t_s = -math.inf
        self._unmonitored_t_s = -math.inf
        self._calibration_t_s: dict[str, float] = {}
        self._last_numbers: dict[str, float] = {}
        self._closed = False

    # lifecycle
    def open(self) -> McapRecorder:
        """Create the file and write its header (idempotent)."""
        with self._lock:
            return self._open()

    def _open(self) -> McapRecorder:
        if self._closed:
            raise ValueError(f"{self.path}: recorder is closed")
        if self._opened:
            return self
        self._opened = True
        if self.path is not None:
            from mcap.writer import CompressionType, Writer

            import flexfence

            kind = {
                "zstd": CompressionType.ZSTD,
                "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE,
            }[self.compression]
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._stream = open(self.path, "wb")
            except OSError as exc:
                self._fail(exc)
            self._writer = Writer(self._stream, compression=kind)
            with self._file_errors():
                self._writer.start(profile="", library=f"flexfence {flexfence.__version__}")
                self._writer.add_metadata("flexfence", {"format": FORMAT})
                self._writer.add_metadata(
                    "flexfence.clock", {"epoch_offset_s": repr(self.epoch_offset_s)}
                )
        for camera in self._initial_cameras:
            self.write_camera(camera, 0.0)
        return self

    def _fail(self, exc: BaseException) -> NoReturn:
        """The file cannot be written on: keep the error, let go of the file."""
        if self.error is None:
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            self.error = RecordingError(
                exc.errno if isinstance(exc, OSError) else None,
                f"{self.path}: recording failed: {reason}",
            )
            stream, self._stream, self._writer = self._stream, None, None
            if stream is not None:
                try:
                    stream.close()  # its buffer cannot be written either: dropped
                except OSError:
                    pass
        raise self.error from exc

    @contextlib.contextmanager
    def _file_errors(self) -> Iterator[None]:
        try:
            yield
        except OSError as exc:
            self._fail(exc)

    def _flush_due(self) -> None:
        """Flush when the interval is up; called after a whole product (a frame with its
        companions, a result on all its topics), so a flush does not split one."""
        if self._writer is not None and (
            time.monotonic() - self._last_flush_s >= self.flush_interval_s
        ):
            self.flush()

    def flush(self) -> None:
        """Close the current chunk and hand the file's bytes to the system."""
        with self._lock:
            if self._writer is not None:
                with self._file_errors():
                    self._writer.flush()
                self._last_flush_s = time.monotonic()

    def close(self) -> None:
        """Finish the file (summary, indexes) and the mirrors; idempotent. After a failed
        write the file is left as it is (readable up to its last flush)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for mirror in self.mirrors:
                mirror.close()
            if self._writer is None:
                return
            try:
                with self._file_errors():
                    self._writer.finish()
                    assert self._stream is not None
                    self._stream.close()
            except RecordingError:
                log.error("%s", self.error)

    def __enter__(self) -> McapRecorder:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # plumbing
    def _wants(self, topic: str) -> bool:
        """Someone takes ``topic``: the file, or a mirror's client."""
        return self.path is not None or any(m.wants(topic) for m in self.mirrors)

    def _channel(self, topic: str, schema: str, encoding: str, schema_data: bytes) -> int:
        if topic not in self._channels:
            if schema not in self._schemas:
                self._schemas[schema] = self._writer.register_schema(
                    name=schema,
                    encoding="jsonschema" if encoding == "json" else encoding,
                    data=schema_data,
                )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=self._schemas[schema]
            )
        return self._channels[topic]

    def _write(self, topic: str, schema: str, t_s: float, message: dict[str, Any]) -> None:
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        self._emit(topic, schema, "json", _schema_bytes(schema), t_s, data)

    def _write_foxglove(self, topic: str, t_s: float, message: Any) -> None:
        """A ``foxglove.messages`` message in its protobuf encoding, Foxglove's own schema."""
        schema = type(message).get_schema()
        self._emit(topic, schema.name, schema.encoding, schema.data, t_s, message.encode())

    def _emit(
        self, topic: str, schema: str, encoding: str, schema_data: bytes, t_s: float, data: bytes
    ) -> None:
        ns = _ns(t_s + self.epoch_offset_s)
        _ns(t_s)  # the runtime's times are non-negative too
        with self._lock:
            self._open()
            if self.error is not None:
                raise self.error
            if self._writer is not None:
                with self._file_errors():
                    channel = self._channel(topic, schema, encoding, schema_data)
                    seq = self._sequence.get(channel, 0)
                    self._sequence[channel] = seq + 1
                    self._writer.add_message(
                        channel, log_time=ns, data=data, publish_time=ns, sequence=seq
                    )
            self._last_t_s = max(self._last_t_s, t_s)
            schema_encoding = "jsonschema" if encoding == "json" else encoding
            for mirror in self.mirrors:
                try:
                    mirror.write(topic, schema, schema_encoding, schema_data, encoding, ns, data)
                except Exception:  # a viewer's stream is no record: the file goes on
                    self._mirror_errors += 1
                    if self._mirror_errors == 1:
                        log.exception("live stream failed publishing %s", topic)

    def _image(
        self, camera_id: str, t_s: float, seq: int, array: NDArray[np.generic], encoding: str
    ) -> dict[str, Any]:
        """A ``foxglove.RawImage`` message: its ``timestamp`` on the epoch, ``timestamp_s`` on
        the runtime's clock."""
        message = _image(camera_id, t_s, seq, array, encoding)
        message["timestamp"] = _stamp(t_s + self.epoch_offset_s)
        return message

    def write_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """A metadata record (string to string), e.g. the scenario's name and seed."""
        with self._lock:
            self._open()
            if self.error is not None:
                raise self.error
            if self._writer is not None:
                with self._file_errors():
                    self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    # the API
    def write_camera(self, camera: CameraModel, t_s: float = 0.0) -> None:
        """The camera's model (``/{camera_id}/camera_model``, ``/{camera_id}/calibration``)."""
        cid = camera.camera_id
        self._write(f"/{cid}/camera_model", "flexfence.CameraModel", t_s, _camera_message(camera))
        self._write(
            f"/{cid}/calibration",
            "foxglove.CameraCalibration",
            t_s,
            _calibration_message(camera, t_s + self.epoch_offset_s),
        )
        self._cameras[cid] = camera
        self._calibration_t_s[cid] = t_s

    def write_frame(self, frame: Frame, camera: CameraModel | None = None) -> None:
        """A frame: ``/{camera_id}/distance`` (32FC1, metres) and ``/amplitude`` (16UC1).

        ``camera`` (or an earlier :meth:`write_camera`) records the camera model,
        which a replay needs; it is written the first time a camera is seen.
        """
        with self._lock:  # one camera model per camera, even from several threads
            self._open()  # writes the models given as ``cameras``
            self._write_frame(frame, camera)
            # The other cameras' frames of the same capture, each on its own topics
            # (their models must be known: ``cameras=`` or ``write_camera``).
            for companion in frame.companions:
                self._write_frame(companion, None)
            self._flush_due()

    def _write_frame(self, frame: Frame, camera: CameraModel | None) -> None:
        cid = frame.camera_id
        if camera is not None and camera.camera_id != cid:
            raise ValueError(f"frame from camera {cid!r} with the model of {camera.camera_id!r}")
        if cid not in self._cameras:
            if camera is None:
                raise ValueError(
                    f"camera {cid!r}: give its CameraModel with the first frame "
                    "(write_frame(frame, camera) or write_camera(camera))"
                )
            self.write_camera(camera, frame.timestamp)
        elif self._cameras[cid].shape != frame.shape:
            raise ValueError(f"frame {frame.shape} does not match camera {cid!r}")
        t, seq = frame.timestamp, frame.seq
        if t - self._calibration_t_s.get(cid, -math.inf) >= CALIBRATION_INTERVAL_S:
            # Again now and then: a viewer that joins a live stream late needs it too.
            self._calibration_t_s[cid] = t
            calibration = _calibration_message(self._cameras[cid], t + self.epoch_offset_s)
            self._write(f"/{cid}/calibration", "foxglove.CameraCalibration", t, calibration)
        for topic, array, encoding in (
            (f"/{cid}/distance", frame.distance, "32FC1"),
            (f"/{cid}/amplitude", frame.amplitude, "16UC1"),
        ):
            if self._wants(topic):  # a live stream encodes only what a client takes
                self._write(
                    topic, "foxglove.RawImage", t, self._image(cid, t, seq, array, encoding)
                )
        if self.scene is not None:
            for tf in self.scene.camera_transforms(t + self.epoch_offset_s, cid):
                self._write_foxglove(TF_TOPIC, t, tf)
        if self.viewer_images and self._wants(f"/{cid}/distance_mm"):
            mm = np.nan_to_num(frame.distance * 1000.0, nan=0.0, posinf=65535.0, neginf=0.0)
            mm_u16 = np.clip(np.rint(mm), 0, 65535).astype(np.uint16)
            self._write(
                f"/{cid}/distance_mm",
                "foxglove.RawImage",
                t,
                self._image(cid, t, seq, mm_u16, "16UC1"),
            )

    def write_result(self, result: Any) -> None:
        """A perception result (``/perception/{camera_id}``, every field) and its intrusion
        mask as an image (``/perception/{camera_id}/intrusion``, mono8, 255 = intrusion).

        A fused result (``flexfence.perception.fusion.FusedResult``) is written as each
        camera's result on its own topics and its fused fields on ``/perception/fused``.
        """
        per_camera = getattr(result, "results", None)
        if isinstance(per_camera, tuple):
            for one in per_camera:
                self._write_one_result(one)
            values = {
                f.name: getattr(result, f.name)
                for f in dataclasses.fields(result)
                if f.name != "results"
            }
            fused = {k: encode_value(v) for k, v in values.items()}
            fused[NAN_FIELDS] = _nan_fields(values)
            fused["camera_ids"] = [str(r.camera_id) for r in per_camera]
            t = float(result.timestamp)
            t = t if math.isfinite(t) else self._last_t_s
            self._write("/perception/fused", "flexfence.FusedResult", t, fused)
        else:
            self._write_one_result(result)
            t = float(result.timestamp)
            t = t if math.isfinite(t) else self._last_t_s
        if self.scene is not None:
            update = self.scene.scene(
                t + self.epoch_offset_s, self._last_q_rad, result, self._last_numbers
            )
            self._write_foxglove(SCENE_TOPIC, t, update)
            if t - self._unmonitored_t_s >= UNMONITORED_INTERVAL_S or t < self._unmonitored_t_s:
                space = self.scene.unmonitored(t + self.epoch_offset_s)
                if space is not None:
                    self._unmonitored_t_s = t
                    self._write_foxglove(UNMONITORED_TOPIC, t, space)
        self._flush_due()

    def _write_one_result(self, result: Any) -> None:
        cid = str(getattr(result, "camera_id", "cam0"))
        t = float(result.timestamp)
        if not math.isfinite(t):
            t = self._last_t_s
        message = encode_value(result)  # with its nan_fields
        self._write(f"/perception/{cid}", "flexfence.PerceptionResult", t, message)
        points = getattr(result, "object_points_m", None)
        if self.scene is not None and isinstance(points, np.ndarray) and points.ndim == 2:
            cloud = point_cloud(t + self.epoch_offset_s, BASE, points)
            self._write_foxglove(f"/perception/{cid}/object_points", t, cloud)
        intrusion = getattr(result, "intrusion", None)
        topic = f"/perception/{cid}/intrusion"
        if isinstance(intrusion, np.ndarray) and intrusion.ndim == 2 and self._wants(topic):
            mask = np.where(intrusion, 255, 0).astype(np.uint8)
            self._write(
                topic, "foxglove.RawImage", t, self._image(cid, t, int(result.seq), mask, "mono8")
            )

    def write_robot_state(self, state: RobotState) -> None:
        """A robot state (``/robot/state``)."""
        message = {
            "t_s": float(state.t_s),
            "q_rad": _list(state.q_rad),
            "T_base_tcp": _list(state.T_base_tcp),
            "tcp_velocity_m_s": _list(state.tcp_velocity_m_s),
            "tcp_speed_m_s": _num(state.tcp_speed_m_s),
            "mode": state.mode,
            "stopped": bool(state.stopped),
            "moving": bool(state.moving),
            "error_code": int(state.error_code),
        }
        self._write("/robot/state", "flexfence.RobotState", state.t_s, message)
        q = np.asarray(state.q_rad, dtype=np.float64)
        if self.scene is not None and q.shape == (6,) and np.isfinite(q).all():
            self._last_q_rad = q
            # The links' transforms at most every LINK_TF_INTERVAL_S: a viewer interpolates
            # between them, and every state's would cost the recorder more than its frames.
            if state.t_s - self._last_tf_t_s >= LINK_TF_INTERVAL_S or state.t_s < self._last_tf_t_s:
                self._last_tf_t_s = state.t_s
                for tf in self.scene.link_transforms(state.t_s + self.epoch_offset_s, q):
                    self._write_foxglove(TF_TOPIC, state.t_s, tf)
        self._flush_due()

    def write_command(self, command: Command, t_s: float | None = None) -> None:
        """A planner command (``/planner/command``) at ``t_s`` (None: the latest time written)."""
        t = self._last_t_s if t_s is None else t_s
        message = {
            "t_s": float(t),
            "goal": None if command.goal is None else _list(command.goal),
            "speed_fraction": float(command.speed_fraction),
            "mode": command.mode,
            "stop": bool(command.stop),
            "reason": command.reason,
            "numbers": {str(k): _num(v) for k, v in command.numbers.items()},
        }
        self._write("/planner/command", "flexfence.Command", t, message)
        self._last_numbers = dict(command.numbers)
        self._flush_due()

    def write_event(self, t_s: float, kind: str, reason: str, level: LogLevel = "info") -> None:
        """An event (``/events``, foxglove.Log): a stop, a latch, a reset, a fault."""
        if level not in _LOG_LEVELS:
            raise ValueError(f"level must be one of {sorted(_LOG_LEVELS)}, got {level!r}")
        message = {
            "timestamp": _stamp(t_s + self.epoch_offset_s),
            "level": _LOG_LEVELS[level],
            "message": reason,
            "name": kind,
            "file": "",
            "line": 0,
            "t_s": float(t_s),
        }
        self._write("/events", "foxglove.Log", t_s, message)
        self._flush_due()

    def write_truth(self, truth: GroundTruth) -> None:
        """The simulated cell's ground truth (``/truth``) and per camera its label image
        (``/{camera_id}/truth/labels``, 16UC1)."""
        distances = truth.min_distance_robot_person()
        message = {
            "t_s": float(truth.timestamp),
            "robot_joints_rad": _list(truth.robot_joints_rad),
            "min_distance_robot_person_m": {k: _num(v) for k, v in distances.items()},
            "contact": {k: bool(v <= 0) for k, v in distances.items()},
            "objects_centre_m": {k: _list(b.centre_m) for k, b in truth.objects.items()},
        }
        self._write("/truth", "flexfence.GroundTruth", truth.timestamp, message)
        for cid, labels in truth.labels.items():
            if labels.size and labels.min() < 0:
                raise ValueError(f"labels of {cid!r} must be >= 0 to fit 16UC1")
            self._write(
                f"/{cid}/truth/labels",
                "foxglove.RawImage",
                truth.timestamp,
                self._image(cid, truth.timestamp, 0, labels.astype(np.uint16), "16UC1"),
            )
        self._flush_due()


# --- reading --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """An event read back: time (s), kind, reason, level."""

    t_s: float
    kind: str
    reason: str
    level: int


@dataclass
class McapContents:
    """Everything in a flexfence MCAP file, in log-time order per kind.

    frames: per camera id, the frames. cameras: per camera id, its model.
    results: perception results as dicts of decoded fields (arrays as numpy), every
    camera's; fused: the fused fields of fused results, likewise.
    robot_states, commands (with their times), events, truth (dicts), labels per camera
    (int16 (N, H, W) or absent), metadata records.
    """

    cameras: dict[str, CameraModel] = field(default_factory=dict)
    frames: dict[str, list[Frame]] = field(default_factory=dict)
    results: list[dict[str, Any]] = field(default_factory=list)
    fused: list[dict[str, Any]] = field(default_factory=list)
    robot_states: list[RobotState] = field(default_factory=list)
    commands: list[tuple[float, Command]] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)
    labels: dict[str, list[NDArray[np.int16]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    """The file was never finished (the run was killed): read up to its last complete chunk."""


NAN_FIELDS = "nan_fields"
"""Key of a result message listing its fields that were NaN (written as null, which JSON
has for NaN; a field may also be None): readers restore the NaN."""


def _nan_fields(fields: Mapping[str, Any]) -> list[str]:
    return [k for k, v in fields.items() if isinstance(v, float) and math.isnan(v)]


def _with_nan(fields: dict[str, Any]) -> dict[str, Any]:
    for name in fields.pop(NAN_FIELDS, None) or ():
        fields[str(name)] = math.nan
    return fields


MAGIC = b"\x89MCAP0\r\n"
"""The bytes that open and close an MCAP file; a file that does not end with them was
never finished (the writer died, or is still writing)."""


def _open_stream(path: Path) -> IO[bytes]:
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise DataFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise DataFileError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise DataFileError(f"{path}: cannot open: {exc}") from exc


def _finished(stream: IO[bytes]) -> bool:
    """The file ends with the MCAP magic: it has its footer and summary."""
    size = stream.seek(0, 2)
    if size < 2 * len(MAGIC):
        stream.seek(0)
        return False
    stream.seek(size - len(MAGIC))
    tail = stream.read(len(MAGIC))
    stream.seek(0)
    return tail == MAGIC


def _open_reader(path: Path) -> tuple[IO[bytes], Any]:
    from mcap.reader import make_reader

    stream = _open_stream(path)
    try:
        return stream, make_reader(stream)
    except Exception as exc:
        stream.close()
        raise DataFileError(f"{path}: not an MCAP file: {exc}") from exc


@dataclass
class _Unfinished:
    """What a file without its summary holds up to its last complete record: messages as
    (log time ns, schema name, topic, message encoding, data), in log-time order, and the
    metadata records."""

    messages: list[tuple[int, str, str, str, bytes]]
    metadata: dict[str, dict[str, str]]
    cut_at_byte: int


def _read_unfinished(path: Path, stream: IO[bytes], topics: list[str] | None) -> _Unfinished:
    """Read a file that was never finished (SIGKILL, power loss) sequentially, up to its
    last complete chunk: the part cut off is lost, the rest read as written."""
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, str]] = {}
    found: list[tuple[int, int, str, str, str, bytes]] = []
    metadata: dict[str, dict[str, str]] = {}
    wanted = None if topics is None else set(topics)
    reader = StreamReader(stream, validate_crcs=True)
    last_good = 0
    try:
        for record in reader.records:
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                name = schemas.get(record.schema_id, "")
                channels[record.id] = (record.topic, name, record.message_encoding)
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise DataFileError(
                        f"{path}: message on channel {record.channel_id} before the channel"
                    )
                topic, name, encoding = channel
                if wanted is None or topic in wanted:
                    found.append((record.log_time, len(found), name, topic, encoding, record.data))
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            last_good = stream.tell()
    except InvalidMagic as exc:
        raise DataFileError(f"{path}: not an MCAP file: {exc}") from exc
    except EndOfFile:
        if last_good == 0:
            raise DataFileError(f"{path}: not an MCAP file: too short") from None
    except DataFileError:
        raise
    except Exception as exc:
        # A record cut off by the end of the file is where the writer died; a broken record
        # with more of the file after it is damage, not a cut.
        if stream.read(1):
            raise DataFileError(
                f"{path}: unreadable MCAP after {len(found)} messages: {exc}"
            ) from exc
    found.sort(key=lambda m: (m[0], m[1]))  # log-time order, as the indexed reader gives
    messages = [(t, name, topic, enc, data) for t, _, name, topic, enc, data in found]
    return _Unfinished(messages, metadata, last_good)


def _warn_unfinished(path: Path, unfinished: _Unfinished) -> None:
    times = [m[0] for m in unfinished.messages]
    span = (max(times) - min(times)) / 1e9 if times else 0.0
    log.warning(
        "%s was not finished (the recording was cut off): read %d messages (%.1f s) up to "
        "its last complete chunk at byte %d; what was written after it is lost",
        path,
        len(unfinished.messages),
        span,
        unfinished.cut_at_byte,
    )


def _iter_json(
    path: Path, topics: list[str] | None = None, status: dict[str, Any] | None = None
) -> Generator[tuple[str, str, dict[str, Any]], None, None]:
    """(topic, schema name, decoded JSON) of every message, in log-time order.

    A file that was never finished is read up to its last complete chunk, with a
    warning; ``status["truncated"]`` then says so.
    """
    stream = _open_stream(path)
    with stream:
        try:
            finished = _finished(stream)
        except OSError as exc:
            raise DataFileError(f"{path}: cannot read: {exc}") from exc
        if finished:
            raw = _indexed_messages(path, stream, topics)
        else:
            unfinished = _read_unfinished(path, stream, topics)
            _warn_unfinished(path, unfinished)
            if status is not None:
                status["truncated"] = True
                status["metadata"] = unfinished.metadata
            raw = ((name, topic, enc, data) for _, name, topic, enc, data in unfinished.messages)
        index = 0
        for name, topic, encoding, data in raw:
            where = f"{path}: message {index} on {topic}"
            index += 1
            if encoding != "json":
                continue  # Foxglove's protobuf topics, or not written by flexfence: left alone
            try:
                body = json.loads(data)
            except ValueError as exc:
                raise DataFileError(f"{where}: not JSON: {exc}") from None
            if not isinstance(body, dict):
                raise DataFileError(f"{where}: expected a JSON object")
            yield topic, name, body


def _indexed_messages(
    path: Path, stream: IO[bytes], topics: list[str] | None
) -> Iterator[tuple[str, str, str, bytes]]:
    """(schema name, topic, message encoding, data) of a finished file, by its index."""
    from mcap.reader import make_reader

    index = 0
    try:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages(topics=topics):
            index += 1
            yield (
                (schema.name if schema else ""),
                channel.topic,
                channel.message_encoding,
                (message.data),
            )
    except Exception as exc:  # the mcap library's own errors: a broken file
        raise DataFileError(f"{path}: unreadable MCAP after {index} messages: {exc}") from exc


def _camera_from(body: dict[str, Any], where: str) -> CameraModel:
    try:
        return CameraModel(
            int(body["width_px"]),
            int(body["height_px"]),
            float(body["fx"]),
            float(body["fy"]),
            float(body["cx"]),
            float(body["cy"]),
            str(body["camera_id"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFileError(f"{where}: bad camera model: {exc!r}") from None


def _floats(values: list[Any], shape: tuple[int, ...]) -> NDArray[np.float64]:
    return np.array([_float(v) for v in values], dtype=np.float64).reshape(shape)


class _FramePairs:
    """Pairs the distance and amplitude images of each frame, as they come."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.cameras: dict[str, CameraModel] = {}
        self._pending: dict[tuple[str, int], dict[str, Any]] = {}

    def feed(self, topic: str, body: dict[str, Any]) -> Frame | None:
        parts = topic.strip("/").split("/")
        if len(parts) == 2 and parts[1] == "camera_model":
            self.cameras[parts[0]] = _camera_from(body, f"{self.path}: {topic}")
            return None
        if len(parts) != 2 or parts[1] not in ("distance", "amplitude"):
            return None
        cid, kind = parts
        where = f"{self.path}: {topic} seq {body.get('seq')}"
        image = _decode_image(body, where)
        key = (cid, int(body.get("seq", -1)))
        entry = self._pending.setdefault(key, {"t_s": float(body.get("timestamp_s", math.nan))})
        entry[kind] = image
        if "distance" not in entry or "amplitude" not in entry:
            return None
        del self._pending[key]
        if cid not in self.cameras:
            raise DataFileError(f"{where}: frame before its camera model /{cid}/camera_model")
        try:
            return Frame(
                entry["distance"].astype(np.float32),  # native byte order, same bits
                entry["amplitude"].astype(np.uint16),
                entry["t_s"],
                key[1],
                cid,
            )
        except ValueError as exc:
            raise DataFileError(f"{where}: {exc}") from None

    def unpaired(self) -> list[tuple[str, int]]:
        return sorted(self._pending)


def read_mcap(path: str | Path) -> McapContents:
    """Read every flexfence message of an MCAP file (:class:`DataFileError` if malformed)."""
    path = Path(path)
    out = McapContents()
    pairs = _FramePairs(path)
    status: dict[str, Any] = {}
    for topic, _schema, body in _iter_json(path, status=status):
        where = f"{path}: {topic}"
        frame = pairs.feed(topic, body)
        if frame is not None:
            out.frames.setdefault(frame.camera_id, []).append(frame)
            continue
        try:
            if topic == "/perception/fused":
                out.fused.append(_with_nan(decode_value(body)))
            elif topic.startswith("/perception/") and topic.count("/") == 2:
                out.results.append(_with_nan(decode_value(body)))
            elif topic == "/robot/state":
                out.robot_states.append(
                    RobotState(
                        t_s=float(body["t_s"]),
                        q_rad=_floats(body["q_rad"], (-1,)),
                        T_base_tcp=_floats(body["T_base_tcp"], (4, 4)),
                        tcp_velocity_m_s=_floats(body["tcp_velocity_m_s"], (3,)),
                        mode=body["mode"],
                        stopped=bool(body["stopped"]),
                        moving=bool(body["moving"]),
                        error_code=int(body["error_code"]),
                    )
                )
            elif topic == "/planner/command":
                goal = body["goal"]
                out.commands.append(
                    (
                        float(body["t_s"]),
                        Command(
                            goal=None if goal is None else _floats(goal, (4, 4)),
                            speed_fraction=float(body["speed_fraction"]),
                            mode=body["mode"],
                            stop=bool(body["stop"]),
                            reason=str(body["reason"]),
                            numbers={k: _float(v) for k, v in body["numbers"].items()},
                        ),
                    )
                )
            elif topic == "/events":
                out.events.append(
                    Event(
                        float(body["t_s"]),
                        str(body["name"]),
                        str(body["message"]),
                        int(body["level"]),
                    )
                )
            elif topic == "/truth":
                out.truth.append(decode_value(body))
            elif topic.endswith("/truth/labels"):
                cid = topic.strip("/").split("/")[0]
                labels = _decode_image(body, where).astype(np.int16)
                out.labels.setdefault(cid, []).append(labels)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFileError(f"{where}: malformed message: {exc!r}") from None
    if pairs.unpaired() and not status.get("truncated"):  # cut off: the last frame may be
        cid, seq = pairs.unpaired()[0]
        raise DataFileError(f"{path}: frame {seq} of {cid!r} lacks its distance or amplitude")
    out.cameras = dict(pairs.cameras)
    if status.get("truncated"):
        out.truncated = True
        out.metadata = status["metadata"]
        return out
    stream, reader = _open_reader(path)
    with stream:
        try:
            out.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception as exc:
            raise DataFileError(f"{path}: unreadable MCAP metadata: {exc}") from exc
    return out


def _pick_camera(cameras: Mapping[str, CameraModel], camera_id: str | None, path: Path) -> str:
    if not cameras:
        raise DataFileError(f"{path}: no camera in the recording")
    if camera_id is None:
        return next(iter(cameras))
    if camera_id not in cameras:
        raise DataFileError(f"{path}: no camera {camera_id!r}; cameras: {', '.join(cameras)}")
    return camera_id


def read_mcap_recording(path: str | Path, camera_id: str | None = None) -> Recording:
    """The frames of one camera (default: the first) as a :class:`Recording`, with the
    ground-truth labels when the file has one label image per frame."""
    path = Path(path)
    contents = read_mcap(path)
    cid = _pick_camera(contents.cameras, camera_id, path)
    frames = contents.frames.get(cid, [])
    if not frames:
        raise DataFileError(f"{path}: camera {cid!r} has no frames")
    labels_list = contents.labels.get(cid, [])
    labels = np.stack(labels_list) if len(labels_list) == len(frames) else None
    names = contents.metadata.get("flexfence.labels")
    return Recording(
        np.stack([f.distance for f in frames]),
        np.stack([f.amplitude for f in frames]),
        np.array([f.timestamp for f in frames], dtype=np.float64),
        contents.cameras[cid],
        labels,
        {int(k): v for k, v in names.items()} if names and labels is not None else None,
    )


class McapReplaySource(FrameSource):
    """The frames of one camera of an MCAP recording, in order, read as they are needed.

    A peer of :class:`~flexfence.sensors.replay.ReplaySource`; reading past the end
    is a :class:`DeviceError`, a malformed file a :class:`DataFileError`. With
    ``companion_ids`` each frame comes with those cameras' frames of the same capture
    (same ``seq``) in ``Frame.companions``, as the runtime got them (fused perception);
    a capture that lacks one of them is a :class:`DataFileError`.
    """

    def __init__(
        self,
        path: str | Path,
        camera_id: str | None = None,
        companion_ids: Sequence[str] = (),
    ) -> None:
        self.path = Path(path)
        self._camera_id = camera_id
        self._companion_ids = tuple(companion_ids)
        self._camera: CameraModel | None = None
        self._frames: Iterator[Frame] | None = None
        self._count = 0

    @property
    def camera(self) -> CameraModel:
        if self._camera is None:
            raise DeviceError("MCAP replay: call connect() to open the recording first")
        return self._camera

    @property
    def is_connected(self) -> bool:
        return self._frames is not None

    def connect(self) -> None:
        cameras: dict[str, CameraModel] = {}
        messages = _iter_json(self.path)
        for topic, _schema, body in messages:
            parts = topic.strip("/").split("/")
            if len(parts) == 2 and parts[1] == "camera_model":
                cameras[parts[0]] = _camera_from(body, f"{self.path}: {topic}")
                if self._camera_id in (None, parts[0]):
                    break  # models come before their frames: no need to read on
        messages.close()
        cid = _pick_camera(cameras, self._camera_id, self.path)
        self._camera = cameras[cid]
        self._frames = self._iterate(cid)
        self._count = 0

    def _iterate(self, cid: str) -> Iterator[Frame]:
        pairs = _FramePairs(self.path)
        ids = (cid, *self._companion_ids)
        topics = [f"/{c}/{t}" for c in ids for t in ("camera_model", "distance", "amplitude")]
        waiting: dict[int, dict[str, Frame]] = {}
        status: dict[str, Any] = {}
        for topic, _schema, body in _iter_json(self.path, topics, status):
            frame = pairs.feed(topic, body)
            if frame is None:
                continue
            if not self._companion_ids:
                yield frame
                continue
            capture = waiting.setdefault(frame.seq, {})
            capture[frame.camera_id] = frame
            if len(capture) == len(ids):
                del waiting[frame.seq]
                # The recorder writes a capture's frames together: an older capture
                # still incomplete never will be.
                self._check_complete(waiting, frame.seq, ids)
                others = tuple(capture[c] for c in self._companion_ids)
                yield dataclasses.replace(capture[cid], companions=others)
        if not status.get("truncated"):  # cut off: the last capture may lack a frame
            self._check_complete(waiting, None, ids)

    def _check_complete(
        self, waiting: dict[int, dict[str, Frame]], before: int | None, ids: tuple[str, ...]
    ) -> None:
        for seq in sorted(waiting):
            if before is None or seq < before:
                missing = sorted(set(ids) - set(waiting[seq]))
                raise DataFileError(f"{self.path}: capture {seq} lacks the frames of {missing}")

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        assert self._frames is not None
        try:
            frame = next(self._frames)
        except StopIteration:
            raise DeviceError(f"MCAP replay: end of recording after {self._count} frames") from None
        self._count += 1
        return frame

    def disconnect(self) -> None:
        if self._frames is not None:
            close: Callable[[], None] | None = getattr(self._frames, "close", None)
            if close is not None:
                close()
        self._frames = None


# --- recording the simulated cell ------------------------------------------------------------


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record_world` wrote: frames per camera, seconds, the closest approach
    of the robot to each person (m, <= 0 = contact)."""

    frames: int
    cameras: tuple[str, ...]
    seconds: float
    closest_m: dict[str, float]


def record_world(
    world: SimWorld,
    path: str | Path,
    seconds: float,
    *,
    metadata: Mapping[str, str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> RecordSummary:
    """Render ``world`` for ``seconds`` and write every camera's frames and the ground
    truth to an MCAP file. All cameras must share one frame rate."""
    rates = {c.config.frame_rate_hz for c in world.cameras}
    if len(rates) != 1:
        raise ValueError(f"cameras run at different frame rates {sorted(rates)}")
    period = 1.0 / rates.pop()
    n = max(1, round(seconds / period))
    closest: dict[str, float] = {}
    with McapRecorder(path, cameras=[cam.model for cam in world.cameras]) as rec:
        rec.write_metadata("flexfence.labels", {str(k): v for k, v in world.label_names.items()})
        rec.write_metadata("flexfence.run", dict(metadata or {}))
        for i in range(n):
            renders, truth = world.render(i * period, i)
            for render in renders:
                rec.write_frame(render.frame)
            rec.write_truth(truth)
            for name, d in truth.min_distance_robot_person().items():
                closest[name] = min(closest.get(name, math.inf), d)
            if progress is not None:
                progress(i + 1, n)
    return RecordSummary(n, tuple(c.model.camera_id for c in world.cameras), n * period, closest)

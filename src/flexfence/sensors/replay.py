"""Replay a recording as a camera, and its robot states as a robot.

* :class:`ReplaySource` -- the frames of a ``.npz`` recording, in order, as fast as they
  are read (the offline pipeline and the evaluation).
* :func:`load_replay` -- everything a live replay needs from an MCAP file: a flexfence
  recording (``flexfence run --record``, docs/recording-format.md; read with
  :func:`~flexfence.sensors.mcap_recording.read_mcap`) or a Foxglove ``RawImage`` depth
  recording of another tool (16-bit millimetres ``16UC1``/``mono16`` or 32-bit float
  metres ``32FC1``, z-depth, with a ``foxglove.CameraCalibration``; JSON-encoded).
* :class:`ReplayCamera` -- a :class:`~flexfence.sensors.base.FrameSource` that returns
  every capture at its recorded time on a :class:`ReplayClock`, the other cameras'
  frames of the capture in ``Frame.companions``: the live fence runs on the recording at
  its own pace.
* :class:`RecordedRobot` -- a robot link (the control loop's ``RobotLink``) whose reads
  are the recording's robot states, each once, at its recorded time; the commands it
  is sent go nowhere and are kept in :attr:`RecordedRobot.sent`.

The :class:`ReplayClock` is the wall clock moved onto the recording's time base, so
frame times, robot-state times and the runtime's own time compare as they did when the
recording was made.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.errors import DataFileError, DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.planning.command import Command
from flexfence.robot import protocol as p
from flexfence.robot.client import ControllerState
from flexfence.robot.state import MoveMode, RobotState
from flexfence.sensors.base import FrameSource
from flexfence.sensors.depth import depth_to_radial
from flexfence.sensors.recording import Recording, read_recording

log = logging.getLogger(__name__)


class ReplaySource(FrameSource):
    """Frames of a recording, in order; reading past the end is a :class:`DeviceError`."""

    def __init__(self, recording: Recording | str | Path) -> None:
        self._path = recording if not isinstance(recording, Recording) else None
        self._recording = recording if isinstance(recording, Recording) else None
        self._index = 0
        self._connected = False

    @property
    def camera(self) -> CameraModel:
        if self._recording is None:
            raise DeviceError("replay source: call connect() to load the recording first")
        return self._recording.camera

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if self._recording is None:
            assert self._path is not None
            self._recording = read_recording(self._path)
        self._index = 0
        self._connected = True

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        assert self._recording is not None
        if self._index >= len(self._recording):
            raise DeviceError(f"replay: end of recording after {self._index} frames")
        frame = self._recording.frame(self._index)
        self._index += 1
        return frame

    def disconnect(self) -> None:
        self._connected = False


# --- what a live replay reads -------------------------------------------------------------


@dataclass
class ReplayData:
    """A recording as the live replay plays it.

    cameras: the models of the cameras played, the primary first (ids as played).
    captures: per capture, the primary's frame with the others in ``companions``; in
        time order.
    robot_states: the robot states read while recording, in time order (empty for a
        recording of another tool).
    results, fused, commands: what the recorded run's perception and planner produced
        (``read_mcap``'s form; empty for a recording of another tool).
    source: ``"flexfence"`` or ``"foxglove"`` (a depth recording of another tool).
    notes: what was mapped or converted, for the user.
    """

    cameras: list[CameraModel]
    captures: list[Frame]
    robot_states: list[RobotState] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)
    fused: list[dict[str, Any]] = field(default_factory=list)
    commands: list[tuple[float, Command]] = field(default_factory=list)
    source: str = "flexfence"
    notes: list[str] = field(default_factory=list)

    @property
    def start_s(self) -> float:
        """The earliest frame or robot-state time, s (the recording's time base)."""
        times = [self.captures[0].timestamp] if self.captures else []
        if self.robot_states:
            times.append(self.robot_states[0].t_s)
        return min(times) if times else 0.0


def load_replay(path: str | Path, camera_ids: Sequence[str] = ()) -> ReplayData:
    """The recording at ``path`` as :class:`ReplayData` (:class:`DataFileError` if unusable).

    ``camera_ids``: the cameras to play as, the primary first (the cell config's cameras
    perception uses). A recording camera of the same id plays as it; if the recording
    lacks one of them, its cameras are taken in their order (a note says so). Empty:
    every camera of the recording.
    """
    from flexfence.sensors.mcap_recording import read_mcap

    path = Path(path)
    if path.suffix != ".mcap":
        raise DataFileError(f"{path}: a replay needs an MCAP recording (.mcap)")
    contents = read_mcap(path)
    recorded = {cid: frames for cid, frames in contents.frames.items() if frames}
    if recorded:
        cameras = dict(contents.cameras)
        data = ReplayData(
            cameras=[],
            captures=[],
            robot_states=sorted(contents.robot_states, key=lambda s: s.t_s),
            results=contents.results,
            fused=contents.fused,
            commands=contents.commands,
        )
        _assign(path, cameras, recorded, camera_ids, data, by_seq=True)
        return data
    foxglove = _read_foxglove_depth(path)
    if not foxglove[1]:
        raise DataFileError(
            f"{path}: no camera frames: neither flexfence frames (/CAMERA/distance) nor "
            "foxglove.RawImage depth images (16UC1, mono16 or 32FC1) with a "
            "foxglove.CameraCalibration"
        )
    data = ReplayData(cameras=[], captures=[], source="foxglove")
    data.notes.append(
        f"{path}: depth images of another tool: z-depth converted to radial distance through "
        "the recorded intrinsics; no robot states in it"
    )
    _assign(path, foxglove[0], foxglove[1], camera_ids, data, by_seq=False)
    return data


def _assign(
    path: Path,
    cameras: dict[str, CameraModel],
    frames: dict[str, list[Frame]],
    camera_ids: Sequence[str],
    data: ReplayData,
    *,
    by_seq: bool,
) -> None:
    """Pick and rename the recorded cameras and group their frames into captures."""
    available = [cid for cid in cameras if cid in frames]
    wanted = list(camera_ids) or available
    if all(cid in available for cid in wanted):
        pairs = [(cid, cid) for cid in wanted]
    elif len(available) >= len(wanted):
        pairs = list(zip(available, wanted, strict=False))
        data.notes.append(
            "recording cameras play as the cell's: "
            + ", ".join(f"{src} as {dst}" for src, dst in pairs)
        )
    else:
        raise DataFileError(
            f"{path}: the cell perceives with cameras {', '.join(wanted)}; the recording has "
            f"frames of {', '.join(available) or 'none'}"
        )
    data.cameras = [dataclasses.replace(cameras[src], camera_id=dst) for src, dst in pairs]
    per_camera = [
        [f if src == dst else dataclasses.replace(f, camera_id=dst) for f in frames[src]]
        for src, dst in pairs
    ]
    primary, others = per_camera[0], per_camera[1:]
    if not others:
        data.captures = list(primary)
        return
    if by_seq:  # the recorder writes each capture's frames with one seq
        keyed = [{f.seq: f for f in frames_k} for frames_k in others]
        captures = []
        for frame in primary:
            companions = [k.get(frame.seq) for k in keyed]
            if any(c is None for c in companions):
                raise DataFileError(
                    f"{path}: capture {frame.seq} of {pairs[0][0]} lacks the frames of the "
                    "other cameras"
                )
            captures.append(
                dataclasses.replace(frame, companions=tuple(c for c in companions if c))
            )
        data.captures = captures
        return
    n = min(len(f) for f in per_camera)
    if any(len(f) != n for f in per_camera):
        data.notes.append(f"cameras have different frame counts: the first {n} captures play")
    data.captures = [
        dataclasses.replace(primary[i], companions=tuple(o[i] for o in others)) for i in range(n)
    ]


# --- Foxglove depth recordings of other tools ---------------------------------------------

_DEPTH_ENCODINGS: dict[str, tuple[np.dtype[Any], float]] = {
    "16UC1": (np.dtype("<u2"), 1e-3),  # millimetres, 0 = no measurement (ROS REP 118)
    "mono16": (np.dtype("<u2"), 1e-3),
    "32FC1": (np.dtype("<f4"), 1.0),  # metres, NaN / 0 = no measurement
}


def _stamp_s(message: dict[str, Any], log_time_ns: int) -> float:
    stamp = message.get("timestamp")
    if isinstance(stamp, dict) and "sec" in stamp:
        return int(stamp["sec"]) + int(stamp.get("nsec", 0)) * 1e-9
    return log_time_ns * 1e-9


def _calibration_camera(message: dict[str, Any], cid: str, where: str) -> CameraModel:
    try:
        k = [float(v) for v in message["K"]]
        width, height = int(message["width"]), int(message["height"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataFileError(f"{where}: bad foxglove.CameraCalibration: {exc!r}") from None
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0 or width <= 0 or height <= 0:
        raise DataFileError(f"{where}: foxglove.CameraCalibration needs K (9) and a size")
    distortion = [float(v) for v in message.get("D", []) or []]
    if any(abs(v) > 0 for v in distortion):
        log.warning(
            "%s: lens distortion %s is not corrected (pinhole model only)", where, distortion
        )
    # Foxglove (like ROS) puts pixel centres at integer coordinates; flexfence at +0.5.
    return CameraModel(width, height, k[0], k[4], k[2] + 0.5, k[5] + 0.5, cid)


def _read_foxglove_depth(path: Path) -> tuple[dict[str, CameraModel], dict[str, list[Frame]]]:
    """Cameras (by ``frame_id``) and their depth frames from JSON foxglove messages."""
    from mcap.reader import make_reader

    cameras: dict[str, CameraModel] = {}
    images: dict[str, list[tuple[float, NDArray[np.generic], float]]] = {}
    skipped: set[str] = set()
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages():
                name = schema.name if schema else ""
                if name not in ("foxglove.RawImage", "foxglove.CameraCalibration"):
                    continue
                where = f"{path}: {channel.topic}"
                if channel.message_encoding != "json":
                    skipped.add(f"{channel.topic} ({channel.message_encoding})")
                    continue
                body = json.loads(message.data)
                cid = str(body.get("frame_id") or channel.topic.strip("/").split("/")[0])
                if name == "foxglove.CameraCalibration":
                    cameras.setdefault(cid, _calibration_camera(body, cid, where))
                    continue
                encoding = body.get("encoding")
                if encoding not in _DEPTH_ENCODINGS:
                    continue  # colour, infrared, masks: not depth
                dtype, scale = _DEPTH_ENCODINGS[encoding]
                rows, cols, step = int(body["height"]), int(body["width"]), int(body["step"])
                raw = base64.b64decode(body["data"])
                if step < cols * dtype.itemsize or len(raw) < rows * step:
                    raise DataFileError(
                        f"{where}: {rows}x{cols} {encoding} image with step {step} has "
                        f"{len(raw)} bytes"
                    )
                if body.get("is_bigendian") or body.get("isBigEndian"):
                    dtype = dtype.newbyteorder(">")
                buffer = np.frombuffer(raw[: rows * step], np.uint8).reshape(rows, step)
                image = buffer[:, : cols * dtype.itemsize].copy().view(dtype).reshape(rows, cols)
                images.setdefault(cid, []).append((_stamp_s(body, message.log_time), image, scale))
    except DataFileError:
        raise
    except FileNotFoundError:
        raise DataFileError(f"{path}: no such file") from None
    except Exception as exc:  # the mcap library's and the JSON decoder's errors
        raise DataFileError(f"{path}: unreadable foxglove depth recording: {exc!r}") from exc
    if skipped and not images:
        raise DataFileError(
            f"{path}: foxglove messages in an encoding replay does not read: "
            f"{', '.join(sorted(skipped))}; it reads JSON-encoded foxglove.RawImage"
        )
    frames: dict[str, list[Frame]] = {}
    for cid, taken in images.items():
        if cid not in cameras:
            raise DataFileError(
                f"{path}: depth images of {cid!r} without a foxglove.CameraCalibration of "
                "that frame_id (the intrinsics turn z-depth into radial distance)"
            )
        camera = cameras[cid]
        out = []
        for seq, (t_s, image, scale) in enumerate(sorted(taken, key=lambda x: x[0])):
            try:
                distance = depth_to_radial(image, camera, scale_m=scale)
            except ValueError as exc:
                raise DataFileError(f"{path}: {exc}") from None
            out.append(Frame(distance, np.zeros(image.shape, np.uint16), t_s, seq, cid))
        frames[cid] = out
    return cameras, frames


# --- playing it in real time ----------------------------------------------------------------


class ReplayClock:
    """The wall clock (``time.monotonic``) moved onto a recording's time base.

    ``start_at(t_s)`` makes ``now()`` read ``t_s`` at that instant; from then on it runs
    at wall speed. ``sleep`` sleeps wall time.
    """

    def __init__(self, t_s: float = 0.0) -> None:
        self._offset_s = t_s - time.monotonic()

    def start_at(self, t_s: float) -> None:
        self._offset_s = t_s - time.monotonic()

    def now(self) -> float:
        return time.monotonic() + self._offset_s

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


class ReplayCamera(FrameSource):
    """The captures of a :class:`ReplayData`, each returned at its capture time plus
    ``latency_s`` on ``clock`` (the camera's delivery latency) with its companions.

    A capture whose time passed more than ``latency_s`` plus a frame period ago when it is
    read (the process fell behind) is skipped and counted in :attr:`skipped`, as a live
    camera's would be. After the last capture :attr:`finished` is set and reading is a
    :class:`DeviceError` (the fence stops: no frames, no motion).
    """

    def __init__(self, data: ReplayData, clock: ReplayClock, *, latency_s: float) -> None:
        if not data.captures:
            raise DataFileError("replay: the recording has no frames")
        self.data = data
        self.clock = clock
        self.latency_s = latency_s
        times = np.array([f.timestamp for f in data.captures])
        steps = np.diff(times)
        self.period_s = float(np.median(steps)) if steps.size else 0.1
        self.finished = threading.Event()
        self.skipped = 0
        self.delivered = 0
        self._index = 0
        self._connected = False

    @property
    def camera(self) -> CameraModel:
        return self.data.cameras[0]

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        captures = self.data.captures
        late_s = self.latency_s + self.period_s
        while (
            self._index < len(captures)
            and self.clock.now() - captures[self._index].timestamp > late_s
        ):
            self._index += 1
            self.skipped += 1
        if self._index >= len(captures):
            self.finished.set()
            raise DeviceError(f"replay: end of the recording after {self.delivered} frames")
        frame = captures[self._index]
        wait = frame.timestamp + self.latency_s - self.clock.now()
        if wait > timeout_s:
            self.clock.sleep(timeout_s)
            raise DeviceError(f"replay: no frame within {timeout_s} s (gap in the recording)")
        self.clock.sleep(wait)
        self._index += 1
        self.delivered += 1
        return frame


@dataclass(frozen=True)
class SentCommand:
    """A command the :class:`RecordedRobot` was sent: ``move`` or ``stop``, at ``t_s``."""

    t_s: float
    kind: str
    T_goal: NDArray[np.float64] | None = None
    mode: MoveMode = "PTP"
    speed_fraction: float = 0.0


def _controller_state(state: RobotState) -> ControllerState:
    phase = "STOPPED" if state.stopped else "MOVING" if state.moving else "IDLE"
    return ControllerState(
        t_s=state.t_s,
        q_rad=np.asarray(state.q_rad, np.float64),
        T_base_tcp=np.asarray(state.T_base_tcp, np.float64),
        tcp_velocity_m_s=np.asarray(state.tcp_velocity_m_s, np.float64),
        tcp_speed_m_s=state.tcp_speed_m_s,
        phase=phase,
        stopped=state.stopped,
        moving=state.moving,
        mode=state.mode,
        error_code=state.error_code,
        external_mode=True,
        enabling=True,
        reduced_speed=False,
    )


class RecordedRobot:
    """The recording's robot as a controller link (module docstring).

    :meth:`read_state` waits for the next recorded state's time on ``clock`` and returns
    it -- every state once, in order, so the link's history (and the velocities it takes
    from it) is the recorded run's. No state due within ``max_wait_s``: a
    :class:`DeviceError`, as a silent controller's (the link reports itself down until
    the states resume); after the last state likewise, for good. ``move`` and ``stop``
    reach no robot: they are kept in :attr:`sent`.
    """

    def __init__(
        self, states: Sequence[RobotState], clock: ReplayClock, *, max_wait_s: float = 0.25
    ) -> None:
        self._states = list(states)
        self.clock = clock
        self.max_wait_s = max_wait_s
        self._index = 0
        self._up = True
        self._lock = threading.Lock()
        self.sent: list[SentCommand] = []

    @property
    def is_connected(self) -> bool:
        """Up until a read found no state due (no connection to lose before that)."""
        return self._up

    @property
    def last_error_code(self) -> p.ErrorCode | None:
        return None

    def read_state(self) -> ControllerState:
        with self._lock:
            if self._index >= len(self._states):
                self._up = False
                raise DeviceError(
                    "replay: no robot state in the recording (give --robot HOST:PORT)"
                    if not self._states
                    else "replay: the recording's robot states have ended"
                )
            state = self._states[self._index]
            wait = state.t_s - self.clock.now()
            if wait > self.max_wait_s:
                self.clock.sleep(self.max_wait_s)
                self._up = False
                raise DeviceError(f"replay: no robot state recorded for {wait:.2f} s")
            self.clock.sleep(wait)
            self._index += 1
            self._up = True
            return _controller_state(state)

    def move(
        self,
        T_goal: ArrayLike | None = None,
        *,
        q_goal_rad: ArrayLike | None = None,
        mode: MoveMode = "PTP",
        speed_fraction: float = 1.0,
        accel_fraction: float | None = None,
    ) -> None:
        goal = None if T_goal is None else np.asarray(T_goal, np.float64)
        self.sent.append(SentCommand(self.clock.now(), "move", goal, mode, speed_fraction))

    def stop(self) -> None:
        self.sent.append(SentCommand(self.clock.now(), "stop"))

    def close(self) -> None:
        """Nothing to close (no connection); for the same calls as a TCP client."""


def same_value(a: Any, b: Any) -> bool:
    """Exact equality of decoded recording values: arrays by dtype, shape and bits (NaN
    equal to NaN), dicts and lists element by element, floats bit for bit."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        if a.dtype.kind == "f":
            return bool(np.array_equal(a, b, equal_nan=True))
        return bool(np.array_equal(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)

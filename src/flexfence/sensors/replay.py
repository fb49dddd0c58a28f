"""Replay a recording (docs/recording-format.md) as a camera source."""

from __future__ import annotations

from pathlib import Path

from flexfence.errors import DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.sensors.base import FrameSource
from flexfence.sensors.recording import Recording, read_recording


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

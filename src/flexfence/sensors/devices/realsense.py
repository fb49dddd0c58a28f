"""Intel RealSense depth cameras (``cameras.type = "realsense"``, extra ``realsense``).

The depth sensor's ``z16`` stream is read through ``pyrealsense2``'s sensor API (the
same calls serve a real device and the SDK's ``software_device``). Each frame's z-depth
(``depth_units`` metres per count, 0 = no measurement) becomes radial distance through
the stream's intrinsics (:func:`~flexfence.sensors.depth.depth_to_radial`); the depth
stream has no amplitude, so the frame's amplitude is zeros (leave
``perception.min_amplitude`` at 0). Not tried on a device (docs/cameras.md).
"""

from __future__ import annotations

import logging
import queue
import time
from typing import Any

import numpy as np

from flexfence.clock import Clock, WallClock
from flexfence.config import CameraConfig
from flexfence.errors import DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.sensors.base import FrameSource
from flexfence.sensors.depth import DeviceFrame, depth_to_radial

log = logging.getLogger(__name__)


def _sdk() -> Any:
    from flexfence.sensors.devices import require_sdk

    return require_sdk("realsense")


def camera_from_intrinsics(intrinsics: Any, camera_id: str) -> CameraModel:
    """A :class:`CameraModel` from ``rs.intrinsics`` (pixel centres at integers there)."""
    return CameraModel(
        int(intrinsics.width),
        int(intrinsics.height),
        float(intrinsics.fx),
        float(intrinsics.fy),
        float(intrinsics.ppx) + 0.5,
        float(intrinsics.ppy) + 0.5,
        camera_id,
    )


class RealSenseSource(FrameSource):
    """The depth stream of one RealSense device as frames of radial distance.

    Parameters
    ----------
    camera_id: the cell's id of the camera.
    width_px, height_px, frame_rate_hz: the depth mode to open (one of the device's).
    serial: the device to open; None: the first one found.
    device: an ``rs.device`` to use instead of looking one up (``rs.software_device``).
    clock: the runtime's clock; frame times are put on it.
    """

    def __init__(
        self,
        camera_id: str,
        *,
        width_px: int,
        height_px: int,
        frame_rate_hz: float,
        serial: str | None = None,
        device: Any = None,
        clock: Clock | None = None,
    ) -> None:
        self.camera_id = camera_id
        self.width_px = width_px
        self.height_px = height_px
        self.frame_rate_hz = frame_rate_hz
        self.wanted_serial = serial
        self.clock: Clock = clock if clock is not None else WallClock()
        self._device = device
        self._sensor: Any = None
        self._queue: Any = None
        self._camera: CameraModel | None = None
        self.serial = ""
        self._seq = 0

    @property
    def camera(self) -> CameraModel:
        if self._camera is None:
            raise DeviceError(f"camera {self.camera_id}: call connect() to open the RealSense")
        return self._camera

    @property
    def is_connected(self) -> bool:
        return self._sensor is not None

    def _find_device(self, rs: Any) -> Any:
        devices = list(rs.context().query_devices())
        if not devices:
            raise DeviceError(f"camera {self.camera_id}: no RealSense device connected")
        for device in devices:
            serial = device.get_info(rs.camera_info.serial_number)
            if self.wanted_serial in (None, serial):
                return device
        found = ", ".join(d.get_info(rs.camera_info.serial_number) for d in devices)
        raise DeviceError(
            f"camera {self.camera_id}: no RealSense with serial {self.wanted_serial}; found {found}"
        )

    def connect(self) -> None:
        rs = _sdk()
        device = self._device if self._device is not None else self._find_device(rs)
        sensors = [s for s in device.query_sensors() if s.is_depth_sensor()]
        if not sensors:
            raise DeviceError(f"camera {self.camera_id}: the RealSense has no depth sensor")
        sensor = sensors[0]
        fps = round(self.frame_rate_hz)
        profiles = [
            p.as_video_stream_profile()
            for p in sensor.get_stream_profiles()
            if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16
        ]
        chosen = [
            p
            for p in profiles
            if (p.width(), p.height(), p.fps()) == (self.width_px, self.height_px, fps)
        ]
        if not chosen:
            modes = sorted({f"{p.width()}x{p.height()}@{p.fps()}" for p in profiles})
            raise DeviceError(
                f"camera {self.camera_id}: the RealSense has no z16 depth mode "
                f"{self.width_px}x{self.height_px}@{fps}; set cameras width_px, height_px, "
                f"frame_rate_hz to one of {', '.join(modes)}"
            )
        profile = chosen[0]
        self.serial = str(device.get_info(rs.camera_info.serial_number))
        self._camera = camera_from_intrinsics(profile.get_intrinsics(), self.camera_id)
        self._queue = rs.frame_queue(2)  # the latest frames only: an old one is no use
        sensor.open(profile)
        sensor.start(self._queue)
        self._sensor = sensor
        self._seq = 0
        log.info("RealSense %s opened: %s", self.serial, profile)

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        try:
            raw = self._queue.wait_for_frame(int(timeout_s * 1000))
        except RuntimeError as exc:  # the SDK's timeout
            raise DeviceError(f"camera {self.camera_id}: no RealSense frame: {exc}") from None
        except queue.Empty:  # pragma: no cover - a queue of another SDK version
            raise DeviceError(f"camera {self.camera_id}: no RealSense frame") from None
        return self.convert(raw)

    def convert(self, raw: Any) -> DeviceFrame:
        """One SDK depth frame as a :class:`DeviceFrame` of radial distance."""
        rs = _sdk()
        depth = raw.as_depth_frame()
        counts = np.asanyarray(depth.get_data()).copy()
        camera = self.camera
        distance = depth_to_radial(counts, camera, scale_m=float(depth.get_units()))
        self._seq += 1
        return DeviceFrame(
            distance=distance,
            amplitude=np.zeros(counts.shape, np.uint16),
            timestamp=self._capture_s(rs, depth),
            seq=self._seq,
            camera_id=self.camera_id,
            camera=camera,
            serial=self.serial,
        )

    def _capture_s(self, rs: Any, depth: Any) -> float:
        """The capture time on the runtime's clock: from the frame's system-time stamp
        (ms since the epoch) where the device gives one, else the arrival time."""
        now = self.clock.now()
        domain = depth.get_frame_timestamp_domain()
        if domain in (rs.timestamp_domain.system_time, rs.timestamp_domain.global_time):
            age_s = time.time() - depth.get_timestamp() / 1000.0
            if 0.0 <= age_s < 1.0:
                return now - age_s
        return now

    def disconnect(self) -> None:
        sensor, self._sensor = self._sensor, None
        if sensor is not None:
            try:
                sensor.stop()
                sensor.close()
            except RuntimeError as exc:
                log.warning("RealSense %s did not close cleanly: %s", self.serial, exc)


def open_source(camera: CameraConfig) -> RealSenseSource:
    """The source of a ``realsense`` camera of the cell config."""
    return RealSenseSource(
        camera.id,
        width_px=camera.width_px,
        height_px=camera.height_px,
        frame_rate_hz=camera.frame_rate_hz,
        serial=camera.serial,
    )

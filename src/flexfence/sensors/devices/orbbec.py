"""Orbbec depth cameras (``cameras.type = "orbbec"``, extra ``orbbec``).

``pyorbbecsdk`` (the vendor's v2 wrapper) delivers the depth stream as ``Y16``: uint16
z-depth in units of the frame's ``get_depth_scale()`` millimetres, 0 where the camera
measured nothing. :func:`convert_orbbec` turns it into radial distance through the
stream's intrinsics; the depth stream has no amplitude, so the frame's amplitude is
zeros. Not tried on a device (docs/cameras.md).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.clock import Clock, WallClock
from flexfence.config import CameraConfig
from flexfence.errors import DeviceError
from flexfence.frames import CameraModel, Frame
from flexfence.sensors.base import FrameSource
from flexfence.sensors.depth import DeviceFrame, depth_to_radial

log = logging.getLogger(__name__)


def convert_orbbec(
    depth: NDArray[np.uint16], camera: CameraModel, depth_scale_mm: float
) -> NDArray[np.float32]:
    """Radial distance float32 (H, W) m, NaN where invalid, from an Orbbec ``Y16`` depth
    image (uint16 (H, W), ``depth_scale_mm`` mm per count, 0 = no measurement)."""
    if depth.dtype != np.uint16:
        raise DeviceError(f"Orbbec depth image of dtype {depth.dtype}: expected uint16 (Y16)")
    return depth_to_radial(depth, camera, scale_m=depth_scale_mm * 1e-3)


def camera_from_intrinsic(intrinsic: Any, camera_id: str) -> CameraModel:
    """A :class:`CameraModel` from ``OBCameraIntrinsic`` (pixel centres at integers)."""
    return CameraModel(
        int(intrinsic.width),
        int(intrinsic.height),
        float(intrinsic.fx),
        float(intrinsic.fy),
        float(intrinsic.cx) + 0.5,
        float(intrinsic.cy) + 0.5,
        camera_id,
    )


class OrbbecSource(FrameSource):
    """The depth stream of one Orbbec device as frames of radial distance."""

    def __init__(
        self,
        camera_id: str,
        *,
        width_px: int,
        height_px: int,
        frame_rate_hz: float,
        serial: str | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.camera_id = camera_id
        self.width_px = width_px
        self.height_px = height_px
        self.frame_rate_hz = frame_rate_hz
        self.wanted_serial = serial
        self.clock: Clock = clock if clock is not None else WallClock()
        self._pipeline: Any = None
        self._camera: CameraModel | None = None
        self.serial = ""
        self._seq = 0

    @property
    def camera(self) -> CameraModel:
        if self._camera is None:
            raise DeviceError(f"camera {self.camera_id}: call connect() to open the Orbbec")
        return self._camera

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    def connect(self) -> None:
        from flexfence.sensors.devices import require_sdk

        ob = require_sdk("orbbec")
        devices = ob.Context().query_devices()
        if devices.get_count() == 0:
            raise DeviceError(f"camera {self.camera_id}: no Orbbec device connected")
        try:
            device = (
                devices.get_device_by_index(0)
                if self.wanted_serial is None
                else devices.get_device_by_serial_number(self.wanted_serial)
            )
            pipeline = ob.Pipeline(device)
            profiles = pipeline.get_stream_profile_list(ob.OBSensorType.DEPTH_SENSOR)
            profile = profiles.get_video_stream_profile(
                self.width_px, self.height_px, ob.OBFormat.Y16, round(self.frame_rate_hz)
            )
            config = ob.Config()
            config.enable_stream(profile)
            pipeline.start(config)
        except Exception as exc:  # the SDK raises its own OBError
            raise DeviceError(f"camera {self.camera_id}: Orbbec not opened: {exc}") from None
        self.serial = str(device.get_device_info().get_serial_number())
        self._camera = camera_from_intrinsic(profile.get_intrinsic(), self.camera_id)
        self._pipeline = pipeline
        self._seq = 0

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        frames = self._pipeline.wait_for_frames(int(timeout_s * 1000))
        depth = None if frames is None else frames.get_depth_frame()
        if depth is None:
            raise DeviceError(
                f"camera {self.camera_id}: no Orbbec depth frame within {timeout_s} s"
            )
        counts = np.frombuffer(depth.get_data(), np.uint16).reshape(
            depth.get_height(), depth.get_width()
        )
        distance = convert_orbbec(counts, self.camera, float(depth.get_depth_scale()))
        self._seq += 1
        return DeviceFrame(
            distance,
            np.zeros(counts.shape, np.uint16),
            self.clock.now(),
            self._seq,
            self.camera_id,
            camera=self.camera,
            serial=self.serial,
        )

    def disconnect(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()


def open_source(camera: CameraConfig) -> OrbbecSource:
    """The source of an ``orbbec`` camera of the cell config."""
    return OrbbecSource(
        camera.id,
        width_px=camera.width_px,
        height_px=camera.height_px,
        frame_rate_hz=camera.frame_rate_hz,
        serial=camera.serial,
    )

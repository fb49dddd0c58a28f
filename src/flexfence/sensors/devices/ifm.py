"""ifm O3R / O3D time-of-flight cameras (``cameras.type = "ifm"``, extra ``ifm``).

These are PMD ToF cameras like the thesis's: the device's ``RADIAL_DISTANCE_IMAGE`` is
already the radial distance perception expects (no z-to-radial conversion), and its
``NORM_AMPLITUDE_IMAGE`` is the amplitude. From the ifm3d documentation:

* distance: float32 metres (O3R; O3D with float images) or uint16 millimetres (O3D by
  default); an invalid pixel is 0;
* confidence: bit 0 set marks an invalid pixel (the other bits say why);
* amplitude: float32 or uint16, 0 for an invalid pixel.

:func:`convert_ifm` is that conversion; :class:`IfmSource` reads the buffers with
``ifm3dpy``'s ``FrameGrabber``. Not tried on a device (docs/cameras.md).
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
from flexfence.sensors.depth import DeviceFrame, amplitude_u16, depth_to_radial

log = logging.getLogger(__name__)

CONFIDENCE_INVALID_BIT = 0x1
"""Bit 0 of an ifm confidence pixel: the pixel is invalid (ifm3d, confidence bits)."""


def convert_ifm(
    distance: NDArray[np.generic],
    camera: CameraModel,
    *,
    amplitude: NDArray[np.generic] | None = None,
    confidence: NDArray[np.integer] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.uint16]]:
    """Radial distance float32 (H, W) m, NaN where invalid, and amplitude uint16 (H, W)
    from an ifm distance image (float32 m or uint16 mm), its amplitude and confidence."""
    if distance.dtype == np.uint16:
        scale = 1e-3
    elif distance.dtype.kind == "f":
        scale = 1.0
    else:
        raise DeviceError(
            f"ifm distance image of dtype {distance.dtype}: expected float32 or uint16"
        )
    radial = depth_to_radial(distance, camera, scale_m=scale, z_depth=False)
    if confidence is not None:
        if confidence.shape != radial.shape:
            raise DeviceError(f"ifm confidence {confidence.shape} does not match {radial.shape}")
        radial[(confidence.astype(np.int64) & CONFIDENCE_INVALID_BIT) != 0] = np.nan
    return radial, amplitude_u16(amplitude, radial.shape)


def camera_from_intrinsic_calib(
    values: NDArray[np.floating], width: int, height: int, cid: str
) -> CameraModel:
    """A :class:`CameraModel` from ifm's ``INTRINSIC_CALIB`` buffer (model id, then fx, fy,
    mx, my, ...; the pinhole part only)."""
    flat = np.asarray(values, np.float64).reshape(-1)
    if flat.size < 5:
        raise DeviceError(f"camera {cid}: ifm intrinsic calibration too short ({flat.size} values)")
    fx, fy, mx, my = (float(v) for v in flat[1:5])
    return CameraModel(width, height, fx, fy, mx, my, cid)


class IfmSource(FrameSource):
    """One ifm 3D camera (an O3R head on a port of its VPU, or an O3D) as frames.

    ``address``: the device's IP address (config ``serial``; None: ifm3d's default);
    ``port``: the O3R head's port (``port2`` etc.), None for an O3D.
    """

    def __init__(
        self,
        camera_id: str,
        *,
        address: str | None = None,
        port: str | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.camera_id = camera_id
        self.address = address
        self.port = port
        self.clock: Clock = clock if clock is not None else WallClock()
        self._grabber: Any = None
        self._camera: CameraModel | None = None
        self.serial = ""
        self._seq = 0

    @property
    def camera(self) -> CameraModel:
        if self._camera is None:
            raise DeviceError(f"camera {self.camera_id}: call connect() to open the ifm camera")
        return self._camera

    @property
    def is_connected(self) -> bool:
        return self._grabber is not None

    def connect(self) -> None:
        from flexfence.sensors.devices import require_sdk

        require_sdk("ifm")
        from ifm3dpy.device import O3D, O3R
        from ifm3dpy.framegrabber import FrameGrabber, buffer_id

        args = () if self.address is None else (self.address,)
        try:
            if self.port is not None:
                device = O3R(*args)
                grabber = FrameGrabber(device, pcic_port=device.port(self.port).pcic_port)
            else:
                device = O3D(*args)
                grabber = FrameGrabber(device)
            grabber.start(
                [
                    buffer_id.RADIAL_DISTANCE_IMAGE,
                    buffer_id.NORM_AMPLITUDE_IMAGE,
                    buffer_id.CONFIDENCE_IMAGE,
                    buffer_id.INTRINSIC_CALIB,
                ]
            )
        except RuntimeError as exc:  # ifm3dpy's errors (no device, wrong port)
            raise DeviceError(f"camera {self.camera_id}: ifm camera not reachable: {exc}") from None
        self._grabber = grabber
        self.serial = self.address or "default"
        self._seq = 0
        self._camera = None

    def read(self, timeout_s: float = 1.0) -> Frame:
        self._require_connected()
        from ifm3dpy.framegrabber import buffer_id

        ok, raw = self._grabber.wait_for_frame().wait_for(int(timeout_s * 1000))
        if not ok:
            raise DeviceError(f"camera {self.camera_id}: no ifm frame within {timeout_s} s")
        distance = np.asarray(raw.get_buffer(buffer_id.RADIAL_DISTANCE_IMAGE))
        height, width = distance.shape
        if self._camera is None:
            self._camera = camera_from_intrinsic_calib(
                np.asarray(raw.get_buffer(buffer_id.INTRINSIC_CALIB)), width, height, self.camera_id
            )
        radial, amplitude = convert_ifm(
            distance,
            self._camera,
            amplitude=np.asarray(raw.get_buffer(buffer_id.NORM_AMPLITUDE_IMAGE)),
            confidence=np.asarray(raw.get_buffer(buffer_id.CONFIDENCE_IMAGE)),
        )
        self._seq += 1
        return DeviceFrame(
            radial,
            amplitude,
            self.clock.now(),
            self._seq,
            self.camera_id,
            camera=self._camera,
            serial=self.serial,
        )

    def disconnect(self) -> None:
        grabber, self._grabber = self._grabber, None
        if grabber is not None:
            grabber.stop()


def open_source(camera: CameraConfig) -> IfmSource:
    """The source of an ``ifm`` camera of the cell config. ``serial``: ``"IP"`` for an O3D,
    ``"IP/PORT"`` for an O3R head (``192.168.0.69/port2``); unset, an O3D at ifm3d's
    default address."""
    if camera.serial is not None and "/" in camera.serial:
        address, port = camera.serial.split("/", 1)
        return IfmSource(camera.id, address=address or None, port=port)
    return IfmSource(camera.id, address=camera.serial)

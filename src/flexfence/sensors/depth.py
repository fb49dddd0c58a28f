"""Depth images of other cameras turned into the radial distance perception expects.

A ToF camera of the thesis's kind measures the radial distance along each pixel's ray
(``flexfence.frames``); most depth cameras and the ROS/Foxglove depth-image convention
give the z-depth along the optical axis instead. Through the pinhole intrinsics the two
differ by the length of the pixel's ray at unit z::

    r = z * sqrt(1 + ((col + 0.5 - cx) / fx)^2 + ((row + 0.5 - cy) / fy)^2)

Invalid pixels become NaN: the device's invalid codes (0 for most 16-bit depth images),
non-finite values and non-positive depths.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flexfence.frames import CameraModel, Frame


def ray_scale(camera: CameraModel) -> NDArray[np.float64]:
    """float64 (H, W): radial distance per metre of z-depth for each pixel (>= 1)."""
    cols = (np.arange(camera.width_px) + 0.5 - camera.cx) / camera.fx
    rows = (np.arange(camera.height_px) + 0.5 - camera.cy) / camera.fy
    return np.sqrt(1.0 + cols[None, :] ** 2 + rows[:, None] ** 2)


def depth_to_radial(
    depth: NDArray[np.generic],
    camera: CameraModel,
    *,
    scale_m: float = 1.0,
    invalid: Iterable[float] = (0,),
    z_depth: bool = True,
) -> NDArray[np.float32]:
    """Radial distance float32 (H, W), metres, NaN where invalid.

    ``depth``: the device's image (H, W) in units of ``scale_m`` metres (1e-3 for a
    16-bit millimetre image); ``invalid``: raw codes that mean "no measurement";
    ``z_depth``: the values are z-depth (False: already radial, only scaled).
    """
    if depth.shape != (camera.height_px, camera.width_px):
        raise ValueError(
            f"depth image {depth.shape} does not match camera {camera.camera_id!r} "
            f"({camera.height_px}, {camera.width_px})"
        )
    raw = np.asarray(depth)
    bad = ~np.isfinite(raw.astype(np.float64))
    for code in invalid:
        bad |= raw == code
    metres = raw.astype(np.float64) * scale_m
    bad |= ~(metres > 0.0)
    if z_depth:
        metres = metres * ray_scale(camera)
    out = metres.astype(np.float32)
    out[bad] = np.nan
    return out


def amplitude_u16(
    amplitude: NDArray[np.generic] | None, shape: tuple[int, int]
) -> NDArray[np.uint16]:
    """uint16 (H, W) amplitude: the device's image clipped to 0..65535, zeros without one."""
    if amplitude is None:
        return np.zeros(shape, np.uint16)
    values = np.nan_to_num(np.asarray(amplitude, dtype=np.float64), nan=0.0, posinf=65535.0)
    if values.shape != shape:
        raise ValueError(f"amplitude image {values.shape} does not match the depth {shape}")
    return np.clip(np.rint(values), 0, 65535).astype(np.uint16)


@dataclass(frozen=True, eq=False)
class DeviceFrame(Frame):
    """A :class:`~flexfence.frames.Frame` of a real device with the device's own data.

    ``camera``: the intrinsics the distance was computed with (from the device);
    ``serial``: the device's serial number.
    """

    camera: CameraModel | None = None
    serial: str = ""

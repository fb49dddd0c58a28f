"""Frames from a ToF camera and the camera's geometric model (ARCHITECTURE.md, Core types).

The camera frame is the optical one: x to the right in the image (growing
column), y down (growing row), z along the optical axis. A ToF camera measures
*radial* distance along each pixel's ray, not depth along z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class Frame:
    """One capture of one camera.

    Attributes
    ----------
    distance:
        float32 (H, W), radial distance in metres; NaN where invalid.
    amplitude:
        uint16 (H, W), returned signal amplitude in counts.
    timestamp:
        Capture time in seconds (the capturing clock's time).
    seq:
        Frame sequence number of this camera.
    camera_id:
        Id of the camera that captured it.
    companions:
        The frames of the cell's other cameras taken at the same capture (one
        trigger), for fused perception (``flexfence.perception.fusion``); empty
        with one camera.
    """

    distance: NDArray[np.float32]
    amplitude: NDArray[np.uint16]
    timestamp: float
    seq: int = 0
    camera_id: str = "cam0"
    companions: tuple[Frame, ...] = ()

    def __post_init__(self) -> None:
        if self.distance.ndim != 2 or self.distance.dtype != np.float32:
            raise ValueError(
                f"distance must be float32 (H, W), got {self.distance.dtype} {self.distance.shape}"
            )
        if self.amplitude.shape != self.distance.shape or self.amplitude.dtype != np.uint16:
            raise ValueError(
                f"amplitude must be uint16 {self.distance.shape}, "
                f"got {self.amplitude.dtype} {self.amplitude.shape}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.distance.shape[0]), int(self.distance.shape[1]))


@dataclass(frozen=True)
class CameraModel:
    """Pinhole model of a ToF camera: resolution and intrinsics (pixels).

    Pixel ``(row, col)`` looks through its centre ``(col + 0.5, row + 0.5)``.

    >>> cam = CameraModel.from_fov(176, 144, 47.5, 39.6)
    >>> ray = cam.unit_rays[72, 88]          # the pixel just right/below the centre
    >>> bool(ray[2] > 0.9999)
    True
    >>> d = np.full((144, 176), 2.0, np.float32)
    >>> float(np.linalg.norm(cam.to_points(d)[0, 0]))  # radial distance is kept
    2.0
    """

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_id: str = field(default="cam0", compare=False)

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"resolution must be positive, got {self.width_px}x{self.height_px}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(
        cls,
        width_px: int,
        height_px: int,
        hfov_deg: float,
        vfov_deg: float,
        camera_id: str = "cam0",
    ) -> CameraModel:
        """Intrinsics from the full horizontal and vertical field of view in degrees."""
        if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180):
            raise ValueError(f"field of view must lie in (0, 180) deg, got {hfov_deg}, {vfov_deg}")
        fx = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        fy = (height_px / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(width_px, height_px, fx, fy, width_px / 2.0, height_px / 2.0, camera_id)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(rows, cols)``."""
        return (self.height_px, self.width_px)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Full horizontal and vertical field of view in degrees (centred principal point)."""
        return (
            math.degrees(2 * math.atan(self.width_px / 2.0 / self.fx)),
            math.degrees(2 * math.atan(self.height_px / 2.0 / self.fy)),
        )

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    @cached_property
    def unit_rays(self) -> NDArray[np.float64]:
        """float64 (H, W, 3): unit ray of every pixel in the camera frame."""
        cols = (np.arange(self.width_px) + 0.5 - self.cx) / self.fx
        rows = (np.arange(self.height_px) + 0.5 - self.cy) / self.fy
        x, y = np.meshgrid(cols, rows)
        rays = np.stack([x, y, np.ones_like(x)], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        rays.setflags(write=False)
        return rays

    def check_image(self, image: NDArray[np.generic], name: str = "image") -> None:
        """Raise ``ValueError`` unless ``image`` has this camera's (H, W) shape."""
        if image.shape[:2] != self.shape:
            raise ValueError(f"{name} must have shape {self.shape}, got {image.shape}")

    def to_points(self, distance_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Points (H, W, 3) in metres in the camera frame from radial distance (H, W).

        NaN distances give NaN points.
        """
        self.check_image(distance_m, "distance")
        return self.unit_rays * np.asarray(distance_m, dtype=np.float64)[..., None]

    def to_distance(self, points_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Radial distance (...) in metres of camera-frame points (..., 3)."""
        return np.linalg.norm(np.asarray(points_m, dtype=np.float64), axis=-1)

    def project(self, points_m: NDArray[np.floating]) -> NDArray[np.float64]:
        """Pixel coordinates ``(row, col)`` (..., 2) of camera-frame points (..., 3), float.

        Integer part is the pixel index; points behind the camera give NaN.
        """
        p = np.asarray(points_m, dtype=np.float64)
        z = np.where(p[..., 2] > 1e-9, p[..., 2], np.nan)
        col = p[..., 0] / z * self.fx + self.cx
        row = p[..., 1] / z * self.fy + self.cy
        return np.stack([row, col], axis=-1)

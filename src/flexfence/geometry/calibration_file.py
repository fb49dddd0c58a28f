"""The calibration file: marker observations and the camera-to-robot transform (Thesis 4.3.5).

Thesis 4.3.5: "the voxel data acquired in this part can be stored to disk and
retrieved later ... Only the voxel positions have to be stored, the
transformation matrix can be easily recomputed after the retrieval". So the
file keeps the point pairs, and :func:`load_calibration` solves the transform
again from them; the stored matrix is there for people reading the file and
must agree with the recomputed one.

The file is JSON (UTF-8), written atomically (temporary file, then
``os.replace``), with a format version, the camera's id and resolution, the
creation time and a sha256 checksum over everything else (ARCHITECTURE.md,
Persistence). A file for another camera or resolution is refused with
:class:`flexfence.errors.DataFileError`, never used silently.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.errors import CalibrationError, DataFileError
from flexfence.frames import CameraModel
from flexfence.geometry.transforms import (
    RigidFit,
    least_squares_transform,
    three_point_transform,
)
from flexfence.persistence import atomic_open

FORMAT_VERSION = 1
KIND = "flexfence.calibration"
FloatArray = NDArray[np.float64]

_SOLVERS = {"three-point": three_point_transform, "least-squares": least_squares_transform}
_TRANSFORM_TOLERANCE = 1e-6  # stored vs recomputed matrix entries (m and rotation entries)


@dataclass(frozen=True)
class CalibrationRecord:
    """What a calibration measured and what the runtime needs from it.

    Attributes
    ----------
    camera_id, width_px, height_px:
        The camera it belongs to.
    method:
        Solver of the transform: ``"three-point"`` (Thesis 5.5.2) or ``"least-squares"`` (7.2).
    points_camera_m, points_robot_m:
        float64 (N, 3), the marker centres in the camera and robot frame, metres.
    pixels_rc:
        float64 (N, 2), the sub-pixel ``(row, col)`` each marker was measured at.
    marker_radius_m:
        Radius of the ball markers, metres (added along the view, see ``geometry.markers``).
    n_frames:
        Frames whose per-pixel median gave each camera point (Thesis 4.3.5).
    base_centre_rc, base_radius_px:
        The robot base in the image (Thesis 5.2.3): centre ``(row, col)`` and radius, pixels.
    created_s:
        Creation time, seconds since the Unix epoch.
    """

    camera_id: str
    width_px: int
    height_px: int
    method: str
    points_camera_m: FloatArray
    points_robot_m: FloatArray
    pixels_rc: FloatArray
    marker_radius_m: float
    n_frames: int
    base_centre_rc: tuple[float, float]
    base_radius_px: float
    created_s: float = field(default_factory=time.time)

    def __post_init__(self) -> None:
        if self.method not in _SOLVERS:
            raise ValueError(f"method must be one of {sorted(_SOLVERS)}, got {self.method!r}")
        n = np.shape(self.points_camera_m)[0] if np.ndim(self.points_camera_m) == 2 else -1
        if (
            np.shape(self.points_camera_m) != (n, 3)
            or np.shape(self.points_robot_m) != (n, 3)
            or np.shape(self.pixels_rc) != (n, 2)
        ):
            raise ValueError(
                "points_camera_m, points_robot_m must be (N, 3) and pixels_rc (N, 2), got "
                f"{np.shape(self.points_camera_m)}, {np.shape(self.points_robot_m)}, "
                f"{np.shape(self.pixels_rc)}"
            )

    @property
    def fit(self) -> RigidFit:
        """The transform solved from the stored points (Thesis 4.3.5: recomputed, not stored)."""
        return _SOLVERS[self.method](self.points_camera_m, self.points_robot_m)

    @property
    def T_robot_camera(self) -> FloatArray:
        """float64 (4, 4): camera-frame points (m) into the robot base frame."""
        return self.fit.T_robot_camera

    def check_camera(self, camera: CameraModel, source: str = "calibration") -> None:
        """Raise ``DataFileError`` unless this calibration belongs to ``camera``."""
        if (self.height_px, self.width_px) != camera.shape:
            raise DataFileError(
                f"{source}: calibrated at {self.width_px}x{self.height_px} px, but camera "
                f"'{camera.camera_id}' is {camera.width_px}x{camera.height_px} px; "
                "run `flexfence calibrate` for this camera"
            )
        if self.camera_id != camera.camera_id:
            raise DataFileError(
                f"{source}: belongs to camera '{self.camera_id}', not '{camera.camera_id}'; "
                "run `flexfence calibrate` for this camera or load the right file"
            )


def _payload(record: CalibrationRecord) -> dict[str, Any]:
    return {
        "kind": KIND,
        "format_version": FORMAT_VERSION,
        "camera_id": record.camera_id,
        "width_px": int(record.width_px),
        "height_px": int(record.height_px),
        "created_s": float(record.created_s),
        "method": record.method,
        "marker_radius_m": float(record.marker_radius_m),
        "n_frames": int(record.n_frames),
        "points_camera_m": np.asarray(record.points_camera_m, dtype=float).tolist(),
        "points_robot_m": np.asarray(record.points_robot_m, dtype=float).tolist(),
        "pixels_rc": np.asarray(record.pixels_rc, dtype=float).tolist(),
        "base_centre_rc": [float(v) for v in record.base_centre_rc],
        "base_radius_px": float(record.base_radius_px),
        "T_robot_camera": record.T_robot_camera.tolist(),
    }


def _checksum(payload: dict[str, Any]) -> str:
    canonical = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def save_calibration(record: CalibrationRecord, path: str | Path) -> Path:
    """Write ``record`` to ``path`` (JSON) atomically: temporary file, then ``os.replace``.

    Raises
    ------
    CalibrationError
        The stored points do not give a transform (degenerate).
    """
    path = Path(path)
    payload = _payload(record)
    document = dict(payload, sha256=_checksum(payload))
    text = json.dumps(document, indent=2, sort_keys=True) + "\n"
    with atomic_open(path, "w") as handle:
        handle.write(text)
    return path


def load_calibration(path: str | Path, camera: CameraModel | None = None) -> CalibrationRecord:
    """Read a calibration file, verify it, recompute its transform, and (given) match ``camera``.

    Raises
    ------
    DataFileError
        Missing, unreadable, not a calibration file, wrong version, corrupt
        (checksum), inconsistent (stored and recomputed transform differ, or
        the points are degenerate), or made for another camera or resolution.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise DataFileError(
            f"{path}: calibration file not found; run `flexfence calibrate`"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(f"{path}: not a readable calibration file: {exc}") from exc
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataFileError(
            f"{path}: not valid JSON at line {exc.lineno}, column {exc.colno} "
            f"(byte {exc.pos}): {exc.msg}; run `flexfence calibrate` again"
        ) from exc
    if not isinstance(document, dict) or document.get("kind") != KIND:
        raise DataFileError(f"{path}: not a flexfence calibration file (kind != {KIND!r})")
    version = document.get("format_version")
    if version != FORMAT_VERSION:
        raise DataFileError(
            f"{path}: calibration format version {version!r}, this flexfence reads "
            f"version {FORMAT_VERSION}; run `flexfence calibrate` again"
        )
    stored = document.pop("sha256", None)
    if stored != _checksum(document):
        raise DataFileError(
            f"{path}: checksum mismatch, the file is corrupt or was edited; "
            "run `flexfence calibrate` again"
        )
    try:
        record = CalibrationRecord(
            camera_id=str(document["camera_id"]),
            width_px=int(document["width_px"]),
            height_px=int(document["height_px"]),
            method=str(document["method"]),
            points_camera_m=np.asarray(document["points_camera_m"], dtype=np.float64),
            points_robot_m=np.asarray(document["points_robot_m"], dtype=np.float64),
            pixels_rc=np.asarray(document["pixels_rc"], dtype=np.float64).reshape(-1, 2),
            marker_radius_m=float(document["marker_radius_m"]),
            n_frames=int(document["n_frames"]),
            base_centre_rc=(
                float(document["base_centre_rc"][0]),
                float(document["base_centre_rc"][1]),
            ),
            base_radius_px=float(document["base_radius_px"]),
            created_s=float(document["created_s"]),
        )
        stored_T = np.asarray(document["T_robot_camera"], dtype=np.float64)
        recomputed = record.T_robot_camera
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise DataFileError(f"{path}: inconsistent calibration file: {exc!r}") from exc
    except CalibrationError as exc:
        raise DataFileError(f"{path}: the stored points give no transform: {exc}") from exc
    if stored_T.shape != (4, 4) or not np.allclose(
        stored_T, recomputed, atol=_TRANSFORM_TOLERANCE, rtol=0.0
    ):
        raise DataFileError(
            f"{path}: the stored transform does not match the one recomputed from its points; "
            "run `flexfence calibrate` again"
        )
    if camera is not None:
        record.check_camera(camera, str(path))
    return record

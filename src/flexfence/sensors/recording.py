"""The interchange format for recorded frames (docs/recording-format.md).

One ``.npz`` file per camera run:

``distance``   float32 [N, H, W], metres, NaN = invalid
``amplitude``  uint16 [N, H, W]
``timestamp``  float64 [N], seconds
``labels``     optional integer [N, H, W], ground truth (simulation only)
``fov_deg``    float64 [2], horizontal and vertical field of view, or
``intrinsics`` float64 [4], fx, fy, cx, cy in pixels
``camera_id``  optional str
``robot_joints_rad``    optional float64 [N, 6], robot joints at each capture time (simulation)
``truth_separation_m``  optional float32 [N, P], person-robot capsule distance (simulation)
``truth_contact``       optional bool [N, P], person touches the robot (simulation)

Readers accept files from other sources: no labels, no ground truth, only ``fov_deg``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.errors import DataFileError
from flexfence.frames import CameraModel, Frame
from flexfence.persistence import atomic_open, load_npz

FORMAT = "flexfence-recording/1"


@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded run of one camera; arrays as in the module docstring."""

    distance: NDArray[np.float32]
    amplitude: NDArray[np.uint16]
    timestamp: NDArray[np.float64]
    camera: CameraModel
    labels: NDArray[np.integer] | None = None
    label_names: dict[int, str] | None = None
    robot_joints_rad: NDArray[np.float64] | None = None
    truth_separation_m: NDArray[np.float32] | None = None
    truth_contact: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        n, h, w = self.distance.shape
        if (h, w) != self.camera.shape:
            raise ValueError(f"frames are {h}x{w} but the camera model is {self.camera.shape}")
        if self.amplitude.shape != self.distance.shape:
            raise ValueError(
                f"amplitude shape {self.amplitude.shape} != distance shape {self.distance.shape}"
            )
        if self.timestamp.shape != (n,):
            raise ValueError(f"timestamp must have shape ({n},), got {self.timestamp.shape}")
        if self.labels is not None and self.labels.shape != self.distance.shape:
            raise ValueError(f"labels shape {self.labels.shape} != {self.distance.shape}")
        problem = _truth_problem(
            n, self.robot_joints_rad, self.truth_separation_m, self.truth_contact
        )
        if problem is not None:
            raise ValueError(problem)

    def __len__(self) -> int:
        return int(self.distance.shape[0])

    def frame(self, index: int) -> Frame:
        return Frame(
            self.distance[index],
            self.amplitude[index],
            float(self.timestamp[index]),
            index,
            self.camera.camera_id,
        )

    def frames(self) -> Iterator[Frame]:
        for index in range(len(self)):
            yield self.frame(index)


def write_recording(path: str | Path, recording: Recording) -> Path:
    """Write ``recording`` to ``path`` (.npz, compressed), atomically (temp file + rename)."""
    path = Path(path)
    arrays: dict[str, NDArray[np.generic]] = {
        "format": np.array(FORMAT),
        "distance": recording.distance.astype(np.float32, copy=False),
        "amplitude": recording.amplitude.astype(np.uint16, copy=False),
        "timestamp": recording.timestamp.astype(np.float64, copy=False),
        "intrinsics": np.array(recording.camera.intrinsics, dtype=np.float64),
        "fov_deg": np.array(recording.camera.fov_deg, dtype=np.float64),
        "camera_id": np.array(recording.camera.camera_id),
    }
    if recording.labels is not None:
        arrays["labels"] = recording.labels
    if recording.label_names is not None:
        arrays["label_names"] = np.array(json.dumps(recording.label_names))
    if recording.robot_joints_rad is not None:
        arrays["robot_joints_rad"] = recording.robot_joints_rad.astype(np.float64, copy=False)
    if recording.truth_separation_m is not None:
        arrays["truth_separation_m"] = recording.truth_separation_m.astype(np.float32, copy=False)
    if recording.truth_contact is not None:
        arrays["truth_contact"] = recording.truth_contact.astype(bool, copy=False)
    return write_npz_atomic(path, arrays)


def _truth_problem(
    n: int,
    joints: NDArray[np.generic] | None,
    separation: NDArray[np.generic] | None,
    contact: NDArray[np.generic] | None,
) -> str | None:
    """What is wrong with the ground-truth arrays of an N-frame recording (None: fine)."""
    if joints is not None and (
        joints.shape != (n, 6) or not np.issubdtype(joints.dtype, np.floating)
    ):
        return f"'robot_joints_rad' must be float [{n}, 6], got {joints.dtype} {joints.shape}"
    if (separation is None) != (contact is None):
        return "'truth_separation_m' and 'truth_contact' come together"
    if separation is not None and contact is not None:
        if separation.ndim != 2 or separation.shape[0] != n:
            return f"'truth_separation_m' must be float [{n}, P], got {separation.shape}"
        if not np.issubdtype(separation.dtype, np.floating):
            return f"'truth_separation_m' must be float, got {separation.dtype}"
        if contact.shape != separation.shape or contact.dtype != np.bool_:
            return (
                f"'truth_contact' must be bool {separation.shape}, got {contact.dtype} "
                f"{contact.shape}"
            )
    return None


def write_npz_atomic(path: str | Path, arrays: dict[str, NDArray[np.generic]]) -> Path:
    """Write arrays to a compressed ``.npz`` atomically: a temporary file, then a rename."""
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)  # type: ignore[arg-type]
    return Path(path)


def _require(data: dict[str, Any], key: str, path: Path) -> Any:
    if key not in data:
        raise DataFileError(f"{path}: missing array {key!r} (has {sorted(data)})")
    return data[key]


def read_recording(path: str | Path) -> Recording:
    """Read a recording; any malformed content raises :class:`DataFileError` naming the key.

    The file is read with :func:`flexfence.persistence.load_npz`: no pickled data,
    at most :data:`~flexfence.persistence.MAX_NPZ_BYTES` decompressed.
    """
    path = Path(path)
    try:
        data = load_npz(path, ".npz recording")
    except FileNotFoundError as exc:
        raise DataFileError(f"{path}: no such file") from exc
    try:
        # A value that does not fit its type (a cast that overflows) is an error too.
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            return _recording_from(data, path)
    except (ValueError, TypeError, OverflowError, FloatingPointError) as exc:
        # what the checks below do not name: a value numpy or the camera model refuses
        raise DataFileError(f"{path}: inconsistent recording: {exc}") from exc


def _recording_from(data: dict[str, Any], path: Path) -> Recording:
    """The recording in the arrays of ``path``; every named problem a DataFileError."""
    distance = _require(data, "distance", path)
    if distance.ndim != 3 or not np.issubdtype(distance.dtype, np.floating):
        raise DataFileError(
            f"{path}: 'distance' must be float [N, H, W], got {distance.dtype} {distance.shape}"
        )
    amplitude = _require(data, "amplitude", path)
    if amplitude.shape != distance.shape or not np.issubdtype(amplitude.dtype, np.integer):
        raise DataFileError(
            f"{path}: 'amplitude' must be integer {distance.shape}, "
            f"got {amplitude.dtype} {amplitude.shape}"
        )
    if amplitude.size and (amplitude.min() < 0 or amplitude.max() > 65535):
        raise DataFileError(f"{path}: 'amplitude' values must fit uint16")
    timestamp = _require(data, "timestamp", path).astype(np.float64)
    if timestamp.shape != (distance.shape[0],):
        raise DataFileError(
            f"{path}: 'timestamp' must have shape ({distance.shape[0]},), got {timestamp.shape}"
        )
    if timestamp.size > 1 and np.any(np.diff(timestamp) < 0):
        raise DataFileError(f"{path}: 'timestamp' must not go backwards")
    camera_id = str(data["camera_id"]) if "camera_id" in data else "cam0"
    height, width = int(distance.shape[1]), int(distance.shape[2])
    try:
        if "intrinsics" in data:
            fx, fy, cx, cy = (float(v) for v in data["intrinsics"].reshape(-1))
            camera = CameraModel(width, height, fx, fy, cx, cy, camera_id)
        elif "fov_deg" in data:
            hfov, vfov = (float(v) for v in data["fov_deg"].reshape(-1))
            camera = CameraModel.from_fov(width, height, hfov, vfov, camera_id)
        else:
            raise DataFileError(f"{path}: needs 'fov_deg' (2 values) or 'intrinsics' (4 values)")
    except ValueError as exc:
        raise DataFileError(f"{path}: bad camera model: {exc}") from exc
    labels = None
    if "labels" in data:
        labels = data["labels"]
        if labels.shape != distance.shape or not np.issubdtype(labels.dtype, np.integer):
            raise DataFileError(
                f"{path}: 'labels' must be integer {distance.shape}, "
                f"got {labels.dtype} {labels.shape}"
            )
    label_names = None
    if "label_names" in data:
        try:
            label_names = {int(k): str(v) for k, v in json.loads(str(data["label_names"])).items()}
        except (ValueError, AttributeError) as exc:
            raise DataFileError(f"{path}: 'label_names' is not a JSON object: {exc}") from exc
    truth = {
        key: data[key] if key in data else None
        for key in ("robot_joints_rad", "truth_separation_m", "truth_contact")
    }
    problem = _truth_problem(
        int(distance.shape[0]),
        truth["robot_joints_rad"],
        truth["truth_separation_m"],
        truth["truth_contact"],
    )
    if problem is not None:
        raise DataFileError(f"{path}: {problem}")
    joints = truth["robot_joints_rad"]
    separation = truth["truth_separation_m"]
    return Recording(
        distance.astype(np.float32, copy=False),
        amplitude.astype(np.uint16, copy=False),
        timestamp,
        camera,
        labels,
        label_names,
        None if joints is None else joints.astype(np.float64, copy=False),
        None if separation is None else separation.astype(np.float32, copy=False),
        truth["truth_contact"],
    )

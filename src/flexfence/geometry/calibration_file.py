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

The record also says how far off its transform may be, from its own points
alone (no truth needed): :attr:`CalibrationRecord.predicted_error_m`, the
simultaneous 99.9 % confidence bound of :func:`predicted_error_m` over the work
space, and :meth:`CalibrationRecord.check_tolerance` refuses a calibration
whose bound is above a tolerance. Format version 2 stores the figure (for
readers; it is recomputed on loading and must agree); version 1 files, written
before, load as well and are judged by the same figure recomputed from their
points.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from flexfence.errors import CalibrationError, DataFileError
from flexfence.frames import CameraModel
from flexfence.geometry.transforms import (
    RigidFit,
    least_squares_transform,
    three_point_transform,
)
from flexfence.persistence import atomic_open

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Version 1 has no ``predicted_error_m``; it is recomputed from the points alike."""
KIND = "flexfence.calibration"
FloatArray = NDArray[np.float64]

_SOLVERS = {"three-point": three_point_transform, "least-squares": least_squares_transform}
_TRANSFORM_TOLERANCE = 1e-6  # stored vs recomputed matrix entries (m and rotation entries)
_PREDICTED_TOLERANCE_M = 1e-6  # stored vs recomputed predicted error

WORKSPACE_MIN_M = (-1.5, -1.9, 0.0)
WORKSPACE_MAX_M = (1.8, 1.9, 2.0)
"""The box (robot frame, m) a calibration must map well: the cell's floor inside its walls
(x -1.5..1.8 m, y -1.9..1.9 m) from the floor up to 2 m, where people and the arm are."""

PREDICTION_CONFIDENCE = 0.999
"""Confidence of :func:`predicted_error_m` (simultaneous over the whole work space)."""


def workspace_grid_m(shape: tuple[int, int, int] = (12, 12, 5)) -> FloatArray:
    """float64 (M, 3): a grid over the work-space box :data:`WORKSPACE_MIN_M`..
    :data:`WORKSPACE_MAX_M` (robot frame, m), ``shape`` points along x, y, z, corners included.

    >>> workspace_grid_m((2, 2, 2)).shape, float(workspace_grid_m().max())
    ((8, 3), 2.0)
    """
    axes = [
        np.linspace(lo, hi, n)
        for lo, hi, n in zip(WORKSPACE_MIN_M, WORKSPACE_MAX_M, shape, strict=True)
    ]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def _skew(v: FloatArray) -> FloatArray:
    """(..., 3) -> (..., 3, 3): the matrices of ``w -> v x w``."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def error_factors(points_robot_m: ArrayLike, grid_m: ArrayLike) -> FloatArray:
    """float64 (M,): how much a rigid fit to ``points_robot_m`` (N, 3) can err at each
    point of ``grid_m`` (M, 3), per unit of noise on a point's coordinates.

    To first order a fit's error is a small rotation ``w`` and translation ``t``
    (robot frame); at ``x`` it moves the point by ``t + w x x = A(x) (w, t)``. With
    independent noise of standard deviation ``s`` on every coordinate of every
    point, ``(w, t)`` has covariance ``s^2 (J^T J)^-1``, ``J`` (3N, 6) stacking
    ``A(p_i)`` of the N points. The factor is ``sqrt`` of the largest eigenvalue
    of ``A(x) (J^T J)^-1 A(x)^T``: the error's standard deviation at ``x`` in its
    worst direction, for ``s = 1``. Points spread wide in every direction make
    it small; a grid point far from them (extrapolation) makes it large.

    Raises
    ------
    ValueError
        Fewer than three points, or all on a line (the rotation about it is free).

    >>> square = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 1.0]]
    >>> near, far = error_factors(square, [[0.5, 0.5, 0.3], [3.0, 3.0, 0.3]])
    >>> bool(0.4 < near < far)
    True
    """
    points = np.asarray(points_robot_m, dtype=np.float64)
    grid = np.asarray(grid_m, dtype=np.float64).reshape(-1, 3)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 3:
        raise ValueError(f"points_robot_m must be (N >= 3, 3), got {points.shape}")
    # Centred coordinates keep J^T J well conditioned; the rotation is the same.
    centre = points.mean(axis=0)

    def design(x: FloatArray) -> FloatArray:  # (K, 3) -> (K, 3, 6): A(x) = [-[x]_x, I]
        return np.concatenate([-_skew(x - centre), np.broadcast_to(np.eye(3), (len(x), 3, 3))], 2)

    J = design(points).reshape(-1, 6)
    normal = J.T @ J
    if np.linalg.cond(normal) > 1e12:
        raise ValueError("the points are (nearly) on a line: the fit's rotation about it is free")
    inverse = np.linalg.inv(normal)
    A = design(grid)
    covariance = A @ inverse @ np.swapaxes(A, 1, 2)
    return np.asarray(np.sqrt(np.linalg.eigvalsh(covariance)[:, -1]), dtype=np.float64)


def confidence_factor(n_points: int, confidence: float = PREDICTION_CONFIDENCE) -> float:
    """Scheffe's factor ``sqrt(6 F(6, 3N - 6; confidence))`` for a rigid fit to N points.

    It turns standard deviations into a bound that holds at ``confidence`` for
    every point and direction at once, with the noise estimated from the
    residuals (3N - 6 degrees of freedom: fewer points, larger factor). Infinite
    below three points.

    >>> round(confidence_factor(12), 2), round(confidence_factor(3), 1)
    (5.54, 28.2)
    """
    dof = 3 * n_points - 6
    if dof < 1:
        return math.inf
    return math.sqrt(6.0 * float(stats.f.ppf(confidence, 6, dof)))


def predicted_error_m(
    fit: RigidFit,
    grid_m: ArrayLike | None = None,
    confidence: float = PREDICTION_CONFIDENCE,
) -> float:
    """A bound (m) on how far the fit maps any work-space point from where it truly is,
    from the fit's own points and residuals: no truth needed.

    The noise per coordinate is estimated from the residuals,
    ``s^2 = sum |r_i|^2 / (3N - 6)``; the bound is
    ``confidence_factor(N) * s * max(error_factors(points, grid))`` over the
    work-space grid (default :func:`workspace_grid_m`). If every point's
    measurement error is independent (from pose to pose), zero-mean and of about
    equal spread, the fit's true error is below it at every grid point at once with
    probability ``confidence`` (Scheffe's simultaneous bound, exact for the linearised
    fit). It is conservative: the worst grid point and the worst direction are
    taken, and the factor covers the uncertainty of ``s`` itself.

    What it cannot see: an error common to every point (a wrong marker radius, a
    TCP offset, a range offset of the camera) moves the fit without leaving
    residuals. Measurement errors that vary from pose to pose, such as a ball
    partly hidden by the arm, do leave residuals and raise the bound.
    """
    grid = workspace_grid_m() if grid_m is None else grid_m
    points = np.asarray(fit.points_robot_m, dtype=np.float64)
    n = points.shape[0]
    dof = 3 * n - 6
    if dof < 1:
        return math.inf
    s = math.sqrt(float(np.sum(fit.residuals_m**2)) / dof)
    factor = float(np.max(error_factors(points, grid)))
    return confidence_factor(n, confidence) * s * factor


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

    @functools.cached_property
    def predicted_error_m(self) -> float:
        """Bound (m) on the transform's error anywhere in the work space, from the stored
        points and their residuals (:func:`predicted_error_m`, 99.9 %)."""
        return predicted_error_m(self.fit)

    def check_tolerance(
        self, tolerance_m: float, setting: str = "perception.calibration_error_m"
    ) -> str | None:
        """None if :attr:`predicted_error_m` is within ``tolerance_m``, else the reason to
        refuse this calibration (one line, the figure, the limit, what to do).

        ``setting`` names where the tolerance comes from, for the message.
        """
        predicted = self.predicted_error_m
        if predicted <= tolerance_m:
            return None
        figure = "unbounded" if math.isinf(predicted) else f"{predicted * 1e3:.1f} mm"
        return (
            f"calibration of {self.camera_id} refused: predicted error {figure} above the "
            f"{tolerance_m * 1e3:.0f} mm tolerance ({setting}): calibrate again with "
            f"`flexfence calibrate --method auto --camera {self.camera_id}`, the tool ball in "
            "clear view of the camera, or raise the tolerance"
        )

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
        "predicted_error_m": _json_float(record.predicted_error_m),
        "predicted_error_confidence": PREDICTION_CONFIDENCE,
    }


def _json_float(value: float) -> float | None:
    """JSON has no infinity: an unbounded figure is written as null."""
    return None if math.isinf(value) else float(value)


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
        (checksum), inconsistent (stored and recomputed transform differ, the
        points are degenerate, or a value overflows), or made for another camera
        or resolution.
    """
    path = Path(path)
    try:
        # A value that overflows its type, or a fit on it that numpy or scipy warns about
        # (points that define no rotation well), is an error of the file: never used.
        with (
            np.errstate(over="raise", invalid="raise", divide="raise"),
            warnings.catch_warnings(),
        ):
            warnings.simplefilter("error")
            return _load_calibration(path, camera)
    except (OverflowError, FloatingPointError, Warning) as exc:
        raise DataFileError(
            f"{path}: inconsistent calibration file: {exc}; run `flexfence calibrate` again"
        ) from exc


def _load_calibration(path: Path, camera: CameraModel | None) -> CalibrationRecord:
    """:func:`load_calibration` without the guard against overflowing values."""
    if path.is_dir():
        raise DataFileError(f"{path}: is a directory, not a calibration file")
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
    if version not in READABLE_VERSIONS:
        readable = " and ".join(str(v) for v in READABLE_VERSIONS)
        raise DataFileError(
            f"{path}: calibration format version {version!r}, this flexfence reads "
            f"versions {readable}; run `flexfence calibrate` again"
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
    if version >= 2:
        stored_error = document.get("predicted_error_m", "missing")
        recomputed_error = record.predicted_error_m
        if stored_error is None:  # written as null: unbounded
            agrees = math.isinf(recomputed_error)
        elif isinstance(stored_error, (int, float)) and not isinstance(stored_error, bool):
            agrees = abs(float(stored_error) - recomputed_error) <= _PREDICTED_TOLERANCE_M
        else:
            agrees = False
        if not agrees:
            raise DataFileError(
                f"{path}: the stored predicted_error_m ({stored_error}) does not match the "
                f"{recomputed_error:.6f} m recomputed from its points; "
                "run `flexfence calibrate` again"
            )
    if camera is not None:
        record.check_camera(camera, str(path))
    return record

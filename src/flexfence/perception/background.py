"""Background model of the empty cell (Thesis 4.3.2, 5.2.1).

N frames of the empty workspace are fused per pixel by a Kalman filter whose
measurement sigma is 1 % of the measured distance (Thesis eq. 6-7, 5.2.1.1); the
per-pixel minimum is tracked as well (Thesis 5.2.1), and the fused image is
smoothed by a separable Gaussian (Thesis 5.2.1.2). Pixels that were invalid in
too many frames are *unusable*: they have no background (NaN) and are outside
the monitored area.

Files (ARCHITECTURE.md, Persistence) are ``.npz`` with a format version, the
camera's resolution and id, the creation time and a sha256 checksum, written
atomically; loading one that does not match the camera is a ``DataFileError``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.errors import DataFileError
from flexfence.frames import CameraModel, Frame
from flexfence.persistence import atomic_open, load_npz

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1

#: Manufacturer's distance error: 1 % of the measured distance (Thesis 3.2, 5.2.1.1).
MEASUREMENT_SIGMA_FRACTION = 0.01

ProgressCallback = Callable[[int, int], None]

_ARRAYS = ("distance_m", "minimum_m", "sigma_m", "invalid_count")


def kalman_update(
    estimate: NDArray[np.float64],
    variance: NDArray[np.float64],
    measurement: NDArray[np.float64],
    measurement_variance: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One Kalman fusion step per pixel (Thesis eq. 6 and eq. 7).

    ``x = z1 + s1^2 / (s1^2 + s2^2) * (z2 - z1)`` and ``1/sx^2 = 1/s1^2 + 1/s2^2``,
    where ``z1, s1`` is the previous estimate and ``z2, s2`` the new measurement.
    (The thesis prints the second form of eq. 6 without the leading ``z1 +``.)
    All arrays have one shape; distances in metres, variances in m^2.

    >>> x, v = kalman_update(np.array([2.0]), np.array([1.0]), np.array([4.0]), np.array([1.0]))
    >>> float(x[0]), float(v[0])
    (3.0, 0.5)
    """
    gain = variance / (variance + measurement_variance)
    new_estimate = estimate + gain * (measurement - estimate)  # Thesis eq. 6
    new_variance = variance * measurement_variance / (variance + measurement_variance)  # eq. 7
    return new_estimate, new_variance


def gaussian_kernel_1d(size_px: int) -> NDArray[np.float64]:
    """Normalised Gaussian vector of odd length ``size_px`` (Thesis fig. 46).

    The sigma is OpenCV's default for the size; for 5 it is the binomial vector.

    >>> (gaussian_kernel_1d(5) * 16).round(6).tolist()
    [1.0, 4.0, 6.0, 4.0, 1.0]
    """
    if size_px < 1 or size_px % 2 == 0:
        raise ValueError(f"Gaussian kernel size must be a positive odd number, got {size_px}")
    return np.asarray(cv2.getGaussianKernel(size_px, 0, ktype=cv2.CV_64F), np.float64).ravel()


def _normalised_filter(
    image: NDArray[np.floating], apply: Callable[[NDArray[np.float64]], NDArray[np.float64]]
) -> NDArray[np.float64]:
    """Blur ``image`` ignoring NaN pixels and the outside of the image (normalised convolution)."""
    valid = np.isfinite(image)
    values = np.where(valid, image, 0.0).astype(np.float64)
    weights = valid.astype(np.float64)
    num = apply(values)
    den = apply(weights)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den
    out[~valid] = np.nan
    return out


def gaussian_blur(image: NDArray[np.floating], size_px: int = 5) -> NDArray[np.float64]:
    """Separable Gaussian blur: rows by the vector, then columns by its transpose.

    Thesis 5.2.1.2, fig. 47: ``2 n`` multiplications per pixel instead of ``n^2``.
    NaN pixels stay NaN and do not contribute; at the image border and next to NaN
    the weights are renormalised, so a constant image stays constant.

    Parameters
    ----------
    image:
        float (H, W); NaN where unknown.
    size_px:
        Odd kernel size (Thesis default 5).

    Returns
    -------
    float64 (H, W).

    >>> img = np.full((4, 4), 2.0); img[0, 0] = np.nan
    >>> out = gaussian_blur(img)
    >>> bool(np.isnan(out[0, 0])), bool(np.allclose(out[1:, 1:], 2.0))
    (True, True)
    """
    kernel = gaussian_kernel_1d(size_px)

    def apply(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(
            cv2.sepFilter2D(a, cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
        )

    return _normalised_filter(image, apply)


def gaussian_blur_2d(image: NDArray[np.floating], size_px: int = 5) -> NDArray[np.float64]:
    """Reference: the same blur with the full ``n x n`` Gaussian matrix (Thesis fig. 45-46)."""
    kernel = gaussian_kernel_1d(size_px)
    matrix = np.outer(kernel, kernel)  # Thesis fig. 46: vector times its transpose

    def apply(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(cv2.filter2D(a, cv2.CV_64F, matrix, borderType=cv2.BORDER_CONSTANT))

    return _normalised_filter(image, apply)


@dataclass(frozen=True, eq=False)
class Background:
    """The fused background of one camera (Thesis 5.2.1).

    Attributes
    ----------
    distance_m:
        float32 (H, W): Kalman-fused, Gaussian-smoothed distance; NaN where unusable.
    minimum_m:
        float32 (H, W): smallest valid distance seen per pixel; NaN where unusable.
    sigma_m:
        float32 (H, W): Kalman estimate's standard deviation (eq. 7); NaN where unusable.
    invalid_count:
        int32 (H, W): frames in which the pixel was invalid.
    unusable:
        bool (H, W): pixels invalid in too many frames; outside the monitored area.
    n_frames:
        Number of frames fused.
    camera_id, width_px, height_px:
        The camera the background belongs to.
    created_s:
        Creation time (Unix seconds).
    never_seen:
        bool (H, W): pixels covered by the robot model (or otherwise excluded) in
        every frame, so never seen free. Their background is filled in
        from the seen pixels around them (OpenCV inpainting); they stay monitored.
    """

    distance_m: NDArray[np.float32]
    minimum_m: NDArray[np.float32]
    sigma_m: NDArray[np.float32]
    invalid_count: NDArray[np.int32]
    unusable: NDArray[np.bool_]
    n_frames: int
    camera_id: str
    width_px: int
    height_px: int
    created_s: float
    never_seen: NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        shape = (self.height_px, self.width_px)
        if self.never_seen is None:
            object.__setattr__(self, "never_seen", np.zeros(shape, bool))
        for name in (*_ARRAYS, "unusable", "never_seen"):
            array = getattr(self, name)
            if array.shape != shape:
                raise ValueError(f"Background.{name} must have shape {shape}, got {array.shape}")
            array.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(rows, cols)``."""
        return (self.height_px, self.width_px)

    def check_camera(self, camera: CameraModel, source: str = "background") -> None:
        """Raise ``DataFileError`` unless this background belongs to ``camera``."""
        if self.shape != camera.shape:
            raise DataFileError(
                f"{source}: recorded at {self.width_px}x{self.height_px} px, but camera "
                f"'{camera.camera_id}' is {camera.width_px}x{camera.height_px} px; "
                "record a new background for this camera"
            )
        if self.camera_id != camera.camera_id:
            raise DataFileError(
                f"{source}: belongs to camera '{self.camera_id}', not '{camera.camera_id}'; "
                "record a new background for this camera or load the right file"
            )


def valid_mask(
    distance_m: NDArray[np.floating],
    amplitude: NDArray[np.uint16] | None = None,
    min_amplitude: float = 0.0,
) -> NDArray[np.bool_]:
    """Pixels with a usable measurement: finite, positive and bright enough (Thesis 3.2, 7.2)."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(distance_m) & (distance_m > 0)
    if amplitude is not None and min_amplitude > 0:
        valid &= amplitude >= min_amplitude
    return np.asarray(valid)


class BackgroundBuilder:
    """Fuses background frames one at a time (Thesis 4.3.2, 5.2.1.1).

    Parameters
    ----------
    camera:
        The camera the frames come from.
    n_frames:
        Frames to fuse (Thesis default 500).
    blur_kernel_px:
        Gaussian blur size applied when finishing (Thesis default 5).
    min_amplitude:
        Pixels below this amplitude count as invalid.
    max_invalid_fraction:
        A pixel invalid in more than this fraction of the frames is unusable.
    progress:
        Called as ``progress(done, total)`` after every added frame.

    >>> cam = CameraModel.from_fov(4, 3, 40, 30)
    >>> builder = BackgroundBuilder(cam, n_frames=2)
    >>> for d in (2.0, 4.0):
    ...     builder.add(np.full((3, 4), d, np.float32), np.full((3, 4), 1000, np.uint16))
    >>> bg = builder.finish()
    >>> float(bg.minimum_m[0, 0]), bool(2.0 < bg.distance_m[0, 0] < 3.0)  # weighted to near
    (2.0, True)
    """

    def __init__(
        self,
        camera: CameraModel,
        n_frames: int = 500,
        *,
        blur_kernel_px: int = 5,
        min_amplitude: float = 0.0,
        max_invalid_fraction: float = 0.5,
        progress: ProgressCallback | None = None,
    ) -> None:
        if n_frames < 1:
            raise ValueError(f"n_frames must be at least 1, got {n_frames}")
        if not 0.0 <= max_invalid_fraction < 1.0:
            raise ValueError(f"max_invalid_fraction must lie in [0, 1), got {max_invalid_fraction}")
        gaussian_kernel_1d(blur_kernel_px)  # validates the size now, not after 500 frames
        self.camera = camera
        self.n_frames = n_frames
        self.blur_kernel_px = blur_kernel_px
        self.min_amplitude = min_amplitude
        self.max_invalid_fraction = max_invalid_fraction
        self.progress = progress
        shape = camera.shape
        self._estimate = np.full(shape, np.nan)
        self._variance = np.full(shape, np.inf)
        self._minimum = np.full(shape, np.inf)
        self._invalid = np.zeros(shape, np.int32)
        self._observed = np.zeros(shape, np.int32)
        self._added = 0

    @property
    def frames_added(self) -> int:
        return self._added

    @property
    def done(self) -> bool:
        """True once ``n_frames`` frames have been added."""
        return self._added >= self.n_frames

    def add_frame(self, frame: Frame, exclude: NDArray[np.bool_] | None = None) -> None:
        """Fuse one :class:`~flexfence.frames.Frame` (checked against the camera id)."""
        if frame.camera_id != self.camera.camera_id:
            raise ValueError(
                f"frame from camera '{frame.camera_id}', builder is for '{self.camera.camera_id}'"
            )
        self.add(frame.distance, frame.amplitude, exclude)

    def add(
        self,
        distance_m: NDArray[np.float32],
        amplitude: NDArray[np.uint16],
        exclude: NDArray[np.bool_] | None = None,
    ) -> None:
        """Fuse one distance image (float32 (H, W) metres, NaN invalid) and its amplitude.

        ``exclude`` (bool (H, W)): pixels that do not update the background in this
        frame, e.g. where the robot model covers the image, so the robot
        may work while the background is learned and never becomes part of it.
        """
        if self.done:
            raise ValueError(f"background already has its {self.n_frames} frames")
        self.camera.check_image(distance_m, "distance")
        self.camera.check_image(amplitude, "amplitude")
        if distance_m.dtype != np.float32 or amplitude.dtype != np.uint16:
            raise ValueError(
                f"expected float32 distance and uint16 amplitude, got {distance_m.dtype} and "
                f"{amplitude.dtype}"
            )
        valid = valid_mask(distance_m, amplitude, self.min_amplitude)
        observed = np.ones(self.camera.shape, bool)
        if exclude is not None:
            if exclude.shape != self.camera.shape or exclude.dtype != np.bool_:
                raise ValueError(
                    f"exclude must be bool {self.camera.shape}, got {exclude.dtype} {exclude.shape}"
                )
            observed = ~exclude
            valid = valid & observed
        z = np.where(valid, distance_m, 0.0).astype(np.float64)
        measurement_variance = (MEASUREMENT_SIGMA_FRACTION * z) ** 2
        first = valid & ~np.isfinite(self._estimate)
        update = valid & ~first
        # First iteration: the filter is set to the measurement and its error (Thesis 5.2.1.1).
        self._estimate[first] = z[first]
        self._variance[first] = measurement_variance[first]
        est, var = kalman_update(
            self._estimate[update], self._variance[update], z[update], measurement_variance[update]
        )
        self._estimate[update] = est
        self._variance[update] = var
        np.minimum(self._minimum, np.where(valid, z, np.inf), out=self._minimum)
        self._invalid += ~valid & observed
        self._observed += observed
        self._added += 1
        if self.progress is not None:
            self.progress(self._added, self.n_frames)

    def finish(self, created_s: float | None = None) -> Background:
        """Smooth the fused image and return the :class:`Background` (needs >= 1 frame)."""
        if self._added == 0:
            raise ValueError("no frames were added to the background")
        never_seen = self._observed == 0
        unusable = (self._invalid > self.max_invalid_fraction * self._observed) | (
            ~np.isfinite(self._estimate) & ~never_seen
        )
        fused = np.where(unusable | never_seen, np.nan, self._estimate)
        smoothed = gaussian_blur(fused, self.blur_kernel_px)  # Thesis 5.2.1.2
        minimum = np.where(unusable | never_seen, np.nan, self._minimum)
        sigma = np.where(unusable | never_seen, np.nan, np.sqrt(self._variance))
        if never_seen.any():
            known = ~unusable & ~never_seen
            if known.any():
                smoothed = _fill_from_neighbours(smoothed, never_seen & ~unusable, known)
                minimum = _fill_from_neighbours(minimum, never_seen & ~unusable, known)
                sigma = _fill_from_neighbours(sigma, never_seen & ~unusable, known)
            else:
                unusable = unusable | never_seen
            logger.info(
                "background of camera %s: %d pixels never seen free (robot model), filled in "
                "from their neighbours",
                self.camera.camera_id,
                int(never_seen.sum()),
            )
        n_unusable = int(unusable.sum())
        if n_unusable:
            logger.info(
                "background of camera %s: %d of %d pixels unusable "
                "(invalid in > %.0f %% of frames)",
                self.camera.camera_id,
                n_unusable,
                unusable.size,
                100 * self.max_invalid_fraction,
            )
        return Background(
            distance_m=smoothed.astype(np.float32),
            minimum_m=minimum.astype(np.float32),
            sigma_m=sigma.astype(np.float32),
            invalid_count=self._invalid.copy(),
            unusable=unusable,
            n_frames=self._added,
            camera_id=self.camera.camera_id,
            width_px=self.camera.width_px,
            height_px=self.camera.height_px,
            created_s=time.time() if created_s is None else float(created_s),
            never_seen=never_seen,
        )


def _fill_from_neighbours(
    image: NDArray[np.floating],
    holes: NDArray[np.bool_],
    known: NDArray[np.bool_],
    iterations: int = 400,
) -> NDArray[np.float64]:
    """``image`` with ``holes`` filled smoothly from the ``known`` pixels around them.

    Each hole pixel starts at its nearest known pixel's value, then takes the mean
    of its four neighbours, repeatedly (a discrete Laplace fill: a plane, like the
    floor behind the robot's base, comes back nearly exactly). Pixels neither known
    nor holes (unusable) stay NaN.
    """
    if not holes.any():
        return np.asarray(image, np.float64)
    _, nearest = cv2.distanceTransformWithLabels(
        (~known).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    known_values = np.asarray(image, np.float64)[known]
    # Labels number the known (zero) pixels in row-major order, from 1.
    filled = np.where(known, image, known_values[np.clip(nearest - 1, 0, known_values.size - 1)])
    filled = np.asarray(filled, np.float64)
    kernel = np.array([[0, 0.25, 0], [0.25, 0, 0.25], [0, 0.25, 0]])
    for _ in range(iterations):
        mean = cv2.filter2D(filled, cv2.CV_64F, kernel, borderType=cv2.BORDER_REPLICATE)
        filled = np.where(holes, mean, filled)
    return np.where(known, image, np.where(holes, filled, np.nan))


def build_background(
    distance_m: NDArray[np.float32],
    amplitude: NDArray[np.uint16],
    camera: CameraModel,
    *,
    blur_kernel_px: int = 5,
    min_amplitude: float = 0.0,
    max_invalid_fraction: float = 0.5,
    progress: ProgressCallback | None = None,
) -> Background:
    """Fuse a stack of frames, float32 (N, H, W) and uint16 (N, H, W), into a background."""
    if distance_m.ndim != 3 or amplitude.shape != distance_m.shape:
        raise ValueError(
            f"expected distance and amplitude stacks (N, H, W) of one shape, got "
            f"{distance_m.shape} and {amplitude.shape}"
        )
    builder = BackgroundBuilder(
        camera,
        int(distance_m.shape[0]),
        blur_kernel_px=blur_kernel_px,
        min_amplitude=min_amplitude,
        max_invalid_fraction=max_invalid_fraction,
        progress=progress,
    )
    for d, a in zip(distance_m, amplitude, strict=True):
        builder.add(d, a)
    return builder.finish()


# --- persistence -----------------------------------------------------------------------------


def _metadata(background: Background) -> dict[str, object]:
    return {
        "format_version": FORMAT_VERSION,
        "kind": "flexfence.background",
        "camera_id": background.camera_id,
        "width_px": background.width_px,
        "height_px": background.height_px,
        "n_frames": background.n_frames,
        "created_s": background.created_s,
    }


def _checksum(metadata_json: str, arrays: dict[str, NDArray[np.generic]]) -> str:
    digest = hashlib.sha256(metadata_json.encode("utf-8"))
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def save_background(background: Background, path: str | Path) -> Path:
    """Write ``background`` to ``path`` (.npz) atomically: temporary file, then ``os.replace``."""
    path = Path(path)
    arrays: dict[str, NDArray[np.generic]] = {name: getattr(background, name) for name in _ARRAYS}
    arrays["unusable"] = background.unusable
    assert background.never_seen is not None
    arrays["never_seen"] = background.never_seen
    metadata_json = json.dumps(_metadata(background), sort_keys=True)
    checksum = _checksum(metadata_json, arrays)
    with atomic_open(path, "wb") as handle:
        np.savez(
            handle,
            metadata=np.array(metadata_json),
            checksum=np.array(checksum),
            **arrays,  # type: ignore[arg-type]
        )
    return path


def load_background(path: str | Path, camera: CameraModel | None = None) -> Background:
    """Read a background file, verify version and checksum, and (given) match ``camera``.

    Raises
    ------
    DataFileError
        Missing, unreadable, corrupt, wrong version, or recorded for another camera.
    """
    path = Path(path)
    try:
        contents = load_npz(path, "background file (.npz)")
    except FileNotFoundError as exc:
        raise DataFileError(f"{path}: background file not found; record one first") from exc
    missing = [k for k in ("metadata", "checksum", *_ARRAYS, "unusable") if k not in contents]
    if missing:
        raise DataFileError(f"{path}: not a flexfence background file, missing {missing}")
    metadata_json = str(contents.pop("metadata"))
    stored_checksum = str(contents.pop("checksum"))
    try:
        metadata = json.loads(metadata_json)
    except json.JSONDecodeError as exc:
        raise DataFileError(f"{path}: metadata is not valid JSON: {exc}") from exc
    if not isinstance(metadata, dict):
        raise DataFileError(f"{path}: metadata is not a JSON object")
    version = metadata.get("format_version")
    if version != FORMAT_VERSION:
        raise DataFileError(
            f"{path}: background format version {version!r}, this flexfence reads "
            f"version {FORMAT_VERSION}; record a new background"
        )
    if _checksum(metadata_json, contents) != stored_checksum:
        raise DataFileError(f"{path}: checksum mismatch, the file is corrupt; record it again")
    try:
        # A value that does not fit its type (a cast that overflows) is an error.
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            background = Background(
                distance_m=contents["distance_m"].astype(np.float32, copy=False),
                minimum_m=contents["minimum_m"].astype(np.float32, copy=False),
                sigma_m=contents["sigma_m"].astype(np.float32, copy=False),
                invalid_count=contents["invalid_count"].astype(np.int32, copy=False),
                unusable=contents["unusable"].astype(bool, copy=False),
                n_frames=int(metadata["n_frames"]),
                camera_id=str(metadata["camera_id"]),
                width_px=int(metadata["width_px"]),
                height_px=int(metadata["height_px"]),
                created_s=float(metadata["created_s"]),
                never_seen=(
                    contents["never_seen"].astype(bool, copy=False)
                    if "never_seen" in contents
                    else None
                ),
            )
    except (KeyError, ValueError, TypeError, OverflowError, FloatingPointError) as exc:
        raise DataFileError(f"{path}: inconsistent background file: {exc}") from exc
    if camera is not None:
        background.check_camera(camera, str(path))
    return background

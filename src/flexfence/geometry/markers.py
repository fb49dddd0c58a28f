"""Reflective calibration markers: find them in the image, measure where they are (Thesis 4.3.5).

The reference balls of Thesis 3.3 and the ball the robot carries for the
automated calibration (Thesis 7.2) are covered in highly reflective material,
so they are the brightest things in the amplitude image (fig. 29a). This
module

1. folds N frames into per-pixel medians (Thesis 4.3.5: "500 sample data are
   taken ... the medians of each targeted pixel is computed"),
   :func:`median_images`;
2. finds the bright blobs with sub-pixel centroids, :func:`detect_markers`
   (automatic), or takes the pixel the user typed, :func:`locate_marker_at_pixel`
   (the thesis's manual aiming, the fallback);
3. turns a blob into the 3-D position of the ball's centre in the camera frame,
   :func:`locate_marker`.

The camera sees the ball's *surface*: the measured distance along the ray
through the centre is the centre's distance minus the ball's radius. Given the
radius, the centre is recovered exactly for a perfect sphere: for a pixel ray
``u`` at angle ``theta`` from the centre direction ``c`` that meets the surface at
distance ``d``, the centre's distance is ``D = d cos(theta) + sqrt(r^2 - d^2 sin^2(theta))``.
``radius_m=0`` measures the surface point itself (a flat marker).

Image coordinates follow :class:`flexfence.frames.CameraModel.project`:
``(row, col)`` floats whose integer part is the pixel index, so the centre of
pixel ``(r, c)`` is ``(r + 0.5, c + 0.5)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from flexfence.errors import CalibrationError
from flexfence.frames import CameraModel, Frame

FloatArray = NDArray[np.float64]

DEFAULT_MARKER_FRAMES = 500
"""Frames whose per-pixel median gives a marker's position (Thesis 4.3.5)."""

SATURATION_COUNTS = float(np.iinfo(np.uint16).max)
"""Amplitude of a saturated pixel: the top of the uint16 range of ``Frame.amplitude``."""


# --------------------------------------------------------------------------- medians


@dataclass(frozen=True)
class MedianImages:
    """Per-pixel medians of N frames of one camera (Thesis 4.3.5).

    Attributes
    ----------
    distance_m:
        float32 (H, W), median of the valid distances, metres; NaN where no frame was valid.
    amplitude:
        float32 (H, W), median amplitude in counts.
    valid_count:
        int32 (H, W), in how many frames the pixel had a valid (finite) distance.
    n_frames:
        Number of frames folded in.
    camera_id:
        Id of the camera that took them.
    """

    distance_m: NDArray[np.float32]
    amplitude: NDArray[np.float32]
    valid_count: NDArray[np.int32]
    n_frames: int
    camera_id: str


def median_images(frames: Sequence[Frame]) -> MedianImages:
    """Per-pixel median distance and amplitude of ``frames`` (Thesis 4.3.5).

    Parameters
    ----------
    frames:
        At least one :class:`~flexfence.frames.Frame`, all of one camera and shape.

    >>> d = np.full((2, 3), 2.0, np.float32); a = np.full((2, 3), 100, np.uint16)
    >>> frames = [Frame(d + k * 0.1, a, 0.0) for k in range(3)]
    >>> frames[1].distance[0, 0] = np.nan
    >>> m = median_images(frames)
    >>> round(float(m.distance_m[0, 0]), 2), round(float(m.distance_m[1, 1]), 2)
    (2.1, 2.1)
    >>> m.valid_count.tolist()
    [[2, 3, 3], [3, 3, 3]]
    """
    if len(frames) == 0:
        raise ValueError("median_images needs at least one frame")
    shape = frames[0].shape
    camera_id = frames[0].camera_id
    for frame in frames:
        if frame.shape != shape or frame.camera_id != camera_id:
            raise ValueError(
                f"frames must all be {shape} from camera {camera_id!r}, got "
                f"{frame.shape} from {frame.camera_id!r}"
            )
    distance = np.stack([f.distance for f in frames])
    amplitude = np.stack([f.amplitude for f in frames])
    valid = np.isfinite(distance)
    valid_count = valid.sum(axis=0).astype(np.int32)
    # nanmedian warns on all-NaN pixels; fill those with inf and put NaN back.
    filled = np.where(valid, distance, np.float32(np.inf))
    sorted_d = np.sort(filled, axis=0)
    lo = np.clip((valid_count - 1) // 2, 0, None)
    hi = np.clip(valid_count // 2, 0, None)
    d_lo = np.take_along_axis(sorted_d, lo[None], axis=0)[0]
    d_hi = np.take_along_axis(sorted_d, hi[None], axis=0)[0]
    median_d = np.where(valid_count > 0, 0.5 * (d_lo + d_hi), np.nan).astype(np.float32)
    median_a = np.median(amplitude, axis=0).astype(np.float32)
    return MedianImages(median_d, median_a, valid_count, len(frames), camera_id)


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class MarkerBlob:
    """One bright blob in an amplitude image.

    Attributes
    ----------
    centroid_rc:
        Sub-pixel ``(row, col)`` of the amplitude-weighted centroid (pixel ``(r, c)``
        has its centre at ``(r + 0.5, c + 0.5)``, as in ``CameraModel.project``).
    area_px:
        Number of pixels above the threshold.
    peak_amplitude:
        Largest amplitude in the blob, counts.
    rows, cols:
        int (K,), indices of the blob's pixels and the one-pixel ring around them.
    weights:
        float64 (K,), value above the local background of each of them (the centroid
        weights; 0 where below it).
    """

    centroid_rc: tuple[float, float]
    area_px: int
    peak_amplitude: float
    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    weights: FloatArray


def local_background(image: NDArray[np.generic], window_px: int) -> NDArray[np.float32]:
    """float32 (H, W): the local median of ``image`` over about ``window_px`` x ``window_px``.

    A spot narrower than half the window (a marker) does not move the median,
    so ``image / background`` is a marker's local contrast whatever the
    vignetting of the illumination. The median is taken on the image
    decimated by 2 (four times fewer pixels, same window in the scene) and
    expanded back; a median, unlike a grey-scale opening, is not pulled down
    by a few dark or invalid pixels in the window.

    >>> img = np.full((40, 40), 10.0, np.float32); img[18:22, 18:22] = 500.0
    >>> float(local_background(img, 21)[20, 20])
    10.0
    """
    data = np.asarray(image, dtype=np.float32)
    if data.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {data.shape}")
    small = data[::2, ::2]
    size = max(3, (int(window_px) // 2) | 1)
    median = ndimage.median_filter(small, size=size, mode="nearest")
    expanded = np.repeat(np.repeat(median, 2, axis=0), 2, axis=1)
    return np.ascontiguousarray(expanded[: data.shape[0], : data.shape[1]], dtype=np.float32)


def detect_markers(
    amplitude: NDArray[np.generic],
    distance_m: NDArray[np.floating] | None = None,
    *,
    contrast: float = 4.0,
    min_amplitude: float = 1000.0,
    window_px: int = 31,
    min_area_px: int = 3,
    max_area_px: int = 2000,
    saturation: float = SATURATION_COUNTS,
) -> list[MarkerBlob]:
    """Find bright reflective markers in an amplitude image (Thesis 4.3.5, fig. 29a).

    Given the distance image, the amplitude is first multiplied by the squared
    distance (``A d^2``, in counts m^2), which undoes the 1/d^2 fall-off of
    the returned light and leaves what the surface reflects: a robot link near
    the camera is then no brighter than the floor, a ball still about eight
    times. A pixel belongs to a marker where this value is at least
    ``contrast`` times the :func:`local_background`, or its amplitude is
    saturated (a near ball saturates before it reaches the contrast, since
    the clipped value no longer grows as it comes nearer; "white pixels",
    Thesis 4.3.5), and its raw amplitude at least ``min_amplitude``; the
    8-connected groups of such pixels (``cv2.connectedComponentsWithStats``)
    with ``min_area_px <= area <= max_area_px`` are the blobs. Each blob's
    centroid is the mean pixel centre weighted by the amplitude above the local
    background, which puts it to a fraction of a pixel.

    The reflective balls return about eight times what floor or robot do
    (reflectivity 4 against 0.45-0.55). Without the distance, a contrast of 4
    still separates them from most of the robot, but a thin link close to the
    camera can come near it; pass the distance where there is one.

    Parameters
    ----------
    amplitude:
        (H, W) amplitude image in counts, any real dtype (uint16 from the camera).
    distance_m:
        float (H, W) radial distance in metres (NaN invalid), or None.
    contrast:
        Minimum ratio to the local background.
    min_amplitude:
        Minimum amplitude in counts (keeps dark noise out).
    window_px:
        Width of the local background window; must exceed a marker's diameter in pixels.
    min_area_px, max_area_px:
        Blob size limits in pixels.
    saturation:
        Amplitude (counts) at and above which a pixel is saturated.

    Returns
    -------
    list of MarkerBlob
        Brightest first (by summed weight).

    Notes
    -----
    ``cv2.connectedComponentsWithStats`` labels the blobs; the centroid is
    computed here rather than taken from OpenCV because OpenCV's is
    unweighted and in pixel-index coordinates.

    >>> img = np.full((20, 20), 1000, np.uint16)
    >>> img[5:8, 10:13] = 30000
    >>> [b.centroid_rc for b in detect_markers(img)]
    [(6.5, 11.5)]
    """
    image = np.asarray(amplitude)
    if image.ndim != 2:
        raise ValueError(f"amplitude must be (H, W), got shape {image.shape}")
    a = image.astype(np.float32)
    if distance_m is None:
        reflect = a
    else:
        if np.shape(distance_m) != image.shape:
            raise ValueError(f"distance must have shape {image.shape}, got {np.shape(distance_m)}")
        d = np.nan_to_num(np.asarray(distance_m, dtype=np.float32), nan=0.0, posinf=0.0)
        reflect = a * d * d
    background = local_background(reflect, window_px)
    contrasting = (reflect >= contrast * background) | (a >= saturation)
    bright = contrasting & (a >= min_amplitude) & (reflect > 0)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(
        bright.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S
    )
    blobs = []
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if not (min_area_px <= area <= max_area_px):
            continue
        # The centroid also takes the ring just outside the thresholded blob, so the
        # threshold's pixel-sampled contour does not cut the blob's tails asymmetrically.
        blob = (labels == k).astype(np.uint8)
        grown = cv2.dilate(blob, np.ones((3, 3), np.uint8)).astype(bool)
        grown &= (labels == 0) | (labels == k)
        rows, cols = np.nonzero(grown)
        excess = reflect[rows, cols] - background[rows, cols]
        weights = np.maximum(excess, 0.0).astype(np.float64)
        weights[labels[rows, cols] == k] += 1e-3  # never all zero
        total = float(weights.sum())
        centroid = (
            float((weights * (rows + 0.5)).sum() / total),
            float((weights * (cols + 0.5)).sum() / total),
        )
        blobs.append(MarkerBlob(centroid, area, float(a[rows, cols].max()), rows, cols, weights))
    blobs.sort(key=lambda b: -float(b.weights.sum()))
    return blobs


# --------------------------------------------------------------------------- 3-D position


@dataclass(frozen=True)
class MarkerObservation:
    """Where one marker is, seen by one camera.

    Attributes
    ----------
    centre_camera_m:
        float64 (3,), the ball's centre (the surface point for ``radius_m == 0``)
        in the camera frame, metres.
    pixel_rc:
        Sub-pixel ``(row, col)`` the position was measured at.
    radius_m:
        The ball's radius added along the view (0: surface point).
    valid_frames:
        Frames in which the marker's measuring pixels had a valid distance (the fewest of them).
    n_frames:
        Frames taken.
    """

    centre_camera_m: FloatArray
    pixel_rc: tuple[float, float]
    radius_m: float
    valid_frames: int
    n_frames: int


def ray_at(camera: CameraModel, pixel_rc: tuple[float, float]) -> FloatArray:
    """float64 (3,): unit ray in the camera frame through sub-pixel ``(row, col)``.

    The inverse of ``CameraModel.project``: ``ray_at(cam, (r + 0.5, c + 0.5))``
    is ``cam.unit_rays[r, c]``.

    >>> cam = CameraModel.from_fov(176, 144, 47.5, 39.6)
    >>> bool(np.allclose(ray_at(cam, (10.5, 20.5)), cam.unit_rays[10, 20]))
    True
    """
    row, col = pixel_rc
    ray = np.array([(col - camera.cx) / camera.fx, (row - camera.cy) / camera.fy, 1.0])
    return ray / np.linalg.norm(ray)


def _centre_distance(surface_m: FloatArray, cos_theta: FloatArray, radius_m: float) -> FloatArray:
    """Distance of a sphere's centre from surface distances along rays at angle theta to it."""
    sin2 = np.clip(1.0 - cos_theta**2, 0.0, None)
    inside = np.clip(radius_m**2 - surface_m**2 * sin2, 0.0, None)
    return np.asarray(surface_m * cos_theta + np.sqrt(inside), dtype=np.float64)


def _check_visible(
    valid: NDArray[np.int32],
    n_frames: int,
    min_valid_fraction: float,
    pixel_rc: tuple[float, float],
) -> None:
    need = math.ceil(min_valid_fraction * n_frames)
    best = int(valid.max()) if valid.size else 0
    if best < max(need, 1):
        raise CalibrationError(
            f"the marker at pixel (row {pixel_rc[0]:.1f}, col {pixel_rc[1]:.1f}) had a valid "
            f"distance in only {best} of {n_frames} frames (need {need}); make sure it is "
            "not covered, not at the image border and not over-exposed, and measure again"
        )


def locate_marker(
    camera: CameraModel,
    medians: MedianImages,
    blob: MarkerBlob,
    *,
    radius_m: float,
    core_px: int = 9,
    min_valid_fraction: float = 0.5,
) -> MarkerObservation:
    """3-D centre (camera frame) of a ball marker from its blob and the per-pixel medians.

    The direction to the centre is the blob's weight-averaged unit ray (the
    lit cap of a sphere is symmetric about that direction, so this avoids the
    small perspective shift of the image centroid). Its distance comes from the
    ``core_px`` blob pixels nearest that direction, each corrected for the
    ball's curvature (module docstring), as their median. Pixels with fewer
    than ``min_valid_fraction`` of the frames valid are not used.

    Parameters
    ----------
    camera:
        The camera's model (its rays; ``to_points`` of the median distance gives the surface).
    medians:
        :func:`median_images` of the frames (default 500, Thesis 4.3.5).
    blob:
        From :func:`detect_markers` on ``medians.amplitude`` (and ``medians.distance_m``).
    radius_m:
        The ball's radius in metres; 0 for the surface point.

    Raises
    ------
    CalibrationError
        The marker's pixels were valid in too few frames.
    """
    camera.check_image(medians.distance_m, "median distance")
    rays = camera.unit_rays[blob.rows, blob.cols]
    mean_ray = (blob.weights[:, None] * rays).sum(axis=0)
    direction = mean_ray / np.linalg.norm(mean_ray)
    valid = medians.valid_count[blob.rows, blob.cols]
    _check_visible(valid, medians.n_frames, min_valid_fraction, blob.centroid_rc)
    usable = valid >= max(1, math.ceil(min_valid_fraction * medians.n_frames))
    cos_theta = np.clip(rays[usable] @ direction, -1.0, 1.0)
    order = np.argsort(-cos_theta)[:core_px]
    rows, cols = blob.rows[usable][order], blob.cols[usable][order]
    points = camera.to_points(medians.distance_m)[rows, cols]
    surface = np.linalg.norm(points, axis=1)
    distance = float(np.median(_centre_distance(surface, cos_theta[order], radius_m)))
    pixel = camera.project(direction)
    return MarkerObservation(
        direction * distance,
        (float(pixel[0]), float(pixel[1])),
        float(radius_m),
        int(medians.valid_count[rows, cols].min()),
        medians.n_frames,
    )


def locate_marker_at_pixel(
    camera: CameraModel,
    medians: MedianImages,
    pixel_rc: tuple[int, int],
    *,
    radius_m: float,
    min_valid_fraction: float = 0.5,
) -> MarkerObservation:
    """3-D position of a marker at the pixel the user typed (the thesis's manual aiming, 4.3.5).

    The median distance of that one pixel, plus ``radius_m`` along its ray: the
    centre is found as well as the user aims (Thesis fig. 29b).

    Parameters
    ----------
    pixel_rc:
        Integer pixel ``(row, col)`` the user entered.

    Raises
    ------
    ValueError
        The pixel lies outside the image.
    CalibrationError
        The pixel was valid in too few frames.

    >>> cam = CameraModel.from_fov(176, 144, 47.5, 39.6)
    >>> d = np.full((144, 176), 4.0, np.float32)
    >>> m = median_images([Frame(d, np.zeros((144, 176), np.uint16), 0.0)])
    >>> obs = locate_marker_at_pixel(cam, m, (72, 88), radius_m=0.06)
    >>> round(float(np.linalg.norm(obs.centre_camera_m)), 3)
    4.06
    """
    row, col = int(pixel_rc[0]), int(pixel_rc[1])
    height, width = camera.shape
    if not (0 <= row < height and 0 <= col < width):
        raise ValueError(f"pixel {pixel_rc} (row, col) lies outside the image {camera.shape}")
    camera.check_image(medians.distance_m, "median distance")
    valid = medians.valid_count[row : row + 1, col : col + 1]
    centre_rc = (row + 0.5, col + 0.5)
    _check_visible(valid, medians.n_frames, min_valid_fraction, centre_rc)
    ray = camera.unit_rays[row, col]
    distance = float(medians.distance_m[row, col]) + radius_m
    return MarkerObservation(
        ray * distance, centre_rc, float(radius_m), int(valid[0, 0]), medians.n_frames
    )


def observe_markers(
    camera: CameraModel,
    frames: Sequence[Frame],
    *,
    count: int,
    radius_m: float,
    min_valid_fraction: float = 0.5,
    contrast: float = 4.0,
    min_amplitude: float = 1000.0,
) -> list[MarkerObservation]:
    """Detect and measure the ``count`` brightest markers in ``frames`` (Thesis 4.3.5, automated).

    Parameters
    ----------
    frames:
        The frames to fold (default count in callers: :data:`DEFAULT_MARKER_FRAMES`).
    count:
        How many markers must be there.
    radius_m:
        Their ball radius, metres.
    contrast, min_amplitude:
        Passed to :func:`detect_markers`.

    Returns
    -------
    list of MarkerObservation
        ``count`` observations, brightest first (not yet numbered; see
        :func:`flexfence.geometry.transforms.match_by_distances`).

    Raises
    ------
    CalibrationError
        Fewer than ``count`` markers found, or one not valid in enough frames.
    """
    medians = median_images(frames)
    blobs = detect_markers(
        medians.amplitude, medians.distance_m, contrast=contrast, min_amplitude=min_amplitude
    )
    if len(blobs) < count:
        where = ", ".join(f"({b.centroid_rc[0]:.0f}, {b.centroid_rc[1]:.0f})" for b in blobs)
        raise CalibrationError(
            f"found {len(blobs)} marker(s) in the amplitude image, need {count}"
            + (f" (found at row, col {where})" if blobs else "")
            + "; check that every reflective ball is in place and in view, or enter the "
            "marker pixels by hand"
        )
    return [
        locate_marker(
            camera, medians, blob, radius_m=radius_m, min_valid_fraction=min_valid_fraction
        )
        for blob in blobs[:count]
    ]

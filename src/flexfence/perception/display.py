"""Depiction of amplitude and distance images for a human observer (Thesis 5.1).

All functions return OpenCV-convention images: uint8 (H, W, 3) in BGR order.
They are for set-up and demonstration only; nothing downstream uses them
(Thesis 5.1: "the algorithms controlling the robot are designed to work with the
unmodified data").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: BGR colour of invalid (NaN) distance pixels; black is on no edge of the colour bar.
INVALID_BGR: tuple[int, int, int] = (0, 0, 0)

DEFAULT_RANGE_M: tuple[float, float] = (0.0, 7.5)


def _check_amplitude(amplitude: NDArray[np.generic]) -> NDArray[np.uint16]:
    if amplitude.ndim != 2 or amplitude.dtype != np.uint16:
        raise ValueError(
            f"amplitude must be uint16 (H, W), got {amplitude.dtype} {amplitude.shape}"
        )
    return amplitude  # type: ignore[return-value]


def _grey_to_bgr(grey: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.repeat(grey[:, :, None], 3, axis=2)


def scale_amplitude(amplitude: NDArray[np.uint16]) -> NDArray[np.uint8]:
    """Stretch the used amplitude range onto 0-255 (Thesis eq. 3, scaling algorithm).

    ``new = complete_range / used_range * (brightness - min_brightness)`` with
    ``used_range = max - min`` and ``complete_range = 255``. A constant image
    (used range 0) becomes black.

    Parameters
    ----------
    amplitude:
        uint16 (H, W), amplitude counts.

    Returns
    -------
    uint8 (H, W, 3) BGR grey image.

    >>> a = np.array([[100, 200], [350, 100]], np.uint16)
    >>> scale_amplitude(a)[:, :, 0].tolist()
    [[0, 102], [255, 0]]
    """
    amplitude = _check_amplitude(amplitude)
    low = int(amplitude.min()) if amplitude.size else 0
    high = int(amplitude.max()) if amplitude.size else 0
    used_range = high - low
    if used_range == 0:
        return np.zeros((*amplitude.shape, 3), np.uint8)
    scaled = (amplitude.astype(np.float64) - low) * 255.0 / used_range
    return _grey_to_bgr(np.rint(scaled).astype(np.uint8))


def equalise_histogram(amplitude: NDArray[np.uint16]) -> NDArray[np.uint8]:
    """Histogram equalisation of the uint16 amplitude image (Thesis eq. 4-5).

    ``PDiF(n)`` counts the pixels with a value <= n (eq. 4); every pixel of value
    ``v`` becomes ``IllumRange * PDiF(v) / N`` (eq. 5) with ``IllumRange = 255``.
    The thesis names ``N`` "number of different intensity values"; the mapping only
    stays inside the output range when ``N`` is the number of *pixels* (the value
    ``PDiF`` reaches at the brightest value), so that is used here.

    Parameters
    ----------
    amplitude:
        uint16 (H, W), amplitude counts.

    Returns
    -------
    uint8 (H, W, 3) BGR grey image; the brightest value maps to 255.

    >>> a = np.array([[10, 10], [20, 9000]], np.uint16)
    >>> equalise_histogram(a)[:, :, 0].tolist()   # PDiF = 2, 2, 3, 4 of 4 pixels
    [[128, 128], [191, 255]]
    """
    amplitude = _check_amplitude(amplitude)
    if amplitude.size == 0:
        return np.zeros((*amplitude.shape, 3), np.uint8)
    counts = np.bincount(amplitude.ravel(), minlength=65536)
    pdif = np.cumsum(counts)  # Thesis eq. 4
    lut = np.rint(255.0 * pdif / amplitude.size).astype(np.uint8)  # Thesis eq. 5
    return _grey_to_bgr(lut[amplitude])


def distance_to_bgr(
    distance_m: NDArray[np.floating],
    range_m: tuple[float, float] = DEFAULT_RANGE_M,
    invalid_bgr: tuple[int, int, int] = INVALID_BGR,
) -> NDArray[np.uint8]:
    """Colour a distance image along the RGB cube's edges (Thesis 5.1.2, fig. 41-42).

    ``range_m[0]`` is red (255, 0, 0), then yellow, green, cyan, and ``range_m[1]``
    blue (0, 0, 255); each of the four edges spans a quarter of the range. Values
    outside the range are clipped to its ends; NaN pixels get ``invalid_bgr``.

    Parameters
    ----------
    distance_m:
        float (H, W), metres; NaN where invalid.
    range_m:
        (near, far) in metres mapped to red and blue; default 0-7.5 m (the
        camera's unambiguous range).
    invalid_bgr:
        BGR colour of NaN pixels.

    Returns
    -------
    uint8 (H, W, 3) BGR image.

    >>> d = np.array([[0.0, 1.875, 3.75, 5.625, 7.5, np.nan]], np.float32)
    >>> distance_to_bgr(d)[0].tolist()  # BGR: red, yellow, green, cyan, blue, invalid
    [[0, 0, 255], [0, 255, 255], [0, 255, 0], [255, 255, 0], [255, 0, 0], [0, 0, 0]]
    """
    distance_m = np.asarray(distance_m)
    if distance_m.ndim != 2 or not np.issubdtype(distance_m.dtype, np.floating):
        raise ValueError(
            f"distance must be a float (H, W) array, got {distance_m.dtype} {distance_m.shape}"
        )
    near, far = float(range_m[0]), float(range_m[1])
    if not far > near:
        raise ValueError(f"range_m must be (near, far) with far > near, got {range_m}")
    invalid = ~np.isfinite(distance_m)
    t = np.clip((np.where(invalid, near, distance_m) - near) / (far - near), 0.0, 1.0) * 4.0
    red = np.clip(2.0 - t, 0.0, 1.0)
    green = np.clip(np.minimum(t, 4.0 - t), 0.0, 1.0)
    blue = np.clip(t - 2.0, 0.0, 1.0)
    image = np.rint(np.stack([blue, green, red], axis=-1) * 255.0).astype(np.uint8)
    image[invalid] = invalid_bgr
    return image

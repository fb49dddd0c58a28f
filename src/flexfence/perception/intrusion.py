"""Intrusions: compare a frame with the background and filter the noise (Thesis 5.2.2).

The intrusion map is a bool (H, W) array, True where something is believed to be
closer to the camera than the background:

1. offset filter (Thesis 5.2.2.1): a valid pixel is an intrusion when its distance
   plus the offset is still shorter than the background;
2. invalid pixels (NaN, zero, amplitude below the threshold) inside the monitored
   area count as intrusions by default, because a hole may be a person in dark
   clothes (Thesis 7.2); pixels the background marks unusable are outside the
   monitored area and never intrusions;
3. spike filter (Thesis 5.2.2.2, off by default) and plausibility filter
   (Thesis 5.2.2.3, on by default) remove the remaining fluctuation noise.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.config import PerceptionConfig
from flexfence.frames import CameraModel
from flexfence.perception.background import Background, valid_mask

logger = logging.getLogger(__name__)

#: Largest offset allowed in industry (EN ISO 13857; Thesis 4.3.3, 6.2.1).
MAX_INDUSTRIAL_OFFSET_MM = 120.0

BoolArray = NDArray[np.bool_]

_NEIGHBOURS = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float32)


def offset_exceeds_limit(offset_mm: float) -> bool:
    """True (and a logged warning) when ``offset_mm`` is above the 120 mm industrial limit.

    Such an offset is accepted, as the thesis's demonstrator used 200 mm (Thesis
    4.3.3), but it may hide people close to the floor (EN ISO 13857, Thesis 6.2.1).
    A negative offset is a ``ValueError``.

    >>> offset_exceeds_limit(120.0), offset_exceeds_limit(200.0)
    (False, True)
    """
    if not np.isfinite(offset_mm) or offset_mm < 0:
        raise ValueError(f"offset must be a non-negative number of mm, got {offset_mm}")
    if offset_mm > MAX_INDUSTRIAL_OFFSET_MM:
        logger.warning(
            "offset filter %.0f mm is above the %.0f mm allowed in industry (EN ISO 13857, "
            "thesis 6.2.1): objects close to the floor may be missed",
            offset_mm,
            MAX_INDUSTRIAL_OFFSET_MM,
        )
        return True
    return False


def offset_filter(
    distance_m: NDArray[np.floating],
    background_m: NDArray[np.floating],
    offset_m: float,
    valid: BoolArray | None = None,
) -> BoolArray:
    """Possible intrusions: ``distance + offset < background`` (Thesis 5.2.2, 5.2.2.1).

    ``distance_m`` and ``background_m`` are float (H, W) metres; NaN in either gives
    False. ``valid`` (bool (H, W)) restricts the result further.

    >>> offset_filter(np.array([[1.0, 1.9, np.nan]]), np.full((1, 3), 2.0), 0.12).tolist()
    [[True, False, False]]
    """
    with np.errstate(invalid="ignore"):
        intrusion = (distance_m + offset_m) < background_m
    if valid is not None:
        intrusion &= valid
    return np.asarray(intrusion)


def spike_filter(intrusion: BoolArray, threshold: int = 4) -> BoolArray:
    """Delete intrusions with at most ``threshold`` intruding 8-neighbours (Thesis 5.2.2.2).

    Neighbours are counted on the *input* map and the result goes to a new array,
    so a deletion never lowers another pixel's count (no chain reaction). Outside
    the image counts as free.

    >>> m = np.zeros((3, 4), bool); m[1, 0] = True; m[:, 2:] = True
    >>> spike_filter(m, threshold=2).astype(int).tolist()
    [[0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1]]
    """
    _check_mask(intrusion)
    counts = cv2.filter2D(
        intrusion.astype(np.float32), -1, _NEIGHBOURS, borderType=cv2.BORDER_CONSTANT
    )
    return np.asarray(intrusion & (counts > threshold + 0.5))


def spike_filter_reference(intrusion: BoolArray, threshold: int = 4) -> BoolArray:
    """Plain-loop reference of :func:`spike_filter` (Thesis 5.2.2.2), for the tests."""
    _check_mask(intrusion)
    rows, cols = intrusion.shape
    out = intrusion.copy()  # a new variable: no chain reaction
    for r in range(rows):
        for c in range(cols):
            if not intrusion[r, c]:
                continue
            count = 0
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr or dc) and 0 <= rr < rows and 0 <= cc < cols and intrusion[rr, cc]:
                        count += 1
            if count <= threshold:
                out[r, c] = False
    return out


def near_free(intrusion: BoolArray, radius_px: int = 1) -> BoolArray:
    """bool (H, W): pixels with a free pixel within Chebyshev distance ``radius_px``.

    Outside the image is not free.
    """
    size = 2 * radius_px + 1
    kernel = np.ones((size, size), np.uint8)
    # Erosion's border value is "set", so the outside never counts as free.
    all_intruding = cv2.erode(intrusion.view(np.uint8), kernel)
    return np.asarray(all_intruding == 0)


def plausibility_filter(
    intrusion: BoolArray,
    distance_m: NDArray[np.floating],
    minimum_m: NDArray[np.floating],
    radius_px: int = 1,
) -> BoolArray:
    """Remove implausible intrusions next to free pixels (Thesis 5.2.2.3).

    Around every free pixel, within the search radius (Chebyshev distance, radius 1
    = the 8 neighbours, the thesis's setting), every intrusion whose measured
    distance is *greater* than the background minimum of that pixel (Thesis 5.2.1)
    is fluctuation noise and is set free. Intrusions nearer than the minimum are
    definite positives and stay; so do pixels without a distance (invalid). Free
    pixels are taken from the input map (a removal does not free further pixels in
    the same pass), and outside the image is not free.

    Parameters
    ----------
    intrusion:
        bool (H, W) intrusion map after the offset filter.
    distance_m:
        float (H, W), the frame's measured distance in metres (NaN invalid).
    minimum_m:
        float (H, W), per-pixel minimum of the background in metres.
    radius_px:
        Search radius in pixels (>= 1).

    >>> m = np.array([[False, True, True, True]])
    >>> d = np.array([[3.0, 1.9, 1.0, 1.9]]); mn = np.full((1, 4), 1.8)
    >>> plausibility_filter(m, d, mn).tolist()   # only the pixel next to free space goes
    [[False, False, True, True]]
    """
    _check_mask(intrusion)
    if radius_px < 1:
        raise ValueError(f"plausibility radius must be >= 1 px, got {radius_px}")
    with np.errstate(invalid="ignore"):
        behind_minimum = distance_m > minimum_m
    noise = intrusion & behind_minimum & near_free(intrusion, radius_px)
    return np.asarray(intrusion & ~noise)


def plausibility_filter_reference(
    intrusion: BoolArray,
    distance_m: NDArray[np.floating],
    minimum_m: NDArray[np.floating],
    radius_px: int = 1,
) -> BoolArray:
    """Plain-loop reference of :func:`plausibility_filter`: from each free pixel, search out."""
    _check_mask(intrusion)
    rows, cols = intrusion.shape
    out = intrusion.copy()
    for r in range(rows):
        for c in range(cols):
            if intrusion[r, c]:
                continue  # the search starts at free pixels
            for rr in range(max(0, r - radius_px), min(rows, r + radius_px + 1)):
                for cc in range(max(0, c - radius_px), min(cols, c + radius_px + 1)):
                    if intrusion[rr, cc] and distance_m[rr, cc] > minimum_m[rr, cc]:
                        out[rr, cc] = False
    return out


def _check_mask(mask: NDArray[np.generic]) -> None:
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise ValueError(f"intrusion map must be bool (H, W), got {mask.dtype} {mask.shape}")


class IntrusionDetector:
    """All of Thesis 5.2.2 for one background, with the settings of ``PerceptionConfig``.

    The filter settings are read from the one config tree (``offset_mm``,
    ``spike_filter``, ``spike_threshold``, ``plausibility_filter``,
    ``plausibility_radius_px``, ``invalid_is_intrusion``, ``min_amplitude``); there
    is no second set of defaults here. ``offset_flagged`` is True when the offset is
    above the 120 mm industrial limit (accepted, logged once, carried into every
    result).

    >>> cam = CameraModel.from_fov(3, 2, 40, 30)
    >>> bg = Background(np.full((2, 3), 3.0, np.float32), np.full((2, 3), 2.9, np.float32),
    ...     np.full((2, 3), 0.01, np.float32), np.zeros((2, 3), np.int32),
    ...     np.zeros((2, 3), bool), 1, "cam0", 3, 2, 0.0)
    >>> det = IntrusionDetector(bg, cam, PerceptionConfig(plausibility_filter=False))
    >>> d = np.array([[1.0, 2.95, np.nan], [3.0, 3.0, 3.0]], np.float32)
    >>> det.detect(d, np.full((2, 3), 500, np.uint16)).astype(int).tolist()
    [[1, 0, 1], [0, 0, 0]]
    """

    def __init__(
        self,
        background: Background,
        camera: CameraModel,
        config: PerceptionConfig | None = None,
    ) -> None:
        background.check_camera(camera)
        self.background = background
        self.camera = camera
        self.config = config if config is not None else PerceptionConfig()
        self.offset_flagged = offset_exceeds_limit(self.config.offset_mm)
        self._offset_m = self.config.offset_mm / 1000.0  # the config is in mm; the maps in m
        self._monitored = ~background.unusable

    def detect(self, distance_m: NDArray[np.float32], amplitude: NDArray[np.uint16]) -> BoolArray:
        """bool (H, W) filtered intrusion map of one frame (float32 metres, uint16 counts)."""
        return self.detect_with_valid(distance_m, amplitude)[0]

    def detect_with_valid(
        self, distance_m: NDArray[np.float32], amplitude: NDArray[np.uint16]
    ) -> tuple[BoolArray, BoolArray]:
        """As :meth:`detect`, also returning bool (H, W): the pixels with a valid distance.

        "Valid distance" is finite and positive (the amplitude threshold aside), as
        :func:`valid_mask` without an amplitude; computed once for both uses.
        """
        self.camera.check_image(distance_m, "distance")
        self.camera.check_image(amplitude, "amplitude")
        if distance_m.dtype != np.float32 or amplitude.dtype != np.uint16:
            raise ValueError(
                f"expected float32 distance and uint16 amplitude, got {distance_m.dtype} and "
                f"{amplitude.dtype}"
            )
        c = self.config
        valid_distance = valid_mask(distance_m)
        valid = valid_distance
        if c.min_amplitude > 0:
            valid = valid_distance & (amplitude >= c.min_amplitude)
        # Thesis 5.2.2.1, on valid pixels only (a zero reading is no measurement, not a near one).
        intrusion = offset_filter(distance_m, self.background.distance_m, self._offset_m, valid)
        if c.invalid_is_intrusion:
            intrusion |= ~valid & self._monitored  # Thesis 7.2
        if c.spike_filter:
            intrusion = spike_filter(intrusion, c.spike_threshold)
        if c.plausibility_filter:
            intrusion = plausibility_filter(
                intrusion, distance_m, self.background.minimum_m, c.plausibility_radius_px
            )
        return intrusion, valid_distance


def detect_intrusions(
    distance_m: NDArray[np.float32],
    amplitude: NDArray[np.uint16],
    background: Background,
    camera: CameraModel,
    config: PerceptionConfig | None = None,
) -> BoolArray:
    """One-shot form of :class:`IntrusionDetector` (Thesis 5.2.2)."""
    return IntrusionDetector(background, camera, config).detect(distance_m, amplitude)


__all__ = [
    "MAX_INDUSTRIAL_OFFSET_MM",
    "IntrusionDetector",
    "detect_intrusions",
    "near_free",
    "offset_exceeds_limit",
    "offset_filter",
    "plausibility_filter",
    "plausibility_filter_reference",
    "spike_filter",
    "spike_filter_reference",
    "valid_mask",
]

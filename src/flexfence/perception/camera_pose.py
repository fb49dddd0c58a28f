"""Has the camera moved since its background was taken? (fail safe; beyond the thesis)

A camera knocked or sagging on its mount moves its whole view: every background
pixel the camera still sees -- floor, walls, furniture -- reads a slightly different
distance, and the perception's calibration (where the robot is in the image, where
a pixel lies in the cell) no longer holds. Intrusions and people cover only part of
the view, so the check looks at what they leave:

1. ``diff = distance - background`` on pixels both see, keeping only small
   differences (``|diff| < near_m``: people, boxes and the robot differ by far more);
2. the median of ``diff`` in each tile of a ``tiles`` grid with enough such pixels;
3. a plane ``a + b x + c y`` fitted to the tile medians (x, y the tile centres in
   -1..1): a camera that moves along its view shifts ``a``, one that tilts tilts the
   plane; ``deviation_m`` is the plane's largest value at the image corners;
4. the camera has moved when ``deviation_m`` exceeds ``tolerance_m`` in ``needed``
   of the last ``window`` frames (a single odd frame is no move).

A move parallel to a flat floor under a camera that looks straight down changes no
distance the floor shows, so this check does not see it; the robot model's
mismatch check (the robot's silhouette against its expected image) sees large ones.

>>> import numpy as np
>>> from flexfence.frames import Frame
>>> bg = np.full((48, 64), 2.5, np.float32)
>>> monitor = CameraPoseMonitor("cam0", bg, np.zeros((48, 64), bool), tolerance_m=0.02)
>>> def frame(d):
...     return Frame(d.astype(np.float32), np.ones(d.shape, np.uint16), 0.0, camera_id="cam0")
>>> [monitor.check(frame(bg + 0.001)) for _ in range(3)]
[None, None, None]
>>> reasons = [monitor.check(frame(bg + 0.05)) for _ in range(3)]
>>> reasons[:2], reasons[2]
([None, None], 'camera cam0 moved: the background reads 50 mm off (tolerance 20 mm)')
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from flexfence.frames import Frame

MIN_TILES = 6  # a plane needs a few tiles that show background
STRIDE = 2  # pixels sampled: every STRIDE-th row and column


class CameraPoseMonitor:
    """One camera's check against its background (module docstring).

    Parameters
    ----------
    camera_id: the camera whose frames are checked.
    background_m: float32 (H, W) background distance, m (NaN: unusable).
    unusable: bool (H, W): background pixels outside the monitored area.
    tolerance_m: largest plane deviation (m) that is no move.
    near_m: differences beyond this (m) are objects, not background.
    tiles: rows, columns of the tile grid.
    min_share: share of a tile's pixels that must show background for its median.
    window, needed: the move is reported when ``needed`` of the last ``window``
        frames deviate.
    """

    def __init__(
        self,
        camera_id: str,
        background_m: NDArray[np.float32],
        unusable: NDArray[np.bool_],
        *,
        tolerance_m: float = 0.02,
        near_m: float = 0.15,
        tiles: tuple[int, int] = (6, 8),
        min_share: float = 0.25,
        window: int = 5,
        needed: int = 3,
    ) -> None:
        if not (tolerance_m > 0 and near_m > tolerance_m):
            raise ValueError(f"need 0 < tolerance_m < near_m, got {tolerance_m}, {near_m}")
        if not 1 <= needed <= window:
            raise ValueError(f"need 1 <= needed <= window, got {needed}, {window}")
        self.camera_id = camera_id
        # Every other pixel in each direction: a tile's median needs no more, at a quarter
        # of the cost.
        self.background_m = np.asarray(background_m, np.float32)[::STRIDE, ::STRIDE]
        self.usable = (
            np.isfinite(self.background_m) & ~np.asarray(unusable, bool)[::STRIDE, ::STRIDE]
        )
        self.tolerance_m = float(tolerance_m)
        self.near_m = float(near_m)
        self.min_share = float(min_share)
        self.needed = int(needed)
        self._recent: deque[bool] = deque(maxlen=int(window))
        h, w = self.background_m.shape
        rows, cols = tiles
        if not (1 <= rows <= h and 1 <= cols <= w):  # h, w: of the sampled image
            raise ValueError(f"tiles {tiles} do not fit an image of {w} x {h} pixels")
        self._tiles = (rows, cols)
        self._tile_px = (h // rows, w // cols)
        # Tile centres in -1..1, row-major: the plane's design matrix (rows * cols, 3).
        ys, xs = np.meshgrid(
            (np.arange(rows) + 0.5) / rows * 2.0 - 1.0,
            (np.arange(cols) + 0.5) / cols * 2.0 - 1.0,
            indexing="ij",
        )
        self._design = np.column_stack([np.ones(rows * cols), xs.ravel(), ys.ravel()])
        self.last_deviation_m = math.nan

    def deviation_m(self, distance_m: NDArray[np.floating]) -> float:
        """The plane's largest deviation at the image corners (m); NaN if too few tiles."""
        diff = np.asarray(distance_m, np.float32)[::STRIDE, ::STRIDE] - self.background_m
        with np.errstate(invalid="ignore"):
            keep = self.usable & np.isfinite(diff) & (np.abs(diff) < self.near_m)
        rows, cols = self._tiles
        th, tw = self._tile_px

        # (rows, cols, th * tw): one row of pixels per tile (the image cropped to whole tiles)
        def by_tile(a: NDArray[np.generic]) -> NDArray[np.generic]:
            a = a[: rows * th, : cols * tw].reshape(rows, th, cols, tw)
            return a.transpose(0, 2, 1, 3).reshape(rows, cols, th * tw)

        kept = by_tile(keep)
        enough = kept.sum(axis=2) >= self.min_share * th * tw
        if int(enough.sum()) < MIN_TILES:
            return math.nan
        # Median of each tile's kept pixels: sorted, NaN last (np.nanmedian is 10x slower).
        values = np.sort(np.where(kept[enough], by_tile(diff)[enough], np.nan), axis=1)
        counts = kept[enough].sum(axis=1)
        medians = values[np.arange(len(values)), (counts - 1) // 2]
        A = self._design[enough.ravel()]
        (a, b, c), *_ = np.linalg.lstsq(A, medians.astype(np.float64), rcond=None)
        return float(max(abs(a + sx * b + sy * c) for sx in (-1, 1) for sy in (-1, 1)))

    def check(self, frame: Frame) -> str | None:
        """The reason the camera counts as moved after this frame, else None.

        A frame with too little background in view (a crowd, a covered lens) counts as
        no evidence either way; the frame checks (invalid pixels) judge such frames.
        """
        deviation = self.deviation_m(frame.distance)
        self.last_deviation_m = deviation
        self._recent.append(math.isfinite(deviation) and deviation > self.tolerance_m)
        if sum(self._recent) < self.needed:
            return None
        return (
            f"camera {self.camera_id} moved: the background reads {deviation * 1e3:.0f} mm off "
            f"(tolerance {self.tolerance_m * 1e3:.0f} mm)"
            if math.isfinite(deviation)
            else f"camera {self.camera_id} moved: its background no longer matches"
        )

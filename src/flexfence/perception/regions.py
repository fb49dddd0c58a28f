"""Virtual robot base, regions, size filter and the robot's region (Thesis 5.2.3-5.2.4).

Regions are 8-connected groups of intruding pixels with their holes filled
(Thesis 5.2.4.1: the robot may not work above or below an object, so a hole in a
region changes nothing). A region lying in another's hole becomes part of it.

Two implementations give the same regions (tested by a property test):

- :func:`label_regions_reference`, the thesis's outline-and-fill algorithm in
  plain Python (outline by neighbour search with backtracking along one-pixel
  threads, fill top-down and bottom-up, keep the intersection);
- :func:`label_regions`, the fast path: flood-fill the outside to fill holes,
  then OpenCV's 8-connected components.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]
LabelArray = NDArray[np.int32]

#: The 8 directions, clockwise on screen (rows grow downwards), starting north.
DIRECTIONS: tuple[tuple[int, int], ...] = (
    (-1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
    (1, 0),
    (1, -1),
    (0, -1),
    (-1, -1),
)
_EAST = 2


def _check_mask(mask: NDArray[np.generic], name: str = "intrusion map") -> None:
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise ValueError(f"{name} must be bool (H, W), got {mask.dtype} {mask.shape}")


# --- virtual robot base (Thesis 5.2.3) ---------------------------------------------------


def virtual_base_mask(
    shape: tuple[int, int], centre_rc: tuple[float, float], radius_px: float
) -> BoolArray:
    """bool (H, W): pixels whose centre is within ``radius_px`` of the base centre (Thesis 5.2.3).

    The distance of every pixel ``(row, col)`` to ``centre_rc`` is computed by
    Pythagoras; equal or less than the radius is base. The circle is cut at the
    image border (fig. 53b).

    >>> virtual_base_mask((3, 4), (0, 0), 1.0).astype(int).tolist()
    [[1, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]]
    """
    if radius_px < 0 or not np.isfinite(radius_px):
        raise ValueError(f"base radius must be >= 0 px, got {radius_px}")
    rows = np.arange(shape[0], dtype=np.float64)[:, None] - centre_rc[0]
    cols = np.arange(shape[1], dtype=np.float64)[None, :] - centre_rc[1]
    return np.asarray(rows**2 + cols**2 <= float(radius_px) ** 2)


@dataclass(frozen=True)
class VirtualBase:
    """The robot base as the user targeted it: centre ``(row, col)`` and radius, in pixels."""

    centre_rc: tuple[float, float]
    radius_px: float
    shape: tuple[int, int]
    mask: BoolArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        r, c = self.centre_rc
        if not (0 <= r < self.shape[0] and 0 <= c < self.shape[1]):
            raise ValueError(
                f"base centre {self.centre_rc} (row, col) lies outside the image {self.shape}"
            )
        mask = virtual_base_mask(self.shape, self.centre_rc, self.radius_px)
        mask.setflags(write=False)
        object.__setattr__(self, "mask", mask)

    @cached_property
    def centre_pixel(self) -> tuple[int, int]:
        """Integer pixel ``(row, col)`` holding the centre."""
        return (int(self.centre_rc[0]), int(self.centre_rc[1]))


# --- reference: outline and fill (Thesis 5.2.4.1) ----------------------------------------


def trace_outline(
    mask: BoolArray, start: tuple[int, int], *, thesis_stop: bool = False
) -> list[tuple[int, int]]:
    """Outer outline of the region containing ``start``, clockwise (Thesis 5.2.4.1, fig. 55).

    ``start`` must be the region's first pixel in row-major order. From each outline
    pixel the search begins at the last direction reversed and turned 45 degrees
    clockwise and turns clockwise until an intrusion is found; the reversed last
    direction comes last, which walks back along one-pixel threads.

    The thesis stops when the next pixel is the starting pixel. That misses part of
    a region whose starting pixel is a junction (e.g. a thread leaving it to the
    lower left), so by default the trace stops when the *first step* (start to its
    successor) would be repeated; ``thesis_stop=True`` gives the literal rule.

    >>> m = np.array([[0, 1, 1], [1, 0, 0]], bool)
    >>> trace_outline(m, (0, 1))
    [(0, 1), (0, 2), (0, 1), (1, 0)]
    >>> trace_outline(m, (0, 1), thesis_stop=True)   # misses (1, 0)
    [(0, 1), (0, 2)]
    """
    rows, cols = mask.shape

    def step(r: int, c: int, arrived: int) -> tuple[int, int, int] | None:
        first = (arrived + 5) % 8  # reversed (+4) and turned 45 degrees clockwise (+1)
        for k in range(8):
            d = (first + k) % 8
            rr, cc = r + DIRECTIONS[d][0], c + DIRECTIONS[d][1]
            if 0 <= rr < rows and 0 <= cc < cols and mask[rr, cc]:
                return rr, cc, d
        return None

    outline = [start]
    nxt = step(start[0], start[1], _EAST)  # the row scan arrived moving east
    if nxt is None:
        return outline  # a single pixel
    second = (nxt[0], nxt[1])
    r, c, d = nxt
    limit = 8 * mask.size + 8
    for _ in range(limit):
        if thesis_stop and (r, c) == start:
            return outline
        following = step(r, c, d)
        assert following is not None  # a pixel reached from a neighbour has that neighbour
        if (r, c) == start and (following[0], following[1]) == second:
            return outline
        outline.append((r, c))
        r, c, d = following
    raise RuntimeError("outline tracing did not close")  # pragma: no cover - a bug guard


def _runs(outline_row: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open column ranges of non-outline pixels between two outline pixels of a row."""
    cols = np.flatnonzero(outline_row)
    return [(int(a) + 1, int(b)) for a, b in itertools.pairwise(cols) if b - a > 1]


def fill_outline(outline: BoolArray, *, thesis_rounds: bool = False) -> BoolArray:
    """Fill an outline: top-down and bottom-up, keeping the intersection (Thesis fig. 56-57).

    A run of pixels between two outline pixels of one row is filled top-down when
    every pixel above it is outline or filled, bottom-up when every pixel below is;
    the region is the outline plus the runs filled both ways. One round of the two
    passes (the thesis, ``thesis_rounds=True``) still fills a pocket that is open to
    the outside through a corridor bending up and then down; so the two passes are
    repeated, each only over the runs the previous round kept, until nothing
    changes. On shapes without such corridors the first round already settles.

    Parameters
    ----------
    outline:
        bool (H, W), the outline pixels of one region.

    Returns
    -------
    bool (H, W): outline plus filled interior.

    >>> ring = np.ones((3, 3), bool); ring[1, 1] = False
    >>> fill_outline(ring).all()
    np.True_
    """
    rows = outline.shape[0]
    runs = [_runs(outline[r]) for r in range(rows)]
    keep = [[True] * len(row_runs) for row_runs in runs]

    def one_pass(order: range, neighbour: int) -> list[list[bool]]:
        filled = np.zeros_like(outline)
        result = [[False] * len(row_runs) for row_runs in runs]
        for r in order:
            n = r + neighbour
            for i, (a, b) in enumerate(runs[r]):
                if not keep[r][i] or not 0 <= n < rows:
                    continue
                if np.all(outline[n, a:b] | filled[n, a:b]):
                    filled[r, a:b] = True
                    result[r][i] = True
        return result

    while True:
        top_down = one_pass(range(rows), -1)
        bottom_up = one_pass(range(rows - 1, -1, -1), +1)
        new_keep = [
            [t and b for t, b in zip(td, bu, strict=True)]
            for td, bu in zip(top_down, bottom_up, strict=True)
        ]
        changed = new_keep != keep
        keep = new_keep
        if thesis_rounds or not changed:
            break
    region = outline.copy()
    for r in range(rows):
        for i, (a, b) in enumerate(runs[r]):
            if keep[r][i]:
                region[r, a:b] = True
    return region


def label_regions_reference(
    intrusion: BoolArray, *, thesis_literal: bool = False
) -> tuple[LabelArray, int]:
    """Regions by outlining and filling, one after the other (Thesis 5.2.4.1).

    Rows are searched for the first intrusion; its region is outlined, filled,
    labelled and removed from the map, and the search goes on until every intrusion
    belongs to a region. ``thesis_literal=True`` uses the thesis's stop rule and a
    single fill round (see :func:`trace_outline`, :func:`fill_outline`).

    Returns
    -------
    (labels, n): int32 (H, W) with 0 = none and 1..n in the order found.

    >>> m = np.array([[1, 1, 1, 0], [1, 0, 1, 0], [1, 1, 1, 0], [0, 0, 0, 1]], bool)
    >>> labels, n = label_regions_reference(m)   # hole filled; diagonal pixel joins
    >>> n, int(labels[1, 1]), int(labels[3, 3])
    (1, 1, 1)
    """
    _check_mask(intrusion)
    remaining = intrusion.copy()
    labels = np.zeros(intrusion.shape, np.int32)
    n = 0
    while True:
        flat = np.flatnonzero(remaining)
        if flat.size == 0:
            return labels, n
        start = (int(flat[0] // remaining.shape[1]), int(flat[0] % remaining.shape[1]))
        outline = np.zeros_like(remaining)
        for r, c in trace_outline(remaining, start, thesis_stop=thesis_literal):
            outline[r, c] = True
        region = fill_outline(outline, thesis_rounds=thesis_literal)
        n += 1
        labels[region] = n
        remaining &= ~region


# --- fast path ---------------------------------------------------------------------------


def fill_holes(mask: BoolArray) -> BoolArray:
    """bool (H, W): ``mask`` plus every free pixel not 4-connected to the outside.

    >>> ring = np.ones((3, 3), bool); ring[1, 1] = False
    >>> bool(fill_holes(ring)[1, 1])
    True
    """
    rows, cols = mask.shape
    padded = np.zeros((rows + 2, cols + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    flood_mask = np.zeros((rows + 4, cols + 4), np.uint8)
    cv2.floodFill(padded, flood_mask, (0, 0), 2, flags=4)  # the outside, 4-connected
    return np.asarray(padded[1:-1, 1:-1] != 2)


def label_regions(intrusion: BoolArray) -> tuple[LabelArray, int]:
    """Fast path of :func:`label_regions_reference`: fill holes, then 8-connected components.

    Labels are 1..n, 0 = none; their order may differ from the reference's.
    """
    labels, n, _ = label_regions_with_sizes(intrusion)
    return labels, n


def label_regions_with_sizes(
    intrusion: BoolArray,
) -> tuple[LabelArray, int, NDArray[np.int64]]:
    """As :func:`label_regions`, also returning the pixel count per label (index 0 = none)."""
    _check_mask(intrusion)
    filled = fill_holes(intrusion)
    # With BBDT OpenCV computes the statistics about three times faster than by default here.
    count, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
        filled.view(np.uint8), 8, cv2.CV_32S, cv2.CCL_BBDT
    )
    sizes = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    sizes[0] = 0
    return np.asarray(labels, np.int32), int(count) - 1, sizes


def size_filter(
    labels: LabelArray, sizes: NDArray[np.int64], min_region_px: int
) -> tuple[LabelArray, NDArray[np.int64]]:
    """Drop regions smaller than ``min_region_px`` and renumber the rest 1..k (Thesis 5.2.4.2).

    ``sizes[i]`` is the pixel count of label ``i`` (index 0 ignored). Returns the
    new labels and sizes.

    >>> labels = np.array([[1, 0, 2, 2]], np.int32)
    >>> new, sizes = size_filter(labels, np.array([0, 1, 2]), 2)
    >>> new.tolist(), sizes.tolist()
    ([[0, 0, 1, 1]], [0, 2])
    """
    keep = sizes >= min_region_px
    keep[0] = False
    if keep[1:].all():
        return labels, sizes
    lut = np.zeros(sizes.shape[0], np.int32)
    lut[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    new_sizes = np.concatenate([[0], sizes[keep]]).astype(np.int64)
    return np.take(lut, labels), new_sizes


@dataclass(frozen=True, eq=False)
class Regions:
    """Regions of one frame (Thesis 5.2.4).

    Attributes
    ----------
    labels:
        int32 (H, W): 0 = none, 1..n regions that passed the size filter.
    sizes:
        int64 (n + 1,): pixel count per label; ``sizes[0] = 0``.
    robot_id:
        Label of the region holding the base centre; 0 if none (Thesis 5.2.4.3).
    object_ids:
        Every other label: dynamic objects.
    """

    labels: LabelArray
    sizes: NDArray[np.int64]
    robot_id: int
    object_ids: tuple[int, ...]

    def __post_init__(self) -> None:
        self.labels.setflags(write=False)
        self.sizes.setflags(write=False)

    @property
    def count(self) -> int:
        return int(self.sizes.shape[0]) - 1

    def set_masks(self, robot_mask: BoolArray, object_mask: BoolArray) -> None:
        """Give :attr:`robot_mask` and :attr:`object_mask` when the caller has them already.

        They must equal what the properties compute (``labels == robot_id``, and
        the other labelled pixels); the caller's arrays are then used as they are.
        """
        self.__dict__["robot_mask"] = robot_mask
        self.__dict__["object_mask"] = object_mask

    @cached_property
    def robot_mask(self) -> BoolArray:
        """bool (H, W): the robot's region (all False if none)."""
        if self.robot_id == 0:
            return np.zeros(self.labels.shape, bool)
        return np.asarray(self.labels == self.robot_id)

    @cached_property
    def object_mask(self) -> BoolArray:
        """bool (H, W): all object regions."""
        return np.asarray((self.labels != 0) & ~self.robot_mask)


def find_regions(
    intrusion: BoolArray,
    base: VirtualBase | None = None,
    *,
    min_region_px: int = 12,
    reference: bool = False,
) -> Regions:
    """Add the virtual base, grow regions, size-filter, find the robot (Thesis 5.2.3-5.2.4.3).

    Parameters
    ----------
    intrusion:
        bool (H, W), the filtered intrusion map.
    base:
        The virtual robot base, added after filtering (Thesis 5.2.3); None: no robot.
    min_region_px:
        Regions with fewer pixels are noise (Thesis 5.2.4.2).
    reference:
        Use the outline-and-fill reference instead of the fast path.

    >>> m = np.zeros((5, 8), bool); m[0, 7] = True; m[2:5, 5:8] = True
    >>> base = VirtualBase((1.0, 1.0), 1.0, (5, 8))
    >>> r = find_regions(m, base, min_region_px=2)
    >>> r.count, int(r.labels[1, 1]) == r.robot_id, len(r.object_ids)
    (2, True, 1)
    """
    _check_mask(intrusion)
    if base is not None:
        if base.shape != intrusion.shape:
            raise ValueError(f"base is for images {base.shape}, map is {intrusion.shape}")
        intrusion = intrusion | base.mask
    if reference:
        labels, n = label_regions_reference(intrusion)
        sizes = np.bincount(labels.ravel(), minlength=n + 1).astype(np.int64)
        sizes[0] = 0
    else:
        labels, n, sizes = label_regions_with_sizes(intrusion)
    labels, sizes = size_filter(labels, sizes, min_region_px)
    robot_id = 0
    if base is not None:
        robot_id = int(labels[base.centre_pixel])
    object_ids = tuple(i for i in range(1, int(sizes.shape[0])) if i != robot_id)
    return Regions(labels=labels, sizes=sizes, robot_id=robot_id, object_ids=object_ids)

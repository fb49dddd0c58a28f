"""Reachable space: the flexible fence around the robot (Thesis 5.5.3).

From the base centre a line is drawn to every pixel on the image border, in
order around the border. Along each line every pixel is checked; the first one
holding a (non-robot) intrusion, or the border pixel when none does, is stored
as unreachable. The stored pixels, in border order, are the closed borderline:
the first pixels the robot cannot reach (Thesis fig. 65).

Lines are 4-connected (every diagonal step passes through the side pixel the
exact line is nearer to), so a line cannot slip between the two pixels of a
diagonal step of an 8-connected object.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]

_BLOCK_PX = 8


def border_pixels(shape: tuple[int, int]) -> NDArray[np.int32]:
    """int32 (N, 2) ``(row, col)`` of the border, clockwise from the top-left corner.

    >>> border_pixels((3, 3)).tolist()
    [[0, 0], [0, 1], [0, 2], [1, 2], [2, 2], [2, 1], [2, 0], [1, 0]]
    """
    rows, cols = shape
    if rows < 1 or cols < 1:
        raise ValueError(f"image shape must be positive, got {shape}")
    if rows == 1:
        return np.stack([np.zeros(cols, np.int32), np.arange(cols, dtype=np.int32)], axis=1)
    if cols == 1:
        return np.stack([np.arange(rows, dtype=np.int32), np.zeros(rows, np.int32)], axis=1)
    top = [(0, c) for c in range(cols)]
    right = [(r, cols - 1) for r in range(1, rows)]
    bottom = [(rows - 1, c) for c in range(cols - 2, -1, -1)]
    left = [(r, 0) for r in range(rows - 2, 0, -1)]
    return np.array(top + right + bottom + left, np.int32)


def line_pixels(start: tuple[int, int], end: tuple[int, int]) -> NDArray[np.int32]:
    """int32 (K, 2): 4-connected digital line from ``start`` to ``end`` (both included).

    >>> line_pixels((0, 0), (2, 2)).tolist()
    [[0, 0], [0, 1], [1, 1], [1, 2], [2, 2]]
    >>> line_pixels((1, 1), (1, 3)).tolist()
    [[1, 1], [1, 2], [1, 3]]
    """
    r0, c0 = start
    r1, c1 = end
    dr, dc = r1 - r0, c1 - c0
    steps = max(abs(dr), abs(dc))
    if steps == 0:
        return np.array([[r0, c0]], np.int32)
    k = np.arange(steps + 1)
    rows = r0 + np.floor(k * dr / steps + 0.5).astype(np.int64)
    cols = c0 + np.floor(k * dc / steps + 0.5).astype(np.int64)
    out = [(int(rows[0]), int(cols[0]))]
    for i in range(1, steps + 1):
        pr, pc = out[-1]
        nr, nc = int(rows[i]), int(cols[i])
        if nr != pr and nc != pc:
            # Diagonal step: go through the side pixel whose centre is nearer the exact line.
            side_a, side_b = (pr, nc), (nr, pc)
            out.append(min(side_a, side_b, key=lambda p: _line_distance(p, start, end)))
        out.append((nr, nc))
    return np.array(out, np.int32)


def _line_distance(p: tuple[int, int], a: tuple[int, int], b: tuple[int, int]) -> float:
    (pr, pc), (ar, ac), (br, bc) = p, a, b
    return abs((br - ar) * (pc - ac) - (bc - ac) * (pr - ar))


class ReachableSpace:
    """Borderline of the reachable space for one image size and base centre (Thesis 5.5.3).

    The lines are computed once here; :meth:`borderline` runs per frame.

    Parameters
    ----------
    shape:
        Image shape ``(rows, cols)``.
    centre_rc:
        Base centre pixel ``(row, col)``.

    >>> rs = ReachableSpace((5, 5), (2, 2))
    >>> obstacles = np.zeros((5, 5), bool); obstacles[2, 3] = True
    >>> line = rs.borderline(obstacles)
    >>> [2, 3] in line.tolist(), [2, 4] in line.tolist()   # stopped before the border
    (True, False)
    """

    def __init__(self, shape: tuple[int, int], centre_rc: tuple[int, int]) -> None:
        rows, cols = shape
        r, c = int(centre_rc[0]), int(centre_rc[1])
        if not (0 <= r < rows and 0 <= c < cols):
            raise ValueError(f"base centre {centre_rc} lies outside the image {shape}")
        self.shape = (rows, cols)
        self.centre_rc = (r, c)
        self.border = border_pixels(self.shape)
        lines = [line_pixels((r, c), (int(b[0]), int(b[1]))) for b in self.border]
        self.lengths = np.array([len(line) for line in lines], np.int64)
        sentinel = rows * cols  # index of an always-set element appended to the map
        width = int(self.lengths.max()) + 1  # every line ends in the sentinel: argmax finds one
        flat = np.full((len(lines), width), sentinel, np.int64)
        for i, line in enumerate(lines):
            flat[i, : len(line)] = line[:, 0] * cols + line[:, 1]
        self._flat: NDArray[np.signedinteger] = flat.astype(
            np.int32 if rows * cols < 2**31 - 1 else np.int64
        )
        self._buffer = np.zeros(rows * cols + 1, bool)
        # Coarse pass: a line needs the pixel check only if a block it crosses holds an obstacle.
        block = _BLOCK_PX
        self._coarse_shape = (-(-rows // block), -(-cols // block))
        coarse_cols = self._coarse_shape[1]
        coarse_lines = []
        for line in lines:
            cells = (line[:, 0] // block) * coarse_cols + line[:, 1] // block
            keep = np.concatenate([[True], cells[1:] != cells[:-1]])
            coarse_lines.append(cells[keep])
        coarse_sentinel = self._coarse_shape[0] * coarse_cols  # always-free element
        coarse_width = max(len(c) for c in coarse_lines) + 1
        coarse = np.full((len(lines), coarse_width), coarse_sentinel, np.int32)
        for i, cells in enumerate(coarse_lines):
            coarse[i, : len(cells)] = cells
        self._coarse = coarse
        self._padded = np.zeros(
            (self._coarse_shape[0] * block, self._coarse_shape[1] * block), np.uint8
        )
        self._coarse_buffer = np.zeros(coarse_sentinel + 1, bool)
        # Each line's border pixel: where it stops without an obstacle.
        self._rc = np.stack(np.divmod(np.arange(rows * cols), cols), axis=1).astype(np.int32)
        self._last = self._flat[np.arange(self._flat.shape[0]), self.lengths - 1].astype(np.int64)

    def stop_pixels(self, obstacles: BoolArray) -> NDArray[np.int32]:
        """int32 (N, 2): per border pixel (in border order) where its line stopped."""
        return self._rc[self._stops(obstacles)]

    def _stops(self, obstacles: BoolArray) -> NDArray[np.int64]:
        """int64 (N,): flat index per border pixel (in border order) where its line stopped."""
        if obstacles.shape != self.shape or obstacles.dtype != np.bool_:
            raise ValueError(
                f"obstacle map must be bool {self.shape}, got {obstacles.dtype} {obstacles.shape}"
            )
        rows, cols = self.shape
        stop = self._last.copy()
        padded = self._padded
        padded[:rows, :cols] = obstacles
        block = _BLOCK_PX
        # One block row of 8 bytes is one uint64: OR the block's rows, test for non-zero.
        words = padded.view(np.uint64).reshape(self._coarse_shape[0], block, self._coarse_shape[1])
        self._coarse_buffer[:-1] = np.bitwise_or.reduce(words, axis=1).ravel() != 0
        # np.take: indexing with int32 arrays is several times slower.
        candidates = np.flatnonzero(np.take(self._coarse_buffer, self._coarse).any(axis=1))
        if candidates.size:
            buffer = self._buffer
            buffer[:-1] = obstacles.ravel()
            buffer[-1] = True
            flat = self._flat[candidates]
            hits = np.take(buffer, flat)
            # The first obstacle, or the border pixel at the latest.
            first = np.minimum(hits.argmax(axis=1), self.lengths[candidates] - 1)
            stop[candidates] = np.take_along_axis(flat, first[:, None], axis=1)[:, 0]
        return stop

    def borderline(self, obstacles: BoolArray) -> NDArray[np.int32]:
        """int32 (M, 2): the closed borderline, stop pixels in border order, repeats removed.

        Consecutive equal pixels are merged (also last-to-first), so the line is a
        closed polygon through the remembered pixels (Thesis fig. 65f).
        """
        stop = self._stops(obstacles)
        keep = np.empty(stop.shape, bool)
        keep[0] = stop[0] != stop[-1]
        np.not_equal(stop[1:], stop[:-1], out=keep[1:])
        if not keep.any():
            return self._rc[stop[:1]]
        return self._rc[stop[keep]]

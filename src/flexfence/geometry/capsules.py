"""Capsules (swept spheres) and exact distances between them.

Robot links and body parts of people are capsules: a segment ``a``-``b`` and a
radius. A sphere is a capsule with ``a == b``. All coordinates in metres in one
common frame (the cell's world frame = robot base frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Capsule:
    """A capsule: segment from ``a_m`` to ``b_m`` (shape (3,), metres) swept by ``radius_m``."""

    a_m: FloatArray
    b_m: FloatArray
    radius_m: float
    name: str = ""

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.b_m - self.a_m))


def segment_segment_distance(
    p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray
) -> float:
    """Minimum distance in metres between segments ``p0-p1`` and ``q0-q1`` (each shape (3,)).

    Closest points of two segments by clamped parameters (Ericson, Real-Time
    Collision Detection, 5.1.9), robust to degenerate (zero-length) segments.

    >>> a = np.array([0.0, 0, 0]); b = np.array([1.0, 0, 0])
    >>> c = np.array([0.5, 1, 0]); d = np.array([0.5, 2, 0])
    >>> segment_segment_distance(a, b, c, d)
    1.0
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = float(d1 @ d1)
    e = float(d2 @ d2)
    f = float(d2 @ r)
    eps = 1e-12
    if a <= eps and e <= eps:
        return float(np.linalg.norm(r))
    if a <= eps:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= eps:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = float(d1 @ d2)
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    closest_p = p0 + d1 * s
    closest_q = q0 + d2 * t
    return float(np.linalg.norm(closest_p - closest_q))


def capsule_distance(first: Capsule, second: Capsule) -> float:
    """Surface-to-surface distance in metres between two capsules; negative when they overlap."""
    axis_distance = segment_segment_distance(first.a_m, first.b_m, second.a_m, second.b_m)
    return axis_distance - first.radius_m - second.radius_m


def min_capsule_distance(group_a: list[Capsule], group_b: list[Capsule]) -> float:
    """Smallest surface distance in metres between any capsule of ``group_a`` and of ``group_b``.

    Returns ``inf`` when either group is empty.
    """
    best = float("inf")
    for first in group_a:
        for second in group_b:
            best = min(best, capsule_distance(first, second))
    return best

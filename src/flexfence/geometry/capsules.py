"""Capsules (swept spheres) and exact distances between them.

Robot links and body parts of people are capsules: a segment ``a``-``b`` and a
radius. A sphere is a capsule with ``a == b``. All coordinates in metres in one
common frame (the cell's world frame = robot base frame).
"""

from __future__ import annotations

import math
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

    The smaller of the four end-point-to-segment distances and, when both lines'
    closest points lie inside both segments, their distance. No length threshold: a
    segment of any length, zero included, is exact (a 1e-7 m segment is no point).

    >>> a = np.array([0.0, 0, 0]); b = np.array([1.0, 0, 0])
    >>> c = np.array([0.5, 1, 0]); d = np.array([0.5, 2, 0])
    >>> segment_segment_distance(a, b, c, d)
    1.0
    """
    # Plain floats: for 3-vectors this is ten times faster than numpy calls.
    P0, P1 = _xyz(p0), _xyz(p1)
    Q0, Q1 = _xyz(q0), _xyz(q1)
    d1 = _sub(P1, P0)
    d2 = _sub(Q1, Q0)
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    # The minimum lies at an end of one segment (four point-segment distances, exact for any
    # length, zero included) or at an inner point of both (the two lines' closest points).
    best = min(
        _point_segment_distance(P0, Q0, d2, e),
        _point_segment_distance(P1, Q0, d2, e),
        _point_segment_distance(Q0, P0, d1, a),
        _point_segment_distance(Q1, P0, d1, a),
    )
    n = _cross(d1, d2)  # zero for parallel lines and for point segments
    n2 = _dot(n, n)  # |d1 x d2|^2 without the cancellation of a * e - (d1 . d2)^2
    if n2 > 0.0:
        w = _sub(Q0, P0)
        s = _dot(_cross(w, d2), n) / n2
        t = _dot(_cross(w, d1), n) / n2
        if 0.0 < s < 1.0 and 0.0 < t < 1.0:
            gap = _sub(_add(P0, d1, s), _add(Q0, d2, t))
            best = min(best, math.sqrt(_dot(gap, gap)))
    return best


_Vec = tuple[float, float, float]


def _xyz(v: FloatArray) -> _Vec:
    return (float(v[0]), float(v[1]), float(v[2]))


def _sub(u: _Vec, v: _Vec) -> _Vec:
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _add(u: _Vec, v: _Vec, k: float) -> _Vec:
    return (u[0] + v[0] * k, u[1] + v[1] * k, u[2] + v[2] * k)


def _dot(u: _Vec, v: _Vec) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross(u: _Vec, v: _Vec) -> _Vec:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _point_segment_distance(x: _Vec, q0: _Vec, d: _Vec, length2: float) -> float:
    """Distance from point ``x`` to the segment ``q0 + u * d``, u in [0, 1] (``length2 = d.d``)."""
    u = 0.0 if length2 == 0.0 else min(max(_dot(_sub(x, q0), d) / length2, 0.0), 1.0)
    gap = _sub(x, _add(q0, d, u))
    return math.sqrt(_dot(gap, gap))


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


def points_capsules_distance(points_m: FloatArray, capsules: list[Capsule]) -> FloatArray:
    """float64 (N,): each point's (N, 3) smallest surface distance in metres to ``capsules``.

    Negative inside a capsule; ``inf`` for every point when there is no capsule.

    >>> c = Capsule(np.zeros(3), np.array([1.0, 0, 0]), 0.1)
    >>> points_capsules_distance(np.array([[0.5, 0.3, 0], [2.0, 0, 0]]), [c]).round(6).tolist()
    [0.2, 0.9]
    """
    points = np.asarray(points_m, dtype=float).reshape(-1, 3)
    best = np.full(points.shape[0], np.inf)
    for capsule in capsules:
        axis = capsule.b_m - capsule.a_m
        length2 = float(axis @ axis)
        rel = points - capsule.a_m
        t = np.clip(rel @ axis / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(points))
        gap = np.linalg.norm(rel - t[:, None] * axis, axis=1) - capsule.radius_m
        best = np.minimum(best, gap)
    return best

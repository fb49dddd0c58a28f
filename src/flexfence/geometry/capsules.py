"""Capsules (swept spheres) and exact distances between them.

Robot links and body parts of people are capsules: a segment ``a``-``b`` and a
radius. A sphere is a capsule with ``a == b``. All coordinates in metres in one
common frame (the cell's world frame = robot base frame).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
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


# --- vectorised over capsule pairs (the fast path; tests/evaluation/test_distances.py
# checks it against min_capsule_distance) ----------------------------------------------

_EPS = 1e-12


def stack_capsules(capsules: Sequence[Capsule]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The capsules' ends (K, 3), (K, 3) and radii (K,), float64, metres."""
    a = np.array([c.a_m for c in capsules], dtype=float).reshape(-1, 3)
    b = np.array([c.b_m for c in capsules], dtype=float).reshape(-1, 3)
    r = np.array([c.radius_m for c in capsules], dtype=float)
    return a, b, r


def segment_distances(p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray) -> FloatArray:
    """Distances (N, M) between segments ``p0[i]-p1[i]`` (N, 3) and ``q0[j]-q1[j]`` (M, 3), m.

    >>> p0 = np.array([[0.0, 0, 0]]); p1 = np.array([[1.0, 0, 0]])
    >>> q0 = np.array([[0.5, 1, 0], [2.0, 0, 0]]); q1 = np.array([[0.5, 2, 0], [3.0, 0, 0]])
    >>> segment_distances(p0, p1, q0, q1).round(6).tolist()
    [[1.0, 1.0]]
    """
    d1 = (p1 - p0)[:, None, :]  # (N, 1, 3)
    d2 = (q1 - q0)[None, :, :]  # (1, M, 3)
    r = p0[:, None, :] - q0[None, :, :]  # (N, M, 3)
    a = np.broadcast_to(np.sum(d1 * d1, axis=-1), r.shape[:2])
    e = np.broadcast_to(np.sum(d2 * d2, axis=-1), r.shape[:2])
    b = np.sum(d1 * d2, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    a_ok, e_ok = a > _EPS, e > _EPS
    safe_a = np.where(a_ok, a, 1.0)
    safe_e = np.where(e_ok, e, 1.0)
    denom = a * e - b * b
    s = np.where(
        denom > _EPS, np.clip((b * f - c * e) / np.where(denom > _EPS, denom, 1.0), 0, 1), 0.0
    )
    t = (b * s + f) / safe_e
    low, high = t < 0.0, t > 1.0
    s = np.where(
        low, np.clip(-c / safe_a, 0, 1), np.where(high, np.clip((b - c) / safe_a, 0, 1), s)
    )
    t = np.clip(t, 0.0, 1.0)
    # degenerate segments (points), as in the reference
    s = np.where(~a_ok, 0.0, np.where(~e_ok, np.clip(-c / safe_a, 0, 1), s))
    t = np.where(~e_ok, 0.0, np.where(~a_ok, np.clip(f / safe_e, 0, 1), t))
    closest = r + d1 * s[..., None] - d2 * t[..., None]
    return np.asarray(np.linalg.norm(closest, axis=-1), dtype=float)


def min_capsule_distance_fast(group_a: Sequence[Capsule], group_b: Sequence[Capsule]) -> float:
    """Smallest surface distance (m) between the groups; ``inf`` if either is empty."""
    if not group_a or not group_b:
        return math.inf
    pa, pb, ra = stack_capsules(group_a)
    qa, qb, rb = stack_capsules(group_b)
    gaps = segment_distances(pa, pb, qa, qb) - ra[:, None] - rb[None, :]
    return float(gaps.min())


def distances_to_groups(
    robot: Sequence[Capsule], groups: Mapping[str, Sequence[Capsule]]
) -> dict[str, float]:
    """Smallest surface distance (m) from ``robot`` to each non-empty group, in one pass."""
    names = [name for name, caps in groups.items() if caps]
    if not robot or not names:
        return {}
    everyone = [c for name in names for c in groups[name]]
    pa, pb, ra = stack_capsules(robot)
    qa, qb, rb = stack_capsules(everyone)
    gaps = (segment_distances(pa, pb, qa, qb) - ra[:, None] - rb[None, :]).min(axis=0)
    starts = np.cumsum([0] + [len(groups[name]) for name in names[:-1]])
    return {
        name: float(v) for name, v in zip(names, np.minimum.reduceat(gaps, starts), strict=True)
    }

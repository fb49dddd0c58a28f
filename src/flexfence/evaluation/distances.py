"""Truth distances for the metrics, vectorised over capsule pairs (a fast path).

Measuring a run computes the robot-to-person distance in every frame; the
plain reference, :func:`flexfence.geometry.capsules.min_capsule_distance`,
loops over capsule pairs in Python. :func:`min_capsule_distance_fast` (in
:mod:`flexfence.geometry.capsules`, re-exported here; the simulated cell uses it
too) does the same clamped-parameter closest points (Ericson 5.1.9) for all
pairs at once with numpy; tests/evaluation/test_distances.py checks that both
agree.
Boxes (:class:`flexfence.sim.world.PlacedBox`) are measured by a golden-section
search along each capsule's axis, after a bounding-sphere test that settles
most pairs at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from flexfence.geometry.capsules import (  # the vectorised pairs live with the reference
    Capsule,
    distances_to_groups,
    min_capsule_distance_fast,
    segment_distances,
    stack_capsules,
)
from flexfence.sim.world import PlacedBox

FloatArray = NDArray[np.float64]

__all__ = [
    "capsule_box_distance_m",
    "distances_to_groups",
    "min_capsule_distance_fast",
    "segment_distances",
    "touches_box",
]


def capsule_box_distance_m(capsule: Capsule, box: PlacedBox, iterations: int = 40) -> float:
    """Surface distance from a capsule to a box (yawed about z), metres; <= 0: touching.

    The distance of a point on the capsule's axis to the box is convex along the axis,
    so a golden-section search over the axis finds its minimum (to ~1e-8 of the
    axis length after 40 iterations); the capsule's radius is then subtracted.

    >>> box = PlacedBox(np.array([1.0, 0.0, 0.5]), (0.1, 0.1, 0.5), 0.0)
    >>> c = Capsule(np.array([1.5, -1.0, 0.5]), np.array([1.5, 1.0, 0.5]), 0.1)
    >>> round(capsule_box_distance_m(c, box), 6)
    0.3
    """
    cos_y, sin_y = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    rot = np.array([[cos_y, sin_y, 0.0], [-sin_y, cos_y, 0.0], [0.0, 0.0, 1.0]])  # world -> box
    a = rot @ (np.asarray(capsule.a_m, dtype=float) - box.centre_m)
    b = rot @ (np.asarray(capsule.b_m, dtype=float) - box.centre_m)
    half = np.asarray(box.half_size_m, dtype=float)

    def point_distance(s: float) -> float:
        p = a + s * (b - a)
        outside = np.maximum(np.abs(p) - half, 0.0)
        if outside.any():
            return float(np.linalg.norm(outside))
        return -float(np.min(half - np.abs(p)))

    lo, hi = 0.0, 1.0
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = point_distance(x1), point_distance(x2)
    for _ in range(iterations):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = point_distance(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = point_distance(x2)
    best = min(f1, f2, point_distance(0.0), point_distance(1.0))
    return best - capsule.radius_m


def touches_box(capsules: Sequence[Capsule], box: PlacedBox) -> bool:
    """Whether any capsule touches the box (surface distance <= 0).

    A capsule farther from the box's centre than the box's half diagonal plus its own
    radius cannot touch it; only the others are measured exactly.
    """
    if not capsules:
        return False
    pa, pb, ra = stack_capsules(capsules)
    centre = box.centre_m[None, :]
    reach = float(np.linalg.norm(box.half_size_m))
    near = segment_distances(pa, pb, centre, centre)[:, 0] - ra <= reach
    return any(
        capsule_box_distance_m(capsules[i], box) <= 0.0 for i in np.flatnonzero(near).tolist()
    )

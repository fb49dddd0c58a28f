"""Collision detection by region history (Thesis 5.3).

When an object touches the robot, the two regions merge and the merged region
holds the base centre, so it is all "robot". The current robot region is
therefore checked against the *previous* frame's object regions: any overlap is
a collision (Thesis fig. 60). Latching the stop until an operator reset is the
planner's job (Thesis 4.4.3), not this module's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flexfence.perception.regions import Regions


@dataclass(frozen=True)
class CollisionCheck:
    """Outcome of one check.

    Attributes
    ----------
    collision:
        True when the current robot region overlaps an object region of the previous frame.
    region_id:
        That previous-frame object region's label (the one overlapping most); None if no collision.
    overlap_px:
        Number of overlapping pixels (0 if no collision).
    """

    collision: bool
    region_id: int | None = None
    overlap_px: int = 0


NO_COLLISION = CollisionCheck(False)


def check_collision(
    robot_mask: NDArray[np.bool_],
    previous_labels: NDArray[np.int32],
    previous_robot_id: int,
) -> CollisionCheck:
    """Does the robot region overlap an object region of the previous frame? (Thesis 5.3)

    Parameters
    ----------
    robot_mask:
        bool (H, W), the current robot region.
    previous_labels:
        int32 (H, W), the previous frame's region labels (0 = none).
    previous_robot_id:
        The previous frame's robot label (0 if none); every other label is an object.

    >>> prev = np.array([[1, 0, 2, 2]], np.int32)
    >>> robot = np.array([[True, True, True, False]])
    >>> check_collision(robot, prev, previous_robot_id=1)
    CollisionCheck(collision=True, region_id=2, overlap_px=1)
    """
    if robot_mask.shape != previous_labels.shape:
        raise ValueError(
            f"robot mask {robot_mask.shape} and previous labels {previous_labels.shape} differ"
        )
    under_robot = previous_labels[robot_mask]
    if under_robot.size == 0:
        return NO_COLLISION
    counts = np.bincount(under_robot)
    counts[0] = 0
    if 0 < previous_robot_id < counts.shape[0]:
        counts[previous_robot_id] = 0
    region = int(np.argmax(counts))
    if counts[region] == 0:
        return NO_COLLISION
    return CollisionCheck(True, region, int(counts[region]))


class CollisionDetector:
    """Keeps the previous frame's regions and checks each new frame against them (Thesis 5.3).

    >>> from flexfence.perception.regions import Regions
    >>> def regions(row, robot):
    ...     labels = np.array([row], np.int32)
    ...     n = int(labels.max())
    ...     return Regions(labels, np.bincount(labels.ravel(), minlength=n + 1), robot,
    ...                    tuple(i for i in range(1, n + 1) if i != robot))
    >>> det = CollisionDetector()
    >>> det.update(regions([1, 1, 0, 2], robot=1)).collision   # no history yet
    False
    >>> det.update(regions([1, 1, 1, 1], robot=1)).region_id   # merged with object 2
    2
    """

    def __init__(self) -> None:
        self._previous: Regions | None = None

    def reset(self) -> None:
        """Forget the history (e.g. after the background changed)."""
        self._previous = None

    def update(self, regions: Regions) -> CollisionCheck:
        """Check ``regions`` against the previous frame's, then remember them."""
        previous = self._previous
        if previous is not None and previous.labels.shape != regions.labels.shape:
            raise ValueError(
                f"regions changed shape from {previous.labels.shape} to {regions.labels.shape}"
            )
        if previous is None or regions.robot_id == 0 or not previous.object_ids:
            result = NO_COLLISION
        else:
            result = check_collision(regions.robot_mask, previous.labels, previous.robot_id)
        self._previous = regions
        return result

"""What the planner reads from a perception result: exactly these attributes.

:class:`PerceptionView` is a structural type: the pipeline's ``PerceptionResult``
satisfies it (``PerceptionResult`` of one camera, ``FusedResult`` of several; mypy checks
both against it).
:class:`PerceptionSnapshot` is the smallest thing that satisfies it (the planner
benchmark's and the planning tests' stand-in for a result). Nothing else of a
result is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from flexfence.robot.kinematics import CAPSULE_NAMES

LINKS = len(CAPSULE_NAMES)
"""Number of robot capsules, so of per-link separations."""


class PerceptionView(Protocol):
    """The attributes of a ``PerceptionResult`` the planner reads.

    Attributes
    ----------
    timestamp: the frame's capture time, seconds (the runtime's clock).
    robot_method: ``"thesis"`` (the robot is the region on the virtual base) or ``"model"``.
    contact: a seen contact between robot and object (thesis method: its collision flag).
    collision: the thesis collision flag (Thesis 5.3).
    distance_px: robot to nearest object in pixel rings (Thesis 5.4); NaN = no object,
        None = stage off.
    separation_m: conservative 3-D separation of the moving links from occupied or
        possibly occupied space, metres; NaN = nothing.
    link_separation_m: float64 (K,) the same per capsule (the order of
        ``robot.kinematics.link_capsules``), exact up to the perception's horizon;
        inf = nothing within it.
    link_robot_point_m, link_object_point_m: float64 (K, 3) the pair attaining each
        link's separation, robot base frame; NaN rows where it is inf.
    closest_robot_point_m, closest_object_point_m: float64 (3,) robot base frame, metres,
        or None.
    object_points_m: float32 (K, 3) visible object points, robot base frame, metres
        (empty without a calibration).
    borderline: int32 (M, 2) ``(row, col)`` closed borderline of the reachable space
        (Thesis 5.5.3), or None.
    model_mismatch: the robot is not where its model says (the separation is unreliable).
    """

    @property
    def timestamp(self) -> float: ...
    @property
    def robot_method(self) -> str: ...
    @property
    def contact(self) -> bool: ...
    @property
    def collision(self) -> bool: ...
    @property
    def distance_px(self) -> float | None: ...
    @property
    def separation_m(self) -> float: ...
    @property
    def link_separation_m(self) -> NDArray[np.float64]: ...
    @property
    def link_robot_point_m(self) -> NDArray[np.float64]: ...
    @property
    def link_object_point_m(self) -> NDArray[np.float64]: ...
    @property
    def closest_robot_point_m(self) -> NDArray[np.float64] | None: ...
    @property
    def closest_object_point_m(self) -> NDArray[np.float64] | None: ...
    @property
    def object_points_m(self) -> NDArray[np.float32]: ...
    @property
    def borderline(self) -> NDArray[np.int32] | None: ...
    @property
    def model_mismatch(self) -> bool: ...


@dataclass(frozen=True)
class PerceptionSnapshot:
    """The attributes of :class:`PerceptionView` (and the model mismatch's size, which the
    runtime reads), as plain fields.

    The defaults are an empty cell at t = 0 with the model method: no contact, no
    object (NaN distances, every link's separation inf), no points, no borderline.
    """

    timestamp: float = 0.0
    robot_method: str = "model"
    contact: bool = False
    collision: bool = False
    distance_px: float | None = math.nan
    separation_m: float = math.nan
    link_separation_m: NDArray[np.float64] = field(default_factory=lambda: np.full(LINKS, np.inf))
    link_robot_point_m: NDArray[np.float64] = field(
        default_factory=lambda: np.full((LINKS, 3), np.nan)
    )
    link_object_point_m: NDArray[np.float64] = field(
        default_factory=lambda: np.full((LINKS, 3), np.nan)
    )
    closest_robot_point_m: NDArray[np.float64] | None = None
    closest_object_point_m: NDArray[np.float64] | None = None
    object_points_m: NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((0, 3), np.float32)
    )
    borderline: NDArray[np.int32] | None = None
    model_mismatch: bool = False
    model_mismatch_px: int = 0


def seen_contact(result: PerceptionView) -> bool:
    """A contact as the planner counts it: ``contact``, or the collision flag in thesis mode.

    Thesis 4.4.3: a detected collision stops the robot until an operator reset.
    """
    return bool(result.contact) or (result.robot_method == "thesis" and bool(result.collision))

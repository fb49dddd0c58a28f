"""Work routines (Thesis 4.4.1, 5.5.1 eq. 8).

* :class:`WorkRoutine` -- the planner's routine: a cycle of goal poses; the next
  goal becomes active when the TCP is within the tolerance of the current one
  (Thesis eq. 8, 50 mm in 4.4.1); goals go to the robot in PTP mode.
* :class:`RobotRoutine` -- the simulated cell's scripted routine (synchronised PTP
  moves over joint waypoints with a dwell, as a function of time). It drives the
  simulated robot when no controller does (``SimWorld.joint_source`` is None).

>>> goals = [pose_tool_down((0.8, 0.5, 0.8)), pose_tool_down((1.2, 0.5, 0.8))]
>>> routine = WorkRoutine(goals, tolerance_m=0.05)
>>> routine.update(np.array([0.5, 0.0, 0.8])) is routine.goal, routine.index
(True, 0)
>>> _ = routine.update(np.array([0.79, 0.51, 0.8])); routine.index  # 14 mm away: next
1
>>> _ = routine.update(np.array([1.2, 0.5, 0.82])); routine.index   # cycles back to 0
0
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.robot import kinematics

FloatArray = NDArray[np.float64]

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])
"""Rotation (3, 3) of a TCP whose z axis points down (x forward), robot base frame."""


def pose_tool_down(position_m: ArrayLike) -> FloatArray:
    """float64 (4, 4) pose at ``position_m`` (3,) metres with the tool pointing down."""
    p = np.asarray(position_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"position_m must be 3 finite values, got {p}")
    T = np.eye(4)
    T[:3, :3] = TOOL_DOWN
    T[:3, 3] = p
    return T


def goal_distance_m(position_m: ArrayLike, goal_m: ArrayLike) -> float:
    """Thesis eq. 8: Euclidean distance (m) between a TCP position (3,) and a goal (3,).

    >>> goal_distance_m([0.0, 0.0, 0.0], [0.03, 0.04, 0.0])
    0.05
    """
    d = np.asarray(position_m, dtype=np.float64) - np.asarray(goal_m, dtype=np.float64)
    return math.sqrt(float(d @ d))


class WorkRoutine:
    """A cycle of goal poses (Thesis 4.4.1).

    Parameters
    ----------
    goals:
        Goal TCP poses, each float (4, 4) in the robot base frame, metres; at least one.
    tolerance_m:
        The next goal is activated when the TCP is closer than this (Thesis 4.4.1: 50 mm).
    """

    def __init__(self, goals: Sequence[ArrayLike], tolerance_m: float = 0.05) -> None:
        poses = [np.asarray(g, dtype=np.float64) for g in goals]
        if not poses:
            raise ValueError("a work routine needs at least one goal")
        for i, T in enumerate(poses):
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"goal {i} must be a finite (4, 4) pose, got shape {T.shape}")
        if not tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {tolerance_m}")
        self.goals: tuple[FloatArray, ...] = tuple(poses)
        self.tolerance_m = float(tolerance_m)
        self.index = 0

    @classmethod
    def from_positions_mm(
        cls, positions_mm: Sequence[Sequence[float]], tolerance_mm: float
    ) -> WorkRoutine:
        """Goals at positions (mm, robot base frame) with the tool pointing down."""
        return cls(
            [pose_tool_down(np.asarray(p, dtype=np.float64) / 1000.0) for p in positions_mm],
            tolerance_mm / 1000.0,
        )

    @classmethod
    def from_joint_waypoints(
        cls,
        arm: kinematics.ArmModel,
        waypoints_rad: Sequence[ArrayLike],
        tolerance_m: float = 0.05,
    ) -> WorkRoutine:
        """Goals at the TCP poses (forward kinematics) of joint waypoints, each (6,) rad.

        Lets a scenario's joint routine (``sim.scenario.RobotProgram``) be the planner's.
        """
        return cls([kinematics.forward(arm, q) for q in waypoints_rad], tolerance_m)

    @property
    def goal(self) -> FloatArray:
        """The active goal pose, float64 (4, 4)."""
        return self.goals[self.index]

    def update(self, tcp_position_m: ArrayLike) -> FloatArray:
        """Advance past every goal the TCP (3,) metres is within the tolerance of; the active goal.

        At most one full cycle is advanced, so a routine whose goals all lie within
        the tolerance of each other still returns.
        """
        for _ in range(len(self.goals)):
            if goal_distance_m(tcp_position_m, self.goal[:3, 3]) >= self.tolerance_m:
                break
            self.index = (self.index + 1) % len(self.goals)
        return self.goal

    def advance(self) -> FloatArray:
        """Make the next goal active (the current one was reached where it could be: on the
        safety borderline, Thesis 5.5.5); the new active goal."""
        self.index = (self.index + 1) % len(self.goals)
        return self.goal

    def unreachable(self, arm: kinematics.ArmModel) -> list[int]:
        """Indices of goals no in-limit inverse-kinematics solution reaches (Thesis 3.1)."""
        return [i for i, T in enumerate(self.goals) if not kinematics.inverse(arm, T)]


class JointProgram(Protocol):
    """What :class:`RobotRoutine` reads of a program (``sim.scenario.RobotProgram`` fits)."""

    @property
    def waypoints_deg(self) -> Sequence[Sequence[float]]: ...
    @property
    def speed_fraction(self) -> float: ...
    @property
    def dwell_s(self) -> float: ...
    @property
    def stop_at_s(self) -> float | None: ...


class RobotRoutine:
    """A scripted routine: synchronised PTP moves over joint waypoints, cycling
    (thesis 4.4.1, eq. 1), with a dwell at each waypoint."""

    def __init__(self, arm: kinematics.JointLimits, program: JointProgram) -> None:
        self.program = program
        waypoints = [np.radians(np.asarray(w, dtype=float)) for w in program.waypoints_deg]
        self.start_q = waypoints[0]
        self.moves: list[tuple[float, kinematics.PtpMotion]] = []
        t = 0.0
        if len(waypoints) > 1:
            for i, q in enumerate(waypoints):
                q_next = waypoints[(i + 1) % len(waypoints)]
                motion = kinematics.plan_ptp(arm, q, q_next, program.speed_fraction)
                self.moves.append((t, motion))
                t += motion.duration_s + program.dwell_s
        self.cycle_s = t

    def joints_at(self, t_s: float) -> NDArray[np.float64]:
        """Joint angles (6,) rad at time ``t_s`` (s) of the routine."""
        if self.program.stop_at_s is not None:
            t_s = min(t_s, self.program.stop_at_s)
        if not self.moves or self.cycle_s <= 0:
            return self.start_q.copy()
        t = t_s % self.cycle_s
        for start, motion in reversed(self.moves):
            if t >= start:
                return motion.position_at(min(t - start, motion.duration_s))
        return self.start_q.copy()

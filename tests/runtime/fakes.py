"""Simple fakes of the planner and perception for the runtime tests."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.planning.command import Command
from flexfence.robot import kinematics
from flexfence.robot.state import RobotState
from flexfence.sim.scenario import Scenario


class RoutinePlanner:
    """A fake planner: the work routine only (Thesis 4.4.1), no reaction to people.

    Cycles PTP goals over the scenario's joint waypoints (as TCP poses) at its speed;
    a goal counts as reached when the TCP is within ``goal_tolerance_mm`` and the robot
    stands. Without a robot state it asks for a stop. The runtime's watchdogs still
    stop the robot on any fault.
    """

    def __init__(
        self,
        waypoints_rad: list[NDArray[np.float64]],
        speed_fraction: float,
        goal_tolerance_m: float,
        arm: kinematics.ArmModel | None = None,
    ) -> None:
        if not waypoints_rad:
            raise ValueError("the work routine needs at least one waypoint")
        self.arm = arm if arm is not None else kinematics.default_arm()
        self.goals = [kinematics.forward(self.arm, q) for q in waypoints_rad]
        self.speed_fraction = speed_fraction
        self.goal_tolerance_m = goal_tolerance_m
        self.index = 1 % len(self.goals)
        self.goals_reached = 0
        self.latched = False
        self.latch_reason = ""

    def step(self, result: Any, state: RobotState | None, now_s: float) -> Command:
        if state is None:
            return Command.stop_with("no robot state at the frame's capture time")
        goal = self.goals[self.index]
        error_m = float(np.linalg.norm(state.T_base_tcp[:3, 3] - goal[:3, 3]))
        if error_m <= self.goal_tolerance_m and not state.moving and len(self.goals) > 1:
            self.goals_reached += 1
            self.index = (self.index + 1) % len(self.goals)
            goal = self.goals[self.index]
        return Command(
            goal=goal,
            speed_fraction=self.speed_fraction,
            mode="PTP",
            reason=f"mode off: work routine, goal {self.index}",
        )

    def reset_contact(self, result: Any) -> bool:
        return True


class SlowingPlanner:
    """A fake planner: the scenario's routine at full speed (the controller's cap), slowed by
    perception's metric distance (full speed beyond 1.0 m, stop under 0.5 m)."""

    def __init__(self, scenario: Scenario, cell: CellConfig) -> None:
        waypoints = [np.radians(np.asarray(w, dtype=float)) for w in scenario.robot.waypoints_deg]
        self.routine = RoutinePlanner(waypoints, 1.0, 0.05)
        self.latched = False
        self.latch_reason = ""
        self.steps = 0

    def step(self, result: Any, state: RobotState | None, now_s: float) -> Command:
        self.steps += 1
        base = self.routine.step(result, state, now_s)
        distance = getattr(result, "distance_m", None)
        if distance is None or not np.isfinite(distance):
            return base
        if distance < 0.5:
            return Command.stop_with(f"person {distance:.2f} m away", separation_m=distance)
        scale = min(1.0, (distance - 0.5) / 0.5)
        return Command(
            goal=base.goal,
            speed_fraction=max(0.01, base.speed_fraction * scale),
            reason=f"person {distance:.2f} m away",
        )

    def reset_contact(self, result: Any) -> bool:
        return True


class RaisingPerception:
    """A fake perception that raises from frame ``from_seq`` on."""

    def __init__(self, inner: Any, from_seq: int) -> None:
        self.inner = inner
        self.from_seq = from_seq

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
        if frame.seq >= self.from_seq:
            raise ValueError("depth image out of range (injected)")
        return self.inner.process(frame, robot_state)

    def process_frames(self, frames: Any, robot_state: RobotState | None) -> Any:
        """Fused cameras (``CameraFusion``): raises likewise from ``from_seq`` on."""
        if frames[0].seq >= self.from_seq:
            raise ValueError("depth image out of range (injected)")
        return self.inner.process_frames(frames, robot_state)

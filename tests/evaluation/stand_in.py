"""Hand-built lock-step steps whose metrics are known by construction.

:class:`StandInStep` has the fields of ``flexfence.runtime.lockstep.LockstepStep``
(HELPERS.md); the worlds are one robot capsule standing at the origin and people
that are single spheres on the x axis, so every distance is plain arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.geometry.capsules import Capsule
from flexfence.planning.command import Command
from flexfence.robot import kinematics
from flexfence.robot.state import RobotState
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth, PlacedBox, SimWorld

PERIOD_S = 0.1
ROBOT_RADIUS_M = 0.1
PERSON_RADIUS_M = 0.2
CAMERA = "cam0"


@dataclass(frozen=True)
class StandInResult:
    """The region fields of a PerceptionResult."""

    camera_id: str
    regions: NDArray[np.int32]
    object_regions: tuple[int, ...]


@dataclass(frozen=True)
class StandInStep:
    """The fields of LockstepStep."""

    t_s: float
    frame: Frame | None
    result: StandInResult | None
    state: RobotState | None
    command: Command | None
    truth: GroundTruth
    robot_truth: RobotState
    goals_reached: int = 0
    latched: bool = False
    processing_ms: float = 0.0


def robot_capsules() -> list[Capsule]:
    """The robot: one vertical capsule of radius 0.1 m on the origin."""
    return [Capsule(np.zeros(3), np.array([0.0, 0.0, 1.0]), ROBOT_RADIUS_M, "link")]


def person_at(distance_m: float, name: str = "p") -> list[Capsule]:
    """A person as one sphere whose surface is ``distance_m`` from the robot's surface."""
    x = distance_m + ROBOT_RADIUS_M + PERSON_RADIUS_M
    centre = np.array([x, 0.0, 0.5])
    return [Capsule(centre, centre.copy(), PERSON_RADIUS_M, f"{name}/body")]


def robot_state(
    t_s: float, moving: bool, speed_m_s: float = 0.0, q_rad: NDArray[np.float64] | None = None
) -> RobotState:
    return RobotState(
        t_s=t_s,
        q_rad=np.zeros(6) if q_rad is None else q_rad,
        T_base_tcp=np.eye(4),
        tcp_velocity_m_s=np.array([speed_m_s, 0.0, 0.0]),
        stopped=not moving,
        moving=moving,
    )


@dataclass
class Script:
    """Builds a step sequence frame by frame (10 fps)."""

    steps: list[StandInStep] = field(default_factory=list)

    def add(
        self,
        people: dict[str, float | None] | None = None,
        *,
        moving: bool = True,
        speed_m_s: float = 0.0,
        command: Command | None = None,
        latched: bool = False,
        goals: int = 0,
        objects: dict[str, PlacedBox] | None = None,
        result: StandInResult | None = None,
        labels: NDArray[np.int16] | None = None,
        processing_ms: float = 0.0,
        seen: bool = True,
    ) -> Script:
        """One frame; ``people`` maps names to surface distances (None: not present).

        ``seen``: whether the camera sees the touch of each touching person
        (``GroundTruth.contact_seen``)."""
        t = len(self.steps) * PERIOD_S
        caps = {
            name: ([] if d is None else person_at(d, name)) for name, d in (people or {}).items()
        }
        truth = GroundTruth(
            timestamp=t,
            robot_joints_rad=np.zeros(6),
            robot=robot_capsules(),
            people=caps,
            objects=objects or {},
            labels={} if labels is None else {CAMERA: labels},
            contact_seen={
                name: seen for name, d in (people or {}).items() if d is not None and d <= 0.0
            },
        )
        self.steps.append(
            StandInStep(
                t_s=t,
                frame=None,
                result=result,
                state=None,
                command=command,
                truth=truth,
                robot_truth=robot_state(t, moving, speed_m_s),
                goals_reached=goals,
                latched=latched,
                processing_ms=processing_ms,
            )
        )
        return self


INTERFACE_KEYS = (
    "contacts",
    "contact_time_s",
    "min_separation_m",
    "protective_stops",
    "false_stops",
    "goals_per_min",
    "collision_latch_frames",
    "person_frames",
    "person_frames_detected",
    "phantom_region_frames",
    "seconds_simulated",
)
"""Keys scripts rely on in ``flexfence evaluate --json`` (issue 13, "Interfaces")."""

GO = Command(goal=np.eye(4), speed_fraction=1.0)
STOP = Command.stop_with("test stop")


def fake_runner(
    scenario: Scenario,
    config: CellConfig,
    *,
    seed: int,
    seconds: float,
    mode: str,
    robot_method: str,
    background: object = None,
    calibration: object = None,
    perception: object = None,
) -> Iterator[StandInStep]:
    """A stand-in for ``run_lockstep`` on the simulated world's truth, with a toy planner.

    The robot runs its scripted routine, whose clock only advances while it moves; in
    every mode but ``off`` the toy planner stops it while a person is within 0.5 m.
    Only for testing the campaign's plumbing: no perception, no latch.
    """
    world = SimWorld(scenario, config, seed=seed)
    routine_s = [0.0]
    world.joint_source = lambda t_s: world.routine.joints_at(routine_s[0])
    for i in range(round(seconds / PERIOD_S)):
        t = i * PERIOD_S
        truth = world.truth_at(t)
        near = min(truth.min_distance_robot_person().values(), default=math.inf)
        stop = mode != "off" and near < 0.5
        state = robot_state(t, not stop, 0.0 if stop else 0.25, truth.robot_joints_rad)
        T = kinematics.forward(world.arm, truth.robot_joints_rad)
        yield StandInStep(
            t_s=t,
            frame=None,
            result=None,
            state=None,
            command=STOP if stop else GO,
            truth=truth,
            robot_truth=replace(state, T_base_tcp=T),
        )
        if not stop:
            routine_s[0] += PERIOD_S


def routine_goals_config(scenario: Scenario) -> CellConfig:
    """The default cell whose work routine's goals are the TCP at ``scenario``'s waypoints."""
    arm = kinematics.default_arm()
    goals = [
        [float(v) * 1000.0 for v in kinematics.forward(arm, np.radians(w))[:3, 3]]
        for w in scenario.robot.waypoints_deg
    ]
    return CellConfig.model_validate({"planning": {"goals_mm": goals}})


def failing_runner(
    scenario: Scenario,
    config: CellConfig,
    *,
    seed: int,
    seconds: float,
    mode: str,
    robot_method: str,
    background: object = None,
    calibration: object = None,
    perception: object = None,
) -> Iterator[StandInStep]:
    """:func:`fake_runner`, except that every run in mode ``ssm`` raises."""
    if mode == "ssm":
        raise ValueError("the stand-in fails in ssm")
    return fake_runner(
        scenario, config, seed=seed, seconds=seconds, mode=mode, robot_method=robot_method
    )

"""The throughput limit of a cell: speed and separation monitoring on the true separation.

An idealised option of the evaluation (ARCHITECTURE.md, Evaluate what runs): in place
of perception, :class:`TruthPerception` reads the simulated cell's ground truth at each
frame's capture time -- every person's capsules against every robot capsule -- and the
planner in mode ``ssm`` drives at the largest speed ISO/TS 15066 (5.5.4.2.3) allows for
that true separation, link by link, with the cell's own reaction time and braking. No
camera noise, no shadows, no unmonitored space, no latch: what the robot could achieve
in this scenario were perception perfect. ``flexfence evaluate --oracle`` runs it, and
reports a run's productivity as a share of it.

The oracle is not a safety figure: its contacts (a person running into a robot that
SSM allows to move) are the standard's assumptions at work, not the fence's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.perception.robot_model import segment_segment_closest
from flexfence.planning.inputs import LINKS, PerceptionSnapshot
from flexfence.robot.kinematics import CAPSULE_NAMES
from flexfence.robot.state import RobotState
from flexfence.runtime.lockstep import LockstepStep
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth

FloatArray = NDArray[np.float64]

#: Capsule names of fixed parts: no moving hazard (as the planner's).
_FIXED = ("base",)


def true_link_separation(
    truth: GroundTruth,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per robot capsule, the true surface distance (m) to the nearest person capsule and
    the pair attaining it (robot point, person point), robot base frame.

    Returns float64 (K,) (inf without people; 0 where they touch), (K, 3), (K, 3) (NaN
    rows where inf).
    """
    k = len(truth.robot)
    distance = np.full(k, np.inf)
    robot_point = np.full((k, 3), np.nan)
    person_point = np.full((k, 3), np.nan)
    people = [c for capsules in truth.people.values() for c in capsules]
    if not people:
        return distance, robot_point, person_point
    p0 = np.array([c.a_m for c in people], np.float64)
    p1 = np.array([c.b_m for c in people], np.float64)
    radii = np.array([c.radius_m for c in people], np.float64)
    for i, link in enumerate(truth.robot):
        axis_d, on_person, on_robot = segment_segment_closest(
            p0, p1, np.asarray(link.a_m, np.float64), np.asarray(link.b_m, np.float64)
        )
        gaps = axis_d - radii - link.radius_m
        j = int(np.argmin(gaps))
        distance[i] = max(float(gaps[j]), 0.0)
        line = on_person[j] - on_robot[j]
        length = float(np.linalg.norm(line))
        u = line / length if length > 1e-12 else np.zeros(3)
        robot_point[i] = on_robot[j] + u * link.radius_m
        person_point[i] = on_person[j] - u * radii[j]
    return distance, robot_point, person_point


class TruthPerception:
    """A perception stand-in that reports the true separation (module docstring).

    Parameters
    ----------
    truth_of:
        The ground truth at a frame's capture time (the lock-step run keeps it).
    """

    robot_method = "model"

    def __init__(self, truth_of: Callable[[Frame], GroundTruth]) -> None:
        self.truth_of = truth_of
        self._moving = np.array([name not in _FIXED for name in CAPSULE_NAMES], dtype=bool)

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> PerceptionSnapshot:
        truth = self.truth_of(frame)
        links, robot_points, person_points = true_link_separation(truth)
        if links.shape != (LINKS,):
            raise ValueError(f"the truth has {links.shape[0]} robot capsules, expected {LINKS}")
        moving = links[self._moving]
        nearest = float(moving.min()) if moving.size else math.inf
        k = int(np.flatnonzero(self._moving)[np.argmin(moving)]) if moving.size else 0
        seen = math.isfinite(nearest)
        points = [c.a_m for capsules in truth.people.values() for c in capsules]
        return PerceptionSnapshot(
            timestamp=frame.timestamp,
            robot_method="model",
            separation_m=nearest if seen else math.nan,
            link_separation_m=links,
            link_robot_point_m=robot_points,
            link_object_point_m=person_points,
            closest_robot_point_m=robot_points[k] if seen else None,
            closest_object_point_m=person_points[k] if seen else None,
            object_points_m=np.asarray(points, np.float32).reshape(-1, 3),
        )

    def process_frames(
        self, frames: Sequence[Frame], robot_state: RobotState | None = None
    ) -> PerceptionSnapshot:
        """One capture of several cameras: the truth of its first frame's time."""
        return self.process(frames[0], robot_state)

    def reset(self) -> None:
        """Nothing to forget."""


def run_truth(
    scenario: Scenario, config: CellConfig, *, seed: int, seconds: float, mode: str
) -> list[LockstepStep]:
    """The scenario in lock-step with :class:`TruthPerception` and the planner in ``mode``.
    Calibrations are the exact ones (the planner's borderline projection needs one;
    nothing here is measured)."""
    from flexfence.runtime.components import perceiving_cameras, truth_calibration
    from flexfence.runtime.lockstep import Lockstep
    from flexfence.sim.world import SimWorld

    world = SimWorld(scenario, config, seed=seed)
    calibrations = [truth_calibration(world, k) for k in perceiving_cameras(config, "model")]
    truths: dict[int, GroundTruth] = {}

    def truth_of(frame: Frame) -> GroundTruth:
        return truths.pop(frame.seq)

    run = Lockstep(
        scenario,
        config,
        seed=seed,
        seconds=seconds,
        mode=mode,
        robot_method="model",
        calibration=calibrations,
        perception=TruthPerception(truth_of),
        truth_sink=truths,
    )
    return list(run)


def run_oracle(
    scenario: Scenario, config: CellConfig, *, seed: int, seconds: float
) -> list[LockstepStep]:
    """The oracle: :func:`run_truth` in mode ``ssm``, the cell's throughput limit (module
    docstring)."""
    return run_truth(scenario, config, seed=seed, seconds=seconds, mode="ssm")


def empty_progress_per_min(
    scenario: Scenario, config: CellConfig, *, seed: int, seconds: float
) -> float:
    """``progress_per_min`` of the scenario's robot routine in the empty cell, mode ``off``:
    productivity's 100 % (the figure ``goals_per_min_relative`` divides by), without
    perception (in mode ``off`` nothing it finds changes the robot's motion)."""
    from flexfence.evaluation.campaign import work_goals
    from flexfence.evaluation.metrics import progress_per_min

    empty = scenario.model_copy(update={"people": [], "objects": []})
    steps = run_truth(empty, config, seed=seed, seconds=seconds, mode="off")
    return progress_per_min(steps, work_goals(config, scenario))

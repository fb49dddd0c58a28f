"""Lock-step runs: deterministic, closed loop, faults become stops."""

from __future__ import annotations

from typing import Any

import numpy as np

from flexfence.clock import SimClock
from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.perception.background import Background
from flexfence.robot.state import RobotState
from flexfence.runtime.components import build_perception, truth_calibration
from flexfence.runtime.lockstep import Lockstep, LockstepStep, run_lockstep
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld
from runtime.fakes import RaisingPerception, SlowingPlanner


def _run(
    reach: Scenario, cell: CellConfig, background: Background, **kwargs: object
) -> list[LockstepStep]:
    mode = str(kwargs.pop("mode", "off"))
    return list(
        run_lockstep(reach, cell, seed=3, seconds=4.0, mode=mode, background=background, **kwargs)  # type: ignore[arg-type]
    )


def test_same_seed_same_run(reach: Scenario, cell: CellConfig, background: Background) -> None:
    a = _run(reach, cell, background)
    b = _run(reach, cell, background)
    assert len(a) == len(b) == 40
    for x, y in zip(a, b, strict=True):
        assert x.t_s == y.t_s
        np.testing.assert_array_equal(x.robot_truth.q_rad, y.robot_truth.q_rad)
        assert x.frame is not None and y.frame is not None
        np.testing.assert_array_equal(x.frame.distance, y.frame.distance)
        assert (x.command is None) == (y.command is None)
        if x.command is not None and y.command is not None:
            assert x.command.speed_fraction == y.command.speed_fraction


def test_mode_off_robot_works_its_routine(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    empty = reach.model_copy(update={"people": []})  # the routine, nobody in the cell
    steps = list(run_lockstep(empty, cell, seed=3, seconds=9.0, mode="off", background=background))
    start = steps[0].robot_truth.T_base_tcp[:3, 3]
    moved = max(float(np.linalg.norm(s.robot_truth.T_base_tcp[:3, 3] - start)) for s in steps)
    assert moved > 0.3  # the planner's routine moves the TCP; the world's robot follows
    for s in steps:
        np.testing.assert_allclose(s.truth.robot_joints_rad, s.robot_truth.q_rad)
    assert all(s.command is not None and not s.command.stop for s in steps[1:])
    assert steps[-1].goals_reached >= 1


def test_real_planner_slows_then_stops_the_robot_in_the_world(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    """Speed mode (Thesis 5.4): the person reaches into the path; the commands slow the
    robot, then stop it, and the world's robot (the motion core) stands."""
    steps = _run(reach, cell, background, mode="speed")
    commands = [s.command for s in steps]
    assert all(c is not None for c in commands)
    first_stop = next(i for i, s in enumerate(steps) if s.command is not None and s.command.stop)
    speeds = [s.command.speed_fraction for s in steps[:first_stop] if s.command is not None]
    assert min(speeds) < 1.0 and speeds[0] == 1.0
    later = steps[first_stop + 3 : first_stop + 8]
    assert later and all(not s.robot_truth.moving for s in later)
    np.testing.assert_allclose(later[0].truth.robot_joints_rad, later[-1].truth.robot_joints_rad)
    # No contact in the world's truth.
    assert min(min(s.truth.min_distance_robot_person().values()) for s in steps) > 0.0


def test_person_in_the_path_slows_and_stops_the_robot_in_the_world(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    steps = _run(reach, cell, background, planner=SlowingPlanner(reach, cell))
    stops = [i for i, s in enumerate(steps) if s.command is not None and s.command.stop]
    assert stops, "the planner never stopped the robot"
    first = stops[0]
    slowed = [
        s.command.speed_fraction
        for s in steps[:first]
        if s.command is not None and s.command.speed_fraction < reach.robot.speed_fraction
    ]
    assert slowed, "the robot was not slowed before the stop"
    # Ground truth: within two frames of the stop command the robot stands in the world.
    standing = steps[first + 3 :]
    assert standing
    assert all(not s.robot_truth.moving for s in standing[:5])
    q_stop = standing[0].truth.robot_joints_rad
    np.testing.assert_allclose(standing[4].truth.robot_joints_rad, q_stop)
    # Without the fence (mode off) the same robot keeps moving at that time.
    free = _run(reach, cell, background)
    assert free[first + 5].robot_truth.moving


def test_a_stage_that_raises_stops_with_its_reason(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    world = SimWorld(reach, cell, seed=3)
    calibration = truth_calibration(world)
    inner = build_perception(cell, background, calibration)
    steps = _run(reach, cell, background, perception=RaisingPerception(inner, from_seq=10))
    assert steps[9].command is not None and not steps[9].command.stop
    after = steps[10:]
    assert all(s.result is None for s in after)
    assert all(
        s.stop_reason is not None and "perception stage raised" in s.stop_reason for s in after
    )
    assert "depth image out of range" in (after[0].stop_reason or "")
    assert not steps[-1].robot_truth.moving


def test_lost_link_is_a_stop(reach: Scenario, cell: CellConfig, background: Background) -> None:
    run = Lockstep(reach, cell, seed=3, seconds=3.0, mode="off", background=background)
    steps = []
    for step in run:
        steps.append(step)
        if len(steps) == 10:
            run.link.disconnect()
    assert steps[9].stop_reason is None
    assert all("robot link lost" in (s.stop_reason or "") for s in steps[11:])
    assert all(s.command is not None and s.command.stop for s in steps[11:])


def test_camera_stage_stopped_robot_stands_within_two_frame_periods(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    run = Lockstep(reach, cell, seed=3, seconds=3.0, mode="off", background=background)
    steps = []
    stopped_at = None
    for step in run:
        steps.append(step)
        if len(steps) == 10:
            assert step.robot_truth.moving
            run.stop_stage("camera")
            stopped_at = step.t_s
    assert stopped_at is not None
    after = [s for s in steps if s.t_s > stopped_at]
    assert all(s.frame is None for s in after)
    assert all("camera stage stopped" in (s.stop_reason or "") for s in after)
    period = run.period_s
    standing = [s for s in after if s.t_s >= stopped_at + 2 * period - 1e-9]
    assert standing and all(not s.robot_truth.moving for s in standing)
    np.testing.assert_allclose(standing[0].robot_truth.q_rad, standing[-1].robot_truth.q_rad)


class SlowPerception:
    """A fake perception that takes ``delay_s`` of the simulated clock from frame 8 on."""

    def __init__(self, inner: Any, clock: SimClock, delay_s: float) -> None:
        self.inner, self.clock, self.delay_s = inner, clock, delay_s

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
        if frame.seq >= 8:
            self.clock.advance(self.delay_s)
        return self.inner.process(frame, robot_state)


def test_a_stage_that_misses_its_deadline_stops_the_robot(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    run = Lockstep(reach, cell, seed=3, seconds=2.0, mode="off", background=background)
    assert run.fence.perception is not None
    slow = SlowPerception(run.fence.perception.perception, run.clock, 0.25)
    run.fence.perception.perception = slow
    steps = list(run)
    assert steps[7].stop_reason is None
    reason = steps[8].stop_reason or ""
    assert "perception stage took 250 ms (deadline 200 ms)" in reason
    assert steps[8].command is not None and steps[8].command.stop


def _people_m(step: LockstepStep) -> dict[str, np.ndarray]:
    """Each present person's capsule end points, float64 (K, 2, 3) m."""
    return {
        name: np.array([(c.a_m, c.b_m) for c in capsules])
        for name, capsules in step.truth.people.items()
        if capsules
    }


def test_a_run_longer_than_the_scenario_repeats_its_people_as_the_live_cell(
    reach: Scenario, cell: CellConfig, background: Background
) -> None:
    """Scenario time is run time mod duration_s (as runtime.simcell loops it): the people
    stand where they stood one duration earlier, while the robot's routine goes on."""
    short = reach.model_copy(update={"duration_s": 2.0})
    steps = list(run_lockstep(short, cell, seed=3, seconds=4.0, mode="off", background=background))
    assert len(steps) == 40
    assert steps[-1].t_s > short.duration_s
    compared = 0
    for i in range(20):
        first, again = _people_m(steps[i]), _people_m(steps[i + 20])
        assert first.keys() == again.keys()
        for name in first:
            np.testing.assert_allclose(first[name], again[name])
            compared += 1
    assert compared, "nobody in the cell to compare"
    # The robot is not rewound: it is the motion core's, in run time, and its frames
    # are stamped with the run's time (no frame counts as old after the wrap).
    for s in steps:
        np.testing.assert_allclose(s.truth.robot_joints_rad, s.robot_truth.q_rad)
        assert s.frame is not None and s.frame.timestamp == s.t_s
    assert all(s.command is not None and not s.command.stop for s in steps[1:])
    # Without the loop the people hold their last scenario instant instead.
    held = list(
        Lockstep(short, cell, seed=3, seconds=4.0, mode="off", background=background, loop=False)
    )
    differs = 0
    for i in range(20, 40):
        looped, still = _people_m(steps[i]), _people_m(held[i])
        differs += looped.keys() != still.keys() or any(
            not np.allclose(looped[n], still[n]) for n in looped.keys() & still.keys()
        )
    assert differs

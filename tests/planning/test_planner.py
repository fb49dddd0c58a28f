"""The planner (Thesis 4.4): modes, precedence, latch, hysteresis, impossible situations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flexfence.config import CellConfig, PlanningConfig
from flexfence.planning.command import Command
from flexfence.planning.inputs import LINKS
from flexfence.planning.planner import Planner
from flexfence.robot import kinematics
from flexfence.robot.state import RobotState
from planning.fakes import (
    FakeResult,
    borderline_pixels,
    calibration_for,
    ring_points,
    state_at_tcp,
)

TCP = (1.0, 0.5, 0.8)  # 200 mm from the first default goal (0.8, 0.5, 0.8): that goal is active
TOOL = LINKS - 1


def make(mode: str, calibrated: bool = True, **planning: object) -> Planner:
    config = CellConfig(planning=PlanningConfig.model_validate({"mode": mode, **planning}))
    return Planner(config, calibration_for(config) if calibrated else None)


def ring_border(planner: Planner, radius_m: float | np.ndarray = 1.8) -> np.ndarray:
    return borderline_pixels(planner.config, ring_points(radius_m, 0.8))


def person_at(
    offset_m: tuple[float, float, float], separation_m: float, t: float = 0.0
) -> FakeResult:
    """A person ``separation_m`` from the tool (its nearest link) in the direction ``offset_m``
    from the TCP; every other link farther than the horizon."""
    return tool_result(TCP, offset_m, separation_m, t)


def tool_result(
    tcp: tuple[float, float, float],
    offset_m: tuple[float, float, float],
    separation_m: float,
    t: float = 0.0,
    **fields: object,
) -> FakeResult:
    robot = np.array(tcp)
    obj = robot + np.asarray(offset_m)
    links = np.full(LINKS, np.inf)
    links[TOOL] = separation_m
    robot_points = np.full((LINKS, 3), np.nan)
    object_points = np.full((LINKS, 3), np.nan)
    robot_points[TOOL], object_points[TOOL] = robot, obj
    return FakeResult(
        timestamp=t,
        separation_m=separation_m,
        link_separation_m=links,
        link_robot_point_m=robot_points,
        link_object_point_m=object_points,
        closest_robot_point_m=robot,
        closest_object_point_m=obj,
        object_points_m=np.array([obj], np.float32),
        **fields,  # type: ignore[arg-type]
    )


# ------------------------------------------------------------------ modes


def test_off_mode_runs_the_routine() -> None:
    planner = make("off", calibrated=False)
    cmd = planner.step(None, state_at_tcp(TCP), 0.0)
    assert (cmd.stop, cmd.speed_fraction, cmd.mode) == (False, 1.0, "PTP")
    assert cmd.goal is not None
    np.testing.assert_allclose(cmd.goal[:3, 3], [0.8, 0.5, 0.8])


@pytest.mark.parametrize(
    ("px", "fraction", "words"),
    [
        (20.0, 1.0, "pixel distance 20 px"),
        (10.0, 0.5, "pixel distance 10 px"),
        (math.nan, 1.0, "no object"),
    ],
)
def test_speed_mode_pixel_ramp(px: float, fraction: float, words: str) -> None:
    planner = make("speed", calibrated=False)  # the pixel form needs no calibration
    cmd = planner.step(FakeResult(distance_px=px), state_at_tcp(TCP), 0.0)
    assert not cmd.stop
    assert cmd.speed_fraction == pytest.approx(fraction)
    assert cmd.reason == words


def test_speed_mode_stops_at_5_px_and_without_the_stage() -> None:
    planner = make("speed", calibrated=False)
    assert planner.step(FakeResult(distance_px=5.0), state_at_tcp(TCP), 0.0).stop
    cmd = planner.step(FakeResult(distance_px=None), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "not computed" in cmd.reason


def _closed_loop_tool_speed(separation_m: float, direction: np.ndarray) -> tuple[float, float]:
    """The planner in the loop with the simulated controller, a frame every 0.1 s, the person
    always ``separation_m`` from the tool along ``direction``: (the tool's fastest speed
    towards them, the smallest allowance the planner gave), m/s."""
    from flexfence.clock import SimClock
    from flexfence.planning.link_speed import capsule_end_velocities
    from flexfence.robot.motion import MotionConfig, MotionCore

    planner = make("ssm", clear_time_s=0.0)
    state = state_at_tcp(TCP)
    core = MotionCore(
        arm=planner.arm,
        config=MotionConfig.from_robot(planner.config.robot),
        clock=SimClock(),
        q0_rad=state.q_rad,
    )
    fastest, allowed = 0.0, math.inf
    for frame in range(30):
        t = 0.1 * frame
        s = core.state
        pose = kinematics.forward(planner.arm, s.q_rad)
        now = RobotState(
            t_s=t,
            q_rad=s.q_rad,
            T_base_tcp=pose,
            tcp_velocity_m_s=(kinematics.jacobian(planner.arm, s.q_rad) @ s.qd_rad_s)[:3],
            qd_rad_s=s.qd_rad_s,
            moving=s.moving,
        )
        tcp = tuple(float(x) for x in pose[:3, 3])
        result = tool_result(tcp, tuple(direction * separation_m), separation_m, t)  # type: ignore[arg-type]
        cmd = planner.step(result, now, t)
        assert not cmd.stop, cmd.reason
        assert cmd.goal is not None
        allowed = min(allowed, cmd.numbers.get("allowed_speed_m_s", math.inf))
        core.start(core.prepare_pose(cmd.goal, speed_fraction=cmd.speed_fraction))
        for _ in range(10):
            s = core.step(0.01)
            v = capsule_end_velocities(planner.arm, s.q_rad, s.qd_rad_s)[-1]  # the tool
            fastest = max(fastest, float(np.max(v @ direction)))
        if s.phase == "IDLE":
            break
    return fastest, allowed


@pytest.mark.parametrize("separation", [0.96, 1.0, 1.05, 1.2])
def test_ssm_speed_keeps_every_link_within_its_allowance(separation: float) -> None:
    """Planner and simulated controller in the loop: the tool (the link the person is near)
    never moves towards them faster than S_p allows for that separation, and not
    needlessly slower: at least a third of the allowance, or the TCP cap."""
    direction = np.array([-1.0, 0.0, 0.0])  # the person straight ahead on the way to the goal
    speed, allowed = _closed_loop_tool_speed(separation, direction)
    assert speed <= allowed + 1e-9
    assert speed >= min(allowed / 3.0, 0.25 * 0.99)


def test_ssm_fraction_is_the_allowance_over_the_cap_in_any_direction() -> None:
    """The controller holds every axis point within fraction x cap whatever the motion, so
    the fraction is the tightest link's allowance over the 250 mm/s cap, the same for a
    person ahead, beside or behind."""
    fractions = []
    for offset in ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)):
        cmd = make("ssm").step(person_at(offset, 1.0), state_at_tcp(TCP), 0.0)
        assert cmd.speed_fraction == pytest.approx(cmd.numbers["allowed_speed_m_s"] / 0.25)
        fractions.append(cmd.speed_fraction)
    assert fractions[0] == fractions[1] == fractions[2] < 1.0


def test_ssm_stops_only_where_even_rest_is_too_close() -> None:
    planner = make("ssm")
    cmd = planner.step(person_at((-0.9, 0.0, 0.0), 0.9), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "below S_p" in cmd.reason and "at rest" in cmd.reason
    # 1.0 m allows about 0.16 m/s towards the person; the robot already runs at 0.25 m/s
    # towards them: it is slowed (the controller brakes to the new speed), not stopped.
    planner = make("ssm")
    state = state_at_tcp(TCP, velocity_m_s=(-0.25, 0.0, 0.0))
    cmd = planner.step(person_at((-1.0, 0.0, 0.0), 1.0), state, 0.0)
    assert not cmd.stop and 0.0 < cmd.speed_fraction < 1.0
    assert cmd.numbers["speed_towards_m_s"] == pytest.approx(0.25, rel=1e-3)


def test_ssm_fixed_base_is_no_hazard() -> None:
    """A person next to the fixed base, far from every moving link, costs nothing."""
    planner = make("ssm")
    links = np.full(LINKS, np.inf)
    links[0] = 0.3  # the base capsule
    result = FakeResult(
        separation_m=math.nan,
        link_separation_m=links,
        object_points_m=np.zeros((1, 3), np.float32),
    )
    cmd = planner.step(result, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "no separation" in cmd.reason  # points without any separation
    result = replace(result, separation_m=2.5)  # the moving links' separation
    cmd = make("ssm").step(result, state_at_tcp(TCP), 0.0)
    assert (cmd.stop, cmd.speed_fraction) == (False, 1.0)


def test_ssm_fail_safe_inputs() -> None:
    planner = make("ssm")
    unknown = replace(
        person_at((-1.2, 0.0, 0.0), 1.2),
        separation_m=math.nan,
        link_separation_m=np.full(LINKS, np.inf),
    )
    assert "no separation" in planner.step(unknown, state_at_tcp(TCP), 0.0).reason
    mismatch = replace(person_at((-1.2, 0.0, 0.0), 3.0), model_mismatch=True)
    assert "mismatch" in make("ssm").step(mismatch, state_at_tcp(TCP), 0.0).reason
    empty = make("ssm").step(FakeResult(), state_at_tcp(TCP), 0.0)
    assert (empty.stop, empty.speed_fraction) == (False, 1.0)


def test_static_zones() -> None:
    def at(r: float) -> FakeResult:
        return FakeResult(object_points_m=np.array([[r, 0.0, 1.0]], np.float32))

    assert make("static-zones").step(at(3.0), state_at_tcp(TCP), 0.0).speed_fraction == 1.0
    assert make("static-zones").step(at(2.5), state_at_tcp(TCP), 0.0).speed_fraction == 0.3
    cmd = make("static-zones").step(at(2.0), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "protective" in cmd.reason
    # Nothing seen in any field, but space no camera monitors 0.5 m from the tool: the
    # separation monitoring still stops the robot.
    hidden = replace(person_at((-0.5, 0.0, 0.0), 0.5), object_points_m=np.zeros((0, 3), np.float32))
    cmd = make("static-zones").step(hidden, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "below S_p" in cmd.reason


def test_evasion_free_line_is_ptp_to_the_goal() -> None:
    planner = make("evasion", safety_margin_mm=100.0)
    cmd = planner.step(FakeResult(borderline=ring_border(planner)), state_at_tcp(TCP), 0.0)
    assert (cmd.stop, cmd.mode, cmd.speed_fraction) == (False, "PTP", 1.0)
    assert cmd.goal is not None
    np.testing.assert_allclose(cmd.goal[:3, 3], [0.8, 0.5, 0.8])


def _blocked_ring(planner: Planner) -> np.ndarray:
    # An object 0.9 m from the base between -10 and +10 deg, 1.8 m elsewhere.
    angles = np.arange(-180.0, 180.0, 5.0)
    return ring_border(planner, np.where(np.abs(angles) <= 10, 0.9, 1.8))


def test_evasion_sends_the_first_subgoal_linear() -> None:
    planner = make("evasion", safety_margin_mm=100.0)
    tcp = (1.2, -0.5, 0.8)  # the line to the goal (0.8, 0.5) crosses x = 1.0 at y = 0
    cmd = planner.step(FakeResult(borderline=_blocked_ring(planner)), state_at_tcp(tcp), 0.0)
    assert (cmd.stop, cmd.mode) == (False, "LINEAR")
    assert cmd.goal is not None
    sub = cmd.goal[:3, 3]
    # The sub-goal is a point of the safety borderline: 0.9 - 0.1 m out (a pixel is ~2 cm).
    assert math.hypot(sub[0], sub[1]) == pytest.approx(0.8, abs=0.03)
    assert abs(math.degrees(math.atan2(sub[1], sub[0]))) <= 11
    assert sub[2] == pytest.approx(0.8)
    assert planner.last_plan is not None and planner.last_plan.status == "evade"


def test_evasion_skips_points_within_30_mm() -> None:
    planner = make("evasion", safety_margin_mm=100.0)
    first = planner.step(
        FakeResult(borderline=_blocked_ring(planner)), state_at_tcp((1.2, -0.5, 0.8)), 0.0
    )
    assert first.goal is not None
    at_subgoal = tuple((first.goal[:3, 3] + [0.01, -0.01, 0.0]).tolist())  # 14 mm away
    cmd = planner.step(FakeResult(borderline=_blocked_ring(planner)), state_at_tcp(at_subgoal), 0.0)
    assert cmd.goal is not None
    assert np.linalg.norm(cmd.goal[:2, 3] - first.goal[:2, 3]) > 0.03


def test_evasion_relocates_a_blocked_goal() -> None:
    planner = make("evasion", safety_margin_mm=100.0)
    angles = np.arange(-180.0, 180.0, 5.0)
    # An object 0.7 m out around the goal's angle (32 deg): the goal (0.94 m) is blocked.
    border = ring_border(planner, np.where(np.abs(angles - 30) <= 10, 0.7, 1.8))
    tcp = (1.0, -0.3, 0.8)  # at -17 deg, clear of the object
    cmd = planner.step(FakeResult(borderline=border), state_at_tcp(tcp), 0.0)
    assert cmd.goal is not None and not cmd.stop
    plan = planner.last_plan
    assert plan is not None and plan.relocated
    goal = plan.goal_xy_m
    assert math.atan2(goal[1], goal[0]) == pytest.approx(math.atan2(0.5, 0.8))
    assert math.hypot(goal[0], goal[1]) == pytest.approx(0.6, abs=0.03)
    np.testing.assert_allclose(plan.path_xy_m[-1], goal)


def test_a_goal_reached_on_the_safety_borderline_lets_the_routine_go_on() -> None:
    """Where the goal lies beyond the safety borderline the TCP goes as near as it may; once
    there the next goal becomes active (no standstill under a 100 % command)."""
    planner = make("evasion", safety_margin_mm=100.0)
    angles = np.arange(-180.0, 180.0, 5.0)
    border = ring_border(planner, np.where(np.abs(angles - 30) <= 10, 0.7, 1.8))
    first = planner.step(FakeResult(borderline=border), state_at_tcp((1.0, -0.3, 0.8)), 0.0)
    assert first.goal is not None and planner.routine.index == 0
    plan = planner.last_plan
    assert plan is not None and plan.relocated
    there = (float(plan.goal_xy_m[0]), float(plan.goal_xy_m[1]), 0.8)
    cmd = planner.step(FakeResult(borderline=border, timestamp=0.1), state_at_tcp(there, 0.1), 0.1)
    assert planner.routine.index == 1 and planner.goals_relocated == 1
    assert cmd.goal is not None and not cmd.stop
    assert np.linalg.norm(cmd.goal[:2, 3] - np.array(there[:2])) > 0.05  # on to the next goal


def test_dynamic_margin() -> None:
    planner = make("evasion")
    p = planner.params
    # tool 0.08 + Z_d 0.0412 + Z_r 0.001 + the full 0.25 m/s for T_r + braking from it;
    # T_r is the cell's own: 0.1 s wait + 0.1 s delivery + 0.01 s processing + 0.02 s.
    t_r = 0.23
    assert p.reaction_time_s == pytest.approx(t_r)
    expected = 0.08 + 0.0412 + 0.001 + 0.25 * t_r + 0.25 * 0.3 / 2
    assert planner.safety_margin_m(state_at_tcp(TCP, velocity_m_s=(0.0, 0.2, 0.0))) == (
        pytest.approx(expected)
    )
    # Standing still does not shrink it (no stop-go cycle); moving faster grows it.
    assert planner.safety_margin_m(state_at_tcp(TCP)) == pytest.approx(expected)
    fast = 0.08 + 0.0412 + 0.001 + 0.4 * t_r + 0.4 * 0.3 / 2
    assert planner.safety_margin_m(state_at_tcp(TCP, velocity_m_s=(0.4, 0.0, 0.0))) == (
        pytest.approx(fast)
    )
    assert p.z_d_m == pytest.approx(0.0412)
    assert make("evasion", safety_margin_mm=150.0).safety_margin_m(state_at_tcp(TCP)) == 0.15


# ------------------------------------------------------------------ combined precedence


def test_combined_lower_speed_wins_and_keeps_the_subgoal() -> None:
    planner = make("combined", safety_margin_mm=100.0)
    tcp = (1.2, -0.5, 0.8)
    robot = np.array(tcp)
    # The person straight along the way to the sub-goal (the sub-goal is at about
    # (0.8, 0)), 1.0 m away: ssm allows less than full speed, evasion wants full.
    towards = np.array([-0.4, 0.5, 0.0]) / math.hypot(0.4, 0.5)
    result = tool_result(tcp, tuple(towards * 1.0), 1.0, borderline=_blocked_ring(planner))
    del robot
    cmd = planner.step(result, state_at_tcp(tcp), 0.0)
    assert (cmd.stop, cmd.mode) == (False, "LINEAR")
    assert 0.0 < cmd.speed_fraction < 1.0
    assert "separation" in cmd.reason
    assert {"separation_m", "safety_margin_m", "subgoals"} <= set(cmd.numbers)


def test_combined_a_stop_always_wins() -> None:
    # ssm stops (too close) while the evasion path is free.
    planner = make("combined", safety_margin_mm=100.0)
    result = replace(person_at((-0.9, 0.0, 0.0), 0.9), borderline=ring_border(planner))
    cmd = planner.step(result, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "S_p" in cmd.reason
    # The evasion is blocked (TCP beyond the safety borderline) while ssm sees nobody.
    planner = make("combined", safety_margin_mm=100.0)
    cmd = planner.step(FakeResult(borderline=ring_border(planner, 1.0)), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "TCP beyond" in cmd.reason


# ------------------------------------------------------------------ latch


MOVING = (-0.25, 0.0, 0.0)  # the TCP's velocity while the robot works


def test_contact_latches_until_a_reset_with_a_clear_cell() -> None:
    planner = make("ssm", clear_time_s=0.5)
    state = state_at_tcp(TCP, velocity_m_s=MOVING)
    cmd = planner.step(FakeResult(contact=True), state, 0.0)
    assert cmd.stop and planner.latched and "operator reset" in cmd.reason
    assert "moving robot" in cmd.reason
    # The contact is gone but the latch holds.
    cmd = planner.step(FakeResult(timestamp=0.1), state_at_tcp(TCP, t_s=0.1), 0.1)
    assert cmd.stop and "contact" in cmd.reason
    # A reset while the contact persists, or without a result, is refused.
    assert not planner.reset_contact(FakeResult(contact=True))
    assert "still seen" in planner.latch_reason
    assert not planner.reset_contact(None)
    assert planner.latched
    assert planner.reset_contact(FakeResult(timestamp=0.2))
    assert not planner.latched
    # After the reset the robot still waits the clear time before moving.
    assert planner.step(FakeResult(timestamp=0.2), state_at_tcp(TCP, t_s=0.2), 0.2).stop
    cmd = planner.step(FakeResult(timestamp=0.75), state_at_tcp(TCP, t_s=0.75), 0.75)
    assert not cmd.stop and cmd.speed_fraction == 1.0


def test_touching_the_stopped_robot_holds_and_resumes_by_itself() -> None:
    """ISO 10218-2: a person at the stopped robot keeps it stopped while within the
    protective separation; it restarts by itself once the separation has held."""
    planner = make("ssm", clear_time_s=0.5)

    def step(result: FakeResult, t: float) -> Command:
        return planner.step(replace(result, timestamp=t), state_at_tcp(TCP, t_s=t), t)

    cmd = step(FakeResult(contact=True), 0.0)
    assert cmd.stop and not planner.latched and "stopped robot" in cmd.reason
    # The touch ends but the person stays within S_p at rest (0.94 m): still stopped.
    near = person_at((-0.5, 0.0, 0.0), 0.5)
    assert step(near, 0.1).stop
    assert planner.latch.holding
    # Nobody within reach: the hold ends, the speed-up waits the clear time, no reset.
    assert step(FakeResult(), 0.2).stop
    assert not planner.latch.holding
    assert step(FakeResult(), 0.6).stop
    cmd = step(FakeResult(), 0.75)
    assert not cmd.stop and cmd.speed_fraction == 1.0
    assert not planner.latched


def test_thesis_latch_on_any_contact_is_a_setting() -> None:
    planner = make("ssm", contact_latch="any")
    cmd = planner.step(FakeResult(contact=True), state_at_tcp(TCP), 0.0)
    assert cmd.stop and planner.latched


def test_off_mode_latches_nothing() -> None:
    planner = make("off", calibrated=False)
    cmd = planner.step(FakeResult(contact=True), state_at_tcp(TCP, velocity_m_s=MOVING), 0.0)
    assert not cmd.stop and not planner.latched


def test_thesis_collision_flag_latches_in_thesis_mode_only() -> None:
    planner = make("speed", calibrated=False)
    moving = state_at_tcp(TCP, velocity_m_s=MOVING)
    planner.step(FakeResult(robot_method="model", collision=True), moving, 0.0)
    assert not planner.latched
    planner.step(FakeResult(robot_method="thesis", collision=True), moving, 0.0)
    assert planner.latched
    assert not planner.reset_contact(FakeResult(robot_method="thesis", collision=True))


# ------------------------------------------------------------------ time and hysteresis


def test_slowing_acts_at_once_speeding_up_waits() -> None:
    planner = make("speed", calibrated=False, clear_time_s=0.5)

    def step(px: float, t: float) -> float:
        cmd = planner.step(FakeResult(timestamp=t, distance_px=px), state_at_tcp(TCP, t_s=t), t)
        return 0.0 if cmd.stop else cmd.speed_fraction

    assert step(20.0, 0.0) == 1.0
    assert step(10.0, 0.1) == pytest.approx(0.5)  # slowing: the first frame that asks
    assert step(4.0, 0.2) == 0.0  # stopping: the first frame that asks
    assert step(20.0, 0.3) == 0.0  # clear since 0.3 s
    assert step(20.0, 0.7) == 0.0
    assert step(20.0, 0.8) == 1.0  # clear for 0.5 s
    assert step(12.0, 0.9) == pytest.approx(0.7)


def test_noise_cannot_make_the_robot_jerk() -> None:
    planner = make("speed", calibrated=False, clear_time_s=0.5)
    fractions = []
    for k in range(20):
        t = 0.1 * k
        px = 4.0 if k % 3 == 0 else 20.0  # a stop every third frame
        cmd = planner.step(FakeResult(timestamp=t, distance_px=px), state_at_tcp(TCP, t_s=t), t)
        fractions.append(0.0 if cmd.stop else cmd.speed_fraction)
    assert fractions == [0.0] * 20


def test_stopping_envelope_each_cycle() -> None:
    planner = make("ssm")
    planner.step(FakeResult(), state_at_tcp(TCP, velocity_m_s=(0.25, 0.0, 0.0)), 0.0)
    assert planner.stopping_envelope is not None
    assert planner.stopping_envelope.distance_m == pytest.approx(0.25 * 0.23 + 0.25 * 0.15)


def test_reaction_time_is_the_cells_own_or_the_configured() -> None:
    assert make("ssm").params.reaction_time_s == pytest.approx(0.23)
    assert make("ssm", reaction_time_ms=333.0).params.reaction_time_s == pytest.approx(0.333)
    slow_camera = CellConfig.model_validate(
        {"cameras": [{"frame_rate_hz": 5.0}], "planning": {"mode": "ssm"}}
    )
    # 0.2 s wait + 0.2 s delivery (one period) + 0.01 s + 0.02 s.
    assert Planner(slow_camera, calibration_for(slow_camera)).params.reaction_time_s == (
        pytest.approx(0.43)
    )


# ------------------------------------------------------------------ impossible situations


@pytest.mark.parametrize("mode", ["static-zones", "speed", "ssm", "evasion", "combined"])
def test_no_robot_state_or_result_is_a_stop(mode: str) -> None:
    planner = make(mode)
    cmd = planner.step(FakeResult(), None, 0.0)
    assert cmd.stop and "no robot state" in cmd.reason
    cmd = planner.step(None, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "no perception result" in cmd.reason


def test_off_mode_without_state_stops() -> None:
    assert make("off", calibrated=False).step(None, None, 0.0).stop


@pytest.mark.parametrize("mode", ["static-zones", "ssm", "evasion", "combined"])
def test_calibration_missing_is_a_stop(mode: str) -> None:
    cmd = make(mode, calibrated=False).step(FakeResult(), state_at_tcp(TCP), 0.0)
    assert cmd.stop and cmd.reason == "calibration missing"


def test_calibration_of_another_resolution_is_a_stop() -> None:
    config = CellConfig(planning=PlanningConfig(mode="ssm"))
    other = replace(calibration_for(config), width_px=320, height_px=240)
    cmd = Planner(config, other).step(FakeResult(), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "calibration unusable" in cmd.reason


def test_calibration_residual_counts_in_z_r() -> None:
    config = CellConfig()
    calibration = calibration_for(config, residual_m=0.02)
    planner = Planner(config, calibration)
    residual = float(np.max(calibration.fit.residuals_m))
    assert residual > 0.004
    assert planner.params.z_r_m == pytest.approx(residual + 0.001)


def test_state_not_at_the_capture_time_or_stale_result_is_a_stop() -> None:
    planner = make("ssm")
    cmd = planner.step(FakeResult(timestamp=1.0), state_at_tcp(TCP, t_s=1.1), 1.1)
    assert cmd.stop and "capture time" in cmd.reason
    cmd = planner.step(FakeResult(timestamp=1.0), state_at_tcp(TCP, t_s=1.0), 2.0)
    assert cmd.stop and "stale" in cmd.reason


def test_unreachable_goal_is_a_stop() -> None:
    planner = make("ssm", goals_mm=[(3000.0, 0.0, 800.0), (800.0, 0.0, 800.0)])
    cmd = planner.step(FakeResult(), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "unreachable" in cmd.reason


def test_no_free_path_is_a_stop() -> None:
    planner = make("evasion", safety_margin_mm=100.0, min_reach_mm=400.0)
    angles = np.arange(-180.0, 180.0, 5.0)
    # The object leaves only 0.45 m - 0.1 m at the goal's angle: below the 0.4 m reach.
    border = ring_border(planner, np.where(np.abs(angles - 30) <= 10, 0.45, 1.8))
    cmd = planner.step(FakeResult(borderline=border), state_at_tcp((1.0, -0.3, 0.8)), 0.0)
    assert cmd.stop and "goal blocked" in cmd.reason
    # An object between TCP and goal that pushes the path past the base.
    planner = make("evasion", safety_margin_mm=100.0, min_reach_mm=400.0)
    border = ring_border(planner, np.where(np.abs(angles) <= 10, 0.45, 1.8))
    cmd = planner.step(FakeResult(borderline=border), state_at_tcp((1.2, -0.5, 0.8)), 0.0)
    assert cmd.stop and "no free path" in cmd.reason


def test_no_borderline_and_broken_input_are_stops_not_crashes() -> None:
    planner = make("evasion")
    cmd = planner.step(FakeResult(borderline=None), state_at_tcp(TCP), 0.0)
    assert cmd.stop and "no borderline" in cmd.reason
    bad = FakeResult(borderline=np.array([[500, 500], [0, 0]], np.int32))
    cmd = planner.step(bad, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "planner fault" in cmd.reason


def test_the_state_at_the_capture_time_not_the_latest() -> None:
    from flexfence.robot.state import state_at

    planner = make("ssm")
    # Readings every 20 ms while the TCP moves in -x at 0.25 m/s; the frame was captured
    # at 1.03 s, the planner runs at 1.12 s with readings up to 1.10 s.
    history = [
        state_at_tcp((1.0 - 0.25 * (t - 1.0), 0.5, 0.8), t_s=t, velocity_m_s=(-0.25, 0.0, 0.0))
        for t in np.arange(1.0, 1.101, 0.02)
    ]
    result = person_at((-1.5, 0.0, 0.0), 1.5, t=1.03)
    latest = planner.step(result, history[-1], 1.12)
    assert latest.stop and "capture time" in latest.reason
    at_capture = state_at(history, result.timestamp, max_gap_s=0.05)
    assert at_capture is not None
    assert at_capture.T_base_tcp[0, 3] == pytest.approx(1.0 - 0.25 * 0.03)
    command = make("ssm").step(result, at_capture, 1.12)
    assert not command.stop
    # Outside the history state_at gives None: a stop.
    assert make("ssm").step(result, state_at(history, 1.2, max_gap_s=0.05), 1.21).stop


def test_the_speed_up_wait_counts_from_the_first_higher_demand() -> None:
    """A lower demand among the higher ones does not restart the wait (docs/planning.md):
    released exactly clear_time_s after the first of them, at the lowest of them. The
    times are exact binary fractions, so the boundary is exact too."""
    planner = make("speed", calibrated=False, clear_time_s=0.5)

    def step(px: float, t: float) -> float:
        cmd = planner.step(FakeResult(timestamp=t, distance_px=px), state_at_tcp(TCP, t_s=t), t)
        return 0.0 if cmd.stop else cmd.speed_fraction

    assert step(4.0, 0.0) == 0.0  # a stop
    assert step(20.0, 0.125) == 0.0  # full speed asked: the wait starts
    assert step(12.0, 0.25) == 0.0  # 70 % asked, lower: the wait goes on, not anew
    assert step(12.0, 0.5) == 0.0
    assert step(12.0, 0.625) == pytest.approx(0.7)  # 0.5 s after the first: the lowest


def test_a_point_exactly_on_a_fields_radius_is_inside_it() -> None:
    """docs/planning.md: on the protective radius the robot stops, on the warning radius it
    slows; a hair beyond, the next field applies (2.25 and 2.75 are exact in float32)."""
    from flexfence.planning.zones import zone_speed

    def field_at(r: float) -> str:
        points = np.array([[r, 0.0, 1.0]], np.float32)
        return zone_speed(points, protective_m=2.25, warning_m=2.75, warning_fraction=0.3).field

    beyond = float(np.nextafter(np.float32(2.25), np.float32(3.0)))
    assert field_at(2.25) == "protective"
    assert field_at(beyond) == "warning"
    assert field_at(2.75) == "warning"
    assert field_at(float(np.nextafter(np.float32(2.75), np.float32(3.0)))) == "clear"
    # The planner reads the configured radii in mm: the default 2250 mm field, exactly.
    planner = make("static-zones")
    on_radius = FakeResult(object_points_m=np.array([[0.0, -2.25, 1.0]], np.float32))
    cmd = planner.step(on_radius, state_at_tcp(TCP), 0.0)
    assert cmd.stop and "protective" in cmd.reason
    just_out = FakeResult(object_points_m=np.array([[0.0, -beyond, 1.0]], np.float32))
    assert make("static-zones").step(just_out, state_at_tcp(TCP), 0.0).speed_fraction == 0.3

"""Link speeds for speed and separation monitoring per link (ISO/TS 15066 5.5.4.2.3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexfence.clock import SimClock
from flexfence.config import RobotConfig
from flexfence.planning.link_speed import (
    SpeedModel,
    capsule_end_velocities,
    capsule_end_velocities_reference,
    joint_contributions,
    joint_senses,
    joint_speed_limits,
    speed_bound_towards,
    speed_towards,
    velocities,
)
from flexfence.robot import kinematics
from flexfence.robot.motion import MotionConfig, MotionCore

ARM = kinematics.default_arm()
angles = st.lists(st.floats(-2.5, 2.5), min_size=6, max_size=6)
rates = st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6)


@given(angles, rates)
def test_end_velocities_agree_with_the_derivative(q: list[float], qd: list[float]) -> None:
    fast = capsule_end_velocities(ARM, np.array(q), np.array(qd))
    reference = capsule_end_velocities_reference(ARM, np.array(q), np.array(qd))
    np.testing.assert_allclose(fast, reference, atol=1e-7)


def test_the_base_never_moves() -> None:
    rng = np.random.default_rng(3)
    shares = joint_contributions(ARM, rng.uniform(-1, 1, 6))
    assert np.all(shares[0] == 0.0)  # the fixed base
    assert np.all(shares[1, :, 1:] == 0.0)  # the shoulder moves with joint 1 only


def test_the_tool_end_is_the_tcp_velocity() -> None:
    rng = np.random.default_rng(4)
    q, qd = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
    tcp = (kinematics.jacobian(ARM, q) @ qd)[:3]
    np.testing.assert_allclose(capsule_end_velocities(ARM, q, qd)[-1, 1], tcp, atol=1e-9)


def _model(reduced: bool = True) -> SpeedModel:
    return SpeedModel.from_motion(MotionConfig.from_robot(RobotConfig(reduced_speed=reduced)))


def test_speed_model_from_the_controller_settings() -> None:
    assert _model().tcp_cap_m_s == pytest.approx(0.25)
    assert _model(reduced=False).tcp_cap_m_s == pytest.approx(4.0)
    assert _model().linear_full_m_s == pytest.approx(4.0)
    assert _model().creep_fraction == pytest.approx(0.01)
    # Below the creep fraction the controller still creeps: the limits are the creep's.
    q0, q1 = np.zeros(6), np.radians([30.0, -20.0, -15.0, 10.0, 5.0, 15.0])
    np.testing.assert_allclose(
        joint_speed_limits(ARM, q0, q1, "PTP", 0.001, _model()),
        joint_speed_limits(ARM, q0, q1, "PTP", 0.01, _model()),
    )


MOVES = [
    (
        np.radians([0.0, -30.0, -60.0, 0.0, 60.0, 0.0]),
        np.radians([30.0, -20.0, -75.0, 10.0, 50.0, 15.0]),
    ),
    (
        np.radians([-40.0, -50.0, -40.0, 0.0, 80.0, 0.0]),
        np.radians([50.0, -10.0, -90.0, 0.0, 10.0, 90.0]),
    ),
]
DIRECTIONS = [np.array(u, float) / np.linalg.norm(u) for u in ([1, 0, 0], [0, -1, 0], [1, 1, -1])]


@pytest.mark.parametrize("move", range(len(MOVES)))
@pytest.mark.parametrize("fraction", [0.005, 0.05, 0.3, 1.0])
@pytest.mark.parametrize("mode", ["PTP", "LINEAR"])
def test_the_controller_never_moves_a_link_faster_than_the_bound(
    move: int, fraction: float, mode: str
) -> None:
    """At every step of a move the simulated controller runs at ``fraction``, no capsule moves
    along any direction faster than :func:`speed_bound_towards` of the limits taken at that
    step's pose (the planner takes them each frame) with the move's start."""
    model = _model(reduced=False)  # no cap: the bound must hold on its own
    q0, q1 = MOVES[move]
    core = MotionCore(
        arm=ARM,
        config=MotionConfig.from_robot(RobotConfig(reduced_speed=False)),
        clock=SimClock(),
        q0_rad=q0,
    )
    try:
        core.start(core.prepare_joints(q1, speed_fraction=fraction, mode=mode))  # type: ignore[arg-type]
    except Exception:
        pytest.skip("no straight line between these joints")
    worst = -1.0
    for _ in range(600):
        s = core.step(0.01)
        shares = joint_contributions(ARM, s.q_rad)
        v = velocities(shares, s.qd_rad_s)
        limits = joint_speed_limits(ARM, s.q_rad, q1, mode, fraction, model, q0)  # type: ignore[arg-type]
        senses = joint_senses(s.q_rad, q1, s.qd_rad_s)
        for u in DIRECTIONS:
            bound = speed_bound_towards(shares, limits, u, senses)
            actual = np.max(v @ u, axis=1)
            worst = max(worst, float(np.max(actual - bound)))
        if s.phase == "IDLE":
            break
    assert worst <= 1e-6


def test_the_bound_is_not_far_from_the_speed() -> None:
    """Head-on, the bound of a PTP cruise is within a factor of the tool's real speed."""
    model = _model(reduced=False)
    q0, q1 = MOVES[0]
    core = MotionCore(
        arm=ARM,
        config=MotionConfig.from_robot(RobotConfig(reduced_speed=False)),
        clock=SimClock(),
        q0_rad=q0,
    )
    core.start(core.prepare_joints(q1, speed_fraction=0.3))
    fastest = 0.0
    bound_there = 0.0
    for _ in range(600):
        s = core.step(0.01)
        shares = joint_contributions(ARM, s.q_rad)
        tool = velocities(shares, s.qd_rad_s)[-1, 1]
        speed = float(np.linalg.norm(tool))
        if speed > fastest:
            limits = joint_speed_limits(ARM, s.q_rad, q1, "PTP", 0.3, model, q0)
            head_on = tool / speed  # the person straight in the tool's way
            fastest = speed
            senses = joint_senses(s.q_rad, q1, s.qd_rad_s)
            bound_there = float(speed_bound_towards(shares, limits, head_on, senses)[-1])
        if s.phase == "IDLE":
            break
    assert fastest <= bound_there <= 3.0 * fastest


def test_speed_towards_is_the_largest_end_component() -> None:
    ends = np.array([[0.1, 0.0, 0.0], [0.3, 0.4, 0.0]])
    assert speed_towards(ends, np.array([1.0, 0.0, 0.0])) == pytest.approx(0.3)
    assert speed_towards(ends, np.array([-1.0, 0.0, 0.0])) == 0.0  # moving away
    assert speed_towards(ends, None) == pytest.approx(0.5)  # no direction: full speed

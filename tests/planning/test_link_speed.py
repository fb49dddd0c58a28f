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
    speed_towards,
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


def test_the_base_never_moves_and_the_shoulder_only_with_joint_1() -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, 6)
    assert np.all(capsule_end_velocities(ARM, q, rng.uniform(-1, 1, 6))[0] == 0.0)
    assert np.all(capsule_end_velocities(ARM, q, np.array([0.0, 1, 1, 1, 1, 1]))[1] == 0.0)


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
    assert _model().creep_fraction == pytest.approx(0.01)
    assert _model().speed_limit_m_s(0.001) == pytest.approx(0.0025)  # creeps
    assert _model().fraction_for(0.125) == pytest.approx(0.5)
    assert _model().fraction_for(0.002) is None  # below the creep speed: only a stop


MOVES = [
    (
        np.radians([0.0, -30.0, -60.0, 0.0, 60.0, 0.0]),
        np.radians([30.0, -20.0, -75.0, 10.0, 50.0, 15.0]),
    ),
    (
        np.radians([-40.0, -50.0, -40.0, 0.0, 80.0, 0.0]),
        np.radians([-10.0, -40.0, -50.0, 0.0, 75.0, 20.0]),
    ),
]
"""Joint moves that both modes can run (the straight line keeps the arm's configuration)."""


@pytest.mark.parametrize("move", range(len(MOVES)))
@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.3, 1.0])
@pytest.mark.parametrize("reduced", [True, False])
@pytest.mark.parametrize("mode", ["PTP", "LINEAR"])
def test_the_controller_holds_every_axis_point_within_the_speed_limit(
    move: int, fraction: float, reduced: bool, mode: str
) -> None:
    """What the planner relies on: at every step of a move the simulated controller runs at
    ``fraction``, no capsule axis end point moves faster than ``speed_limit_m_s``."""
    model = _model(reduced)
    q0, q1 = MOVES[move]
    core = MotionCore(
        arm=ARM,
        config=MotionConfig.from_robot(RobotConfig(reduced_speed=reduced)),
        clock=SimClock(),
        q0_rad=q0,
    )
    core.start(core.prepare_joints(q1, speed_fraction=fraction, mode=mode))  # type: ignore[arg-type]
    limit = model.speed_limit_m_s(fraction)
    fastest = 0.0
    for _ in range(500):
        s = core.step(0.01)
        v = capsule_end_velocities(ARM, s.q_rad, s.qd_rad_s)
        fastest = max(fastest, float(np.max(np.linalg.norm(v, axis=-1))))
        if s.phase == "IDLE":
            break
    # The cap is applied where each integration step ends: a step's state may be over it
    # by the change of the lever arms within the step (below 1e-4 of it).
    assert 0.0 < fastest <= limit * (1.0 + 1e-4)


def test_the_axis_point_speed_is_the_fastest_capsule_end() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        q, qd = rng.uniform(-2, 2, 6), rng.uniform(-2, 2, 6)
        ends = np.linalg.norm(capsule_end_velocities(ARM, q, qd), axis=-1).max()
        assert kinematics.axis_point_speed_m_s(ARM, q, qd) == pytest.approx(ends, abs=1e-12)


def test_speed_towards_is_the_largest_end_component() -> None:
    ends = np.array([[0.1, 0.0, 0.0], [0.3, 0.4, 0.0]])
    assert speed_towards(ends, np.array([1.0, 0.0, 0.0])) == pytest.approx(0.3)
    assert speed_towards(ends, np.array([-1.0, 0.0, 0.0])) == 0.0  # moving away
    assert speed_towards(ends, None) == pytest.approx(0.5)  # no direction: full speed

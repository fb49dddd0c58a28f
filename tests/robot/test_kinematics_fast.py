"""The plain-float forward chain of flexfence.robot.kinematics against its matrix reference.

The fast forms (``joint_frames``, ``forward``, ``jacobian``, ``tcp_speed_m_s`` and the
unchecked ones the motion core calls) must agree with the 4x4 DH matrix chain they
replaced within 1e-12 m / rad (not bit for bit: BLAS fuses multiply-adds, plain floats
do not), for the default arm and for other arms of the same layout with a tool.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexfence.robot.kinematics import (
    ArmModel,
    default_arm,
    forward,
    forward_reference,
    jacobian,
    jacobian_reference,
    joint_frames,
    joint_frames_reference,
    tcp_pose_and_speed,
    tcp_speed_m_s,
    tcp_speed_m_s_reference,
)
from flexfence.robot.motion import MotionCore
from hypothesis_budget import examples

ARM = default_arm()
TOL = 1e-12  # m for positions and speeds in m/s, unitless for rotations and axes


def angles() -> st.SearchStrategy[np.ndarray]:
    """Any 6 joint angles in +-2 pi rad (the chain does not care about the limits)."""
    angle = st.floats(-2.0 * math.pi, 2.0 * math.pi, allow_nan=False)
    return st.tuples(*[angle] * 6).map(lambda t: np.array(t, dtype=np.float64))


def speeds() -> st.SearchStrategy[np.ndarray]:
    speed = st.floats(-8.0, 8.0, allow_nan=False)  # rad/s, twice the fastest axis
    return st.tuples(*[speed] * 6).map(lambda t: np.array(t, dtype=np.float64))


@st.composite
def arms(draw: st.DrawFn) -> ArmModel:
    """Arms of the module's layout: other link lengths, a tool, alphas off by < 1e-12."""
    length = st.floats(0.0, 1.0, allow_nan=False)
    a1, a2, a3, d1, d4, d6 = (draw(length) for _ in range(6))
    tool = draw(st.tuples(*[st.floats(-0.3, 0.3, allow_nan=False)] * 3))
    alpha = tuple(v + draw(st.floats(-1e-12, 1e-12)) for v in ARM.dh_alpha_rad)
    offsets = tuple(draw(st.floats(-math.pi, math.pi)) for _ in range(6))
    return dataclasses.replace(
        ARM,
        dh_a_m=(a1, max(a2, 0.01), a3, 0.0, 0.0, 0.0),
        dh_d_m=(d1, 0.0, 0.0, d4, 0.0, d6),
        dh_alpha_rad=alpha,
        dh_theta_offset_rad=offsets,
        tool_offset_m=tool,
    )


@settings(max_examples=examples(300))
@given(q=angles(), qd=speeds())
def test_default_arm_agrees_with_the_matrix_chain(q: np.ndarray, qd: np.ndarray) -> None:
    np.testing.assert_allclose(joint_frames(ARM, q), joint_frames_reference(ARM, q), atol=TOL)
    np.testing.assert_allclose(forward(ARM, q), forward_reference(ARM, q), atol=TOL)
    np.testing.assert_allclose(jacobian(ARM, q), jacobian_reference(ARM, q), atol=TOL)
    assert abs(tcp_speed_m_s(ARM, q, qd) - tcp_speed_m_s_reference(ARM, q, qd)) < TOL


@settings(max_examples=examples(200))
@given(arm=arms(), q=angles(), qd=speeds())
def test_other_arms_with_a_tool_agree_with_the_matrix_chain(
    arm: ArmModel, q: np.ndarray, qd: np.ndarray
) -> None:
    np.testing.assert_allclose(joint_frames(arm, q), joint_frames_reference(arm, q), atol=TOL)
    np.testing.assert_allclose(forward(arm, q), forward_reference(arm, q), atol=TOL)
    np.testing.assert_allclose(jacobian(arm, q), jacobian_reference(arm, q), atol=TOL)
    assert abs(tcp_speed_m_s(arm, q, qd) - tcp_speed_m_s_reference(arm, q, qd)) < TOL


@settings(max_examples=examples(100))
@given(q=angles(), qd=speeds())
def test_pose_and_speed_together_are_the_separate_calls(q: np.ndarray, qd: np.ndarray) -> None:
    """One chain for the controller state: exactly what forward and tcp_speed_m_s give."""
    T, speed = tcp_pose_and_speed(ARM, q, qd)
    assert np.array_equal(T, forward(ARM, q))
    assert speed == tcp_speed_m_s(ARM, q, qd)
    assert speed == pytest.approx(float(np.linalg.norm(jacobian(ARM, q)[:3] @ qd)), abs=TOL)


def test_frames_are_rigid_and_end_in_the_pose_row() -> None:
    frames = joint_frames(ARM, np.array([0.3, -0.3, 0.5, 0.5, 0.7, -0.2]))
    assert frames.dtype == np.float64 and frames.shape == (7, 4, 4)
    assert np.array_equal(frames[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (7, 1)))
    for R in frames[:, :3, :3]:
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=TOL)


def test_public_forms_still_check_their_input() -> None:
    with pytest.raises(ValueError, match="qd_rad_s must have shape"):
        tcp_speed_m_s(ARM, np.zeros(6), np.zeros(5))
    with pytest.raises(ValueError, match="q_rad must be finite"):
        tcp_pose_and_speed(ARM, np.full(6, np.nan), np.zeros(6))
    with pytest.raises(ValueError, match="q_rad must have shape"):
        jacobian(ARM, np.zeros(7))


def test_motion_core_checks_its_start_joints_once() -> None:
    """The core's substeps use the unchecked forms, so a bad start is refused up front."""
    with pytest.raises(ValueError, match="q0_rad must be finite"):
        MotionCore(q0_rad=[0.0, 0.0, math.inf, 0.0, 0.0, 0.0])


def test_derived_constants_follow_the_arm() -> None:
    """A replaced or unpickled arm computes with its own DH constants and tool."""
    q = np.array([0.3, -0.3, 0.5, 0.5, 0.7, -0.2])
    longer = dataclasses.replace(ARM, dh_a_m=(0.2, 0.7, 0.12, 0.0, 0.0, 0.0))
    with_tool = dataclasses.replace(ARM, tool_offset_m=(0.0, 0.0, 0.1))
    for arm in (longer, with_tool, pickle.loads(pickle.dumps(with_tool))):
        np.testing.assert_allclose(forward(arm, q), forward_reference(arm, q), atol=TOL)
    assert with_tool == pickle.loads(pickle.dumps(with_tool))
    assert longer != ARM and dataclasses.replace(longer, dh_a_m=ARM.dh_a_m) == ARM

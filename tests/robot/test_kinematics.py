"""Tests of flexfence.robot.kinematics (Thesis 3.1 and eq. 1)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from flexfence.robot.kinematics import (
    CAPSULE_NAMES,
    LinearMotion,
    default_arm,
    forward,
    inverse,
    jacobian,
    joint_frames,
    link_capsules,
    nearest_solution,
    plan_linear,
    plan_ptp,
    singularities,
    tcp_speed_m_s,
)

ARM = default_arm()
LO = np.asarray(ARM.joint_min_rad)
HI = np.asarray(ARM.joint_max_rad)
GENERIC_Q = np.array([0.3, -0.3, 0.5, 0.5, 0.7, -0.2])


def q_in_limits() -> st.SearchStrategy[np.ndarray]:
    return st.tuples(
        *[st.floats(lo, hi, allow_nan=False) for lo, hi in zip(LO, HI, strict=True)]
    ).map(lambda t: np.array(t, dtype=np.float64))


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + math.pi) % (2 * math.pi) - math.pi)


# --------------------------------------------------------------------------- forward


def test_zero_pose_matches_dh_table() -> None:
    T = forward(ARM, np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [0.96, 0.0, 1.37], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)
    frames = joint_frames(ARM, np.zeros(6))
    assert frames.shape == (7, 4, 4)
    np.testing.assert_allclose(frames[0], np.eye(4))
    np.testing.assert_allclose(frames[1, :3, 3], [0.2, 0.0, 0.65], atol=1e-12)
    np.testing.assert_allclose(frames[6], T, atol=1e-12)  # no tool: flange == TCP


def test_tool_offset_is_in_flange_frame() -> None:
    arm = dataclasses.replace(ARM, tool_offset_m=(0.0, 0.0, 0.1))
    T = forward(arm, GENERIC_Q)
    flange = joint_frames(arm, GENERIC_Q)[6]
    np.testing.assert_allclose(T[:3, 3], flange[:3, 3] + 0.1 * flange[:3, 2], atol=1e-12)
    for sol in inverse(arm, T, within_limits=False):
        np.testing.assert_allclose(forward(arm, sol.q_rad), T, atol=1e-9)


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((6, 1)), np.zeros(7)])
def test_bad_joint_shape_raises(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"\(6,\).*" + re_shape(bad.shape)):
        forward(ARM, bad)


def re_shape(shape: tuple[int, ...]) -> str:
    return str(shape).replace("(", r"\(").replace(")", r"\)")


def test_bad_pose_shape_raises() -> None:
    with pytest.raises(ValueError, match=r"\(4, 4\).*\(3, 3\)"):
        inverse(ARM, np.eye(3))
    with pytest.raises(ValueError, match="orthonormal"):
        inverse(ARM, np.diag([2.0, 1.0, 1.0, 1.0]))


def test_arm_model_validates() -> None:
    with pytest.raises(ValueError, match="link_radius_m"):
        dataclasses.replace(ARM, link_radius_m=(0.1, 0.1))
    with pytest.raises(ValueError, match="joint_min_rad"):
        dataclasses.replace(ARM, joint_min_rad=ARM.joint_max_rad)


# --------------------------------------------------------------------------- inverse


@settings(max_examples=150, deadline=None)
@given(q=q_in_limits())
def test_fk_of_every_ik_solution_reproduces_pose(q: np.ndarray) -> None:
    T = forward(ARM, q)
    sols = inverse(ARM, T, within_limits=False)
    assert sols
    for sol in sols:
        assert sol.q_rad.shape == (6,)
        np.testing.assert_allclose(forward(ARM, sol.q_rad), T, atol=1e-6)
    assume(not singularities(ARM, q, tol=1e-4))
    assert min(angle_diff(s.q_rad, q).max() for s in sols) < 1e-6


@settings(max_examples=150, deadline=None)
@given(q=q_in_limits())
def test_in_limit_solutions_respect_limits_and_contain_original(q: np.ndarray) -> None:
    T = forward(ARM, q)
    sols = inverse(ARM, T)
    for sol in sols:
        assert np.all(sol.q_rad >= LO - 1e-9) and np.all(sol.q_rad <= HI + 1e-9)
        np.testing.assert_allclose(forward(ARM, sol.q_rad), T, atol=1e-6)
    assert len({s.label for s in sols}) == len(sols)
    assume(not singularities(ARM, q, tol=1e-4))
    assert min(angle_diff(s.q_rad, q).max() for s in sols) < 1e-6
    q_near = nearest_solution(ARM, T, q)
    assert q_near is not None
    np.testing.assert_allclose(q_near, q, atol=1e-6)


def test_generic_pose_has_all_eight_distinct_branches() -> None:
    T = forward(ARM, GENERIC_Q)
    sols = inverse(ARM, T, within_limits=False)
    assert len(sols) == 8
    labels = {s.label for s in sols}
    assert len(labels) == 8
    assert labels == {
        (sh, el, wr)
        for sh in ("right", "left")
        for el in ("upper", "lower")
        for wr in ("no-flip", "flip")
    }
    matches = [s for s in sols if angle_diff(s.q_rad, GENERIC_Q).max() < 1e-9]
    assert [m.label for m in matches] == [("right", "upper", "no-flip")]
    # Eight genuinely different joint vectors.
    for i, a in enumerate(sols):
        for b in sols[i + 1 :]:
            assert angle_diff(a.q_rad, b.q_rad).max() > 1e-3


def test_elbow_labels_are_geometric() -> None:
    """Upper arm = joint 3 above the line joint 2 -> wrist centre (Thesis 3.1)."""
    for sol in inverse(ARM, forward(ARM, GENERIC_Q), within_limits=False):
        frames = joint_frames(ARM, sol.q_rad)
        j2, j3, wc = frames[1, :3, 3], frames[2, :3, 3], frames[4, :3, 3]
        d = wc - j2
        up_in_plane = np.cross(d, np.cross([0.0, 0.0, 1.0], d))
        foot = j2 + d * (np.dot(j3 - j2, d) / np.dot(d, d))
        above = float(np.dot(j3 - foot, up_in_plane)) > 0.0
        assert above == (sol.elbow == "upper")


def test_flip_branch_is_axis4_plus_pi() -> None:
    """Flip: axis 4 turned by 180 deg, axis 5 mirrored, axis 6 turned by 180 deg (Thesis 3.1)."""
    sols = {s.label: s.q_rad for s in inverse(ARM, forward(ARM, GENERIC_Q), within_limits=False)}
    no_flip, flip = sols[("right", "upper", "no-flip")], sols[("right", "upper", "flip")]
    np.testing.assert_allclose(flip[:3], no_flip[:3], atol=1e-9)
    assert angle_diff(flip[3:4], no_flip[3:4] + math.pi)[0] < 1e-9
    assert abs(flip[4] + no_flip[4]) < 1e-9
    assert angle_diff(flip[5:6], no_flip[5:6] + math.pi)[0] < 1e-9


def test_unreachable_pose_gives_no_solution() -> None:
    T = np.eye(4)
    T[:3, 3] = [3.0, 0.0, 1.0]
    assert inverse(ARM, T) == []
    assert inverse(ARM, T, within_limits=False) == []
    assert nearest_solution(ARM, T, np.zeros(6)) is None


def test_solutions_are_wrapped_into_limits() -> None:
    q = np.array([0.2, 0.1, -0.3, math.radians(185.0), 0.6, math.radians(300.0)])
    sols = inverse(ARM, forward(ARM, q))
    original = [s for s in sols if angle_diff(s.q_rad, q).max() < 1e-9]
    assert len(original) == 1
    assert np.all(original[0].q_rad >= LO) and np.all(original[0].q_rad <= HI)
    # nearest_solution picks the 2 pi shift closest to the reference.
    q_near = nearest_solution(ARM, forward(ARM, q), q)
    assert q_near is not None
    np.testing.assert_allclose(q_near, q, atol=1e-9)


# --------------------------------------------------------------------------- singularities


def test_singularities() -> None:
    assert singularities(ARM, GENERIC_Q) == []
    assert "wrist" in singularities(ARM, np.array([0.3, 0.2, -0.4, 0.5, 0.0, -0.2]))
    stretched = math.atan2(-ARM.dh_d_m[3], ARM.dh_a_m[2])
    assert "elbow" in singularities(ARM, np.array([0.3, 0.2, stretched, 0.5, 0.7, -0.2]))
    T = np.eye(4)  # tool pointing up with the wrist centre on axis 1
    T[:3, 3] = [0.0, 0.0, 1.2 + ARM.dh_d_m[5]]
    sols = inverse(ARM, T, within_limits=False)
    assert sols
    for sol in sols:
        assert "shoulder" in singularities(ARM, sol.q_rad)
        np.testing.assert_allclose(forward(ARM, sol.q_rad), T, atol=1e-9)


def test_wrist_singular_pose_still_solves() -> None:
    q = np.array([0.3, 0.2, -0.4, 0.5, 0.0, -0.2])
    T = forward(ARM, q)
    for sol in inverse(ARM, T, within_limits=False):
        np.testing.assert_allclose(forward(ARM, sol.q_rad), T, atol=1e-9)
    q_near = nearest_solution(ARM, T, q)
    assert q_near is not None
    np.testing.assert_allclose(q_near, q, atol=1e-9)  # free axis 4 keeps its reference


# --------------------------------------------------------------------------- Jacobian


@settings(max_examples=30, deadline=None)
@given(q=q_in_limits(), qd=st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_jacobian_matches_finite_differences(q: np.ndarray, qd: list[float]) -> None:
    qd_arr = np.array(qd)
    h = 1e-6
    T_plus, T_minus = forward(ARM, q + h * qd_arr), forward(ARM, q - h * qd_arr)
    v_fd = (T_plus[:3, 3] - T_minus[:3, 3]) / (2 * h)
    dR = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ forward(ARM, q)[:3, :3].T
    w_fd = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
    J = jacobian(ARM, q)
    np.testing.assert_allclose(J[:3] @ qd_arr, v_fd, atol=1e-6)
    np.testing.assert_allclose(J[3:] @ qd_arr, w_fd, atol=1e-6)
    assert tcp_speed_m_s(ARM, q, qd_arr) == pytest.approx(float(np.linalg.norm(v_fd)), abs=1e-6)


def test_max_tcp_speed_is_in_the_thesis_class() -> None:
    """Axis 1 at full speed with the arm stretched forward: TCP about 4 m/s (Thesis 3.1)."""
    q = np.array([0.0, math.pi / 2, math.atan2(-ARM.dh_d_m[3], ARM.dh_a_m[2]), 0.0, 0.0, 0.0])
    assert "elbow" in singularities(ARM, q)
    np.testing.assert_allclose(joint_frames(ARM, q)[4, 2, 3], ARM.dh_d_m[0], atol=1e-12)
    qd = np.zeros(6)
    qd[0] = ARM.max_joint_speed_rad_s[0]
    assert 3.5 < tcp_speed_m_s(ARM, q, qd) < 4.5


# --------------------------------------------------------------------------- PTP (eq. 1)


def fastest_time(distance: float, speed: float, accel: float) -> float:
    if distance >= speed**2 / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


@settings(max_examples=60, deadline=None)
@given(q0=q_in_limits(), q1=q_in_limits(), fraction=st.floats(0.05, 1.0))
def test_ptp_follows_equation_1(q0: np.ndarray, q1: np.ndarray, fraction: float) -> None:
    motion = plan_ptp(ARM, q0, q1, speed_fraction=fraction)
    vmax = fraction * np.asarray(ARM.max_joint_speed_rad_s)
    amax = np.asarray(ARM.max_joint_accel_rad_s2)
    times = np.array(
        [fastest_time(abs(b - a), v, acc) for a, b, v, acc in zip(q0, q1, vmax, amax, strict=True)]
    )
    assume(times.max() > 1e-3)
    assert motion.duration_s == pytest.approx(times.max())
    np.testing.assert_allclose(motion.speed_factors, times / times.max(), atol=1e-12)
    assert motion.speed_factors[int(np.argmax(times))] == 1.0
    np.testing.assert_allclose(motion.position_at(0.0), q0, atol=1e-12)
    np.testing.assert_allclose(motion.position_at(motion.duration_s), q1, atol=1e-12)

    ts = np.linspace(0.0, motion.duration_s, 201)
    positions = np.array([motion.position_at(t) for t in ts])
    velocities = np.array([motion.velocity_at(t) for t in ts])
    assert np.all(np.abs(velocities) <= vmax + 1e-9)
    # Monotone travel towards the goal and every moving axis arrives only at the end.
    direction = np.sign(q1 - q0)
    assert np.all(np.diff(positions * direction, axis=0) >= -1e-12)
    moving = np.abs(q1 - q0) > 1e-6
    late = motion.position_at(0.99 * motion.duration_s)
    assert np.all(np.abs(late - q1)[moving] > 0.0)
    # Velocity is the derivative of position; acceleration within limits.
    dt = 1e-6
    for t in ts[1:-1:20]:
        fd = (motion.position_at(t + dt) - motion.position_at(t - dt)) / (2 * dt)
        np.testing.assert_allclose(motion.velocity_at(t), fd, atol=1e-4)
    accel = np.diff(velocities, axis=0) / np.diff(ts)[:, None]
    assert np.all(np.abs(accel) <= amax + 1e-6)


def test_ptp_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="speed_fraction"):
        plan_ptp(ARM, np.zeros(6), np.ones(6) * 0.1, speed_fraction=0.0)
    with pytest.raises(ValueError, match="limits"):
        plan_ptp(ARM, np.zeros(6), np.full(6, 4.0))
    with pytest.raises(ValueError, match=r"\(6,\)"):
        plan_ptp(ARM, np.zeros(5), np.zeros(6))


def test_ptp_without_motion() -> None:
    motion = plan_ptp(ARM, GENERIC_Q, GENERIC_Q)
    assert motion.duration_s == 0.0
    np.testing.assert_allclose(motion.position_at(1.0), GENERIC_Q)
    np.testing.assert_allclose(motion.velocity_at(0.5), np.zeros(6))


# --------------------------------------------------------------------------- linear motion

Q_LINEAR_START = np.array([0.1, 0.4, -0.5, 0.3, 1.0, -0.4])


def distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    if not np.dot(d, d) > 0.0:  # a pure rotation: the "line" is one point
        return float(np.linalg.norm(p - a))
    t = min(max(float(np.dot(p - a, d) / np.dot(d, d)), 0.0), 1.0)
    return float(np.linalg.norm(p - (a + t * d)))


def linear_goal() -> np.ndarray:
    T_goal = forward(ARM, Q_LINEAR_START)
    T_goal[:3, 3] += [0.1, -0.3, -0.25]
    c, s = math.cos(0.3), math.sin(0.3)
    T_goal[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ T_goal[:3, :3]
    return T_goal


def test_linear_motion_keeps_tcp_on_line() -> None:
    T_goal = linear_goal()
    motion = plan_linear(ARM, Q_LINEAR_START, T_goal)
    assert isinstance(motion, LinearMotion)
    a, b = forward(ARM, Q_LINEAR_START)[:3, 3], T_goal[:3, 3]
    assert motion.q_path_rad.shape == (len(motion.times_s), 6)
    np.testing.assert_allclose(motion.q_path_rad[0], Q_LINEAR_START)
    np.testing.assert_allclose(forward(ARM, motion.q_path_rad[-1]), T_goal, atol=1e-9)
    for q in motion.q_path_rad:
        assert distance_to_segment(forward(ARM, q)[:3, 3], a, b) < 1e-9
    # Between samples (interpolated joints) the TCP stays within 1 mm of the line.
    for t in np.linspace(0.0, motion.duration_s, 997):
        assert distance_to_segment(forward(ARM, motion.position_at(t))[:3, 3], a, b) < 1e-3
    # Timing: TCP speed about speed_m_s, joint speed limits kept.
    dt = np.diff(motion.times_s)
    assert np.all(dt > 0)
    step_m = np.linalg.norm(np.diff(motion.tcp_path_m, axis=0), axis=1)
    assert np.all(step_m / dt <= 0.25 + 1e-9)
    assert motion.duration_s == pytest.approx(np.linalg.norm(b - a) / 0.25, rel=0.2)
    joint_speed = np.abs(np.diff(motion.q_path_rad, axis=0)) / dt[:, None]
    assert np.all(joint_speed <= np.asarray(ARM.max_joint_speed_rad_s) + 1e-9)


def test_linear_motion_to_unreachable_goal_raises() -> None:
    T_goal = forward(ARM, Q_LINEAR_START)
    T_goal[:3, 3] = [3.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="unreachable"):
        plan_linear(ARM, Q_LINEAR_START, T_goal)


def rotated_about_axis1(T: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    Rz = np.eye(4)
    Rz[:2, :2] = [[c, -s], [s, c]]
    return Rz @ T


Q_FRONT = np.array([0.0, 0.5, -0.9, 0.0, 1.2, 0.0])
Q_READY = np.array([0.0, 0.3, -0.6, 0.0, 0.9, 0.0])


def check_continuous_on_line(motion: LinearMotion, q_start: np.ndarray, T_goal: np.ndarray) -> None:
    """Every sample on the line, within limits, steps small, starting at q_start exactly."""
    a, b = forward(ARM, q_start)[:3, 3], T_goal[:3, 3]
    np.testing.assert_array_equal(motion.q_path_rad[0], q_start)
    np.testing.assert_allclose(forward(ARM, motion.q_path_rad[-1]), T_goal, atol=1e-9)
    assert np.all(np.diff(motion.path_fraction) > 0)
    assert motion.path_fraction[0] == 0.0 and motion.path_fraction[-1] == 1.0
    assert np.all(motion.q_path_rad >= LO - 1e-9) and np.all(motion.q_path_rad <= HI + 1e-9)
    assert np.abs(np.diff(motion.q_path_rad, axis=0)).max() <= 0.2
    for q in motion.q_path_rad:
        assert distance_to_segment(forward(ARM, q)[:3, 3], a, b) < 1e-9


def reference_track(q_start: np.ndarray, T_goal: np.ndarray, n: int = 400) -> np.ndarray | None:
    """Plain reference: follow the nearest unlimited IK solution, one pose at a time.

    ``n`` even steps; a step where a joint moves more than 0.05 rad is halved again and
    again (down to 2**-14 of it). Returns the unwrapped joint path, or None at a jump.
    """
    T0 = forward(ARM, q_start)
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T_goal[:3, :3]]))
    slerp = Slerp([0.0, 1.0], rots)

    def solve(u: float, q_prev: np.ndarray) -> np.ndarray | None:
        T = np.eye(4)
        T[:3, 3] = T0[:3, 3] + u * (T_goal[:3, 3] - T0[:3, 3])
        T[:3, :3] = slerp([u]).as_matrix()[0]
        best = None
        for sol in inverse(ARM, T, within_limits=False):
            q = q_prev + (sol.q_rad - q_prev + math.pi) % (2 * math.pi) - math.pi
            if best is None or np.abs(q - q_prev).max() < np.abs(best - q_prev).max():
                best = q
        return best

    def step(u0: float, q0: np.ndarray, u1: float, depth: int) -> list[np.ndarray] | None:
        q1 = solve(u1, q0)
        if q1 is not None and np.abs(q1 - q0).max() <= 0.05:
            return [q1]
        if depth == 14:
            return None
        um = 0.5 * (u0 + u1)
        first = step(u0, q0, um, depth + 1)
        if first is None:
            return None
        second = step(um, first[-1], u1, depth + 1)
        return None if second is None else first + second

    path = [q_start]
    grid = np.linspace(0.0, 1.0, n + 1)
    for u0, u1 in itertools.pairwise(grid):
        more = step(float(u0), path[-1], float(u1), 0)
        if more is None:
            return None
        path.extend(more)
    return np.array(path)


def test_linear_motion_across_the_back_names_the_axis_1_limit() -> None:
    """Both ends reachable, the line passes behind axis 1: axis 1 would pass +170 deg.

    At +-100 deg the continuous solution turns axis 1 through the back (Thesis 3.1: the
    robot would have to stop); the same ends by a short arc in front are fine.
    """
    T_front = forward(ARM, Q_FRONT)
    T_start = rotated_about_axis1(T_front, math.radians(100.0))
    T_goal = rotated_about_axis1(T_front, math.radians(-100.0))
    assert inverse(ARM, T_start) and inverse(ARM, T_goal)
    q_start = Q_FRONT + np.array([math.radians(100.0), 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"axis 1 beyond its limit \+170 deg.*no continuous"):
        plan_linear(ARM, q_start, T_goal)
    short_goal = rotated_about_axis1(T_front, math.radians(70.0))
    check_continuous_on_line(plan_linear(ARM, q_start, short_goal), q_start, short_goal)


def test_linear_motion_reports_the_first_problem_on_the_way() -> None:
    """At +-160 deg the line passes behind the base: axis 1 meets its limit before the
    arm would run out of reach."""
    T_front = forward(ARM, Q_FRONT)
    T_goal = rotated_about_axis1(T_front, math.radians(-160.0))
    q_start = Q_FRONT + np.array([math.radians(160.0), 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"axis 1 beyond its limit \+170 deg at .*26\.3 %"):
        plan_linear(ARM, q_start, T_goal)


def test_linear_motion_names_the_axis_6_limit() -> None:
    """Turning the flange about its own axis moves axis 6 only; past +360 deg is refused."""
    q_start = Q_READY + np.array([0, 0, 0, 0, 0, math.radians(350.0)])
    T_start = forward(ARM, q_start)
    turn = np.eye(4)
    c, s = math.cos(math.radians(20.0)), math.sin(math.radians(20.0))
    turn[:2, :2] = [[c, -s], [s, c]]
    with pytest.raises(ValueError, match=r"axis 6 beyond its limit \+360 deg"):
        plan_linear(ARM, q_start, T_start @ turn)
    back = T_start @ turn.T
    motion = plan_linear(ARM, q_start, back)
    check_continuous_on_line(motion, q_start, back)
    assert motion.q_path_rad[-1, 5] == pytest.approx(math.radians(330.0))  # no 2 pi jump


def test_linear_motion_close_by_the_wrist_singularity_is_continuous_and_slowed() -> None:
    """2 mm from q5 = 0 axis 4 must turn fast but continuously: accepted, slowed down."""
    T_mid = forward(ARM, np.array([0.1, 0.3, -0.2, 0.0, 0.0, 0.5]))
    T_start, T_goal = T_mid.copy(), T_mid.copy()
    T_start[:3, 3] += [0.0, -0.1, 0.002]
    T_goal[:3, 3] += [0.0, 0.1, 0.002]
    q_start = nearest_solution(ARM, T_start, np.array([0.1, 0.3, -0.2, 1.5, 0.05, -1.0]))
    assert q_start is not None
    motion = plan_linear(ARM, q_start, T_goal)
    check_continuous_on_line(motion, q_start, T_goal)
    assert abs(motion.q_path_rad[-1, 3] - q_start[3]) > 2.5  # axis 4 turned by about pi
    assert np.all(motion.q_path_rad[:, 4] > 0)  # stays on its side of q5 = 0
    assert motion.duration_s > 1.2 * 0.2 / 0.25  # slower than the TCP speed alone allows
    dt = np.diff(motion.times_s)
    speed = np.abs(np.diff(motion.q_path_rad, axis=0)) / dt[:, None]
    assert np.all(speed <= np.asarray(ARM.max_joint_speed_rad_s) + 1e-9)


def test_linear_motion_exactly_through_the_wrist_singularity_changes_branch() -> None:
    """Through q5 = 0 exactly, the flip configuration continues without a jump."""
    T_mid = forward(ARM, np.array([0.1, 0.3, -0.2, 0.0, 0.0, 0.5]))
    T_start, T_goal = T_mid.copy(), T_mid.copy()
    T_start[:3, 3] += [0.0, -0.1, 0.0]
    T_goal[:3, 3] += [0.0, 0.1, 0.0]
    q_start = nearest_solution(ARM, T_start, np.array([0.1, 0.3, -0.2, 1.5, 0.05, -1.0]))
    assert q_start is not None
    motion = plan_linear(ARM, q_start, T_goal)
    check_continuous_on_line(motion, q_start, T_goal)
    assert motion.q_path_rad[0, 4] > 0 > motion.q_path_rad[-1, 4]  # q5 changed sign
    assert np.abs(np.diff(motion.q_path_rad[:, 3])).max() < 0.05  # axis 4 did not spin


def test_linear_motion_leaving_the_configuration_workspace_is_refused() -> None:
    """The line leaves what the arm's configuration reaches; another one reaches on, but only
    after a jump of axis 1 by about pi: no continuous solution."""
    q_start = np.array([0.427, -0.391, -1.464, -0.994, 0.754, 4.032])
    T_goal = forward(ARM, np.array([-0.751, 0.37, -1.118, 0.451, -0.082, -2.451]))
    with pytest.raises(
        ValueError,
        match=r"leaves the workspace of the arm's configuration \(left/upper/no-flip\) at "
        r"\[ 0\.2104 -0\.4049  1\.8497\] m .*jump of 3\.13\d rad on axis 1",
    ):
        plan_linear(ARM, q_start, T_goal)
    assert reference_track(q_start, T_goal) is None  # the reference finds a jump too


WORK_POSES = [
    p
    for p in (
        rotated_about_axis1(
            np.block([[forward(ARM, Q_READY)[:3, :3], np.array([[x], [0.0], [z]])], [0, 0, 0, 1]]),
            math.radians(yaw),
        )
        for x in (0.8, 1.2)
        for z in (0.7, 1.3)
        for yaw in (-50.0, 0.0, 50.0)
    )
    if inverse(ARM, p)
]


@pytest.mark.parametrize(
    ("i", "j"), [(i, j) for i in range(len(WORK_POSES)) for j in range(len(WORK_POSES)) if i < j]
)
def test_linear_motion_agrees_with_a_plain_reference(i: int, j: int) -> None:
    """Between working poses in front of the robot: accepted exactly when the plain,
    densely sampled reference finds a continuous path inside the limits."""
    q_start = nearest_solution(ARM, WORK_POSES[i], Q_READY)
    assert q_start is not None
    T_goal = WORK_POSES[j]
    reference = reference_track(q_start, T_goal)
    inside = reference is not None and bool(
        np.all(reference >= LO - 1e-9) and np.all(reference <= HI + 1e-9)
    )
    if inside:
        motion = plan_linear(ARM, q_start, T_goal)
        check_continuous_on_line(motion, q_start, T_goal)
        assert reference is not None
        np.testing.assert_allclose(motion.q_path_rad[-1], reference[-1], atol=1e-6)
    else:
        with pytest.raises(ValueError, match=r"beyond its limit|leaves the|joint jump"):
            plan_linear(ARM, q_start, T_goal)


# --------------------------------------------------------------------------- capsules


@settings(max_examples=30, deadline=None)
@given(q=q_in_limits())
def test_link_capsules(q: np.ndarray) -> None:
    caps = link_capsules(ARM, q)
    assert len(caps) == 6
    assert [c.name for c in caps] == list(CAPSULE_NAMES)
    assert [c.radius_m for c in caps] == list(ARM.link_radius_m)
    base = caps[0]
    assert min(base.a_m[2], base.b_m[2]) - base.radius_m == pytest.approx(0.0, abs=1e-12)
    assert max(base.a_m[2], base.b_m[2]) + base.radius_m == pytest.approx(ARM.base_height_m)
    frames = joint_frames(ARM, q)
    wrist_centre = frames[4, :3, 3]
    forearm = caps[3]
    np.testing.assert_allclose(forearm.b_m, wrist_centre, atol=1e-9)
    assert forearm.length_m == pytest.approx(ARM.dh_d_m[3])
    np.testing.assert_allclose(caps[2].a_m, frames[1, :3, 3], atol=1e-12)
    np.testing.assert_allclose(caps[5].b_m, forward(ARM, q)[:3, 3], atol=1e-12)
    for cap in caps:
        assert cap.a_m.shape == (3,) and cap.a_m.dtype == np.float64
    # Consecutive moving links are joined.
    for first, second in itertools.pairwise(caps[1:]):
        gap = float(np.linalg.norm(first.b_m - second.a_m))
        assert gap <= max(first.radius_m, second.radius_m)


# --------------------------------------------------------------------------- docs/robot.md


def test_robot_doc_table_is_the_default_arm() -> None:
    """The DH table of docs/robot.md: limits, speeds and accelerations of default_arm()."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "robot.md").read_text()
    rows = [
        [c.strip() for c in line.strip().strip("|").split("|")]
        for line in text.splitlines()
        if line.startswith("| ") and line[2].isdigit()
    ]
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4, 5, 6]
    for i, row in enumerate(rows):
        lo, hi = (float(v) for v in row[5].split(".."))
        assert (lo, hi) == pytest.approx(
            (math.degrees(ARM.joint_min_rad[i]), math.degrees(ARM.joint_max_rad[i]))
        )
        assert float(row[6]) == pytest.approx(math.degrees(ARM.max_joint_speed_rad_s[i]))
        assert float(row[7]) == ARM.max_joint_accel_rad_s2[i]
        assert float(row[1]) == ARM.dh_a_m[i] and float(row[3]) == ARM.dh_d_m[i]


def test_linear_motion_refuses_a_limit_passed_only_at_the_goal() -> None:
    """Continuity ends axis 6 just past +360 deg at the very last sample: refused."""
    q_start = Q_READY + np.array([0, 0, 0, 0, 0, math.radians(359.5)])
    turn = np.eye(4)
    c, s = math.cos(math.radians(0.6)), math.sin(math.radians(0.6))
    turn[:2, :2] = [[c, -s], [s, c]]
    with pytest.raises(ValueError, match=r"axis 6 beyond its limit \+360 deg at .*100\.0 %"):
        plan_linear(ARM, q_start, forward(ARM, q_start) @ turn)


def test_line_slerp_matches_scipy() -> None:
    """The written-out slerp of LINEAR paths against scipy's Slerp (the plain reference)."""
    from flexfence.robot.kinematics import _Line

    u = np.linspace(0.0, 1.0, 17)
    for seed in range(50):
        R = Rotation.random(2, random_state=seed).as_matrix()
        T0, T1 = np.eye(4), np.eye(4)
        T0[:3, :3], T1[:3, :3] = R[0], R[1]
        line = _Line(T0, T1)
        reference = Slerp([0.0, 1.0], Rotation.from_matrix(R))(u).as_matrix()
        np.testing.assert_allclose(line.rotations(u), reference, atol=1e-9)
        angle = (Rotation.from_matrix(R[0]).inv() * Rotation.from_matrix(R[1])).magnitude()
        assert line.angle_rad == pytest.approx(angle, abs=1e-9)
    same = _Line(np.eye(4), np.eye(4))
    np.testing.assert_allclose(same.rotations(u), np.broadcast_to(np.eye(3), (17, 3, 3)))

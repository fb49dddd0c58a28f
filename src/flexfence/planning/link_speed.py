"""How fast each part of the robot moves, for speed and separation monitoring per link.

ISO/TS 15066 5.5.4.2.3 takes ``v_r`` as the speed of the robot *towards the
person*, point by point: a slow link near a person needs less room than the
fast tool far from them. The robot is bounded by capsules
(:func:`flexfence.robot.kinematics.link_capsules`); a capsule's axis belongs to
one rigid link, so the velocity of its axis points is linear in the position
along the axis and every component of it is largest at one of the two ends.
The speed of a capsule towards a point is therefore bounded by the larger of
its two end points' (:func:`capsule_end_velocities`).

What a speed fraction does is the controller's business; the planner models it
as the simulated controller does (:mod:`flexfence.robot.motion`):
:class:`SpeedModel`. At fraction ``f`` every joint of a PTP move runs its
synchronised profile (Thesis eq. 1) at ``f`` times the full speeds, a LINEAR
move runs at ``f`` times the maximum TCP speed; the TCP cap (250 mm/s in the
reduced-speed mode, Thesis 3.3) slows all joints alike, and below the creep
fraction the robot still creeps (Thesis 4.5). Every point's speed at ``f`` is
then at most ``min(max(f, creep), f_cap)`` times its speed at fraction 1
without the cap, where ``f_cap`` is the fraction at which the TCP reaches the cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flexfence.robot import kinematics
from flexfence.robot.motion import MotionConfig, ptp_limits
from flexfence.robot.state import MoveMode

FloatArray = NDArray[np.float64]

#: Capsule index of the TCP end: the tool capsule's second end point.
_TOOL = len(kinematics.CAPSULE_NAMES) - 1


def capsule_ends(arm: kinematics.ArmModel, q_rad: FloatArray) -> FloatArray:
    """float64 (K, 2, 3): the capsules' axis end points at ``q_rad`` (6,) rad, metres."""
    return kinematics.capsule_axes(arm, q_rad)[0]


#: Joints moving each capsule end point: (capsule, end) -> how many joints come before it.
#: The links of :func:`~flexfence.robot.kinematics.link_capsules`: the fixed base, the
#: shoulder after joint 1, the upper arm after 2, the forearm after 3 (its wrist end after
#: 4 too), the wrist after 5 (its flange end after 6: on axis 6 either way), the tool after 6.
_JOINTS_BEFORE = np.array([(0, 0), (0, 1), (1, 2), (3, 4), (4, 6), (6, 6)], np.intp)


def capsule_end_velocities_many(
    arm: kinematics.ArmModel, q_rad: FloatArray, qd_rad_s: FloatArray
) -> FloatArray:
    """float64 (N, K, 2, 3): :func:`capsule_end_velocities` for N joint velocities (N, 6)
    at one pose (the frames are computed once).

    With ``w_j = qd_j z_j`` the sum over the first n joints is ``W_n x p - C_n``, where
    ``W_n`` sums ``w_j`` and ``C_n`` sums ``w_j x o_j``: two running sums over the
    joints, then one cross product per end point.
    """
    qd = np.asarray(qd_rad_s, np.float64)
    ends, frames = kinematics.capsule_axes(arm, q_rad)
    z = frames[:6, :3, 2]  # (6, 3) joint axes
    o = frames[:6, :3, 3]  # (6, 3) points on them
    zo = np.empty((6, 3))  # z_j x o_j
    zo[:, 0] = z[:, 1] * o[:, 2] - z[:, 2] * o[:, 1]
    zo[:, 1] = z[:, 2] * o[:, 0] - z[:, 0] * o[:, 2]
    zo[:, 2] = z[:, 0] * o[:, 1] - z[:, 1] * o[:, 0]
    w = qd[:, :, None] * z[None, :, :]  # (N, 6, 3)
    c = qd[:, :, None] * zo[None, :, :]
    zeros = np.zeros((qd.shape[0], 1, 3))
    W = np.concatenate([zeros, np.cumsum(w, axis=1)], axis=1)[:, _JOINTS_BEFORE]  # N,K,2,3
    C = np.concatenate([zeros, np.cumsum(c, axis=1)], axis=1)[:, _JOINTS_BEFORE]
    p = ends[None]  # (1, K, 2, 3)
    out = np.empty(W.shape)
    out[..., 0] = W[..., 1] * p[..., 2] - W[..., 2] * p[..., 1]
    out[..., 1] = W[..., 2] * p[..., 0] - W[..., 0] * p[..., 2]
    out[..., 2] = W[..., 0] * p[..., 1] - W[..., 1] * p[..., 0]
    out -= C
    return out


def capsule_end_velocities(
    arm: kinematics.ArmModel, q_rad: FloatArray, qd_rad_s: FloatArray
) -> FloatArray:
    """float64 (K, 2, 3): velocity (m/s, base frame) of each capsule's two axis end points.

    Each end point of :func:`~flexfence.robot.kinematics.link_capsules` is a frame
    origin of the chain (or the TCP), moved by the joints before it: the sum over
    those joints of ``qd_j z_j x (p - o_j)`` (the geometric Jacobian; an end point on
    a later joint's axis gets nothing from it). :func:`capsule_end_velocities_reference`
    differentiates the end points themselves.

    >>> arm = kinematics.default_arm()
    >>> v = capsule_end_velocities(arm, np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0]))
    >>> bool(np.allclose(v[0], 0.0)), v.shape     # the fixed base does not move
    (True, (6, 2, 3))
    """
    qd = np.asarray(qd_rad_s, np.float64).reshape(1, kinematics.N_AXES)
    return capsule_end_velocities_many(arm, q_rad, qd)[0]


def capsule_end_velocities_reference(
    arm: kinematics.ArmModel, q_rad: FloatArray, qd_rad_s: FloatArray
) -> FloatArray:
    """Reference of :func:`capsule_end_velocities`: the end points' central difference
    along ``qd`` (exact to second order in the step of at most 1e-5 rad)."""
    q = np.asarray(q_rad, np.float64)
    qd = np.asarray(qd_rad_s, np.float64)
    peak = float(np.max(np.abs(qd))) if qd.size else 0.0
    if not peak > 0.0 or not math.isfinite(peak):
        return np.zeros((len(kinematics.CAPSULE_NAMES), 2, 3))
    h = 1e-5 / peak
    ahead = capsule_ends(arm, q + h * qd)
    behind = capsule_ends(arm, q - h * qd)
    return np.asarray((ahead - behind) / (2.0 * h), np.float64)


@dataclass(frozen=True)
class SpeedModel:
    """What the controller does with a speed fraction (module docstring), SI units.

    Attributes
    ----------
    tcp_cap_m_s: the TCP never moves faster (reduced-speed mode: 250 mm/s, Thesis 3.3).
    linear_full_m_s: LINEAR moves run at this TCP speed at fraction 1 (before the cap).
    creep_fraction: a fraction below this still moves at it (Thesis 4.5).
    accel_fraction: acceleration setting of PTP moves (the synchronisation of eq. 1).
    """

    tcp_cap_m_s: float
    linear_full_m_s: float
    creep_fraction: float
    accel_fraction: float = 1.0

    @classmethod
    def from_motion(cls, motion: MotionConfig, tcp_cap_mm_s: float | None = None) -> SpeedModel:
        """The model of a controller's motion settings; ``tcp_cap_mm_s`` overrides its cap."""
        cap = motion.max_tcp_speed_mm_s
        if motion.reduced_speed:
            cap = min(cap, motion.reduced_tcp_speed_mm_s)
        if tcp_cap_mm_s is not None:
            cap = tcp_cap_mm_s
        return cls(
            tcp_cap_m_s=cap / 1000.0,
            linear_full_m_s=motion.max_tcp_speed_mm_s / 1000.0,
            creep_fraction=motion.creep_fraction,
        )


def full_speed_joint_velocity(
    arm: kinematics.ArmModel,
    q_rad: FloatArray,
    q_goal_rad: FloatArray,
    mode: MoveMode,
    model: SpeedModel,
) -> FloatArray:
    """float64 (6,) rad/s: joint velocity of the move to ``q_goal_rad`` at fraction 1, no cap.

    PTP: each joint's synchronised cruise speed (Thesis eq. 1, :func:`ptp_limits`)
    towards its goal. LINEAR: the joint direction to the goal scaled so that the
    TCP runs at ``model.linear_full_m_s`` (the straight line's tangent at the
    start is the first-order joint step towards the goal). Zeros at the goal.
    """
    q = np.asarray(q_rad, np.float64)
    step = np.asarray(q_goal_rad, np.float64) - q
    if not np.any(np.abs(step) > 1e-12):
        return np.zeros(kinematics.N_AXES)
    if mode == "PTP":
        v_lim, _ = ptp_limits(arm, q, q + step, 1.0, model.accel_fraction)
        return np.asarray(np.sign(step) * v_lim, np.float64)
    tcp = capsule_end_velocities(arm, q, step)[_TOOL, 1]  # per unit of the step
    speed = float(np.linalg.norm(tcp))
    if speed <= 1e-12:  # a pure rotation about the TCP: no TCP speed to scale by
        v_lim, _ = ptp_limits(arm, q, q + step, 1.0, model.accel_fraction)
        return np.asarray(np.sign(step) * v_lim, np.float64)
    return np.asarray(step * (model.linear_full_m_s / speed), np.float64)


def cap_fraction(full_end_velocities: FloatArray, model: SpeedModel) -> float:
    """The fraction at which the TCP reaches the cap for these velocities at fraction 1
    (1 when it never does): beyond it a higher fraction moves no point faster."""
    tcp = float(np.linalg.norm(full_end_velocities[_TOOL, 1]))
    if tcp <= model.tcp_cap_m_s:
        return 1.0
    return model.tcp_cap_m_s / tcp


def effective_fraction(fraction: float, f_cap: float, model: SpeedModel) -> float:
    """The share of the fraction-1 speeds the robot really moves at when asked ``fraction``:
    at least the creep fraction, at most the cap's."""
    return min(max(fraction, model.creep_fraction), f_cap)


def speed_towards(end_velocities: FloatArray, direction: FloatArray | None) -> float:
    """Largest speed (m/s) of a capsule's end points (2, 3) along the unit ``direction`` (3,)
    (0 when they move away); their full speed when no direction is known (worst case)."""
    if direction is None:
        return float(np.max(np.linalg.norm(end_velocities, axis=1)))
    return max(0.0, float(np.max(end_velocities @ direction)))

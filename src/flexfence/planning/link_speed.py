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
:class:`SpeedModel`. At fraction ``f`` no joint of a PTP move runs faster than
``f`` times its synchronised speed limit (Thesis eq. 1), a LINEAR move runs at
``f`` times the maximum TCP speed; the TCP cap (250 mm/s in the reduced-speed
mode, Thesis 3.3) only slows the robot further, and below the creep fraction
it still creeps (Thesis 4.5). The joints of a short PTP move do not keep their
speeds in proportion (each runs its own profile), so a point's speed towards a
direction is bounded joint by joint: ``max(f, creep)`` times the sum over the
joints of ``|joint speed limit| x |that joint's share of the point's velocity
along the direction|`` (:func:`speed_bound_towards`), which holds whatever the
joints' speeds are within their limits.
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

#: The longest integration step of the controller's trackers (its substep is 2 ms; a
#: bound for a longer step holds for shorter ones).
_TRACKER_STEP_S = 0.01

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
_BEFORE = (np.arange(kinematics.N_AXES)[None, None, :] < _JOINTS_BEFORE[:, :, None])[
    ..., None
].astype(np.float64)  # (K, 2, 6, 1)


def joint_contributions(arm: kinematics.ArmModel, q_rad: FloatArray) -> FloatArray:
    """float64 (K, 2, 6, 3): velocity (m/s) of each capsule end per rad/s of each joint.

    ``z_j x (p - o_j)`` for the joints before the end point (zero for the others);
    an end point on a later joint's axis gets nothing from it either way.
    """
    ends, axes = kinematics.capsule_axes(arm, q_rad)
    z = axes[:, 0]  # (6, 3) joint axes
    r = ends[:, :, None, :] - axes[None, None, :, 1]  # (K, 2, 6, 3)
    out = np.empty(r.shape)
    out[..., 0] = z[:, 1] * r[..., 2] - z[:, 2] * r[..., 1]
    out[..., 1] = z[:, 2] * r[..., 0] - z[:, 0] * r[..., 2]
    out[..., 2] = z[:, 0] * r[..., 1] - z[:, 1] * r[..., 0]
    out *= _BEFORE
    return out


def velocities(contributions: FloatArray, qd_rad_s: FloatArray) -> FloatArray:
    """float64 (K, 2, 3): the capsule ends' velocities (m/s) for joint velocities (6,) rad/s."""
    return np.einsum("kejc,j->kec", contributions, np.asarray(qd_rad_s, np.float64))


def shares_towards(
    contributions: FloatArray, direction: FloatArray | None, signs: FloatArray | None = None
) -> FloatArray:
    """float64 (K, 2, 6): what each joint adds, per rad/s, to each capsule end's speed
    along the unit ``direction`` (3,), or one direction per capsule (K, 3), at worst
    (:func:`speed_bound_towards`); with no direction, the shares' lengths."""
    if direction is None:
        return np.asarray(np.sqrt((contributions * contributions).sum(axis=-1)), np.float64)
    u = np.asarray(direction, np.float64)
    if u.ndim == 1:
        along = contributions @ u  # (K, 2, 6)
    else:
        along = np.einsum("kejc,kc->kej", contributions, u)
    if signs is None:
        return np.asarray(np.abs(along), np.float64)
    sense = np.asarray(signs, np.float64)
    return np.asarray(
        np.where(sense == 0.0, np.abs(along), np.maximum(along * sense, 0.0)), np.float64
    )


def speed_bound_towards(
    contributions: FloatArray,
    joint_speed_rad_s: FloatArray,
    direction: FloatArray | None,
    signs: FloatArray | None = None,
) -> FloatArray:
    """float64 (K,): bound (m/s) of each capsule's speed along the unit ``direction`` (3,)
    while every joint j moves at most ``|joint_speed_rad_s[j]|`` (module docstring).

    ``signs`` (6,): the direction each joint moves in (+1, -1), 0 where it may move
    either way. A joint known to move one way adds its share only where that share
    points along ``direction`` (at its limit; where it points away, the worst case is
    the joint standing); a joint of unknown sense adds ``|share|``. The result is the
    largest over the capsule's two ends. With no direction (None), the sum of the
    shares' lengths: a bound of the full speed.
    """
    speed = np.abs(np.asarray(joint_speed_rad_s, np.float64))
    share = shares_towards(contributions, direction, signs)
    return np.asarray((share @ speed).max(axis=1), np.float64)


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
    return velocities(joint_contributions(arm, q_rad), qd_rad_s)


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


def joint_speed_limits(
    arm: kinematics.ArmModel,
    q_rad: FloatArray,
    q_goal_rad: FloatArray,
    mode: MoveMode,
    fraction: float,
    model: SpeedModel,
    q_start_rad: FloatArray | None = None,
    contributions: FloatArray | None = None,
) -> FloatArray:
    """float64 (6,) rad/s: the most each joint moves at asked ``fraction`` towards the goal.

    ``contributions``: :func:`joint_contributions` at ``q_rad``, when already computed.

    PTP: each joint's synchronised speed limit (Thesis eq. 1, :func:`ptp_limits`) at
    the fraction the controller really runs (at least the creep fraction), for the
    move as the controller planned it -- from ``q_start_rad`` when it was sent there
    and not replanned since, else from here; with both, the larger -- and never more
    than the speed from which the joint can still stop at its goal with its
    acceleration (``sqrt(2 a e)`` plus one step's gain, the tracker's own bound).
    LINEAR: the joint step to the goal scaled so that the TCP runs at that fraction
    of ``model.linear_full_m_s`` (the line's tangent at the start is the first-order
    step towards the goal). The TCP cap is left out: it only slows the robot further.
    Zeros at the goal.
    """
    q = np.asarray(q_rad, np.float64)
    step = np.asarray(q_goal_rad, np.float64) - q
    if not np.any(np.abs(step) > 1e-12):
        return np.zeros(kinematics.N_AXES)
    runs = min(1.0, max(fraction, model.creep_fraction))
    if mode == "LINEAR":
        shares = joint_contributions(arm, q) if contributions is None else contributions
        tcp = step @ shares[_TOOL, 1]  # (6,) @ (6, 3): the TCP velocity per unit of the step
        speed = float(np.linalg.norm(tcp))
        if speed > 1e-12:
            return np.asarray(np.abs(step) * (runs * model.linear_full_m_s / speed), np.float64)
        # a pure rotation about the TCP: bounded as a PTP move
    v_lim, a_lim = ptp_limits(arm, q, q + step, runs, model.accel_fraction)
    if q_start_rad is not None:
        start = np.asarray(q_start_rad, np.float64)
        if np.any(np.abs(np.asarray(q_goal_rad) - start) > 1e-12):
            planned, planned_a = ptp_limits(arm, start, q_goal_rad, runs, model.accel_fraction)
            v_lim = np.maximum(v_lim, planned)
            a_lim = np.maximum(a_lim, planned_a)
    reach = np.sqrt(2.0 * a_lim * np.abs(step)) + a_lim * _TRACKER_STEP_S
    return np.asarray(np.minimum(v_lim, reach), np.float64)


def joint_senses(q_rad: FloatArray, q_goal_rad: FloatArray, qd_rad_s: FloatArray) -> FloatArray:
    """float64 (6,): the sense each joint moves in on the way to the goal (+1, -1), 0 where
    it may move either way (it still runs the other way, from an earlier move)."""
    sense = np.sign(np.asarray(q_goal_rad, np.float64) - np.asarray(q_rad, np.float64))
    against = np.sign(np.asarray(qd_rad_s, np.float64)) * sense < 0
    return np.asarray(np.where(against, 0.0, sense), np.float64)


def speed_towards(end_velocities: FloatArray, direction: FloatArray | None) -> float:
    """Largest speed (m/s) of a capsule's end points (2, 3) along the unit ``direction`` (3,)
    (0 when they move away); their full speed when no direction is known (worst case)."""
    if direction is None:
        return float(np.max(np.linalg.norm(end_velocities, axis=1)))
    return max(0.0, float(np.max(end_velocities @ direction)))

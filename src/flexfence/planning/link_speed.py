"""How fast each part of the robot moves, for speed and separation monitoring per link.

ISO/TS 15066 5.5.4.2.3 takes ``v_r`` as the speed of the robot *towards the
person*, part by part: a slow link near a person needs less room than the
fast tool far from them. The robot is bounded by capsules
(:func:`flexfence.robot.kinematics.link_capsules`); a capsule's distance to
anything changes no faster than its axis points move (its surface turns about
the axis unchanged), and the velocity of a rigid link's axis points is linear
along the axis, so every component of it is largest at one of the two ends
(:func:`capsule_end_velocities`).

What a speed fraction does is the controller's business; the planner relies on
the simulated controller's guarantee (:mod:`flexfence.robot.motion`,
docs/protocol.md, :class:`SpeedModel`): at a fraction ``f`` no axis end point of
the arm moves faster than ``max(f, creep) x cap`` -- the cap is 250 mm/s in the
reduced-speed mode (Thesis 3.3), the creep fraction the slowest speed that is
not standstill (Thesis 4.5). So a link's speed towards a person is at most that,
whatever the motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from flexfence.robot import kinematics
from flexfence.robot.motion import MotionConfig

FloatArray = NDArray[np.float64]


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
    ends, axes = kinematics.capsule_axes(arm, q_rad)
    z = axes[:, 0]  # (6, 3) joint axes
    r = ends[:, :, None, :] - axes[None, None, :, 1]  # (K, 2, 6, 3)
    per_joint = np.empty(r.shape)
    per_joint[..., 0] = z[:, 1] * r[..., 2] - z[:, 2] * r[..., 1]
    per_joint[..., 1] = z[:, 2] * r[..., 0] - z[:, 0] * r[..., 2]
    per_joint[..., 2] = z[:, 0] * r[..., 1] - z[:, 1] * r[..., 0]
    per_joint *= _BEFORE
    return np.einsum("kejc,j->kec", per_joint, np.asarray(qd_rad_s, np.float64))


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
    tcp_cap_m_s: the cap at fraction 1: no axis point of the arm moves faster
        (reduced-speed mode: 250 mm/s, Thesis 3.3).
    creep_fraction: a fraction below this still moves at it (Thesis 4.5).
    """

    tcp_cap_m_s: float
    creep_fraction: float

    def speed_limit_m_s(self, fraction: float) -> float:
        """The speed (m/s) no axis point exceeds when the robot is asked ``fraction``."""
        return min(1.0, max(fraction, self.creep_fraction)) * self.tcp_cap_m_s

    def fraction_for(self, speed_m_s: float) -> float | None:
        """The largest fraction whose speed limit is at most ``speed_m_s`` (m/s); None when
        even the creep speed is faster (then only a stop keeps it).

        >>> model = SpeedModel(tcp_cap_m_s=0.25, creep_fraction=0.01)
        >>> model.fraction_for(0.1), model.fraction_for(1.0), model.fraction_for(0.001)
        (0.4, 1.0, None)
        """
        fraction = min(1.0, speed_m_s / self.tcp_cap_m_s)
        if fraction < self.creep_fraction:
            return None
        return fraction

    @classmethod
    def from_motion(cls, motion: MotionConfig, tcp_cap_mm_s: float | None = None) -> SpeedModel:
        """The model of a controller's motion settings; ``tcp_cap_mm_s`` overrides its cap."""
        cap = motion.max_tcp_speed_mm_s
        if motion.reduced_speed:
            cap = min(cap, motion.reduced_tcp_speed_mm_s)
        if tcp_cap_mm_s is not None:
            cap = tcp_cap_mm_s
        return cls(tcp_cap_m_s=cap / 1000.0, creep_fraction=motion.creep_fraction)


def speed_towards(end_velocities: FloatArray, direction: FloatArray | None) -> float:
    """Largest speed (m/s) of a capsule's end points (2, 3) along the unit ``direction`` (3,)
    (0 when they move away); their full speed when no direction is known (worst case)."""
    if direction is None:
        return float(np.max(np.linalg.norm(end_velocities, axis=1)))
    return max(0.0, float(np.max(end_velocities @ direction)))

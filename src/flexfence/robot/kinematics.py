"""Kinematics of a 6-axis jointed arm with a spherical wrist (Thesis 3.1).

The model is in the size class of the thesis robot, a Reis RV30-16 (16 kg
payload, TCP speed up to 4 m/s). The real RV30-16 DH parameters are not in the
thesis, so the geometry below is a plausible stand-in of the same layout
(shoulder offset, elbow offset, spherical wrist).

Frames
------
Robot base frame: origin at the base centre **on the floor**, z up, x forward,
y left. All lengths in metres, all angles in radians.

Standard Denavit-Hartenberg table of :func:`default_arm` (``A_i = Rz(theta_i)
Tz(d_i) Tx(a_i) Rx(alpha_i)`` with ``theta_i = q_i + theta_offset_i``)::

    axis  a [m]   alpha [rad]  d [m]   theta offset [rad]  limits [deg]   speed [deg/s]
    1     0.20    -pi/2        0.65    0                   -170 .. +170   150
    2     0.60     0           0       -pi/2               -80  .. +150   150
    3     0.12    -pi/2        0       0                   -175 .. +70    160
    4     0        +pi/2       0.62    0                   -190 .. +190   300
    5     0        -pi/2       0       0                   -125 .. +125   300
    6     0        0           0.14    0                   -360 .. +360   450

At ``q = 0`` the upper arm stands vertical, the forearm points forward
(+x) and the flange z axis points forward: the flange is at
``(a1 + d4 + d6, 0, d1 + a2 + a3) = (0.96, 0, 1.37)`` m. Positive ``q2`` leans
the upper arm forward, positive ``q3`` turns the forearm down, positive ``q5``
tilts the flange down. Reach from axis 1 is about
``a1 + a2 + hypot(a3, d4) + d6 = 1.57`` m.

Configurations (Thesis 3.1): *right/left* arm (axis 2 on the side of the
target, or axis 1 turned by 180 deg and the arm bent over backwards),
*upper/lower* arm (joint 3 above or below the line from joint 2 to the wrist
centre, seen along the reaching direction), *no-flip/flip* wrist
(``sin(theta5) >= 0`` or ``< 0``). ``q = 0`` is the upper right arm of
Thesis Figure 6.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from flexfence.geometry.capsules import Capsule

FloatArray = NDArray[np.float64]
Shoulder = Literal["right", "left"]
Elbow = Literal["upper", "lower"]
Wrist = Literal["flip", "no-flip"]

N_AXES = 6
CAPSULE_NAMES: tuple[str, ...] = ("base", "shoulder", "upper_arm", "forearm", "wrist", "tool")
"""Names of :func:`link_capsules`, in order; ``ArmModel.link_radius_m`` follows this order."""
FIXED_CAPSULES: frozenset[str] = frozenset({"base"})
"""Capsules of :func:`link_capsules` that never move (the base standing on the floor).

They are the robot's (its pixels are explained by the model), but not a moving hazard:
ISO/TS 15066 speed and separation monitoring and the contact latch concern the moving
parts; a person at the fixed base is an obstacle of the cell, like a table."""

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
# Below this |sin| a branch angle is arbitrary (axis 1 or axes 4/6 collinear) and the hint is used.
_DEGENERATE = 1e-9
_DH_ALPHA = (-_HALF_PI, 0.0, -_HALF_PI, _HALF_PI, -_HALF_PI, 0.0)


class JointLimits(Protocol):
    """What :func:`plan_ptp` reads of an arm: per-axis limits (rad, rad/s, rad/s^2).

    :class:`ArmModel` and every :class:`~flexfence.robot.description.RobotDescription`
    provide them, so a scripted routine runs on any six-axis arm."""

    @property
    def joint_min_rad(self) -> ArrayLike: ...

    @property
    def joint_max_rad(self) -> ArrayLike: ...

    @property
    def max_joint_speed_rad_s(self) -> ArrayLike: ...

    @property
    def max_joint_accel_rad_s2(self) -> ArrayLike: ...


def _tuple6(name: str, values: tuple[float, ...]) -> None:
    if len(values) != N_AXES:
        raise ValueError(f"{name} needs {N_AXES} values, got {len(values)}")


@dataclass(frozen=True)
class _DHChain:
    """The DH constants of an arm in the form the fast forward chain reads them.

    ``axes`` holds per axis ``(a_m, d_m, theta_offset_rad, cos(alpha), sin(alpha))``,
    so the chain pays no attribute look-ups and no cos/sin of the constant alphas;
    ``tool_m`` is the TCP in the flange frame, metres.
    """

    axes: tuple[tuple[float, float, float, float, float], ...]
    tool_m: tuple[float, float, float]

    @classmethod
    def of(cls, arm: ArmModel) -> _DHChain:
        axes = tuple(
            (float(a), float(d), float(offset), math.cos(alpha), math.sin(alpha))
            for a, alpha, d, offset in zip(
                arm.dh_a_m, arm.dh_alpha_rad, arm.dh_d_m, arm.dh_theta_offset_rad, strict=True
            )
        )
        tx, ty, tz = (float(v) for v in arm.tool_offset_m)
        return cls(axes, (tx, ty, tz))


@dataclass(frozen=True)
class ArmModel:
    """Geometry and limits of a 6-axis arm with a spherical wrist (Thesis 3.1).

    Attributes
    ----------
    dh_a_m, dh_alpha_rad, dh_d_m, dh_theta_offset_rad:
        Standard DH parameters, 6 floats each (metres / radians). The analytic
        inverse needs the layout of the module table: ``alpha = (-pi/2, 0,
        -pi/2, pi/2, -pi/2, 0)``, ``a4 = a5 = a6 = 0`` and ``d2 = d3 = d5 = 0``.
    joint_min_rad, joint_max_rad:
        Joint limits, 6 floats each, radians.
    max_joint_speed_rad_s, max_joint_accel_rad_s2:
        Per-axis speed (rad/s) and acceleration (rad/s^2) limits, positive.
    link_radius_m:
        One radius (metres) per capsule of :func:`link_capsules`, in
        :data:`CAPSULE_NAMES` order; entry 0 (the base) equals ``base_radius_m``.
    base_radius_m, base_height_m:
        The fixed base cylinder standing on the floor around axis 1, metres.
    tool_offset_m:
        TCP position in the flange frame (frame 6), metres; the TCP has the
        flange's orientation.
    """

    dh_a_m: tuple[float, ...]
    dh_alpha_rad: tuple[float, ...]
    dh_d_m: tuple[float, ...]
    dh_theta_offset_rad: tuple[float, ...]
    joint_min_rad: tuple[float, ...]
    joint_max_rad: tuple[float, ...]
    max_joint_speed_rad_s: tuple[float, ...]
    max_joint_accel_rad_s2: tuple[float, ...]
    link_radius_m: tuple[float, ...]
    base_radius_m: float
    base_height_m: float
    tool_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Derived from the fields above once, after they are checked (not an argument).
    _chain: _DHChain = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in (
            "dh_a_m",
            "dh_alpha_rad",
            "dh_d_m",
            "dh_theta_offset_rad",
            "joint_min_rad",
            "joint_max_rad",
            "max_joint_speed_rad_s",
            "max_joint_accel_rad_s2",
        ):
            _tuple6(name, getattr(self, name))
        if not np.allclose(self.dh_alpha_rad, _DH_ALPHA, atol=1e-12):
            raise ValueError(f"dh_alpha_rad must be {_DH_ALPHA} for the analytic inverse")
        a, d = self.dh_a_m, self.dh_d_m
        if a[3] != 0.0 or a[4] != 0.0 or a[5] != 0.0 or d[1] != 0.0 or d[2] != 0.0 or d[4] != 0:
            raise ValueError("a4, a5, a6, d2, d3 and d5 must be 0 (spherical wrist, planar arm)")
        if any(lo >= hi for lo, hi in zip(self.joint_min_rad, self.joint_max_rad, strict=True)):
            raise ValueError("every joint_min_rad must be below its joint_max_rad")
        if min(self.max_joint_speed_rad_s) <= 0 or min(self.max_joint_accel_rad_s2) <= 0:
            raise ValueError("joint speed and acceleration limits must be positive")
        if len(self.link_radius_m) != len(CAPSULE_NAMES):
            raise ValueError(
                f"link_radius_m needs {len(CAPSULE_NAMES)} values {CAPSULE_NAMES}, "
                f"got {len(self.link_radius_m)}"
            )
        if self.link_radius_m[0] != self.base_radius_m:
            raise ValueError("link_radius_m[0] (base capsule) must equal base_radius_m")
        if self.base_height_m < 2.0 * self.base_radius_m:
            raise ValueError("base_height_m must be at least 2 * base_radius_m")
        if len(self.tool_offset_m) != 3:
            raise ValueError(f"tool_offset_m needs 3 values, got {len(self.tool_offset_m)}")
        object.__setattr__(self, "_chain", _DHChain.of(self))  # frozen: set once, here


def default_arm() -> ArmModel:
    """The RV30-16-sized arm of the module table (Thesis 3.1).

    >>> arm = default_arm()
    >>> arm.dh_d_m[0], arm.dh_a_m[1]
    (0.65, 0.6)
    """
    deg = math.radians
    return ArmModel(
        dh_a_m=(0.20, 0.60, 0.12, 0.0, 0.0, 0.0),
        dh_alpha_rad=_DH_ALPHA,
        dh_d_m=(0.65, 0.0, 0.0, 0.62, 0.0, 0.14),
        dh_theta_offset_rad=(0.0, -_HALF_PI, 0.0, 0.0, 0.0, 0.0),
        joint_min_rad=(deg(-170), deg(-80), deg(-175), deg(-190), deg(-125), deg(-360)),
        joint_max_rad=(deg(170), deg(150), deg(70), deg(190), deg(125), deg(360)),
        max_joint_speed_rad_s=(deg(150), deg(150), deg(160), deg(300), deg(300), deg(450)),
        max_joint_accel_rad_s2=(8.0, 8.0, 10.0, 20.0, 20.0, 30.0),
        link_radius_m=(0.25, 0.18, 0.15, 0.13, 0.08, 0.06),
        base_radius_m=0.25,
        base_height_m=0.55,
    )


# --------------------------------------------------------------------------- validation


def _as_q(q_rad: ArrayLike, name: str = "q_rad") -> FloatArray:
    q = np.asarray(q_rad, dtype=np.float64)
    if q.shape != (N_AXES,):
        raise ValueError(f"{name} must have shape ({N_AXES},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be finite, got {q}")
    return q


def _as_pose(T: ArrayLike, name: str = "T_base_tcp") -> FloatArray:
    pose = np.asarray(T, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {pose.shape}")
    R = pose[:3, :3]
    if not np.all(np.isfinite(pose)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise ValueError(f"{name} must be a finite rigid transform (orthonormal rotation)")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name} rotation must be proper (det +1)")
    return pose


# --------------------------------------------------------------------------- forward
#
# The fast path: one DH chain in plain floats. The motion core asks for the TCP speed
# in every substep (97,570 times in a 60-run campaign); as a chain of 4x4 numpy
# products each call made 7 tiny arrays and 6 BLAS calls, which cost more than the
# arithmetic. The matrix chain is kept as the reference (``*_reference`` below) and
# tests/robot/test_kinematics_fast.py checks that both agree (BLAS fuses multiply-adds,
# plain floats do not, so they differ in the last bits: within 1e-12 m / rad).

_Frame = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
"""A rigid transform as 12 floats: the top three rows of its 4x4 matrix, row by row
(``r00, r01, r02, x, r10, ..., r22, z``); rotation unitless, origin in metres."""

_IDENTITY: _Frame = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def _chain_frames(chain: _DHChain, q: list[float]) -> list[_Frame]:
    """Frames 0 (base, identity) to 6 (flange) for joint angles ``q`` (6 floats, rad).

    ``T_i+1 = T_i A_i`` with ``A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` written out on
    the columns X, Y, Z of ``T_i``: the new x axis is ``x = ct X + st Y``; with the
    in-plane normal ``n = ct Y - st X`` the new y axis is ``ca n + sa Z`` and the new
    z axis ``ca Z - sa n``; the origin moves by ``a x + d Z``.
    """
    r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz = _IDENTITY
    frames = [_IDENTITY]
    for qi, (a, d, offset, ca, sa) in zip(q, chain.axes, strict=True):
        theta = qi + offset
        ct, st = math.cos(theta), math.sin(theta)
        x0, x1, x2 = ct * r00 + st * r01, ct * r10 + st * r11, ct * r20 + st * r21
        n0, n1, n2 = ct * r01 - st * r00, ct * r11 - st * r10, ct * r21 - st * r20
        px, py, pz = px + a * x0 + d * r02, py + a * x1 + d * r12, pz + a * x2 + d * r22
        r00, r01, r02 = x0, ca * n0 + sa * r02, ca * r02 - sa * n0
        r10, r11, r12 = x1, ca * n1 + sa * r12, ca * r12 - sa * n1
        r20, r21, r22 = x2, ca * n2 + sa * r22, ca * r22 - sa * n2
        frames.append((r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz))
    return frames


def _tcp_point(chain: _DHChain, flange: _Frame) -> tuple[float, float, float]:
    """The TCP (x, y, z) in metres: the tool offset carried by the flange frame."""
    r00, r01, r02, px, r10, r11, r12, py, r20, r21, r22, pz = flange
    tx, ty, tz = chain.tool_m
    return (
        px + r00 * tx + r01 * ty + r02 * tz,
        py + r10 * tx + r11 * ty + r12 * tz,
        pz + r20 * tx + r21 * ty + r22 * tz,
    )


def _tcp_velocity(
    frames: list[_Frame], tcp: tuple[float, float, float], qd: list[float]
) -> tuple[float, float, float]:
    """Linear TCP velocity (vx, vy, vz), m/s, for joint speeds ``qd`` (6 floats, rad/s).

    ``sum_i qd_i z_i x (p_tcp - o_i)`` over the axes of frames 0..5: the first three
    rows of the Jacobian times ``qd``, without making the Jacobian.
    """
    tx, ty, tz = tcp
    vx = vy = vz = 0.0
    for w, frame in zip(qd, frames[:N_AXES], strict=True):
        zx, zy, zz = frame[2], frame[6], frame[10]
        dx, dy, dz = tx - frame[3], ty - frame[7], tz - frame[11]
        vx += w * (zy * dz - zz * dy)
        vy += w * (zz * dx - zx * dz)
        vz += w * (zx * dy - zy * dx)
    return vx, vy, vz


def _as_pose_array(frame: _Frame, tcp: tuple[float, float, float]) -> FloatArray:
    """float64 (4, 4): the rotation of ``frame`` with the origin ``tcp`` (metres)."""
    r00, r01, r02, _, r10, r11, r12, _, r20, r21, r22, _ = frame
    x, y, z = tcp
    return np.array([[r00, r01, r02, x], [r10, r11, r12, y], [r20, r21, r22, z], [0, 0, 0, 1.0]])


def _frames(arm: ArmModel, q: FloatArray) -> FloatArray:
    """All 7 DH frames, float64 (7, 4, 4), of checked joint angles ``q`` (6,) rad."""
    out = np.zeros((N_AXES + 1, 4, 4))
    out[:, :3, :] = np.reshape(_chain_frames(arm._chain, q.tolist()), (N_AXES + 1, 3, 4))
    out[:, 3, 3] = 1.0
    return out


def _forward(arm: ArmModel, q: FloatArray) -> FloatArray:
    """``T_base_tcp`` float64 (4, 4), metres, of checked joint angles ``q`` (6,) rad."""
    flange = _chain_frames(arm._chain, q.tolist())[N_AXES]
    return _as_pose_array(flange, _tcp_point(arm._chain, flange))


def _jacobian(arm: ArmModel, q: FloatArray) -> FloatArray:
    """Geometric Jacobian float64 (6, 6) at the TCP of checked joint angles ``q`` (6,) rad."""
    frames = _chain_frames(arm._chain, q.tolist())
    tx, ty, tz = _tcp_point(arm._chain, frames[N_AXES])
    J = np.empty((6, N_AXES))
    for i, frame in enumerate(frames[:N_AXES]):
        zx, zy, zz = frame[2], frame[6], frame[10]
        dx, dy, dz = tx - frame[3], ty - frame[7], tz - frame[11]
        J[:, i] = (zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx, zx, zy, zz)
    return J


def _tcp_speed(arm: ArmModel, q: FloatArray, qd: FloatArray) -> float:
    """Linear TCP speed in m/s at ``q`` (rad) for ``qd`` (rad/s), both float64 (6,).

    Unchecked: for the motion core, which checks its joint state once where it is
    set and asks for the speed in every substep.
    """
    frames = _chain_frames(arm._chain, q.tolist())
    tcp = _tcp_point(arm._chain, frames[N_AXES])
    return math.hypot(*_tcp_velocity(frames, tcp, qd.tolist()))


def _axis_point_speed(arm: ArmModel, q: FloatArray, qd: FloatArray) -> float:
    """Largest speed (m/s) of the capsules' axis end points (:func:`capsule_axes`) at ``q``
    (rad) for ``qd`` (rad/s); unchecked, as :func:`_tcp_speed`.

    The end points are the frame origins 1 to 4 and 6 and the TCP (the base and the
    shoulder's foot stand on axis 1); origin ``i`` moves with joints 1 to ``i``:
    ``sum_j qd_j z_j x (o_i - o_j)``. A capsule's distance to any point changes no
    faster than its axis points move (its surface turns about its axis unchanged), and
    they move no faster than the faster of its two ends, so this bounds how fast any
    part of the robot approaches anything.
    """
    frames = _chain_frames(arm._chain, q.tolist())
    rates = qd.tolist()
    points = [(f[3], f[7], f[11]) for f in frames[1:5]]
    points.append((frames[6][3], frames[6][7], frames[6][11]))
    points.append(_tcp_point(arm._chain, frames[N_AXES]))
    movers = (1, 2, 3, 4, 6, 6)
    best = 0.0
    for (px, py, pz), n in zip(points, movers, strict=True):
        vx = vy = vz = 0.0
        for w, frame in zip(rates[:n], frames[:n], strict=True):
            zx, zy, zz = frame[2], frame[6], frame[10]
            dx, dy, dz = px - frame[3], py - frame[7], pz - frame[11]
            vx += w * (zy * dz - zz * dy)
            vy += w * (zz * dx - zx * dz)
            vz += w * (zx * dy - zy * dx)
        speed = vx * vx + vy * vy + vz * vz
        if speed > best:
            best = speed
    return math.sqrt(best)


def axis_point_speed_m_s(arm: ArmModel, q_rad: ArrayLike, qd_rad_s: ArrayLike) -> float:
    """Largest speed (m/s) of any capsule axis end point at ``q_rad`` (6,) rad moving at
    ``qd_rad_s`` (6,) rad/s: the speed the controller's cap holds (docs/protocol.md).

    >>> arm = default_arm()
    >>> tcp = tcp_speed_m_s(arm, np.zeros(6), [0.5, 0, 0, 0, 0, 0])
    >>> axis_point_speed_m_s(arm, np.zeros(6), [0.5, 0, 0, 0, 0, 0]) >= tcp
    True
    """
    return _axis_point_speed(arm, _as_q(q_rad), _as_q(qd_rad_s, "qd_rad_s"))


def _tcp_pose_and_speed(arm: ArmModel, q: FloatArray, qd: FloatArray) -> tuple[FloatArray, float]:
    """``T_base_tcp`` (4, 4) and the TCP speed (m/s); unchecked as :func:`_tcp_speed`."""
    frames = _chain_frames(arm._chain, q.tolist())
    tcp = _tcp_point(arm._chain, frames[N_AXES])
    speed = math.hypot(*_tcp_velocity(frames, tcp, qd.tolist()))
    return _as_pose_array(frames[N_AXES], tcp), speed


def joint_frames(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """DH frames of all links (Thesis 3.1, forward kinematics).

    Parameters
    ----------
    arm:
        The arm model.
    q_rad:
        Joint angles, shape (6,), radians.

    Returns
    -------
    numpy.ndarray
        float64 (7, 4, 4): ``T_base_frame_i`` for i = 0 (the base frame,
        identity) to 6 (the flange, **without** the tool offset). Origins in
        metres. Frame ``i`` rotates about its z axis with joint ``i + 1``.

    >>> frames = joint_frames(default_arm(), np.zeros(6))
    >>> frames.shape, (np.round(frames[4, :3, 3], 3) + 0.0).tolist()
    ((7, 4, 4), [0.82, 0.0, 1.37])
    """
    return _frames(arm, _as_q(q_rad))


def forward(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """Forward kinematics: pose of the TCP in the base frame (Thesis 3.1).

    Parameters
    ----------
    arm:
        The arm model.
    q_rad:
        Joint angles, shape (6,), radians.

    Returns
    -------
    numpy.ndarray
        ``T_base_tcp``, float64 (4, 4), translation in metres.

    >>> T = forward(default_arm(), np.zeros(6))
    >>> (np.round(T[:3, 3], 3) + 0.0).tolist(), (np.round(T[:3, 2], 3) + 0.0).tolist()
    ([0.96, 0.0, 1.37], [1.0, 0.0, 0.0])
    """
    return _forward(arm, _as_q(q_rad))


def jacobian(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """Geometric Jacobian at the TCP, expressed in the base frame.

    Parameters
    ----------
    arm:
        The arm model.
    q_rad:
        Joint angles, shape (6,), radians.

    Returns
    -------
    numpy.ndarray
        float64 (6, 6); rows 0-2 map joint speeds (rad/s) to TCP linear
        velocity (m/s), rows 3-5 to angular velocity (rad/s).

    >>> J = jacobian(default_arm(), np.zeros(6))
    >>> (np.round(J[:3, 0], 3) + 0.0).tolist()
    [0.0, 0.96, 0.0]
    """
    return _jacobian(arm, _as_q(q_rad))


def tcp_speed_m_s(arm: ArmModel, q_rad: ArrayLike, qd_rad_s: ArrayLike) -> float:
    """Linear TCP speed in m/s for joint speeds ``qd_rad_s`` (shape (6,), rad/s) at ``q_rad``.

    >>> round(tcp_speed_m_s(default_arm(), np.zeros(6), [1.0, 0, 0, 0, 0, 0]), 6)
    0.96
    """
    return _tcp_speed(arm, _as_q(q_rad), _as_q(qd_rad_s, "qd_rad_s"))


def tcp_pose_and_speed(
    arm: ArmModel, q_rad: ArrayLike, qd_rad_s: ArrayLike
) -> tuple[FloatArray, float]:
    """``forward(arm, q_rad)`` and ``tcp_speed_m_s(arm, q_rad, qd_rad_s)`` from one chain.

    Returns ``T_base_tcp`` float64 (4, 4), metres, and the linear TCP speed in m/s
    (what a controller state reports together).

    >>> T, speed = tcp_pose_and_speed(default_arm(), np.zeros(6), [1.0, 0, 0, 0, 0, 0])
    >>> round(float(T[0, 3]), 6), round(speed, 6)
    (0.96, 0.96)
    """
    return _tcp_pose_and_speed(arm, _as_q(q_rad), _as_q(qd_rad_s, "qd_rad_s"))


# --------------------------------------------------------------------------- forward: reference
#
# The matrix chain as first written (one numpy 4x4 DH matrix per axis): the reference
# the fast forms above are tested against.


def _dh(a: float, alpha: float, d: float, theta: float) -> FloatArray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _tool(arm: ArmModel) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = arm.tool_offset_m
    return T


def _frames_reference(arm: ArmModel, q: FloatArray) -> FloatArray:
    out = np.empty((N_AXES + 1, 4, 4))
    out[0] = np.eye(4)
    for i in range(N_AXES):
        theta = q[i] + arm.dh_theta_offset_rad[i]
        A = _dh(arm.dh_a_m[i], arm.dh_alpha_rad[i], arm.dh_d_m[i], theta)
        out[i + 1] = out[i] @ A
    return out


def joint_frames_reference(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """:func:`joint_frames` as a product of 4x4 DH matrices (the reference), (7, 4, 4)."""
    return _frames_reference(arm, _as_q(q_rad))


def forward_reference(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """:func:`forward` as a product of 4x4 DH matrices (the reference), (4, 4) metres."""
    return _frames_reference(arm, _as_q(q_rad))[N_AXES] @ _tool(arm)


def jacobian_reference(arm: ArmModel, q_rad: ArrayLike) -> FloatArray:
    """:func:`jacobian` from the reference frames, float64 (6, 6)."""
    frames = _frames_reference(arm, _as_q(q_rad))
    p_tcp = (frames[N_AXES] @ _tool(arm))[:3, 3]
    z = frames[:N_AXES, :3, 2]  # (6, 3): joint axes
    d = p_tcp - frames[:N_AXES, :3, 3]  # (6, 3): joint origin to TCP
    J = np.empty((6, N_AXES))
    # z x d written out: np.cross costs more than the whole rest on (3,) vectors.
    J[0] = z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1]
    J[1] = z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2]
    J[2] = z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]
    J[3:] = z.T
    return J


def tcp_speed_m_s_reference(arm: ArmModel, q_rad: ArrayLike, qd_rad_s: ArrayLike) -> float:
    """:func:`tcp_speed_m_s` from the reference Jacobian, m/s."""
    qd = _as_q(qd_rad_s, "qd_rad_s")
    return float(np.linalg.norm(jacobian_reference(arm, q_rad)[:3] @ qd))


# --------------------------------------------------------------------------- inverse


@dataclass(frozen=True)
class IKSolution:
    """One inverse-kinematics configuration (Thesis 3.1).

    Attributes
    ----------
    q_rad:
        Joint angles, float64 (6,), radians.
    shoulder, elbow, wrist:
        The configuration: right/left arm, upper/lower arm, no-flip/flip.
    """

    q_rad: FloatArray
    shoulder: Shoulder
    elbow: Elbow
    wrist: Wrist

    @property
    def label(self) -> tuple[str, str, str]:
        """``(shoulder, elbow, wrist)``."""
        return (self.shoulder, self.elbow, self.wrist)


def _wrap_pi(angle: FloatArray) -> FloatArray:
    return (angle + math.pi) % _TWO_PI - math.pi


def _fit_limits(arm: ArmModel, q: FloatArray) -> FloatArray | None:
    """Shift each angle by a multiple of 2 pi into its limits (the one nearest 0); None if none."""
    out = q.copy()
    for i in range(N_AXES):
        lo, hi = arm.joint_min_rad[i], arm.joint_max_rad[i]
        candidates = [q[i] + k * _TWO_PI for k in (0, -1, 1, -2, 2)]
        fitting = [c for c in candidates if lo - 1e-12 <= c <= hi + 1e-12]
        if not fitting:
            return None
        out[i] = min(fitting, key=abs)
    return out


def _solve(arm: ArmModel, T: FloatArray, q_hint: FloatArray) -> list[IKSolution]:
    """All analytic branches, DH-angle wrapped to (-pi, pi]; hint fills degenerate angles."""
    a1, a2, a3 = arm.dh_a_m[:3]
    d1, d4, d6 = arm.dh_d_m[0], arm.dh_d_m[3], arm.dh_d_m[5]
    off = np.asarray(arm.dh_theta_offset_rad)
    R = T[:3, :3]
    p_flange = T[:3, 3] - R @ np.asarray(arm.tool_offset_m, dtype=np.float64)
    wc = p_flange - d6 * R[:, 2]

    link_l = math.hypot(a3, d4)
    beta = math.atan2(-d4, a3)
    r = math.hypot(wc[0], wc[1])
    h = wc[2] - d1
    theta1_right = math.atan2(wc[1], wc[0]) if r > _DEGENERATE else q_hint[0] + off[0]

    solutions: list[IKSolution] = []
    shoulders: tuple[Shoulder, Shoulder] = ("right", "left")
    for shoulder in shoulders:
        theta1 = theta1_right if shoulder == "right" else theta1_right + math.pi
        s = (r if shoulder == "right" else -r) - a1
        dist_sq = s * s + h * h
        cos_g = (dist_sq - a2 * a2 - link_l * link_l) / (2.0 * a2 * link_l)
        if abs(cos_g) > 1.0 + 1e-12:
            continue
        g = math.acos(min(1.0, max(-1.0, cos_g)))
        elbows: tuple[Elbow, Elbow] = ("upper", "lower")
        for elbow in elbows:
            # Seen along the reaching direction the "upper" elbow lies clockwise of
            # joint 2 -> wrist centre; the left arm reaches backwards, mirroring the sign.
            gamma = -g if (elbow == "upper") == (shoulder == "right") else g
            theta3 = beta - gamma
            phi2 = math.atan2(h, s) - math.atan2(
                link_l * math.sin(gamma), a2 + link_l * math.cos(gamma)
            )
            theta2 = -phi2
            q123 = np.array([theta1, theta2, theta3, 0.0, 0.0, 0.0]) - off
            q123[3:] = 0.0
            R03 = _frames(arm, q123)[3, :3, :3]
            R36 = R03.T @ R
            s5_abs = math.hypot(R36[0, 2], R36[1, 2])
            wrists: tuple[Wrist, Wrist] = ("no-flip", "flip")
            for wrist in wrists:
                sign = 1.0 if wrist == "no-flip" else -1.0
                theta5 = math.atan2(sign * s5_abs, R36[2, 2])
                if s5_abs > _DEGENERATE:
                    theta4 = math.atan2(-sign * R36[1, 2], -sign * R36[0, 2])
                    theta6 = math.atan2(-sign * R36[2, 1], sign * R36[2, 0])
                else:
                    # Axes 4 and 6 collinear: only their sum (or difference) is defined.
                    theta4 = q_hint[3] + off[3]
                    M = (
                        _dh(0.0, arm.dh_alpha_rad[3], 0.0, theta4)
                        @ _dh(0.0, arm.dh_alpha_rad[4], 0.0, theta5)
                    )[:3, :3]
                    X = M.T @ R36
                    theta6 = math.atan2(X[1, 0], X[0, 0])
                theta = np.array([theta1, theta2, theta3, theta4, theta5, theta6])
                q = _wrap_pi(theta - off)
                solutions.append(IKSolution(q, shoulder, elbow, wrist))
    return solutions


def inverse(
    arm: ArmModel, T_base_tcp: ArrayLike, *, within_limits: bool = True
) -> list[IKSolution]:
    """Analytic inverse kinematics: all configurations reaching a TCP pose (Thesis 3.1).

    Up to 8 configurations: right/left arm x upper/lower arm x no-flip/flip.
    In a singularity the free angle is set to 0 (axis 1 for the shoulder,
    axis 4 for the wrist) and coinciding branches are all returned.

    Parameters
    ----------
    arm:
        The arm model.
    T_base_tcp:
        Desired TCP pose in the base frame, (4, 4), metres.
    within_limits:
        If true, shift each angle by a multiple of 2 pi into its joint range
        (the representative nearest 0) and drop configurations that do not
        fit. If false, every angle is wrapped to [-pi, pi) and nothing is dropped.

    Returns
    -------
    list of IKSolution
        Empty if the pose is out of reach.

    >>> arm = default_arm()
    >>> q = np.array([0.3, 0.2, -0.4, 0.5, 0.7, -0.2])
    >>> sols = inverse(arm, forward(arm, q))
    >>> any(np.allclose(s.q_rad, q) for s in sols)
    True
    """
    T = _as_pose(T_base_tcp)
    return _inverse(arm, T, np.zeros(N_AXES), within_limits)


def _inverse(
    arm: ArmModel, T: FloatArray, q_hint: FloatArray, within_limits: bool
) -> list[IKSolution]:
    raw = _solve(arm, T, q_hint)
    if not within_limits:
        return raw
    kept = []
    for sol in raw:
        q = _fit_limits(arm, sol.q_rad)
        if q is not None:
            kept.append(IKSolution(q, sol.shoulder, sol.elbow, sol.wrist))
    return kept


def _nearest_shift(arm: ArmModel, q: FloatArray, q_ref: FloatArray) -> FloatArray:
    """Per joint, the 2 pi shift of ``q`` inside the limits that is nearest ``q_ref``."""
    out = q.copy()
    for i in range(N_AXES):
        lo, hi = arm.joint_min_rad[i], arm.joint_max_rad[i]
        candidates = [q[i] + k * _TWO_PI for k in range(-2, 3)]
        fitting = [c for c in candidates if lo - 1e-12 <= c <= hi + 1e-12]
        out[i] = min(fitting, key=lambda c: abs(c - q_ref[i]))
    return out


def nearest_solution(
    arm: ArmModel, T_base_tcp: ArrayLike, q_ref_rad: ArrayLike
) -> FloatArray | None:
    """The in-limit IK solution closest to ``q_ref_rad`` (for continuous linear motion).

    Distance is the Euclidean norm of the joint difference; angles are taken
    at the 2 pi shift nearest the reference, and in a singularity the free
    angle keeps its reference value (Thesis 3.1).

    Parameters
    ----------
    arm:
        The arm model.
    T_base_tcp:
        Desired TCP pose, (4, 4), metres.
    q_ref_rad:
        Reference joint angles, shape (6,), radians.

    Returns
    -------
    numpy.ndarray or None
        float64 (6,) radians, or None when no in-limit solution exists.

    >>> arm = default_arm()
    >>> q = np.array([0.3, 0.2, -0.4, 0.5, 0.7, -0.2])
    >>> bool(np.allclose(nearest_solution(arm, forward(arm, q), q + 0.01), q))
    True
    """
    T = _as_pose(T_base_tcp)
    q_ref = _as_q(q_ref_rad, "q_ref_rad")
    best: FloatArray | None = None
    best_dist = math.inf
    for sol in _inverse(arm, T, q_ref, within_limits=True):
        q = _nearest_shift(arm, sol.q_rad, q_ref)
        dist = float(np.linalg.norm(q - q_ref))
        if dist < best_dist:
            best, best_dist = q, dist
    return best


def singularities(arm: ArmModel, q_rad: ArrayLike, tol: float = 1e-3) -> list[str]:
    """Names of the singularities the arm is in, or near, at ``q_rad`` (Thesis 3.1).

    Parameters
    ----------
    arm:
        The arm model.
    q_rad:
        Joint angles, shape (6,), radians.
    tol:
        Tolerance: on ``|sin|`` of the angles for "wrist" and "elbow", and in
        metres on the wrist-centre distance to axis 1 for "shoulder".

    Returns
    -------
    list of str
        A subset of ``["shoulder", "elbow", "wrist"]``: "wrist" when axes 4 and
        6 are collinear (``sin theta5 ~ 0``), "shoulder" when the wrist centre
        is on axis 1, "elbow" when the arm is stretched (or folded): joint 2,
        joint 3 and the wrist centre in a line.

    >>> singularities(default_arm(), np.zeros(6))
    ['wrist']
    """
    q = _as_q(q_rad)
    theta = q + np.asarray(arm.dh_theta_offset_rad)
    frames = _frames(arm, q)
    found = []
    wc = frames[4, :3, 3]
    if math.hypot(wc[0], wc[1]) < tol:
        found.append("shoulder")
    beta = math.atan2(-arm.dh_d_m[3], arm.dh_a_m[2])
    if abs(math.sin(beta - theta[2])) < tol:
        found.append("elbow")
    if abs(math.sin(theta[4])) < tol:
        found.append("wrist")
    return found


# --------------------------------------------------------------------------- capsules


def capsule_axes(arm: ArmModel, q_rad: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The capsules' axis end points at ``q_rad`` and the joint axes that move them.

    Returns ``(ends, axes)``: float64 (K, 2, 3) end points in the base frame (metres,
    the order of :data:`CAPSULE_NAMES`, as :func:`link_capsules`) and float64 (6, 2, 3)
    the joint axes, each as (unit direction z_i, a point o_i on it) of frames 0 to 5
    (joint ``i + 1`` turns about ``z_i`` through ``o_i``, :func:`joint_frames`).
    """
    frames = _chain_frames(arm._chain, _as_q(q_rad).tolist())
    o = [(f[3], f[7], f[11]) for f in frames]
    tcp = _tcp_point(arm._chain, frames[N_AXES])
    r_base = arm.base_radius_m
    h = arm.base_height_m
    ends = np.array(
        [
            ((0.0, 0.0, r_base), (0.0, 0.0, h - r_base)),
            ((0.0, 0.0, h), o[1]),
            (o[1], o[2]),
            (o[3], o[4]),
            (o[4], o[6]),
            (o[6], tcp),
        ],
        np.float64,
    )
    axes = np.array([((f[2], f[6], f[10]), (f[3], f[7], f[11])) for f in frames[:N_AXES]])
    return ends, axes


def link_capsules(arm: ArmModel, q_rad: ArrayLike) -> list[Capsule]:
    """Capsules enclosing the robot at ``q_rad``, in the base frame (metres).

    Order and names are :data:`CAPSULE_NAMES`: the fixed base cylinder
    standing on the floor, the shoulder column (axis 1 to joint 2), upper arm
    (joint 2 to joint 3), forearm (frame 3 origin to wrist centre; the short
    elbow offset is inside the upper-arm capsule), wrist (wrist centre to
    flange) and tool (flange to TCP; a sphere when the tool offset is 0).
    Radii are ``arm.link_radius_m``.

    >>> caps = link_capsules(default_arm(), np.zeros(6))
    >>> [c.name for c in caps][:3], float(caps[0].a_m[2] - caps[0].radius_m)
    (['base', 'shoulder', 'upper_arm'], 0.0)
    """
    frames = _frames(arm, _as_q(q_rad))
    origin = frames[:, :3, 3]
    tcp = (frames[N_AXES] @ _tool(arm))[:3, 3]
    r_base = arm.base_radius_m
    base_bottom = np.array([0.0, 0.0, r_base])
    base_top = np.array([0.0, 0.0, arm.base_height_m - r_base])
    column_bottom = np.array([0.0, 0.0, arm.base_height_m])
    segments = [
        (base_bottom, base_top),
        (column_bottom, origin[1]),
        (origin[1], origin[2]),
        (origin[3], origin[4]),
        (origin[4], origin[6]),
        (origin[6], tcp),
    ]
    return [
        Capsule(a.copy(), b.copy(), float(radius), name)
        for (a, b), radius, name in zip(segments, arm.link_radius_m, CAPSULE_NAMES, strict=True)
    ]


# --------------------------------------------------------------------------- PTP motion


def _trapezoid_time(distance: FloatArray, speed: FloatArray, accel: FloatArray) -> FloatArray:
    """Fastest time of a rest-to-rest trapezoidal (or triangular) profile per axis."""
    triangular = distance < speed * speed / accel
    return np.where(triangular, 2.0 * np.sqrt(distance / accel), distance / speed + speed / accel)


@dataclass(frozen=True)
class PtpMotion:
    """Synchronised point-to-point joint motion (Thesis eq. 1).

    Every axis runs its own fastest trapezoidal profile slowed down in time by
    its factor ``f(n) = t_fastest(n) / max_i t_fastest(i)``: its speed is
    ``f(n)`` times, its acceleration ``f(n)**2`` times that of the fastest
    profile, so all axes start and arrive together at ``duration_s``.

    Attributes
    ----------
    q_start_rad, q_goal_rad:
        float64 (6,), radians.
    duration_s:
        Common motion time in seconds (the slowest axis's fastest time).
    speed_factors:
        float64 (6,), ``f(n)`` of Thesis eq. 1 (0 for an axis that does not move).
    fastest_times_s:
        float64 (6,), each axis's fastest time ``t_end(n) - t_start(n)``, seconds.
    speed_limit_rad_s, accel_limit_rad_s2:
        float64 (6,), the per-axis limits the fastest profiles use.
    """

    q_start_rad: FloatArray
    q_goal_rad: FloatArray
    duration_s: float
    speed_factors: FloatArray
    fastest_times_s: FloatArray
    speed_limit_rad_s: FloatArray
    accel_limit_rad_s2: FloatArray

    def _fastest(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Distance travelled (rad, >= 0) and speed (rad/s) of each fastest profile."""
        dist = np.abs(self.q_goal_rad - self.q_start_rad)
        tau = np.clip(float(t_s) * self.speed_factors, 0.0, self.fastest_times_s)
        a, v, tn = self.accel_limit_rad_s2, self.speed_limit_rad_s, self.fastest_times_s
        t_acc = np.minimum(v / a, np.sqrt(dist / a))
        v_peak = a * t_acc
        t_dec = tn - t_acc
        s = np.where(
            tau < t_acc,
            0.5 * a * tau**2,
            np.where(
                tau < t_dec,
                0.5 * a * t_acc**2 + v_peak * (tau - t_acc),
                dist - 0.5 * a * (tn - tau) ** 2,
            ),
        )
        speed = np.where(tau < t_acc, a * tau, np.where(tau < t_dec, v_peak, a * (tn - tau)))
        return np.clip(s, 0.0, dist), np.maximum(speed, 0.0)

    def position_at(self, t_s: float) -> FloatArray:
        """Joint angles, float64 (6,) radians, at ``t_s`` seconds after the start (clamped).

        >>> m = plan_ptp(default_arm(), np.zeros(6), np.full(6, 0.5))
        >>> bool(np.allclose(m.position_at(m.duration_s), 0.5))
        True
        """
        if t_s >= self.duration_s:
            return self.q_goal_rad.copy()
        s, _ = self._fastest(t_s)
        return self.q_start_rad + np.sign(self.q_goal_rad - self.q_start_rad) * s

    def velocity_at(self, t_s: float) -> FloatArray:
        """Joint speeds, float64 (6,) rad/s, at ``t_s`` seconds (0 outside the motion)."""
        if t_s <= 0.0 or t_s >= self.duration_s:
            return np.zeros(N_AXES)
        _, speed = self._fastest(t_s)
        return np.sign(self.q_goal_rad - self.q_start_rad) * self.speed_factors * speed


def plan_ptp(
    arm: JointLimits, q_start: ArrayLike, q_goal: ArrayLike, speed_fraction: float = 1.0
) -> PtpMotion:
    """Plan a synchronised point-to-point motion (Thesis eq. 1).

    Each axis's fastest time follows from a trapezoidal profile at
    ``speed_fraction`` times its speed limit and its full acceleration limit;
    the slowest axis sets the duration and every axis ``n`` runs at
    ``f(n) = t(n) / max_i t(i)`` of its own fastest profile, so all arrive
    together.

    Parameters
    ----------
    arm:
        The arm's limits (an ``ArmModel`` or a ``RobotDescription``).
    q_start, q_goal:
        Joint angles, shape (6,), radians; both within the joint limits.
    speed_fraction:
        Override in (0, 1] applied to the joint speed limits.

    Returns
    -------
    PtpMotion

    >>> m = plan_ptp(default_arm(), np.zeros(6), [1.0, 0, 0, 0, 0, 0])
    >>> round(m.duration_s, 3), m.speed_factors.tolist()
    (0.709, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    q0 = _as_q(q_start, "q_start")
    q1 = _as_q(q_goal, "q_goal")
    if not 0.0 < speed_fraction <= 1.0:
        raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
    lo, hi = np.asarray(arm.joint_min_rad), np.asarray(arm.joint_max_rad)
    for name, q in (("q_start", q0), ("q_goal", q1)):
        if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
            raise ValueError(f"{name} is outside the joint limits: {q}")
    speed = speed_fraction * np.asarray(arm.max_joint_speed_rad_s, dtype=np.float64)
    accel = np.asarray(arm.max_joint_accel_rad_s2, dtype=np.float64)
    times = _trapezoid_time(np.abs(q1 - q0), speed, accel)
    t_max = float(times.max())
    factors = times / t_max if t_max > 0.0 else np.zeros(N_AXES)
    return PtpMotion(q0.copy(), q1.copy(), t_max, factors, times, speed, accel)


# --------------------------------------------------------------------------- vectorised inverse

_BRANCHES: tuple[tuple[Shoulder, Elbow, Wrist], ...] = tuple(
    (s, e, w) for s in ("right", "left") for e in ("upper", "lower") for w in ("no-flip", "flip")
)
"""Branch order of :func:`_solve_many`, the order :func:`_solve` produces them in."""


def _rot_dh(alpha: float, theta: FloatArray) -> FloatArray:
    """Rotation parts of DH transforms for many ``theta`` (N,): (N, 3, 3)."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    R = np.empty((theta.shape[0], 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = ct, -st * ca, st * sa
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = st, ct * ca, -ct * sa
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = 0.0, sa, ca
    return R


def _solve_many(
    arm: ArmModel, T: FloatArray, q_hint: FloatArray, branch: int | None = None
) -> FloatArray:
    """The analytic branches for many poses at once (the vector form of :func:`_solve`).

    ``T`` is (N, 4, 4); returns (N, 8, 6) joint angles wrapped to [-pi, pi), NaN where a
    branch does not reach the pose, branches in :data:`_BRANCHES` order; with ``branch``
    only that one is solved (the others NaN). In a singularity the free angle takes its
    value from ``q_hint`` (6,).
    """
    a1, a2, a3 = arm.dh_a_m[:3]
    d1, d4, d6 = arm.dh_d_m[0], arm.dh_d_m[3], arm.dh_d_m[5]
    off = np.asarray(arm.dh_theta_offset_rad)
    n = T.shape[0]
    R = T[:, :3, :3]
    p_flange = T[:, :3, 3] - R @ np.asarray(arm.tool_offset_m, dtype=np.float64)
    wc = p_flange - d6 * R[:, :, 2]
    link_l = math.hypot(a3, d4)
    beta = math.atan2(-d4, a3)
    r = np.hypot(wc[:, 0], wc[:, 1])
    h = wc[:, 2] - d1
    theta1_right = np.where(r > _DEGENERATE, np.arctan2(wc[:, 1], wc[:, 0]), q_hint[0] + off[0])
    out = np.full((n, 8, N_AXES), np.nan)
    for i_s, shoulder in enumerate(("right", "left")):
        if branch is not None and branch // 4 != i_s:
            continue
        theta1 = theta1_right if shoulder == "right" else theta1_right + math.pi
        s = (r if shoulder == "right" else -r) - a1
        cos_g = (s * s + h * h - a2 * a2 - link_l * link_l) / (2.0 * a2 * link_l)
        valid = np.abs(cos_g) <= 1.0 + 1e-12
        g = np.arccos(np.clip(cos_g, -1.0, 1.0))
        R1 = _rot_dh(arm.dh_alpha_rad[0], theta1)
        for i_e, elbow in enumerate(("upper", "lower")):
            if branch is not None and (branch // 2) % 2 != i_e:
                continue
            gamma = -g if (elbow == "upper") == (shoulder == "right") else g
            theta3 = beta - gamma
            phi2 = np.arctan2(h, s) - np.arctan2(
                link_l * np.sin(gamma), a2 + link_l * np.cos(gamma)
            )
            theta2 = -phi2
            R03 = R1 @ _rot_dh(arm.dh_alpha_rad[1], theta2) @ _rot_dh(arm.dh_alpha_rad[2], theta3)
            R36 = np.swapaxes(R03, 1, 2) @ R
            s5_abs = np.hypot(R36[:, 0, 2], R36[:, 1, 2])
            degenerate = s5_abs <= _DEGENERATE
            for i_w, wrist in enumerate(("no-flip", "flip")):
                if branch is not None and branch % 2 != i_w:
                    continue
                sign = 1.0 if wrist == "no-flip" else -1.0
                theta5 = np.arctan2(sign * s5_abs, R36[:, 2, 2])
                theta4 = np.where(
                    degenerate,
                    q_hint[3] + off[3],
                    np.arctan2(-sign * R36[:, 1, 2], -sign * R36[:, 0, 2]),
                )
                theta6 = np.arctan2(-sign * R36[:, 2, 1], sign * R36[:, 2, 0])
                if np.any(degenerate):
                    # Axes 4 and 6 collinear: only their sum (or difference) is defined.
                    k = np.flatnonzero(degenerate)
                    M = _rot_dh(arm.dh_alpha_rad[3], theta4[k]) @ _rot_dh(
                        arm.dh_alpha_rad[4], theta5[k]
                    )
                    X = np.swapaxes(M, 1, 2) @ R36[k]
                    theta6[k] = np.arctan2(X[:, 1, 0], X[:, 0, 0])
                theta = np.stack([theta1, theta2, theta3, theta4, theta5, theta6], axis=1)
                q = _wrap_pi(theta - off)
                q[~valid] = np.nan
                out[:, 4 * i_s + 2 * i_e + i_w] = q
    return out


def _follow(branch_q: FloatArray, q_from: FloatArray) -> FloatArray:
    """Unwrap one branch's angles (N, 6) into a path continuous with ``q_from`` (6,)."""
    steps = _wrap_pi(np.diff(np.vstack([q_from, branch_q]), axis=0))
    return np.asarray(q_from + np.cumsum(steps, axis=0), dtype=np.float64)


# --------------------------------------------------------------------------- linear motion


@dataclass(frozen=True)
class LinearMotion:
    """A joint path along a straight TCP line (Thesis 3.1), with timing.

    Attributes
    ----------
    q_path_rad:
        float64 (N, 6), joint angles at the samples, radians.
    times_s:
        float64 (N,), increasing sample times from 0, seconds.
    tcp_path_m:
        float64 (N, 3), the commanded TCP positions on the line, metres.
    path_fraction:
        float64 (N,), increasing from 0 to 1: each sample's fraction of the way along
        the line (samples are denser where a joint turns fast).
    """

    q_path_rad: FloatArray
    times_s: FloatArray
    tcp_path_m: FloatArray
    path_fraction: FloatArray

    @property
    def duration_s(self) -> float:
        """Total time in seconds."""
        return float(self.times_s[-1])

    def position_at(self, t_s: float) -> FloatArray:
        """Joint angles, float64 (6,) radians, at ``t_s`` by linear interpolation (clamped)."""
        return np.array(
            [np.interp(t_s, self.times_s, self.q_path_rad[:, i]) for i in range(N_AXES)]
        )


#: Path steps where a joint changes by more than ``max_joint_step_rad`` are cut into this many
#: pieces, then the same again, up to :data:`LINEAR_REFINE_LEVELS` times (docs/robot.md).
LINEAR_REFINE_FACTOR = 16
LINEAR_REFINE_LEVELS = 3


def plan_linear(
    arm: ArmModel,
    q_start: ArrayLike,
    T_goal: ArrayLike,
    *,
    step_m: float = 0.005,
    step_rad: float = 0.01,
    speed_m_s: float = 0.25,
    angular_speed_rad_s: float = 1.0,
    max_joint_step_rad: float = 0.2,
) -> LinearMotion:
    """Plan a straight-line TCP motion from ``forward(arm, q_start)`` to ``T_goal`` (Thesis 3.1).

    The line is cut into small steps (position linear, orientation by
    quaternion slerp). Every step is solved for all 8 configurations at once;
    the path follows the configuration the arm is in at ``q_start``, each angle
    unwrapped to stay continuous (so axes 4 and 6 may turn past +-180 deg
    inside their limits). Where a joint changes by more than
    ``max_joint_step_rad`` in one step (close by a singularity) the step is
    cut into :data:`LINEAR_REFINE_FACTOR` pieces, up to
    :data:`LINEAR_REFINE_LEVELS` times; a change that stays above the bound at
    the finest level is a jump. At a jump the path may change to another
    configuration that continues without one (passing exactly through a
    singularity, where two configurations meet). It is refused only where no
    continuous solution exists: the line leaves the workspace, the continuous
    solution passes a joint limit (the message names the axis and the limit),
    or a joint would jump (naming the axis and the singularity).

    Sample times keep the TCP at ``speed_m_s`` (and rotation at
    ``angular_speed_rad_s``), slowed down wherever a joint would exceed its
    speed limit; speed jumps at start and end (no ramp).

    Parameters
    ----------
    arm:
        The arm model.
    q_start:
        Start joint angles, shape (6,), radians.
    T_goal:
        Goal TCP pose in the base frame, (4, 4), metres.
    step_m, step_rad:
        Largest translation (m) and rotation (rad) between samples.
    speed_m_s, angular_speed_rad_s:
        TCP linear speed (m/s; the 250 mm/s of the thesis's adjusting mode by
        default) and angular speed (rad/s).
    max_joint_step_rad:
        Largest joint change between two samples before the step is refined.

    Returns
    -------
    LinearMotion

    Raises
    ------
    ValueError
        On bad shapes, an unreachable goal or path point, a joint limit on the
        way, or a joint jump.

    >>> arm = default_arm()
    >>> q0 = np.array([0.0, 0.3, -0.6, 0.0, 0.9, 0.0])
    >>> T1 = forward(arm, q0)
    >>> T1[:3, 3] += [0.0, 0.3, 0.0]
    >>> m = plan_linear(arm, q0, T1)
    >>> bool(np.allclose(forward(arm, m.q_path_rad[-1]), T1))
    True
    """
    q0 = _as_q(q_start, "q_start")
    T1 = _as_pose(T_goal, "T_goal")
    for name, value in (
        ("step_m", step_m),
        ("step_rad", step_rad),
        ("speed_m_s", speed_m_s),
        ("angular_speed_rad_s", angular_speed_rad_s),
        ("max_joint_step_rad", max_joint_step_rad),
    ):
        if not value > 0.0:
            raise ValueError(f"{name} must be positive, got {value}")
    if not _inverse(arm, T1, q0, within_limits=True):
        raise ValueError(f"goal pose is unreachable within the joint limits: {T1[:3, 3]} m")
    T0 = forward(arm, q0)
    line = _Line(T0, T1)
    length_m = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    angle_rad = line.angle_rad
    n_steps = max(1, math.ceil(length_m / step_m), math.ceil(angle_rad / step_rad))
    u_coarse = np.linspace(0.0, 1.0, n_steps + 1)
    first = _solve_many(arm, line.poses(u_coarse[:2]), q0)
    # The configuration the arm is in; at a singular start several match, take the smoothest.
    start_err = np.max(np.abs(_wrap_pi(first[0] - q0)), axis=1)
    matching = [b for b in range(8) if start_err[b] < 1e-6] or [int(np.nanargmin(start_err))]
    branch = min(matching, key=lambda b: _first_step(first[:, b], q0))
    sols = _solve_many(arm, line.poses(u_coarse), q0, branch)
    lo, hi = np.asarray(arm.joint_min_rad), np.asarray(arm.joint_max_rad)
    try:
        u_path, q_path = _track_line(arm, line, u_coarse, sols, branch, q0, max_joint_step_rad)
    except _Refusal as refusal:
        # Report the first problem on the way: a joint limit before the refusal's point wins.
        u_path, q_path = refusal.u_path, refusal.q_path
        if not np.any((q_path < lo - 1e-9) | (q_path > hi + 1e-9)):
            raise ValueError(str(refusal)) from None
    outside = (q_path < lo - 1e-9) | (q_path > hi + 1e-9)
    if np.any(outside):
        k, axis = (int(i) for i in np.argwhere(outside)[0])
        over = q_path[k, axis] > hi[axis]
        limit = math.degrees(hi[axis] if over else lo[axis])
        raise ValueError(
            f"linear path needs axis {axis + 1} beyond its limit {limit:+.0f} deg at "
            f"{line.where(float(u_path[k]))}: no continuous "
            "solution inside the joint limits"
        )
    positions = T0[:3, 3] + u_path[:, None] * (T1[:3, 3] - T0[:3, 3])
    du = np.diff(u_path)
    dt_cart = np.maximum(du * length_m / speed_m_s, du * angle_rad / angular_speed_rad_s)
    vmax = np.asarray(arm.max_joint_speed_rad_s)
    dt_joint = np.max(np.abs(np.diff(q_path, axis=0)) / vmax, axis=1)
    times = np.concatenate([[0.0], np.cumsum(np.maximum(dt_cart, dt_joint))])
    return LinearMotion(q_path, times, positions, u_path)


def _first_step(branch_q: FloatArray, q_from: FloatArray) -> float:
    if branch_q.shape[0] < 2 or np.any(np.isnan(branch_q[1])):
        return math.inf
    return float(np.max(np.abs(_wrap_pi(branch_q[1] - q_from))))


class _Line:
    """The straight TCP line of a LINEAR move: poses at path fractions.

    Orientation by quaternion slerp written out (scipy's Slerp costs more than the
    whole IK of a path); ``angle_rad`` is the rotation from start to end.
    """

    def __init__(self, T0: FloatArray, T1: FloatArray) -> None:
        self.p0, self.p1 = T0[:3, 3], T1[:3, 3]
        quats = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])).as_quat()
        q0, q1 = quats[0], quats[1]
        dot = float(q0 @ q1)
        if dot < 0.0:  # the shorter way round
            q1, dot = -q1, -dot
        self._q0, self._q1 = q0, q1
        self._half = math.acos(min(1.0, dot))
        self.angle_rad = 2.0 * self._half

    def rotations(self, u: FloatArray) -> FloatArray:
        """Rotation matrices (N, 3, 3) at path fractions ``u`` (N,)."""
        if self._half < 1e-9:
            q = np.tile(self._q0, (u.shape[0], 1))
        else:
            s = math.sin(self._half)
            w0 = np.sin((1.0 - u) * self._half) / s
            w1 = np.sin(u * self._half) / s
            q = w0[:, None] * self._q0 + w1[:, None] * self._q1
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        R = np.empty((u.shape[0], 3, 3))
        R[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
        R[:, 0, 1] = 2.0 * (x * y - z * w)
        R[:, 0, 2] = 2.0 * (x * z + y * w)
        R[:, 1, 0] = 2.0 * (x * y + z * w)
        R[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
        R[:, 1, 2] = 2.0 * (y * z - x * w)
        R[:, 2, 0] = 2.0 * (x * z - y * w)
        R[:, 2, 1] = 2.0 * (y * z + x * w)
        R[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
        return R

    def poses(self, u: FloatArray) -> FloatArray:
        T = np.zeros((u.shape[0], 4, 4))
        T[:, :3, :3] = self.rotations(u)
        T[:, :3, 3] = self.p0 + u[:, None] * (self.p1 - self.p0)
        T[:, 3, 3] = 1.0
        return T

    def where(self, u: float) -> str:
        p = self.p0 + u * (self.p1 - self.p0)
        return f"{p.round(4)} m ({u * 100:.1f} % of the way)"


class _Refusal(ValueError):
    """No continuous path on from some point; carries the path up to it."""

    def __init__(self, message: str, u_path: FloatArray, q_path: FloatArray) -> None:
        super().__init__(message)
        self.u_path, self.q_path = u_path, q_path


def _track_line(
    arm: ArmModel,
    line: _Line,
    u: FloatArray,
    sols: FloatArray,
    branch: int,
    q_from: FloatArray,
    max_step_rad: float,
) -> tuple[FloatArray, FloatArray]:
    """Path fractions (M,) and continuous joint angles (M, 6) along ``line`` (see plan_linear).

    ``u`` (N,) starts at the fraction where the arm is at ``q_from``; ``sols`` (N, 8, 6) are
    the branches there. Follows ``branch``; cuts every fast step finer, level by level,
    with one vectorised solve per level; switches branch or refuses at a remaining jump.
    """
    out_u: list[FloatArray] = []
    out_q: list[FloatArray] = []
    while True:
        path = sols[:, branch]
        for _level in range(LINEAR_REFINE_LEVELS):
            steps = _step_sizes(path, q_from)
            fast = np.flatnonzero(steps[1:] > max_step_rad) + 1
            if not fast.size:
                break
            # LINEAR_REFINE_FACTOR - 1 new samples inside each fast step (u[k-1], u[k]).
            t = np.arange(1, LINEAR_REFINE_FACTOR) / LINEAR_REFINE_FACTOR
            new_u = (u[fast - 1, None] + t[None, :] * (u[fast] - u[fast - 1])[:, None]).ravel()
            new_sols = _solve_many(arm, line.poses(new_u), q_from, branch)
            u = np.concatenate([u, new_u])
            order = np.argsort(u, kind="stable")
            u = u[order]
            sols = np.concatenate([sols, new_sols])[order]
            path = sols[:, branch]
        steps = _step_sizes(path, q_from)
        bad = np.flatnonzero(~(steps[1:] <= max_step_rad)) + 1  # NaN (unreachable) is bad too
        end = int(bad[0]) if bad.size else len(u)
        q = _follow(path[1:end], q_from)
        out_u.append(u[:end])
        out_q.append(np.vstack([q_from, q]))
        if not bad.size:
            return np.concatenate(out_u), np.vstack(out_q)
        q_last = out_q[-1][-1]
        k = end
        # Solve this sample again with the last angles as the hint: in a singularity the
        # free angle (axis 1 or axis 4) then keeps its value instead of the start's.
        sols[k] = _solve_many(arm, line.poses(u[k : k + 1]), q_last)[0]
        switched = _switch_branch(sols[k], branch, q_last, max_step_rad)
        if switched is None:
            try:
                _refuse_jump(arm, line, sols[k], branch, q_last, float(u[k]))
            except ValueError as exc:
                raise _Refusal(str(exc), np.concatenate(out_u), np.vstack(out_q)) from None
        branch = switched  # type: ignore[assignment]
        q_from = q_last + _wrap_pi(sols[k, branch] - q_last)
        u = u[k:]
        sols = _solve_many(arm, line.poses(u), q_from, branch)


def _step_sizes(path: FloatArray, q_from: FloatArray) -> FloatArray:
    """Largest joint change (N,) into each sample of one branch (N, 6); entry 0 from ``q_from``."""
    prev = np.vstack([q_from, path[:-1]])
    return np.asarray(np.max(np.abs(_wrap_pi(path - prev)), axis=1), dtype=np.float64)


def _switch_branch(
    sol: FloatArray, branch: int, q_from: FloatArray, max_step_rad: float
) -> int | None:
    """The configuration (``branch`` first) continuing from ``q_from`` at a jump, or None.

    Another one continues where the path passes exactly through a singularity.
    """
    for other in [branch, *(b for b in range(8) if b != branch)]:
        q = sol[other]
        if not np.any(np.isnan(q)) and float(np.max(np.abs(_wrap_pi(q - q_from)))) <= max_step_rad:
            return other
    return None


def _refuse_jump(
    arm: ArmModel, line: _Line, sol: FloatArray, branch: int, q_from: FloatArray, u: float
) -> None:
    valid = [b for b in range(8) if not np.any(np.isnan(sol[b]))]
    if not valid:
        raise ValueError(f"linear path leaves the reachable workspace at {line.where(u)}")
    label = "/".join(_BRANCHES[branch])
    if branch not in valid:
        b = min(valid, key=lambda i: float(np.max(np.abs(_wrap_pi(sol[i] - q_from)))))
        dq = np.abs(_wrap_pi(sol[b] - q_from))
        axis = int(np.argmax(dq))
        raise ValueError(
            f"linear path leaves the workspace of the arm's configuration ({label}) at "
            f"{line.where(u)}: only another configuration reaches on from there, a joint "
            f"jump of {dq[axis]:.3f} rad on axis {axis + 1}; no continuous solution"
        )
    dq = np.abs(_wrap_pi(sol[branch] - q_from))
    axis = int(np.argmax(dq))
    near = sorted(set(singularities(arm, q_from, tol=0.05))) or ["none"]
    raise ValueError(
        f"linear path needs a joint jump of {dq[axis]:.3f} rad on axis {axis + 1} at "
        f"{line.where(u)} (configuration {label}; singularities near: {', '.join(near)}): "
        "no continuous solution; the robot would have to stop and change configuration"
    )

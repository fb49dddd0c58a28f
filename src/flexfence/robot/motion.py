"""Motion core of the simulated controller: executes goals on any clock (thesis 3.1, 3.3, 4.5).

The core integrates the arm's motion incrementally, so a new goal or a stop may
arrive at any moment of a motion:

* **PTP** -- every joint runs a velocity- and acceleration-limited tracker
  towards its goal angle; the limits of joint ``n`` are its own limits slowed
  down in time by the factor of Thesis eq. 1, ``f(n) = t(n) / max_i t(i)``
  (speed ``f(n)``, acceleration ``f(n)**2`` times its own), so from rest all
  joints start and arrive together (the timing of
  :func:`flexfence.robot.kinematics.plan_ptp`).
* **LINEAR** -- the straight TCP line is sampled by
  :func:`flexfence.robot.kinematics.plan_linear` (interpolated inverse
  kinematics) and a one-dimensional tracker runs along it at the commanded TCP
  speed, slowed down wherever a joint would exceed its speed limit.
* **Speed cap** -- in both modes no point of the arm (no end point of its capsules'
  axes: joints, wrist, flange, TCP; :func:`flexfence.robot.kinematics.axis_point_speed_m_s`)
  moves faster than the speed fraction times the cap: 250 mm/s in the reduced-speed
  mode (Thesis 3.3), or the robot's maximum (4 m/s, Thesis 3.1). So a speed fraction is
  a Cartesian speed limit of the whole arm, as a safety controller's speed monitoring
  of the robot's points (ISO/TS 15066 5.5.4: ``v_r`` is the speed of any robot part).
* **Stop** -- after the controller's reaction time (20 ms, Thesis 6.3) every
  joint ramps down together, on path, within the configured stopping time
  (from full speed) and stopping distance.
* **Creep** -- a speed of 0 % still moves at the slowest speed that is not
  standstill, as the thesis's controller did (Thesis 4.5): only a stop stops.

Motion parameters (speed, acceleration, mode) are staged and take effect only
when a new goal is set (Thesis 4.5). The core moves only while external mode
and the enabling (hold-to-run) signal are on (Thesis 3.5, 3.6).

Drive it in lock-step with :meth:`MotionCore.step` or against its clock with
:meth:`MotionCore.update`; read :attr:`MotionCore.state` from any thread.

>>> from flexfence.clock import SimClock
>>> core = MotionCore(clock=SimClock())
>>> core.set_goal_joints(np.radians([10, 0, 0, 0, 0, 0]))
>>> for _ in range(200):
...     state = core.step(0.01)
>>> state.phase, round(float(np.degrees(state.q_rad[0])), 3)
('IDLE', 10.0)
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.clock import Clock, WallClock
from flexfence.config import RobotConfig
from flexfence.robot import kinematics as kin
from flexfence.robot.state import MoveMode

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

Phase = Literal["IDLE", "MOVING", "BRAKING", "STOPPED"]


class ErrorState:
    """Latched error codes of the controller (symbol ``ERROR``, docs/protocol.md)."""

    NONE = 0
    WATCHDOG = 1
    CONNECTION_LOST = 2
    ENABLING_RELEASED = 3
    EXTERNAL_MODE_OFF = 4
    PATH = 5
    CONTROL_RELEASED = 6


@dataclass(frozen=True)
class MotionConfig:
    """The motion settings of the simulated controller: a view of ``CellConfig.robot``.

    Built only by :meth:`from_robot`, so the config tree stays the one source of the
    values and their defaults (:class:`~flexfence.config.RobotConfig`, where every field
    names its thesis section or why it was chosen). Units here are SI (s, m/s), except
    the two TCP speeds and the braking distance, named in mm as in the tree.

    >>> MotionConfig.from_robot(RobotConfig(stop_reaction_ms=30.0)).stop_reaction_s
    0.03
    """

    reduced_tcp_speed_mm_s: float
    max_tcp_speed_mm_s: float
    reduced_speed: bool
    max_tcp_accel_m_s2: float
    max_tcp_rot_speed_rad_s: float
    max_tcp_rot_accel_rad_s2: float
    stop_reaction_s: float
    stop_time_s: float
    stop_distance_mm: float
    creep_fraction: float
    substep_s: float
    linear_step_m: float
    external_mode: bool
    enabling: bool

    @classmethod
    def from_robot(cls, robot: RobotConfig | None = None) -> MotionConfig:
        """The view of a cell's robot section (the defaults of the tree if None)."""
        r = robot if robot is not None else RobotConfig()
        return cls(
            reduced_tcp_speed_mm_s=r.reduced_tcp_speed_mm_s,
            max_tcp_speed_mm_s=r.max_tcp_speed_mm_s,
            reduced_speed=r.reduced_speed,
            max_tcp_accel_m_s2=r.max_tcp_accel_m_s2,
            max_tcp_rot_speed_rad_s=r.max_tcp_rot_speed_rad_s,
            max_tcp_rot_accel_rad_s2=r.max_tcp_rot_accel_rad_s2,
            stop_reaction_s=r.stop_reaction_ms / 1000.0,
            stop_time_s=r.stop_time_s,
            stop_distance_mm=r.stop_distance_mm,
            creep_fraction=r.creep_fraction,
            substep_s=r.substep_s,
            linear_step_m=r.linear_step_m,
            external_mode=r.external_mode,
            enabling=r.enabling,
        )


@dataclass(frozen=True)
class MotionState:
    """Snapshot of the controlled robot (what the simulated cell renders).

    Attributes
    ----------
    t_s: controller time, seconds.
    q_rad, qd_rad_s: joint angles (6,) rad and speeds (6,) rad/s.
    T_base_tcp: TCP pose (4, 4), metres.
    tcp_speed_m_s: linear TCP speed, m/s.
    phase: IDLE, MOVING, BRAKING (stop in progress) or STOPPED (stop complete).
    mode: movement mode of the current (or last) motion.
    speed_fraction: effective speed fraction of the current motion (creep for 0 %).
    goal_q_rad: joint goal of the current motion, or None.
    stop_requested_s: controller time of the last stop request in force, or None.
    """

    t_s: float
    q_rad: FloatArray
    qd_rad_s: FloatArray
    T_base_tcp: FloatArray
    tcp_speed_m_s: float
    phase: Phase
    mode: MoveMode
    speed_fraction: float
    goal_q_rad: FloatArray | None
    stop_requested_s: float | None
    reduced_speed: bool
    external_mode: bool
    enabling: bool
    error_code: int
    error_message: str
    staged_speed_fraction: float
    staged_accel_fraction: float
    staged_mode: MoveMode

    @property
    def moving(self) -> bool:
        return bool(np.any(self.qd_rad_s != 0.0))


class MotionError(ValueError):
    """A goal the core cannot execute (unreachable, outside limits, not ready)."""

    def __init__(self, message: str, *, not_ready: bool = False) -> None:
        super().__init__(message)
        self.not_ready = not_ready


def ptp_limits(
    arm: kin.ArmModel,
    q_start: FloatArray,
    q_goal: FloatArray,
    speed_fraction: float,
    accel_fraction: float,
) -> tuple[FloatArray, FloatArray]:
    """Per-joint speed (rad/s) and acceleration (rad/s^2) limits of a synchronised PTP move.

    Thesis eq. 1: each joint's fastest rest-to-rest time ``t(n)`` at its own limits
    sets ``f(n) = t(n) / max_i t(i)``; slowing joint ``n`` down in time by
    ``f(n)`` gives speed ``f(n) v(n)`` and acceleration ``f(n)**2 a(n)``.
    Shapes (6,) in, two (6,) arrays out (0 for a joint that does not move).
    """
    v = speed_fraction * np.asarray(arm.max_joint_speed_rad_s, dtype=np.float64)
    a = accel_fraction * np.asarray(arm.max_joint_accel_rad_s2, dtype=np.float64)
    d = np.abs(q_goal - q_start)
    triangular = d < v * v / a
    t = np.where(triangular, 2.0 * np.sqrt(d / a), d / v + v / a)
    t_max = float(t.max())
    if t_max <= 0.0:
        return np.zeros(kin.N_AXES), np.zeros(kin.N_AXES)
    f = t / t_max
    return f * v, f * f * a


def _track(
    e: FloatArray,
    v: FloatArray,
    v_lim: FloatArray,
    a_lim: FloatArray,
    a_brake: FloatArray,
    dt: float,
) -> FloatArray:
    """New velocity of velocity/acceleration-limited trackers with position errors ``e``.

    Aims at the fastest speed from which the target is still reached braking at
    ``a_lim`` in steps of ``dt`` (the discrete form of ``sqrt(2 a |e|)``: braking by
    ``a dt`` per step from ``v`` covers ``v (v / (a dt) + 1) dt / 2``), never beyond
    ``|e| / dt``; speeding up is limited to ``a_lim``, slowing down to ``a_brake``.
    """
    adt = a_lim * dt
    reach = 0.5 * (np.sqrt(adt * adt + 8.0 * a_lim * np.abs(e)) - adt)
    mag = np.minimum(v_lim, np.minimum(reach, np.abs(e) / dt))
    v_des = np.sign(e) * mag
    dv = v_des - v
    speeding_up = np.abs(v_des) > np.abs(v)
    limit = np.where(speeding_up & (np.sign(v_des) * np.sign(v) >= 0), a_lim, a_brake) * dt
    return np.asarray(v + np.clip(dv, -limit, limit), dtype=np.float64)


@dataclass
class _Linear:
    q_path: FloatArray  # (N, 6)
    u_samples: FloatArray  # (N,)
    length_m: float
    angle_rad: float
    u: float
    u_dot: float
    v_u: float
    a_u: float

    def _segment(self, u: float) -> int:
        n = len(self.u_samples) - 1
        return min(n - 1, max(0, int(np.searchsorted(self.u_samples, u, side="right")) - 1))

    def q_at(self, u: float) -> FloatArray:
        """Joint angles (6,) rad at path fraction ``u``, linear between samples."""
        k = self._segment(u)
        u0, u1 = self.u_samples[k], self.u_samples[k + 1]
        w = min(1.0, max(0.0, (u - u0) / (u1 - u0)))
        return np.asarray(self.q_path[k] + w * (self.q_path[k + 1] - self.q_path[k]))

    def dq_du(self, u: float) -> FloatArray:
        """Joint change per path fraction (6,) on the segment holding ``u`` (samples uneven)."""
        k = self._segment(u)
        du = self.u_samples[k + 1] - self.u_samples[k]
        return np.asarray((self.q_path[k + 1] - self.q_path[k]) / du, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class GoalPlan:
    """A motion planned by :meth:`MotionCore.prepare_pose` / ``prepare_joints``, not started.

    ``t_s`` and ``q_from_rad`` (6,) rad are the core's time and joints it was planned
    from; :meth:`MotionCore.start` refuses it once either has changed.
    """

    mode: MoveMode
    speed_fraction: float
    accel_fraction: float
    q_goal_rad: FloatArray
    t_s: float
    q_from_rad: FloatArray
    v_lim: FloatArray
    a_lim: FloatArray
    a_brake: FloatArray
    linear: kin.LinearMotion | None = None
    length_m: float = 0.0
    angle_rad: float = 0.0
    u_dot: float = 0.0
    v_u: float = 0.0
    a_u: float = 0.0


class MotionCore:
    """The simulated robot controller's motion, steppable or clocked (module docstring).

    Parameters
    ----------
    arm: kinematic model; :func:`kinematics.default_arm` if None.
    config: motion parameters.
    clock: source of time for :meth:`update` (wall time if None).
    q0_rad: start joint angles, shape (6,), rad (a ready pose if None).

    All public methods are thread-safe.
    """

    READY_Q_RAD = (0.0, 0.3, -0.6, 0.0, 0.9, 0.0)

    def __init__(
        self,
        arm: kin.ArmModel | None = None,
        config: MotionConfig | None = None,
        clock: Clock | None = None,
        q0_rad: ArrayLike | None = None,
    ) -> None:
        self.arm = arm if arm is not None else kin.default_arm()
        self.config = config if config is not None else MotionConfig.from_robot()
        self.clock: Clock = clock if clock is not None else WallClock()
        self._lock = threading.RLock()
        self._t = self.clock.now()
        q0 = np.asarray(self.READY_Q_RAD if q0_rad is None else q0_rad, dtype=np.float64)
        if q0.shape != (kin.N_AXES,):
            raise ValueError(f"q0_rad must have shape (6,), got {q0.shape}")
        # Checked once here: the substeps use the kinematics' unchecked fast forms.
        if not np.all(np.isfinite(q0)):
            raise ValueError(f"q0_rad must be finite, got {q0}")
        self._q = q0.copy()
        self._qd = np.zeros(kin.N_AXES)
        self._vmax = np.asarray(self.arm.max_joint_speed_rad_s, dtype=np.float64)
        self._amax = np.asarray(self.arm.max_joint_accel_rad_s2, dtype=np.float64)
        self._lo = np.asarray(self.arm.joint_min_rad)
        self._hi = np.asarray(self.arm.joint_max_rad)
        self._phase: Phase = "IDLE"
        self._mode: MoveMode = "PTP"
        self._speed = 0.0
        self._goal_q: FloatArray | None = None
        self._v_lim = np.zeros(kin.N_AXES)
        self._a_lim = np.zeros(kin.N_AXES)
        self._a_brake = np.zeros(kin.N_AXES)
        self._linear: _Linear | None = None
        self._stop_at: float | None = None
        self._brake_rate: float | None = None  # fraction of the braking-start speed per second
        self._brake_qd0 = np.zeros(kin.N_AXES)
        self._brake_scale = 1.0
        self._staged_speed = 1.0
        self._staged_accel = 1.0
        self._staged_mode: MoveMode = "PTP"
        self._reduced = self.config.reduced_speed
        self._external = self.config.external_mode
        self._enabling = self.config.enabling
        self._error = ErrorState.NONE
        self._error_msg = ""
        self._state = self._snapshot()

    # ----------------------------------------------------------------- state

    @property
    def state(self) -> MotionState:
        """Latest snapshot (updated after every step)."""
        return self._state

    @property
    def tcp_cap_m_s(self) -> float:
        """The cap (m/s) at fraction 1: reduced-speed mode's 250 mm/s, else the maximum."""
        cap = self.config.max_tcp_speed_mm_s
        if self._reduced:
            cap = min(cap, self.config.reduced_tcp_speed_mm_s)
        return cap / 1000.0

    @property
    def point_cap_m_s(self) -> float:
        """The speed (m/s) no axis point of the arm exceeds in the current motion: the
        motion's speed fraction (at least the creep fraction) times the cap."""
        return self._speed * self.tcp_cap_m_s

    def _snapshot(self) -> MotionState:
        q = self._q.copy()
        qd = self._qd.copy()
        T_base_tcp, tcp_speed = kin._tcp_pose_and_speed(self.arm, q, qd)
        return MotionState(
            t_s=self._t,
            q_rad=q,
            qd_rad_s=qd,
            T_base_tcp=T_base_tcp,
            tcp_speed_m_s=tcp_speed,
            phase=self._phase,
            mode=self._mode,
            speed_fraction=self._speed,
            goal_q_rad=None if self._goal_q is None else self._goal_q.copy(),
            stop_requested_s=self._stop_at,
            reduced_speed=self._reduced,
            external_mode=self._external,
            enabling=self._enabling,
            error_code=self._error,
            error_message=self._error_msg,
            staged_speed_fraction=self._staged_speed,
            staged_accel_fraction=self._staged_accel,
            staged_mode=self._staged_mode,
        )

    # ----------------------------------------------------------------- staged parameters

    def stage(
        self,
        *,
        speed_fraction: float | None = None,
        accel_fraction: float | None = None,
        mode: MoveMode | None = None,
    ) -> None:
        """Stage motion parameters; they act from the next goal on (Thesis 4.5)."""
        with self._lock:
            if speed_fraction is not None:
                if not 0.0 <= speed_fraction <= 1.0:
                    raise ValueError(f"speed_fraction must be in [0, 1], got {speed_fraction}")
                self._staged_speed = float(speed_fraction)
            if accel_fraction is not None:
                if not 0.0 < accel_fraction <= 1.0:
                    raise ValueError(f"accel_fraction must be in (0, 1], got {accel_fraction}")
                self._staged_accel = float(accel_fraction)
            if mode is not None:
                if mode not in ("PTP", "LINEAR"):
                    raise ValueError(f"mode must be PTP or LINEAR, got {mode!r}")
                self._staged_mode = mode
            self._state = self._snapshot()

    # ----------------------------------------------------------------- goals

    def _check_ready(self) -> None:
        if not self._external:
            raise MotionError("robot is not in external mode (set it on the panel)", not_ready=True)
        if not self._enabling:
            raise MotionError("enabling button is not held (hold-to-run)", not_ready=True)

    def set_goal_pose(self, T_base_tcp: ArrayLike) -> None:
        """Start a motion to a TCP pose (4, 4, metres) with the staged parameters."""
        with self._lock:
            self.start(self.prepare_pose(T_base_tcp))

    def set_goal_joints(self, q_goal_rad: ArrayLike) -> None:
        """Start a motion to joint angles (6,) rad with the staged parameters.

        In LINEAR mode the TCP runs straight to the pose of those angles.
        """
        with self._lock:
            self.start(self.prepare_joints(q_goal_rad))

    def _params(
        self, speed_fraction: float | None, accel_fraction: float | None, mode: MoveMode | None
    ) -> tuple[float, float, MoveMode]:
        speed = self._staged_speed if speed_fraction is None else float(speed_fraction)
        accel = self._staged_accel if accel_fraction is None else float(accel_fraction)
        if not 0.0 <= speed <= 1.0 or not 0.0 < accel <= 1.0:
            raise ValueError(f"speed {speed} must be in [0, 1] and accel {accel} in (0, 1]")
        # Thesis 4.5: a speed of zero is the slowest speed that is not standstill.
        return max(speed, self.config.creep_fraction), accel, mode or self._staged_mode

    def prepare_pose(
        self,
        T_base_tcp: ArrayLike,
        *,
        speed_fraction: float | None = None,
        accel_fraction: float | None = None,
        mode: MoveMode | None = None,
    ) -> GoalPlan:
        """Plan a motion to a TCP pose (4, 4, metres) without starting it.

        Parameters default to the staged ones. Raises :class:`MotionError` when the
        goal cannot be executed; nothing changes in the core either way. The plan is
        valid until the core's time or joints change (:meth:`start` checks).
        """
        T = np.asarray(T_base_tcp, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_base_tcp must have shape (4, 4), got {T.shape}")
        with self._lock:
            speed, accel, mode_ = self._params(speed_fraction, accel_fraction, mode)
            self._check_ready()
            if mode_ == "LINEAR":
                return self._plan_linear(T, speed, accel)
            q_goal = kin.nearest_solution(self.arm, T, self._q)
            if q_goal is None:
                raise MotionError(
                    f"goal {np.round(T[:3, 3] * 1000, 1).tolist()} mm is unreachable "
                    "within the joint limits"
                )
            return self._plan_ptp(q_goal, speed, accel)

    def prepare_joints(
        self,
        q_goal_rad: ArrayLike,
        *,
        speed_fraction: float | None = None,
        accel_fraction: float | None = None,
        mode: MoveMode | None = None,
    ) -> GoalPlan:
        """Plan a motion to joint angles (6,) rad without starting it (see prepare_pose).

        In LINEAR mode the TCP runs straight to the pose of those angles; the path
        must end at those very angles (not another configuration of the pose).
        """
        q_goal = np.asarray(q_goal_rad, dtype=np.float64)
        if q_goal.shape != (kin.N_AXES,) or not np.all(np.isfinite(q_goal)):
            raise ValueError(f"q_goal_rad must be 6 finite angles, got {q_goal}")
        with self._lock:
            speed, accel, mode_ = self._params(speed_fraction, accel_fraction, mode)
            self._check_ready()
            outside = (q_goal < self._lo - 1e-9) | (q_goal > self._hi + 1e-9)
            if np.any(outside):
                axis = int(np.flatnonzero(outside)[0])
                limit = self._hi[axis] if q_goal[axis] > self._hi[axis] else self._lo[axis]
                raise MotionError(
                    f"goal joints {np.round(np.degrees(q_goal), 2).tolist()} deg outside the "
                    f"joint limits: axis {axis + 1} beyond {np.degrees(limit):+.0f} deg"
                )
            if mode_ == "LINEAR":
                plan = self._plan_linear(kin.forward(self.arm, q_goal), speed, accel)
                if np.max(np.abs(plan.q_goal_rad - q_goal)) > 1e-4:
                    raise MotionError(
                        "LINEAR goal rejected: the straight line from the current joints ends "
                        f"at {np.round(np.degrees(plan.q_goal_rad), 2).tolist()} deg, another "
                        "configuration of that pose than the goal joints; use PTP"
                    )
                return plan
            return self._plan_ptp(q_goal, speed, accel)

    def start(self, plan: GoalPlan) -> None:
        """Start a prepared motion; clears a stop in force (Thesis 4.5: a new goal moves again)."""
        with self._lock:
            if plan.t_s != self._t or not np.array_equal(plan.q_from_rad, self._q):
                raise MotionError("internal: the goal was planned for an earlier state")
            self._mode = plan.mode
            self._speed = plan.speed_fraction
            self._stop_at = None
            self._brake_rate = None
            self._phase = "MOVING"
            self._goal_q = plan.q_goal_rad.copy()
            self._v_lim, self._a_lim = plan.v_lim, plan.a_lim
            self._a_brake = plan.a_brake
            self._linear = None
            if plan.linear is not None:
                self._linear = _Linear(
                    q_path=plan.linear.q_path_rad,
                    u_samples=plan.linear.path_fraction,
                    length_m=plan.length_m,
                    angle_rad=plan.angle_rad,
                    u=0.0,
                    u_dot=plan.u_dot,
                    v_u=plan.v_u,
                    a_u=plan.a_u,
                )
            self._state = self._snapshot()

    def _plan_ptp(self, q_goal: FloatArray, speed: float, accel: float) -> GoalPlan:
        v_lim, a_lim = ptp_limits(self.arm, self._q, q_goal, speed, accel)
        return GoalPlan(
            mode="PTP",
            speed_fraction=speed,
            accel_fraction=accel,
            q_goal_rad=q_goal.copy(),
            t_s=self._t,
            q_from_rad=self._q.copy(),
            v_lim=v_lim,
            a_lim=a_lim,
            a_brake=np.maximum(a_lim, accel * self._amax),
        )

    def _plan_linear(self, T_goal: FloatArray, speed: float, accel: float) -> GoalPlan:
        cfg = self.config
        try:
            motion = kin.plan_linear(self.arm, self._q, T_goal, step_m=cfg.linear_step_m)
        except ValueError as exc:
            raise MotionError(f"LINEAR goal rejected: {exc}") from None
        T0 = kin.forward(self.arm, self._q)
        length = float(np.linalg.norm(T_goal[:3, 3] - T0[:3, 3]))
        r_rel = T0[:3, :3].T @ T_goal[:3, :3]
        angle = float(math.acos(max(-1.0, min(1.0, (np.trace(r_rel) - 1.0) / 2.0))))
        v_lin = speed * cfg.max_tcp_speed_mm_s / 1000.0
        w = speed * cfg.max_tcp_rot_speed_rad_s
        a_lin = accel * cfg.max_tcp_accel_m_s2
        a_rot = accel * cfg.max_tcp_rot_accel_rad_s2
        v_u = min(v_lin / length if length > 0 else math.inf, w / angle if angle > 0 else math.inf)
        a_u = min(
            a_lin / length if length > 0 else math.inf, a_rot / angle if angle > 0 else math.inf
        )
        # Carry the TCP's current speed along the new line into the new motion.
        u_dot = 0.0
        if length > 0 and np.any(self._qd):
            v_tcp = kin.jacobian(self.arm, self._q)[:3] @ self._qd
            direction = (T_goal[:3, 3] - T0[:3, 3]) / length
            u_dot = max(0.0, float(v_tcp @ direction)) / length
        q_goal = motion.q_path_rad[-1].copy()
        if not math.isfinite(v_u):  # zero-length move: already there
            plan = self._plan_ptp(q_goal, speed, accel)
            return replace(plan, mode="LINEAR", a_brake=np.maximum(plan.a_lim, self._amax))
        return GoalPlan(
            mode="LINEAR",
            speed_fraction=speed,
            accel_fraction=accel,
            q_goal_rad=q_goal,
            t_s=self._t,
            q_from_rad=self._q.copy(),
            v_lim=np.zeros(kin.N_AXES),
            a_lim=np.zeros(kin.N_AXES),
            a_brake=np.zeros(kin.N_AXES),
            linear=motion,
            length_m=length,
            angle_rad=angle,
            u_dot=u_dot,
            v_u=v_u,
            a_u=a_u,
        )

    # ----------------------------------------------------------------- stop and panel

    def stop(self, reason: str = "stop command") -> None:
        """Stop: brake on path after the reaction time; a new goal moves again (Thesis 4.5)."""
        with self._lock:
            if self._phase == "MOVING":
                log.info("stop at t=%.3f s: %s", self._t, reason)
                self._stop_at = self._t
                self._phase = "BRAKING"
            elif self._phase == "IDLE":
                self._stop_at = self._t
                self._phase = "STOPPED"
            self._state = self._snapshot()

    def _fault(self, code: int, message: str) -> None:
        self._error = code
        self._error_msg = message
        log.warning("controller error %d: %s", code, message)
        self.stop(message)

    def fault(self, code: int, message: str) -> None:
        """Latch an error and stop (watchdog, lost connection, ...)."""
        with self._lock:
            self._fault(code, message)

    def acknowledge_error(self) -> None:
        with self._lock:
            self._error = ErrorState.NONE
            self._error_msg = ""
            self._state = self._snapshot()

    def set_external_mode(self, on: bool) -> None:
        """Panel: external mode; switching it off mid-motion stops the robot (Thesis 3.5)."""
        with self._lock:
            self._external = bool(on)
            if not on and self._phase == "MOVING":
                self._fault(ErrorState.EXTERNAL_MODE_OFF, "external mode switched off")
            self._state = self._snapshot()

    def set_enabling(self, held: bool) -> None:
        """Panel: hold-to-run button; releasing it stops the robot (Thesis 3.6)."""
        with self._lock:
            self._enabling = bool(held)
            if not held and self._phase == "MOVING":
                self._fault(ErrorState.ENABLING_RELEASED, "enabling button released")
            self._state = self._snapshot()

    def set_reduced_speed(self, on: bool) -> None:
        """Controller setting: the 250 mm/s reduced-speed mode (Thesis 3.3); acts at once."""
        with self._lock:
            self._reduced = bool(on)
            self._state = self._snapshot()

    # ----------------------------------------------------------------- time

    def update(self) -> MotionState:
        """Integrate up to the clock's now; returns the new state."""
        return self.sync(self.clock.now())

    def sync(self, t_s: float) -> MotionState:
        """Integrate up to controller time ``t_s`` (no-op if it is not later)."""
        with self._lock:
            if t_s > self._t:
                self._integrate(t_s - self._t)
            return self._state

    def step(self, dt_s: float) -> MotionState:
        """Integrate ``dt_s`` seconds (lock-step simulation); returns the new state."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        with self._lock:
            self._integrate(dt_s)
            return self._state

    def _integrate(self, duration_s: float) -> None:
        n = max(1, math.ceil(duration_s / self.config.substep_s - 1e-9))
        dt = duration_s / n
        for _ in range(n):
            self._substep(dt)
        self._state = self._snapshot()

    def _substep(self, dt: float) -> None:
        t_end = self._t + dt
        if self._stop_at is not None and self._phase == "BRAKING":
            brake_start = self._stop_at + self.config.stop_reaction_s
            if t_end <= brake_start:
                self._advance_motion(dt)
            else:
                pre = max(0.0, brake_start - self._t)
                if pre > 0:
                    self._advance_motion(pre)
                self._brake(dt - pre)
        elif self._phase == "MOVING":
            self._advance_motion(dt)
        self._t = t_end

    def _cap(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        # Every substep passes here: the unchecked speed (q, qd are the core's own state).
        speed = kin._axis_point_speed(self.arm, q, qd)
        cap = self.point_cap_m_s
        if speed > cap:
            return np.asarray(qd * (cap / speed), dtype=np.float64)
        return qd

    def _advance_motion(self, dt: float) -> None:
        if dt <= 0 or self._goal_q is None:
            return
        if self._linear is not None:
            self._advance_linear(dt)
        else:
            self._advance_ptp(dt)

    def _advance_ptp(self, dt: float) -> None:
        assert self._goal_q is not None
        e = self._goal_q - self._q
        qd = _track(e, self._qd, self._v_lim, self._a_lim, self._a_brake, dt)
        qd = self._cap(self._q + qd * dt, qd)
        q = self._q + qd * dt
        overshoot = np.sign(self._goal_q - q) * np.sign(e) < 0
        q = np.where(overshoot, self._goal_q, q)
        qd = np.where(overshoot | (np.abs(self._goal_q - q) < 1e-12), 0.0, qd)
        self._q = np.clip(q, self._lo, self._hi)
        self._qd = qd
        if np.all(np.abs(self._goal_q - self._q) < 1e-9) and not np.any(qd):
            self._q = self._goal_q.copy()
            self._arrive()

    def _advance_linear(self, dt: float) -> None:
        lin = self._linear
        assert lin is not None
        dq_du = lin.dq_du(lin.u)
        with np.errstate(divide="ignore"):
            joint_u = float(np.min(np.where(dq_du != 0, self._vmax / np.abs(dq_du), math.inf)))
        cap_u = self.point_cap_m_s / lin.length_m if lin.length_m > 0 else math.inf
        v_u = min(lin.v_u, joint_u, cap_u)
        e = np.array([1.0 - lin.u])
        u_dot = _track(
            e,
            np.array([lin.u_dot]),
            np.array([v_u]),
            np.array([lin.a_u]),
            np.array([lin.a_u]),
            dt,
        )[0]
        # Joint speeds along the path tangent; the cap is checked where the step ends.
        u_new = min(1.0, lin.u + u_dot * dt)
        speed = kin._axis_point_speed(self.arm, lin.q_at(u_new), lin.dq_du(u_new) * u_dot)
        if speed > self.point_cap_m_s:
            u_dot *= self.point_cap_m_s / speed
        u = lin.u + u_dot * dt
        if u >= 1.0 - 1e-12:
            u, u_dot = 1.0, 0.0
        self._qd = lin.dq_du(u) * u_dot
        self._q = lin.q_at(u)
        lin.u, lin.u_dot = u, u_dot
        if u >= 1.0:
            self._arrive()

    def _arrive(self) -> None:
        self._qd = np.zeros(kin.N_AXES)
        # A goal reached during the stop reaction time still leaves the stop in force.
        self._phase = "IDLE" if self._stop_at is None else "STOPPED"
        self._goal_q = None
        self._linear = None

    def _brake(self, dt: float) -> None:
        if dt <= 0:
            return
        if self._brake_rate is None:
            # Braking starts: all joints ramp down together so the TCP stays on path.
            qd0 = self._qd.copy()
            t_joint = float(np.max(np.abs(qd0) / self._vmax)) * self.config.stop_time_s
            v_tcp = kin._tcp_speed(self.arm, self._q, qd0)
            t_dist = 2.0 * self.config.stop_distance_mm / 1000.0 / v_tcp if v_tcp > 0 else math.inf
            t_brake = min(t_joint, t_dist)
            self._brake_qd0 = qd0
            self._brake_scale = 1.0
            self._brake_rate = 1.0 / t_brake if t_brake > 0 else math.inf
        scale = max(0.0, self._brake_scale - self._brake_rate * dt)
        # Exact integral of the linear ramp over the step.
        self._q = np.clip(
            self._q + self._brake_qd0 * 0.5 * (self._brake_scale + scale) * dt, self._lo, self._hi
        )
        self._brake_scale = scale
        self._qd = self._brake_qd0 * scale
        if scale <= 0.0:
            self._qd = np.zeros(kin.N_AXES)
            self._phase = "STOPPED"
            self._goal_q = None
            self._linear = None

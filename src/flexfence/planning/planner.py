"""The path planning control: one :class:`Command` per perception result (Thesis 4.4).

:class:`Planner` is the thesis's path planning control thread without the thread:
the runtime calls :meth:`Planner.step` with each perception result and the
robot state at that frame's capture time. Pure computation and small state (the
work routine's goal index, the contact latch, the speed-up hold); no I/O.

Modes (``config.planning.mode``):

* ``off`` -- the work routine at full speed, no monitoring (a baseline).
* ``static-zones`` -- fixed warning and protective fields (Thesis 2.1) for what is seen,
  and the separation monitoring of ``ssm`` for space no camera monitors.
* ``speed`` -- the thesis's pixel ramp (Thesis 5.4).
* ``ssm`` -- metric speed and separation monitoring (ISO/TS 15066 5.5.4).
* ``evasion`` -- the evasion path (Thesis 5.5), full speed.
* ``combined`` -- the evasion path with ``ssm`` as the safety function with the
  last word (Thesis 7.1): the lower speed wins, a stop always wins.

In every mode but ``off``: a contact with the moving robot latches a stop until
:meth:`Planner.reset_contact` (Thesis 4.4.3), a person touching the stopped robot keeps
it stopped while within the protective separation (:mod:`flexfence.planning.latch`);
a missing result, a stale one, a missing robot state or one not at the frame's
capture time stop the robot; slowing and stopping act on the first cycle that asks,
speeding up waits until the demand has been higher for ``clear_time_s``. Mode ``off``
monitors nothing and latches nothing: it is the baseline of the figures.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CameraConfig, CellConfig
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.planning.command import Command
from flexfence.planning.evasion import BorderlineProjector, EvasionPlan, plan_evasion
from flexfence.planning.inputs import PerceptionView
from flexfence.planning.latch import ContactLatch
from flexfence.planning.link_speed import SpeedModel, capsule_end_velocities, speed_towards
from flexfence.planning.routine import WorkRoutine, goal_distance_m
from flexfence.planning.speed import pixel_speed_fraction
from flexfence.planning.ssm import (
    SsmParameters,
    StoppingEnvelope,
    max_robot_speed_m_s,
    protective_separation_m,
    stopping_distance_m,
    stopping_envelope,
)
from flexfence.planning.zones import zone_speed
from flexfence.robot import kinematics
from flexfence.robot.motion import MotionConfig
from flexfence.robot.state import MoveMode, RobotState

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

_NEEDS_CALIBRATION = frozenset({"static-zones", "ssm", "evasion", "combined"})

#: Capsules of fixed parts (the base): no moving hazard (ISO/TS 15066 5.5.4.2.3).
_FIXED = frozenset({"base"})
_MOVING = tuple(k for k, name in enumerate(kinematics.CAPSULE_NAMES) if name not in _FIXED)


def cell_reaction_time_s(config: CellConfig) -> float:
    """T_r (s) of the cell (``planning.reaction_time_ms``, or derived: its description).

    >>> round(cell_reaction_time_s(CellConfig()), 3)
    0.23
    """
    pc = config.planning
    if pc.reaction_time_ms is not None:
        return pc.reaction_time_ms / 1000.0
    camera = config.cameras[0]
    period = 1.0 / camera.frame_rate_hz
    latency = camera.timing.latency_s if camera.timing.latency_s is not None else period
    return (
        period
        + latency
        + pc.processing_allowance_ms / 1000.0
        + config.robot.stop_reaction_ms / 1000.0
    )


@dataclass(frozen=True)
class _Demand:
    """One cycle's wish: speed fraction (0 = stop), why, and the figures."""

    t_s: float
    fraction: float
    reason: str
    numbers: Mapping[str, float] = field(default_factory=dict)


def _camera_model(config: CameraConfig) -> CameraModel:
    # The same pinhole model as sim.camera.camera_model_from_config; planning may not import sim.
    if config.intrinsics is not None:
        fx, fy, cx, cy = config.intrinsics
        return CameraModel(config.width_px, config.height_px, fx, fy, cx, cy, config.id)
    return CameraModel.from_fov(config.width_px, config.height_px, *config.fov_deg, config.id)


def _pose_reachable(
    arm: kinematics.ArmModel, T: FloatArray, tool_offset_m: FloatArray | None = None
) -> bool:
    """Cheap reach test (the analytic inverse's own condition, right arm): wrist centre
    within the arm's annulus and axis 1 within its limits. Exact enough for a sub-goal.

    ``tool_offset_m``: ``arm.tool_offset_m`` as a float64 (3,) array, when the caller keeps one.
    """
    R = T[:3, :3]
    offset = np.asarray(arm.tool_offset_m) if tool_offset_m is None else tool_offset_m
    px, py, pz = (T[:3, 3] - R @ offset - arm.dh_d_m[5] * R[:, 2]).tolist()
    a1, a2, a3 = arm.dh_a_m[:3]
    link = math.hypot(a3, arm.dh_d_m[3])
    s = math.hypot(px, py) - a1
    h = pz - arm.dh_d_m[0]
    reach = math.hypot(s, h)
    q1 = math.atan2(py, px)
    return (
        abs(a2 - link) <= reach <= a2 + link and arm.joint_min_rad[0] <= q1 <= arm.joint_max_rad[0]
    )


class Planner:
    """Path planning control (Thesis 4.4), one :meth:`step` per perception result.

    Parameters
    ----------
    config:
        The cell config; ``config.planning`` holds the planner's settings, the robot
        section the braking model, the first camera the pinhole model.
    calibration:
        The camera-to-robot calibration (Thesis 5.5.2). Every mode but ``off`` and
        ``speed`` needs it; without it they stop with the reason.
    arm:
        The arm model (reach checks); the default arm when None.
    camera:
        The camera model of the borderline's pixels; built from ``config.cameras[0]``
        when None.
    routine:
        The work routine; when None, ``config.planning.goals_mm`` with
        ``goal_tolerance_mm`` (a scenario's joint routine:
        :meth:`WorkRoutine.from_joint_waypoints`).

    Attributes
    ----------
    latch: the contact latch (:class:`~flexfence.planning.latch.ContactLatch`).
    latched: a contact stop is in force until :meth:`reset_contact`.
    latch_reason: why it latched or holds, or why the last reset was refused.
    stopping_envelope: the TCP's stopping envelope of the last cycle with a robot state.
    last_plan: the last evasion plan (for the dashboard), or None.
    routine: the work routine (its ``index`` is the active goal).
    goals_relocated: goals reached on the safety borderline instead (Thesis 5.5.5).
    """

    def __init__(
        self,
        config: CellConfig,
        calibration: CalibrationRecord | None = None,
        *,
        arm: kinematics.ArmModel | None = None,
        camera: CameraModel | None = None,
        routine: WorkRoutine | None = None,
    ) -> None:
        self.config = config
        pc = config.planning
        self.mode = pc.mode
        self.arm = arm or kinematics.default_arm()
        self.routine = routine or WorkRoutine.from_positions_mm(pc.goals_mm, pc.goal_tolerance_mm)
        self._unreachable = frozenset(self.routine.unreachable(self.arm))
        self._tool_offset_m = np.asarray(self.arm.tool_offset_m, dtype=np.float64)
        self.camera = camera or _camera_model(config.cameras[0])
        self.calibration = calibration
        self._calibration_problem: str | None = "calibration missing"
        residual_m = 0.0
        self._projector: BorderlineProjector | None = None
        self._camera_height_m = math.nan  # the projector's origin z, read once
        if calibration is not None:
            try:
                if (calibration.height_px, calibration.width_px) != self.camera.shape:
                    raise ValueError(
                        f"calibrated at {calibration.width_px}x{calibration.height_px} px, "
                        f"camera is {self.camera.width_px}x{self.camera.height_px} px"
                    )
                fit = calibration.fit
                T = np.asarray(fit.T_robot_camera, dtype=np.float64)
                residual_m = float(np.max(fit.residuals_m))
                if not np.all(np.isfinite(T)) or not math.isfinite(residual_m):
                    raise ValueError("transform or residual not finite")
                self._projector = BorderlineProjector(self.camera.unit_rays @ T[:3, :3].T, T[:3, 3])
                self._camera_height_m = float(self._projector.origin_m[2])
                self._calibration_problem = None
            except Exception as exc:  # any fault of the file is a stop with its reason
                self._calibration_problem = f"calibration unusable: {exc}"
                log.warning("%s", self._calibration_problem)
        motion = MotionConfig.from_robot(config.robot)
        if pc.sensor_uncertainty_mm is not None:
            z_d = pc.sensor_uncertainty_mm / 1000.0
        else:
            cam = config.cameras[0]
            z_d = cam.noise.distance_error_fraction * cam.position_m[2]
        self.params = SsmParameters(
            reaction_time_s=cell_reaction_time_s(config),
            stop_time_s=motion.stop_time_s,
            stop_distance_max_m=motion.stop_distance_mm / 1000.0,
            intrusion_m=pc.intrusion_distance_mm / 1000.0,
            z_d_m=z_d,
            z_r_m=residual_m + pc.robot_uncertainty_mm / 1000.0,
            human_speed_m_s=pc.human_speed_mm_s / 1000.0,
            human_speed_near_m_s=pc.human_speed_near_mm_s / 1000.0,
            near_separation_m=pc.near_separation_mm / 1000.0,
        )
        self.speed_model = SpeedModel.from_motion(motion, pc.full_speed_tcp_mm_s)
        self.full_speed_m_s = self.speed_model.tcp_cap_m_s
        self.latch = ContactLatch(pc.contact_latch)
        self.goals_relocated = 0
        self.routine_problem: str | None = None
        if self.mode in ("evasion", "combined") and self._projector is not None:
            self.routine_problem = self._goals_beyond_margin(calibration)
            if self.routine_problem is not None:
                log.warning("%s", self.routine_problem)
        self.stopping_envelope: StoppingEnvelope | None = None
        self.last_plan: EvasionPlan | None = None
        self._held: _Demand | None = None
        self._rising: tuple[float, _Demand] | None = None

    # ------------------------------------------------------------------ operator

    @property
    def latched(self) -> bool:
        """A contact with the moving robot is latched until :meth:`reset_contact`."""
        return self.latch.latched

    @property
    def latch_reason(self) -> str:
        """Why the latch holds, or why the last reset was refused ("" when neither)."""
        return self.latch.refusal or self.latch.reason

    def reset_contact(self, result: PerceptionView | None) -> bool:
        """Operator reset after inspecting the cell (Thesis 4.4.3, Machinery Directive 1.2.3).

        Refused (False, the reason in :attr:`latch_reason`) without a current result
        or while the result still shows a contact. Accepted resets still wait
        ``clear_time_s`` before the robot speeds up.
        """
        return self.latch.reset(result)

    # ------------------------------------------------------------------ cycle

    def step(
        self, result: PerceptionView | None, state: RobotState | None, now_s: float
    ) -> Command:
        """One planning cycle: the command for ``result`` with the robot ``state`` at its time.

        Never raises on the situation it is given: every fault is a stop with its reason.
        """
        try:
            command = self._step(result, state, now_s)
        except Exception as exc:  # a safety function answers a fault with a stop
            log.exception("planner fault")
            command = self._emit(now_s, _Demand(now_s, 0.0, f"planner fault: {exc}"), None, "PTP")
        return command

    def _step(
        self, result: PerceptionView | None, state: RobotState | None, now_s: float
    ) -> Command:
        pc = self.config.planning
        if state is not None:
            self.stopping_envelope = stopping_envelope(
                state.T_base_tcp[:3, 3], state.tcp_velocity_m_s, self.params
            )
        if self.mode == "off":
            if state is None:
                return Command.stop_with("no robot state for the frame's capture time")
            goal = self.routine.update(state.T_base_tcp[:3, 3])
            return Command(goal=goal, speed_fraction=1.0, mode="PTP", reason="planning off")

        held = self.latch.update(result, state, self._separation_clear(result))
        if held is not None:
            return self._emit(now_s, _Demand(now_s, 0.0, held), None, "PTP")
        problem = self._input_problem(result, state, now_s)
        if problem is not None:
            return self._emit(now_s, _Demand(now_s, 0.0, problem), None, "PTP")
        assert result is not None and state is not None
        tcp = state.T_base_tcp[:3, 3]
        goal = self.routine.update(tcp)
        if self.routine.index in self._unreachable:
            p = goal[:3, 3] * 1000.0
            return self._emit(
                now_s,
                _Demand(
                    now_s,
                    0.0,
                    f"goal {self.routine.index} at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm "
                    "is unreachable",
                ),
                None,
                "PTP",
            )
        move: MoveMode = "PTP"
        demands: list[_Demand] = []
        mode = self.mode
        if mode in ("evasion", "combined"):
            chosen, move, demand = self._evasion(result, state, goal, now_s)
            if chosen is not None:
                goal = chosen
            demands.append(demand)
        if mode in ("ssm", "combined"):
            demands.append(self._ssm(result, state, goal, move, now_s))
        if mode == "speed":
            px = result.distance_px
            if px is None:
                demands.append(_Demand(now_s, 0.0, "pixel distance not computed (stage off)"))
            else:
                f = pixel_speed_fraction(float(px), pc.speed_full_at_px, pc.speed_zero_at_px)
                words = "no object" if math.isnan(px) else f"pixel distance {px:.0f} px"
                demands.append(_Demand(now_s, f, words, {"distance_px": float(px)}))
        if mode == "static-zones":
            # The fields judge what is seen; a person hidden where no camera looks is in no
            # field, so the moving links' separation (which counts that space) still
            # applies, as in ``ssm``.
            demands.append(self._ssm(result, state, goal, move, now_s, seen_by_zones=True))
            zone = zone_speed(
                result.object_points_m,
                protective_m=pc.protective_field_mm / 1000.0,
                warning_m=pc.warning_field_mm / 1000.0,
                warning_fraction=pc.warning_speed_fraction,
            )
            demands.append(
                _Demand(
                    now_s,
                    zone.fraction,
                    f"static zones: {zone.field}",
                    {"nearest_m": zone.nearest_m},
                )
            )
        # Combined precedence: the lowest fraction wins; a stop (0) is the lowest. The
        # command carries the figures of every part.
        demand = min(demands, key=lambda d: d.fraction)
        if len(demands) > 1:
            numbers: dict[str, float] = {}
            for d in demands:
                numbers.update(d.numbers)
            demand = _Demand(demand.t_s, demand.fraction, demand.reason, numbers)
        return self._emit(now_s, demand, goal, move)

    def _goals_beyond_margin(self, calibration: CalibrationRecord | None) -> str | None:
        """Why the routine cannot be worked in an empty cell: a goal lies beyond the safety
        borderline of the empty view (the view's edge shrunk by the dynamic margin at full
        speed, Thesis 5.5.5, 7.2), or None. Such a goal would be moved inwards for ever and
        a TCP there stops the robot, so the config is refused with the figures."""
        assert self._projector is not None
        if calibration is None or self.config.planning.safety_margin_mm is not None:
            return None
        from flexfence.perception.reachable import ReachableSpace

        centre = (round(calibration.base_centre_rc[0]), round(calibration.base_centre_rc[1]))
        try:
            border_rc = ReachableSpace(self.camera.shape, centre).borderline(
                np.zeros(self.camera.shape, bool)
            )
        except ValueError:
            return None  # the base outside the view: the evasion stops with its own reason
        rest = RobotState(t_s=0.0, q_rad=np.zeros(6), T_base_tcp=np.eye(4))
        margin = self.safety_margin_m(rest)
        for i, goal in enumerate(self.routine.goals):
            height = float(goal[2, 3])
            if self._camera_height_m <= height:
                continue
            border = self._projector.at_height(border_rc, height)
            plan = plan_evasion(goal[:2, 3], goal[:2, 3], border, margin_m=margin)
            if plan.status == "blocked" or plan.relocated:
                p = goal[:3, 3] * 1000.0
                return (
                    f"goal {i} at ({p[0]:.0f}, {p[1]:.0f}, {p[2]:.0f}) mm lies beyond the safety "
                    f"borderline of the empty view: the safety margin at the full "
                    f"{self.full_speed_m_s * 1000:.0f} mm/s is {margin * 1000:.0f} mm (thesis "
                    "5.5.5); lower planning.full_speed_tcp_mm_s or the robot's speed, move the "
                    "goal inwards, or set planning.safety_margin_mm"
                )
        return None

    def _input_problem(
        self, result: PerceptionView | None, state: RobotState | None, now_s: float
    ) -> str | None:
        cfg = self.config
        if self.routine_problem is not None:
            return self.routine_problem
        if result is None:
            return "no perception result"
        age = now_s - result.timestamp
        if not math.isfinite(age) or age > cfg.perception.max_frame_age_s:
            return f"perception result stale ({age * 1000:.0f} ms old)"
        if state is None:
            return "no robot state for the frame's capture time"
        skew = abs(state.t_s - result.timestamp)
        if not skew * 1000.0 <= cfg.planning.max_state_skew_ms:
            return f"robot state {skew * 1000:.0f} ms from the frame's capture time"
        if not np.isfinite(state.T_base_tcp).all():
            return "robot state has no finite TCP pose"
        if self.mode in _NEEDS_CALIBRATION and self._calibration_problem is not None:
            return self._calibration_problem
        return None

    # ------------------------------------------------------------------ hysteresis

    def _emit(
        self, now_s: float, demand: _Demand, goal: FloatArray | None, mode: MoveMode
    ) -> Command:
        """Apply the speed-up hold and build the command.

        A demand at or below the held fraction acts at once. A higher one is held
        back until demands above the held fraction have come for ``clear_time_s``;
        then the lowest of them is taken.
        """
        clear_time = self.config.planning.clear_time_s
        held = self._held
        if held is None or demand.fraction <= held.fraction:
            self._held = held = demand
            self._rising = None
        else:
            rising = self._rising
            if rising is None:
                self._rising = rising = (now_s, demand)
            elif demand.fraction < rising[1].fraction:
                self._rising = rising = (rising[0], demand)
            if now_s - rising[0] >= clear_time:
                self._held = held = rising[1]
                self._rising = None
        if held is demand:
            reason, numbers = demand.reason, demand.numbers
        else:
            since = self._rising[0] if self._rising is not None else now_s
            wait = max(0.0, clear_time - (now_s - since))
            reason = f"holding {held.fraction:.0%} for {wait:.2f} s more: {held.reason}"
            numbers = held.numbers
        if held.fraction <= 0.0 or goal is None:
            return Command.stop_with(reason, **numbers)
        return Command(
            goal=goal,
            speed_fraction=min(1.0, held.fraction),
            mode=mode,
            reason=reason,
            numbers=numbers,
        )

    # ------------------------------------------------------------------ parts

    def safety_margin_m(self, state: RobotState) -> float:
        """Safety margin (m) of the evasion path (Thesis 5.5.5, 7.2).

        Configured, or dynamic: tool radius + uncertainties + the distance the TCP covers
        in the reaction time and while braking at the speed it may move at (the larger
        of its measured speed and the full-speed bound). Not the last commanded speed:
        a margin that shrank while the robot stands would let it start, grow again and
        stop it, over and over.
        """
        pc = self.config.planning
        if pc.safety_margin_mm is not None:
            return pc.safety_margin_mm / 1000.0
        v = max(state.tcp_speed_m_s, self.full_speed_m_s)
        p = self.params
        return (
            pc.tool_radius_mm / 1000.0
            + p.z_d_m
            + p.z_r_m
            + v * p.reaction_time_s
            + stopping_distance_m(v, p)
        )

    def _evasion(
        self,
        result: PerceptionView,
        state: RobotState,
        goal: FloatArray,
        now_s: float,
        skipped: int = 0,
    ) -> tuple[FloatArray | None, MoveMode, _Demand]:
        pc = self.config.planning
        if result.borderline is None:
            return None, "PTP", _Demand(now_s, 0.0, "no borderline (reachable-space stage off)")
        projector = self._projector
        assert projector is not None
        tcp = state.T_base_tcp[:3, 3]
        height = float(tcp[2])
        if self._camera_height_m <= height:
            return None, "PTP", _Demand(now_s, 0.0, "camera not above the TCP: no borderline")
        border = projector.at_height(result.borderline, height)
        margin = self.safety_margin_m(state)
        plan = plan_evasion(
            tcp[:2],
            goal[:2, 3],
            border,
            margin_m=margin,
            min_reach_m=pc.min_reach_mm / 1000.0,
            tcp_tolerance_m=pc.subgoal_tolerance_mm / 1000.0,
        )
        self.last_plan = plan
        numbers = {"safety_margin_m": margin}
        if plan.status == "blocked":
            return None, "PTP", _Demand(now_s, 0.0, plan.reason, numbers)
        if plan.status == "direct":
            target = goal
            if plan.relocated:
                target = goal.copy()
                target[:2, 3] = plan.goal_xy_m
                near = goal_distance_m(tcp, target[:3, 3]) < self.routine.tolerance_m
                if near and skipped < len(self.routine.goals) - 1:
                    # As near the goal as the safety borderline allows: the routine goes on
                    # (it would otherwise wait there for ever, at full speed and no stop).
                    log.info(
                        "goal %d reached on the safety borderline, %.0f mm short of it",
                        self.routine.index,
                        goal_distance_m(goal[:3, 3], target[:3, 3]) * 1000.0,
                    )
                    self.goals_relocated += 1
                    goal = self.routine.advance()
                    return self._evasion(result, state, goal, now_s, skipped + 1)
            reason = "goal relocated onto the safety borderline" if plan.relocated else plan.reason
            if not _pose_reachable(self.arm, target, self._tool_offset_m):
                return None, "PTP", _Demand(now_s, 0.0, "relocated goal unreachable", numbers)
            if not plan.ptp_free:  # the PTP arc would cut the borderline: go straight
                return target, "LINEAR", _Demand(now_s, 1.0, reason + ", LINEAR", numbers)
            return target, "PTP", _Demand(now_s, 1.0, reason, numbers)
        # Evade: the first path point farther than the sub-goal tolerance, in LINEAR.
        tolerance = pc.subgoal_tolerance_mm / 1000.0
        path = plan.path_xy_m
        offsets = path - tcp[:2]
        far = (np.hypot(offsets[:, 0], offsets[:, 1]) > tolerance).nonzero()[0]
        k = int(far[0]) if len(far) else len(path) - 1
        target = goal.copy()
        target[:2, 3] = path[k]
        if k < len(path) - 1:
            target[2, 3] = height  # sub-goals stay at the height the path was planned at
        if not _pose_reachable(self.arm, target, self._tool_offset_m):
            return None, "PTP", _Demand(now_s, 0.0, "evasion sub-goal unreachable", numbers)
        numbers["subgoals"] = float(len(path) - k - 1)
        return target, "LINEAR", _Demand(now_s, 1.0, plan.reason, numbers)

    def _separation_clear(self, result: PerceptionView | None) -> bool:
        """Nobody within the protective separation at rest of the moving links."""
        if result is None or result.model_mismatch:
            return False
        separation = float(result.separation_m)
        if math.isnan(separation):
            return not len(result.object_points_m)
        p = self.params
        return separation >= protective_separation_m(0.0, p, p.human_speed_at(separation))

    def _ssm(
        self,
        result: PerceptionView,
        state: RobotState,
        goal: FloatArray,
        move: MoveMode,
        now_s: float,
        seen_by_zones: bool = False,
    ) -> _Demand:
        """Speed and separation monitoring per link (ISO/TS 15066 5.5.4.2.3).

        For every moving link k with separation d_k: the largest speed towards the
        person that keeps S_p(v) <= d_k. The controller holds every axis point of the
        arm within the speed fraction times its cap (:mod:`flexfence.planning.link_speed`),
        so the fraction is the smallest allowance over the links divided by the cap. A
        stop only where even a robot at rest is too close (S_p(0) > d_k), or where the
        creep speed would be too fast. ``goal`` and ``move`` (the commanded motion) do not
        change the bound: it holds for any motion. ``seen_by_zones``: the static fields
        judge the seen objects (mode ``static-zones``), so objects without a separation
        are no reason to stop here.
        """
        del goal, move
        if result.model_mismatch:
            return _Demand(now_s, 0.0, "robot model mismatch: the separation is unreliable")
        separation = float(result.separation_m)
        links = np.asarray(result.link_separation_m, np.float64)
        if math.isnan(separation) and not np.isfinite(links[list(_MOVING)]).any():
            if len(result.object_points_m) and not seen_by_zones:
                return _Demand(now_s, 0.0, "objects seen but no separation measured")
            return _Demand(now_s, 1.0, "no object")
        p = self.params
        binding: tuple[int, float, float] | None = None  # k, d, allowed
        for k in _MOVING:
            d = float(links[k])
            if not math.isfinite(d):
                continue
            v_h = p.human_speed_at(d)
            allowed = max_robot_speed_m_s(d, p, v_h)
            if allowed < 0.0:
                s_p = protective_separation_m(0.0, p, v_h)
                return _Demand(
                    now_s,
                    0.0,
                    f"{kinematics.CAPSULE_NAMES[k]} separation {d:.3f} m below S_p {s_p:.3f} m "
                    "at rest",
                    {"separation_m": separation, "link_separation_m": d, "s_p_m": s_p},
                )
            if binding is None or allowed < binding[2]:
                binding = (k, d, allowed)
        if binding is None:
            return _Demand(now_s, 1.0, "no object")
        k, d, allowed = binding
        name = kinematics.CAPSULE_NAMES[k]
        fraction = self.speed_model.fraction_for(allowed)
        v_now = self._speed_towards(state, k, result)  # for the figures
        v_h = p.human_speed_at(d)
        numbers = {
            "separation_m": separation,
            "link_separation_m": d,
            "s_p_m": protective_separation_m(v_now, p, v_h),
            "speed_towards_m_s": v_now,
            "allowed_speed_m_s": allowed,
        }
        if fraction is None:
            return _Demand(
                now_s,
                0.0,
                f"{name} separation {d:.3f} m: even the creep speed is too fast",
                numbers,
            )
        s_p0 = protective_separation_m(0.0, p, v_h)
        return _Demand(
            now_s,
            fraction,
            f"{name} separation {d:.3f} m, S_p at rest {s_p0:.3f} m: {allowed:.3f} m/s allowed",
            numbers,
        )

    def _speed_towards(self, state: RobotState, k: int, result: PerceptionView) -> float:
        """Speed (m/s) of link ``k``'s axis ends towards its nearest object now."""
        line = np.asarray(result.link_object_point_m[k], np.float64) - np.asarray(
            result.link_robot_point_m[k], np.float64
        )
        length = float(np.linalg.norm(line))
        direction = line / length if math.isfinite(length) and length > 1e-9 else None
        ends = capsule_end_velocities(self.arm, state.q_rad, state.qd_rad_s)[k]
        return speed_towards(ends, direction)

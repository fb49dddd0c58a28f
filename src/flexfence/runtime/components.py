"""Building the parts the runtime wires: perception, planner, background, calibration.

* :func:`build_perception` -- the perception pipeline for a camera, its background and
  calibration (the thesis method's virtual base comes from the calibration's base circle).
* :func:`perceiving_cameras`, :func:`build_cell_perception` -- which of the cell's cameras
  perception uses (every one with the ``model`` method, the first with the thesis's),
  and their pipelines fused (:class:`~flexfence.perception.fusion.CameraFusion`).
* :func:`work_routine`, :func:`make_planner` -- the routine the robot works, and the planner
  of ``flexfence.planning.planner`` in the given mode driving it.
* :func:`acquire_background_sim` -- a background of the simulated cell with nobody in it,
  the robot working with its model's pixels left out (given a calibration), or parked
  upright over its base (Thesis 4.3.2: the cell free of dynamic objects).
* :func:`acquire_calibration_sim` -- the automated calibration (Thesis 7.2) of a camera of
  the simulated cell, as ``flexfence run`` makes it, computed once per cell and seed.
* :func:`truth_calibration` -- the simulation's exact camera-to-robot calibration;
  :func:`configured_calibration` the configured mount's.
* :func:`cell_calibrations` -- every perceiving camera's calibration for a simulated run:
  given, acquired (the default), or exact.
* :func:`config_problems` -- what makes a valid config unworkable (``config check``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from flexfence.calibration import base_circle_px
from flexfence.calibration.simulated import calibrate_simulated_cell
from flexfence.config import CellConfig
from flexfence.errors import ConfigError
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.transforms import apply_transform, invert_transform
from flexfence.perception.background import Background, BackgroundBuilder
from flexfence.perception.fusion import OTHER_CAMERA_STAGES, CameraFusion
from flexfence.perception.monitored import CellVolume, MonitoredSpace
from flexfence.perception.pipeline import PerceptionPipeline, Stages
from flexfence.perception.robot_model import capsules_in_camera, render_depth
from flexfence.planning.planner import Planner
from flexfence.planning.routine import WorkRoutine
from flexfence.robot import kinematics
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld

log = logging.getLogger(__name__)

PARK_Q_RAD = (0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0)
"""Robot pose while the background is taken: the arm upright over its base."""

PLANNER_MODES = ("off", "static-zones", "speed", "ssm", "evasion", "combined")
"""Every planner mode (docs/planning.md)."""

ROBOT_METHODS = ("thesis", "model")


def build_perception(
    config: CellConfig,
    background: Background,
    calibration: CalibrationRecord | None,
    robot_method: str | None = None,
    camera_index: int = 0,
    stages: Stages | None = None,
) -> PerceptionPipeline:
    """The perception pipeline of camera ``camera_index`` (``process(frame, robot_state)``).

    ``robot_method``: ``thesis`` or ``model``; None takes ``config.perception.robot_method``
    (unset: ``model`` with a calibration, else ``thesis``). The virtual base of the thesis
    method comes from the calibration's base circle.
    """
    from flexfence.sim.camera import camera_model_from_config

    if robot_method is not None and robot_method not in ROBOT_METHODS:
        raise ConfigError(f"robot_method must be one of {ROBOT_METHODS}, got {robot_method!r}")
    camera = camera_model_from_config(config.cameras[camera_index])
    perception = config.perception
    if robot_method is not None:
        perception = perception.model_copy(update={"robot_method": robot_method})
    try:
        return PerceptionPipeline(
            camera, background, config=perception, calibration=calibration, stages=stages
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def perceiving_cameras(config: CellConfig, robot_method: str | None) -> list[int]:
    """Indices of the cameras perception uses: all with the ``model`` method, else the first.

    The thesis's method finds the robot on the virtual base of the overhead camera
    (Thesis 5.2.3), so it has one camera; ``robot_method`` None is the config's (unset:
    ``model``, the default with a calibration).
    """
    method = robot_method or config.perception.robot_method or "model"
    return list(range(len(config.cameras))) if method == "model" else [0]


def build_cell_perception(
    config: CellConfig,
    backgrounds: Sequence[Background],
    calibrations: Sequence[CalibrationRecord | None],
    robot_method: str | None = None,
) -> PerceptionPipeline | CameraFusion:
    """Perception of the cameras :func:`perceiving_cameras` names, one background and
    calibration each in that order: the pipeline itself for one camera, else every
    camera's pipeline fused (``process_frames``)."""
    indices = perceiving_cameras(config, robot_method)
    if len(backgrounds) != len(indices) or len(calibrations) != len(indices):
        raise ConfigError(
            f"{len(indices)} cameras perceive, got {len(backgrounds)} backgrounds and "
            f"{len(calibrations)} calibrations"
        )
    pipelines = [
        build_perception(
            config,
            bg,
            cal,
            robot_method,
            camera_index=k,
            stages=None if j == 0 else OTHER_CAMERA_STAGES,
        )
        for j, (k, bg, cal) in enumerate(zip(indices, backgrounds, calibrations, strict=True))
    ]
    space = None
    model = pipelines[0].robot_method == "model"
    if model and config.perception.monitored_space and len(indices) == len(config.cameras):
        usable = [c for c in calibrations if c is not None]
        if len(usable) == len(calibrations):
            space = build_cell_space(config, usable, list(backgrounds))
    if len(pipelines) == 1:
        pipelines[0].monitored_space = space
        return pipelines[0]
    try:
        return CameraFusion(pipelines, monitored_space=space)
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def work_routine(config: CellConfig, scenario: Scenario | None = None) -> WorkRoutine:
    """The work routine the planner drives (Thesis 4.4.1): a scenario's robot program's joint
    waypoints (their TCP poses, ``goal_tolerance_mm``) when it has one, else
    ``config.planning.goals_mm``. The one place that says which routine runs, so what the
    metrics count is what the robot works."""
    planning = config.planning
    if scenario is not None and scenario.robot.waypoints_deg:
        waypoints = [np.radians(np.asarray(w, dtype=float)) for w in scenario.robot.waypoints_deg]
        return WorkRoutine.from_joint_waypoints(
            kinematics.default_arm(), waypoints, planning.goal_tolerance_mm / 1000.0
        )
    return WorkRoutine.from_positions_mm(planning.goals_mm, planning.goal_tolerance_mm)


def make_planner(
    config: CellConfig,
    calibration: CalibrationRecord | None,
    mode: str,
    scenario: Scenario | None = None,
) -> Planner:
    """The planner (:class:`~flexfence.planning.planner.Planner`) in ``mode``, one of
    :data:`PLANNER_MODES`, driving :func:`work_routine`; ``config.planning`` holds the rest
    of its settings."""
    if mode not in PLANNER_MODES:
        raise ConfigError(f"--mode must be one of {', '.join(PLANNER_MODES)}; got {mode!r}")
    planning = config.planning.model_copy(update={"mode": mode})
    return Planner(
        config.model_copy(update={"planning": planning}),
        calibration,
        routine=work_routine(config, scenario),
    )


class GoalCounter:
    """Work-routine goals a planner has reached (Thesis 4.4.1), counted from the advances of
    its ``routine.index``; a planner's own ``goals_reached`` wins. :meth:`update` after
    each planning step; :meth:`progress` adds the share of the leg under way."""

    def __init__(self, planner: Any) -> None:
        self.planner = planner
        self._index: int | None = None
        self.count = 0
        self._leg_start: NDArray[np.float64] | None = None

    @property
    def known(self) -> bool:
        own = getattr(self.planner, "goals_reached", None)
        routine = getattr(self.planner, "routine", None)
        return isinstance(own, int) or isinstance(getattr(routine, "index", None), int)

    def update(self) -> int:
        own = getattr(self.planner, "goals_reached", None)
        if isinstance(own, int):
            self.count = own
            return own
        routine = getattr(self.planner, "routine", None)
        index = getattr(routine, "index", None)
        goals = getattr(routine, "goals", None)
        if isinstance(index, int) and goals:
            if self._index is not None and index != self._index:
                self.count += (index - self._index) % len(goals)
                self._leg_start = np.asarray(goals[(index - 1) % len(goals)][:3, 3], np.float64)
            self._index = index
        return self.count

    def progress(self, tcp_m: NDArray[np.float64] | None) -> float:
        """Goals reached plus the share (0..1) of the leg under way: the TCP (3,) m projected
        onto the segment from the last goal reached (before any: the first TCP seen) to the
        active goal, as the evaluation counts it (``progress_goals``)."""
        count = self.update()
        routine = getattr(self.planner, "routine", None)
        goals = getattr(routine, "goals", None)
        index = getattr(routine, "index", None)
        if tcp_m is None or not goals or not isinstance(index, int):
            return float(count)
        tcp = np.asarray(tcp_m, np.float64)
        if self._leg_start is None:
            self._leg_start = tcp.copy()
        leg = np.asarray(goals[index][:3, 3], np.float64) - self._leg_start
        length_sq = float(leg @ leg)
        if length_sq <= 1e-12:
            return float(count)
        share = float((tcp - self._leg_start) @ leg) / length_sq
        return count + min(1.0, max(0.0, share))


def empty_cell(scenario: Scenario) -> Scenario:
    """``scenario`` without people and objects (for the background)."""
    return scenario.model_copy(update={"people": [], "objects": []})


def robot_exclusion_mask(
    camera: CameraModel,
    calibration: CalibrationRecord,
    arm: kinematics.ArmModel,
    q_rad: NDArray[np.float64],
    grow_px: int = 2,
) -> NDArray[np.bool_]:
    """bool (H, W): where the robot model's moving links cover the image at joints
    ``q_rad`` (6,) rad, grown by ``grow_px`` for the calibration's error and the edge's
    mixed pixels (the base stays in the background, as in the thesis)."""
    links = kinematics.link_capsules(arm, q_rad)[1:]
    T_camera_robot = invert_transform(calibration.T_robot_camera)
    mask = render_depth(camera, capsules_in_camera(links, T_camera_robot)).mask
    if grow_px > 0:
        mask = ndimage.binary_dilation(mask, iterations=grow_px)
    return np.asarray(mask, dtype=bool)


def acquire_background_sim(
    scenario: Scenario,
    config: CellConfig,
    *,
    seed: int,
    n_frames: int | None = None,
    calibration: CalibrationRecord | None = None,
    camera_index: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Background:
    """Background of the simulated cell with nobody in it (Thesis 4.3.2, 5.2.1).

    With a ``calibration`` the robot works its routine while the frames are taken and
    the robot model's pixels are left out of each frame (:func:`robot_exclusion_mask`,
    docs/perception.md): the robot never becomes background. Without one the robot is parked
    upright over its base (:data:`PARK_Q_RAD`). ``n_frames`` (default
    ``config.perception.background_frames``, thesis 500) are taken one camera period
    apart.
    """
    world = SimWorld(empty_cell(scenario), config, seed=seed)
    if calibration is None:
        world.set_robot_joints(np.asarray(PARK_Q_RAD))
    cam = world.cameras[camera_index]
    n = config.perception.background_frames if n_frames is None else n_frames
    p = config.perception
    builder = BackgroundBuilder(
        cam.model,
        n,
        blur_kernel_px=p.blur_kernel_px,
        min_amplitude=p.min_amplitude,
        max_invalid_fraction=p.background_max_invalid_fraction,
        progress=progress,
    )
    period = 1.0 / cam.config.frame_rate_hz
    for i in range(n):
        t = i * period
        render = world.camera_render(camera_index, t, i)
        exclude = None
        if calibration is not None:
            q = world.robot_joints_at(t)
            exclude = robot_exclusion_mask(cam.model, calibration, world.arm, q)
        builder.add_frame(render.frame, exclude)
    return builder.finish()


def truth_calibration(world: SimWorld, camera_index: int = 0) -> CalibrationRecord:
    """The exact calibration of the simulated camera (from the simulation's truth)."""
    cam = world.cameras[camera_index]
    return _calibration_of(cam.model, cam.config.id, cam.T_world_camera, world.arm)


def configured_calibration(config: CellConfig, camera_index: int = 0) -> CalibrationRecord:
    """A calibration that is exactly the camera's configured mount (``position_m``,
    ``look_at_m``): what the cell would be were it built as drawn (config checks)."""
    from flexfence.sim.camera import camera_model_from_config, look_at

    cam = config.cameras[camera_index]
    T = look_at(cam.position_m, cam.look_at_m, cam.image_up_m)
    return _calibration_of(camera_model_from_config(cam), cam.id, T, kinematics.default_arm())


def _calibration_of(
    camera: CameraModel,
    camera_id: str,
    T_robot_camera: NDArray[np.float64],
    arm: kinematics.ArmModel,
) -> CalibrationRecord:
    points_robot = np.array(
        [[0.5, 0.0, 0.5], [0.0, 0.8, 0.2], [-0.4, -0.6, 1.0], [1.0, 0.5, 0.0], [0.3, -1.0, 1.2]]
    )
    points_camera = apply_transform(invert_transform(T_robot_camera), points_robot)
    pixels = camera.project(points_camera)
    centre, radius = base_circle_px(camera, T_robot_camera, arm)
    return CalibrationRecord(
        camera_id=camera_id,
        width_px=camera.width_px,
        height_px=camera.height_px,
        method="least-squares",
        points_camera_m=np.asarray(points_camera, dtype=np.float64),
        points_robot_m=points_robot,
        pixels_rc=np.asarray(pixels, dtype=np.float64),
        marker_radius_m=0.0,
        n_frames=1,
        base_centre_rc=centre,
        base_radius_px=radius,
    )


def config_problems(config: CellConfig) -> list[str]:
    """What makes a valid config unworkable, each as ``key: why`` (``flexfence config check``).

    Each value is valid by itself; these are the settings that contradict the cell:

    - a routine goal (``planning.goals_mm``) the arm cannot reach within its joint
      limits (Thesis 3.1);
    - a routine goal beyond the safety borderline of the empty view (the fast-robot
      margin, Thesis 5.5.5): the planner of every mode that plans an evasion path is
      built on the configured camera mount and would stop the robot in an empty cell;
    - a configured reaction time (``planning.reaction_time_ms``) below the least this
      cell can react in: the first camera's delivery latency (capture to delivery,
      Thesis 6.3) plus the controller's ``robot.stop_reaction_ms``, even for a person
      who appears at a capture and with no processing time at all;
    - a frame-age limit (``perception.max_frame_age_s``) at or below a camera's delivery
      latency: every frame would arrive stale and the robot would never move.
    """
    problems: list[str] = []
    mode = config.planning.mode if config.planning.mode in ("evasion", "combined") else "combined"
    planner = make_planner(config, configured_calibration(config), mode)
    unreachable = planner.routine.unreachable(planner.arm)
    for index in unreachable:
        x, y, z = config.planning.goals_mm[index]
        problems.append(
            f"planning.goals_mm: goal {index} at ({x:.0f}, {y:.0f}, {z:.0f}) mm, "
            f"{math.hypot(x, y, z) / 1000:.2f} m from the base frame's origin, is out of the "
            "robot's reach: no joint solution within the joint limits with the tool pointing "
            "down (Thesis 3.1; the arm reaches about 1.57 m from axis 1, docs/robot.md, Workspace)"
        )
    if planner.routine_problem is not None and not unreachable:
        problems.append(f"planning.goals_mm: {planner.routine_problem}")
    reaction_ms = config.planning.reaction_time_ms
    if reaction_ms is not None:
        camera = config.cameras[0]
        least_ms = (camera.latency_s * 1e3) + config.robot.stop_reaction_ms
        if reaction_ms < least_ms:
            problems.append(
                f"planning.reaction_time_ms: {reaction_ms:g} ms is below what this cell can "
                f"react in: at least {least_ms:g} ms, the delivery latency of camera "
                f"{camera.id!r} ({camera.latency_s * 1e3:g} ms) plus robot.stop_reaction_ms "
                f"({config.robot.stop_reaction_ms:g} ms); give the measured system reaction "
                "time (flexfence run prints it) or leave it unset for the cell's own figure"
            )
    for index, camera in enumerate(config.cameras):
        if config.perception.max_frame_age_s <= camera.latency_s:
            problems.append(
                f"perception.max_frame_age_s: {config.perception.max_frame_age_s:g} s is not "
                f"above the delivery latency of cameras.{index} ({camera.id!r}, "
                f"{camera.latency_s:g} s): every frame would arrive stale and stop the robot"
            )
    return problems


CalibrationSource = Literal["acquired", "exact"]
"""Where a simulated run's calibrations come from: the automated calibration as
``flexfence run`` makes it, or the simulation's exact ones (an idealisation)."""

_ACQUIRED: dict[tuple[str, int, int], CalibrationRecord] = {}


def _calibration_key(config: CellConfig, seed: int, camera_index: int) -> tuple[str, int, int]:
    """What the simulated calibration depends on: the cameras, the robot, the cell, the seed."""
    sections = {
        "cameras": [c.model_dump(mode="json") for c in config.cameras],
        "robot": config.robot.model_dump(mode="json"),
        "sim": config.sim.model_dump(mode="json"),
    }
    return json.dumps(sections, sort_keys=True), int(seed), int(camera_index)


def acquire_calibration_sim(
    config: CellConfig, *, seed: int, camera_index: int = 0
) -> CalibrationRecord:
    """Camera ``camera_index``'s automated calibration (Thesis 7.2) in the simulated cell, as
    ``flexfence run`` makes it (``calibrate_simulated_cell("auto", ...)``).

    It takes seconds, so it is made once per process for each (cameras, robot and sim
    sections of ``config``, ``seed``, camera) and the same record is returned after.
    The calibration is deterministic for its seed.
    """
    key = _calibration_key(config, seed, camera_index)
    record = _ACQUIRED.get(key)
    if record is None:
        result, _ = calibrate_simulated_cell(
            "auto", config=config, seed=seed, camera_index=camera_index
        )
        record = result.to_record()
        _ACQUIRED[key] = record
        log.info(
            "automated calibration of %s (seed %d): %d poses, predicted error %.1f mm",
            record.camera_id,
            seed,
            len(record.points_camera_m),
            record.predicted_error_m * 1e3,
        )
    return record


def cell_calibrations(
    config: CellConfig,
    camera_indices: Sequence[int],
    *,
    seed: int,
    source: CalibrationSource = "acquired",
    given: Sequence[CalibrationRecord | None] | None = None,
    world: SimWorld | None = None,
) -> list[CalibrationRecord]:
    """The calibration of each camera in ``camera_indices`` for a simulated run.

    A ``given`` one (same order) is used as it is; the others are acquired as ``flexfence
    run`` does (:func:`acquire_calibration_sim`), or with ``source="exact"`` taken from
    the simulation's truth (:func:`truth_calibration`, of ``world`` or of a world of
    ``config``).
    """
    if source not in ("acquired", "exact"):
        raise ConfigError(f"calibration source must be 'acquired' or 'exact', got {source!r}")
    chosen = list(given) if given is not None else [None] * len(camera_indices)
    if len(chosen) != len(camera_indices):
        raise ValueError(f"{len(camera_indices)} cameras, got {len(chosen)} calibrations")
    out: list[CalibrationRecord] = []
    for record, k in zip(chosen, camera_indices, strict=True):
        if record is None:
            if source == "exact":
                if world is None:
                    world = SimWorld(Scenario(name="calibration-exact"), config, seed=seed)
                record = truth_calibration(world, k)
            else:
                record = acquire_calibration_sim(config, seed=seed, camera_index=k)
        out.append(record)
    return out


def cell_volume(config: CellConfig) -> CellVolume:
    """The simulated cell's volume: the floor between its three walls and its open front,
    up to the walls' height (``flexfence.sim.layout.CellLayout``), robot base frame."""
    from flexfence.sim.layout import CellLayout

    layout = CellLayout(wall_height_m=config.sim.wall_height_m)
    return CellVolume(
        (layout.back_x_m, layout.front_x_m),
        (layout.right_y_m, layout.left_y_m),
        (0.0, layout.wall_height_m),
    )


def build_cell_space(
    config: CellConfig,
    calibrations: Sequence[CalibrationRecord],
    backgrounds: Sequence[Background],
    *,
    volume: CellVolume | None = None,
    arm: kinematics.ArmModel | None = None,
) -> MonitoredSpace:
    """The monitored-space model of ``config``'s cameras (one calibration and background
    each, in ``config.cameras`` order); the volume defaults to :func:`cell_volume`.

    The surface band's tolerance is the offset filter's (``perception.offset_mm``).
    """
    from flexfence.sim.camera import camera_model_from_config

    if not (len(calibrations) == len(backgrounds) == len(config.cameras)):
        raise ValueError(
            f"one calibration and background per configured camera needed: "
            f"{len(config.cameras)} cameras, {len(calibrations)} calibrations, "
            f"{len(backgrounds)} backgrounds"
        )
    arm = arm or kinematics.default_arm()
    cameras = [camera_model_from_config(c) for c in config.cameras]
    for camera, calibration in zip(cameras, calibrations, strict=True):
        calibration.check_camera(camera)
    # Building takes seconds; the same cell, calibrations and backgrounds give the same model.
    digest = hashlib.sha256()
    digest.update(json.dumps([c.model_dump(mode="json") for c in config.cameras]).encode())
    digest.update(repr((config.perception.offset_mm, config.sim.wall_height_m, volume)).encode())
    for calibration, background in zip(calibrations, backgrounds, strict=True):
        digest.update(np.ascontiguousarray(calibration.T_robot_camera, np.float64).tobytes())
        digest.update(np.ascontiguousarray(background.distance_m).tobytes())
        digest.update(np.ascontiguousarray(background.minimum_m).tobytes())
        digest.update(np.ascontiguousarray(background.unusable).tobytes())
    key = digest.hexdigest()
    cached = _SPACES.get(key)
    if cached is not None:
        return cached
    space = MonitoredSpace.build(
        cameras,
        [c.T_robot_camera for c in calibrations],
        backgrounds,
        volume or cell_volume(config),
        tolerance_m=config.perception.offset_mm / 1000.0,
        base_radius_m=arm.base_radius_m,
        base_height_m=arm.base_height_m,
    )
    _SPACES[key] = space
    return space


_SPACES: dict[str, MonitoredSpace] = {}
"""Monitored-space models built in this process, by what they were built from."""

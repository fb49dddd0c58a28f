"""Quality figures of the two robot methods on the simulated cell (docs/perception.md).

For one scenario, both methods see the same rendered frames:

- ``model`` (Thesis 7.2): background learned while the robot works (its model's
  pixels excluded), the calibration from the simulated camera's true pose; every
  camera of the cell, fused (:mod:`flexfence.perception.fusion`);
- ``thesis`` (Thesis 5.2.4.3, 5.3): background learned with the robot standing
  at its routine's first pose (the robot is part of the thesis's background),
  the virtual base where the true pose projects the base.

Per frame and person the ground truth gives the visible pixels (label image)
and the true capsule separation from the robot's moving links (the fixed base,
``robot.kinematics.FIXED_CAPSULES``, is an obstacle, not a moving hazard: the
model method neither counts it in the separation nor flags a contact with it).
The figures:

- ``found``: of the frames in which a person shows at least ``min_visible_px``
  pixels, those in which object regions cover at least ``found_fraction`` of
  them;
- ``contacts`` / ``contacts_flagged``: ground-truth contact episodes (true
  separation <= ``CONTACT_TRUTH_M``) and those flagged within ``contact_frames``
  frames of their start;
- ``false_contacts``: frames with a contact flagged while every person and
  every box (by its enclosing capsule) is more than ``FAR_M`` away;
- ``overestimated``: of the frames with a visible person, those whose separation
  exceeds the true one by more than ``OVERESTIMATE_M`` (NaN counts: nothing
  was seen although the person is there);
- ``frames_with_objects``: frames with an object region in any camera (for the empty
  cell).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig, PerceptionConfig
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.capsules import min_capsule_distance
from flexfence.perception.background import BackgroundBuilder
from flexfence.perception.fusion import CameraFusion, FusedResult
from flexfence.perception.pipeline import (
    PerceptionPipeline,
    PerceptionResult,
    Stages,
    background_exclusion,
)
from flexfence.robot.description import RobotDescription, base_cylinder
from flexfence.robot.state import RobotState
from flexfence.sim.scenario import Scenario
from flexfence.sim.scene import LABEL_PERSON_FIRST
from flexfence.sim.world import SimWorld

METHODS = ("model", "thesis")
CONTACT_TRUTH_M = 0.005
FAR_M = 0.2
OVERESTIMATE_M = 0.1


def true_calibration(world: SimWorld, camera_index: int = 0) -> CalibrationRecord:
    """A calibration record whose transform is the simulated camera's true pose.

    Four non-coplanar robot-frame points and their camera-frame images (by the
    camera's ``T_world_camera``, the world frame being the robot base frame)
    give ``T_robot_camera`` exactly; the base is where the true pose projects
    the top of the robot's base.
    """
    camera = world.cameras[camera_index]
    T_camera_world = np.linalg.inv(camera.T_world_camera)
    points_robot = np.array(
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.5]]
    )
    points_camera = points_robot @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    pixels = camera.model.project(points_camera)
    base_radius_m, base_height_m = base_cylinder(world.robot)
    top = T_camera_world @ np.array([0.0, 0.0, base_height_m, 1.0])
    row, col = camera.model.project(top[:3])
    radius_px = base_radius_m * camera.model.fx / top[2]
    return CalibrationRecord(
        camera_id=camera.model.camera_id,
        width_px=camera.model.width_px,
        height_px=camera.model.height_px,
        method="least-squares",
        points_camera_m=points_camera,
        points_robot_m=points_robot,
        pixels_rc=pixels,
        marker_radius_m=0.0,
        n_frames=1,
        base_centre_rc=(float(row), float(col)),
        base_radius_px=float(radius_px),
        created_s=0.0,
    )


@dataclass
class Figures:
    """Counts for one method over one run (see the module docstring)."""

    frames: int = 0
    visible_frames: int = 0
    found: int = 0
    contacts: int = 0
    contacts_flagged: int = 0
    contact_delays: list[int] = field(default_factory=list)
    false_contacts: int = 0
    overestimated: int = 0
    frames_with_objects: int = 0
    model_mismatch_frames: int = 0
    max_overestimate_m: float = 0.0

    @property
    def found_fraction(self) -> float:
        return self.found / self.visible_frames if self.visible_frames else math.nan

    @property
    def overestimated_fraction(self) -> float:
        return self.overestimated / self.visible_frames if self.visible_frames else math.nan

    def as_dict(self) -> dict[str, float]:
        return {
            "frames": float(self.frames),
            "visible_frames": float(self.visible_frames),
            "found_fraction": self.found_fraction,
            "contacts": float(self.contacts),
            "contacts_flagged": float(self.contacts_flagged),
            "false_contacts": float(self.false_contacts),
            "overestimated_fraction": self.overestimated_fraction,
            "max_overestimate_m": self.max_overestimate_m,
            "frames_with_objects": float(self.frames_with_objects),
            "model_mismatch_frames": float(self.model_mismatch_frames),
        }


def _empty_cell(scenario: Scenario) -> Scenario:
    return scenario.model_copy(update={"people": [], "objects": []})


def build_pipelines(
    scenario: Scenario,
    config: CellConfig,
    *,
    background_frames: int,
    seed: int,
    methods: Sequence[str] = METHODS,
    perception: PerceptionConfig | None = None,
    robot: RobotDescription | None = None,
) -> tuple[dict[str, PerceptionPipeline | CameraFusion], CalibrationRecord]:
    """One perception per method with its backgrounds learned in the empty cell.

    ``model`` uses every camera of ``config``, fused (``perceiving_cameras``); ``thesis``
    the first. The calibration returned is the first camera's. ``robot``: the arm in the
    cell and in the perception's model (default: the thesis's).
    """
    empty = SimWorld(_empty_cell(scenario), config, seed=seed + 10_000, robot=robot)
    period = 1.0 / empty.cameras[0].config.frame_rate_hz
    base = perception or config.perception
    stages = Stages(depiction=False, proximity=False, metric_distance=False, reachable=False)
    calibrations = [true_calibration(empty, k) for k in range(len(empty.cameras))]
    pipelines: dict[str, PerceptionPipeline | CameraFusion] = {}
    for method in methods:
        cfg = base.model_copy(update={"robot_method": method})
        indices = range(len(empty.cameras)) if method == "model" else range(1)
        builders = [
            BackgroundBuilder(
                empty.cameras[k].model,
                background_frames,
                blur_kernel_px=cfg.blur_kernel_px,
                min_amplitude=cfg.min_amplitude,
                max_invalid_fraction=cfg.background_max_invalid_fraction,
            )
            for k in indices
        ]
        if method == "model":
            empty.set_robot_joints(None)
            for i in range(background_frames):
                renders, truth = empty.render(-(background_frames - i) * period, i)
                for k, builder in zip(indices, builders, strict=True):
                    exclude = background_exclusion(
                        empty.cameras[k].model,
                        calibrations[k],
                        truth.robot_joints_rad,
                        arm=empty.robot,
                        margin_px=cfg.robot_margin_px,
                    )
                    builder.add_frame(renders[k].frame, exclude)
        else:
            empty.set_robot_joints(empty.routine.start_q)
            for i in range(background_frames):
                renders, _ = empty.render(i * period, i)
                builders[0].add_frame(renders[0].frame)
        each = [
            PerceptionPipeline(
                empty.cameras[k].model,
                builder.finish(created_s=0.0),
                config=cfg,
                calibration=calibrations[k],
                stages=stages,
                arm=empty.robot,
            )
            for k, builder in zip(indices, builders, strict=True)
        ]
        pipelines[method] = each[0] if len(each) == 1 else CameraFusion(each)
    return pipelines, calibrations[0]


def run_scenario(
    scenario: Scenario,
    *,
    frames: int | None = None,
    background_frames: int = 200,
    seed: int | None = None,
    config: CellConfig | None = None,
    methods: Sequence[str] = METHODS,
    min_visible_px: int = 50,
    found_fraction: float = 0.1,
    contact_frames: int = 2,
    perception: PerceptionConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
    robot: RobotDescription | None = None,
) -> dict[str, Figures]:
    """Run ``scenario`` through every method; returns the figures per method.

    ``robot``: the arm in the simulated cell and in the perception's robot model, both
    from the same description (default: the thesis's arm)."""
    config = config or CellConfig()
    seed = scenario.seed if seed is None else seed
    pipelines, _ = build_pipelines(
        scenario,
        config,
        background_frames=background_frames,
        seed=seed,
        methods=methods,
        perception=perception,
        robot=robot,
    )
    world = SimWorld(scenario, config, seed=seed, robot=robot)
    period = 1.0 / world.cameras[0].config.frame_rate_hz
    n = frames if frames is not None else round(scenario.duration_s / period)
    figures = {m: Figures() for m in methods}
    contact_flags = {m: np.zeros(n, bool) for m in methods}
    truth_contact = np.zeros(n, bool)
    names = [p.spec.name for p in world.people]
    for i in range(n):
        t = i * period
        renders, truth = world.render(t, i)
        frame = renders[0].frame
        labels = renders[0].labels
        moving = [c for c in truth.robot if c.name not in world.robot.fixed_capsules]
        distances = [
            min_capsule_distance(moving, truth.people[name]) if truth.people[name] else math.inf
            for name in names
        ]
        visible = [int((labels == LABEL_PERSON_FIRST + k).sum()) for k in range(len(names))]
        truth_min = max(min(distances, default=math.inf), 0.0)  # overlap = 0
        # Boxes are objects too: a contact flagged next to one is no false contact.
        box_min = min(
            (
                min_capsule_distance(moving, [box.as_capsule(name)])
                for name, box in truth.objects.items()
            ),
            default=math.inf,
        )
        truth_contact[i] = truth_min <= CONTACT_TRUTH_M
        shown = any(v >= min_visible_px for v in visible)
        for method, pipeline in pipelines.items():
            result: PerceptionResult | FusedResult
            if isinstance(pipeline, CameraFusion):
                q = truth.robot_joints_rad
                state = RobotState(t_s=t, q_rad=q, T_base_tcp=world.robot.forward(q))
                result = pipeline.process_frames([r.frame for r in renders], state)
            else:
                result = pipeline.process_arrays(
                    frame.distance,
                    frame.amplitude,
                    seq=i,
                    timestamp=t,
                    robot_q_rad=truth.robot_joints_rad,
                )
            fig = figures[method]
            fig.frames += 1
            # Any camera's object region counts: each lowers the fused separation.
            per_camera = result.results if isinstance(result, FusedResult) else (result,)
            fig.frames_with_objects += any(r.object_regions for r in per_camera)
            fig.model_mismatch_frames += result.model_mismatch
            contact_flags[method][i] = result.contact
            if result.contact and min(truth_min, box_min) > FAR_M:
                fig.false_contacts += 1
            if shown:
                fig.visible_frames += 1
                objects = _object_mask(result)
                for k, v in enumerate(visible):
                    if v >= min_visible_px:
                        person = labels == LABEL_PERSON_FIRST + k
                        if (objects & person).sum() >= found_fraction * v:
                            fig.found += 1
                            break
                est = result.separation_m
                over = math.inf if math.isnan(est) else est - truth_min
                if over > OVERESTIMATE_M:
                    fig.overestimated += 1
                if math.isfinite(over):
                    fig.max_overestimate_m = max(fig.max_overestimate_m, over)
        if progress is not None:
            progress(i + 1, n)
    starts = np.flatnonzero(truth_contact & ~np.concatenate([[False], truth_contact[:-1]]))
    for method in methods:
        fig = figures[method]
        fig.contacts = int(starts.size)
        for s in starts:
            window = contact_flags[method][s : s + contact_frames + 1]
            hits = np.flatnonzero(window)
            if hits.size:
                fig.contacts_flagged += 1
                fig.contact_delays.append(int(hits[0]))
    return figures


def _object_mask(result: PerceptionResult | FusedResult) -> NDArray[np.bool_]:
    if not result.object_regions:
        return np.zeros(result.regions.shape, bool)
    return np.asarray(np.isin(result.regions, result.object_regions))

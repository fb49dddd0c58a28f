"""The perception quality figures (docs/perception.md), measured on the simulated cell.

With the default noise (tuned to the thesis's cell, docs/simulation.md), the
120 mm offset and the plausibility filter on:

- the empty cell: frames in which an object region survives the size filter
  (the thesis needed a 200 mm offset for none, 4.3.3);
- a standing person: frames in which the person is found as an object region;
- the same person in low-reflectivity clothes (thesis 3.2, 7.2).

The robot stands still at its work pose; the background is fused from the
cell before anyone enters (Thesis 5.2.1), and the virtual base is placed where
the true camera pose projects the robot's base (Thesis 5.2.3).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flexfence.config import CameraConfig, CellConfig
from flexfence.perception.background import BackgroundBuilder
from flexfence.perception.pipeline import PerceptionPipeline
from flexfence.sim.scenario import Scenario
from flexfence.sim.scene import LABEL_PERSON_FIRST
from flexfence.sim.world import SimWorld

WORK_POSE_DEG = (50.0, 30.0, 20.0, 0.0, 40.0, 0.0)
ENTER_S = 60.0  # people enter after the background has been taken


def _scenario(clothing: str | None) -> Scenario:
    people = []
    if clothing is not None:
        people.append(
            {
                "name": "standing",
                "start_m": (2.4, 0.9),
                "enter_s": ENTER_S,
                "clothing": clothing,
                "actions": [
                    {"type": "walk", "to_m": (1.6, 0.9), "speed_m_s": 1.0},
                    {"type": "stand", "duration_s": 3600.0},
                ],
            }
        )
    return Scenario.model_validate(
        {"name": "quality", "robot": {"waypoints_deg": [WORK_POSE_DEG]}, "people": people}
    )


def base_in_image(world: SimWorld) -> tuple[tuple[float, float], float]:
    """Pixel centre ``(row, col)`` and radius of the robot's base top, by the true camera pose."""
    camera = world.cameras[0]
    T_camera_world = np.linalg.inv(camera.T_world_camera)
    top = T_camera_world @ np.array([0.0, 0.0, world.arm.base_height_m, 1.0])
    row, col = camera.model.project(top[:3])
    radius_px = world.arm.base_radius_m * camera.model.fx / top[2]
    return (float(row), float(col)), float(radius_px)


def run_case(
    clothing: str | None,
    frames: int = 3000,
    background_frames: int = 500,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, float]:
    """Run one case; returns counts of frames with object regions and with the person found."""
    # The thesis's method has one camera: the overhead one (the others are not rendered).
    world = SimWorld(_scenario(clothing), CellConfig(cameras=[CameraConfig()]), seed=seed)
    camera = world.cameras[0]
    builder = BackgroundBuilder(camera.model, background_frames)
    period = 1.0 / camera.config.frame_rate_hz
    for i in range(background_frames):
        frame = world.camera_render(0, i * period, i).frame
        builder.add(frame.distance, frame.amplitude)
    centre, radius = base_in_image(world)
    pipeline = PerceptionPipeline(
        camera.model, builder.finish(), base_centre_rc=centre, base_radius_px=radius
    )
    start_s = ENTER_S + 2.0 if clothing is not None else ENTER_S
    with_objects = found = 0
    for i in range(frames):
        render = world.camera_render(0, start_s + i * period, background_frames + i)
        result = pipeline.process(render.frame)
        with_objects += bool(result.object_regions)
        if clothing is not None:
            person = render.labels == LABEL_PERSON_FIRST
            objects = np.isin(result.regions, result.object_regions)
            # found: an object region covers at least a tenth of the person's pixels
            found += bool((objects & person).sum() >= 0.1 * person.sum())
        if progress is not None:
            progress(i + 1, frames)
    return {
        "frames": float(frames),
        "frames_with_objects": float(with_objects),
        "frames_person_found": float(found),
    }


def run(frames: int = 3000, seed: int = 0) -> dict[str, float]:
    """All three cases, as one flat dict of figures."""
    empty = run_case(None, frames, seed=seed)
    normal = run_case("normal", frames, seed=seed + 1)
    dark = run_case("dark", frames, seed=seed + 2)
    return {
        "empty_frames": empty["frames"],
        "empty_frames_with_object_regions": empty["frames_with_objects"],
        "standing_person_found_fraction": normal["frames_person_found"] / normal["frames"],
        "dark_clothes_person_found_fraction": dark["frames_person_found"] / dark["frames"],
    }

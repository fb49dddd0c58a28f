"""Speed of the perception pipeline (docs/perception.md, speed).

Thesis method (``perception_WxH_ms``): a floor at about 4 m with 1 % distance
noise, a background fused from noisy frames, a robot blob on the virtual base,
two object blobs (people), and each frame's own noise.

Model method (``perception_model_WxH_ms``): frames of the simulated cell (the
``reach`` scenario: the robot works, a person reaches into its path) rendered
beforehand at the resolution, the background learned while the robot works,
the calibration from the simulated camera's true pose; all stages, the robot
model's rendering included.

The full pipeline (intrusions through reachable space and metric distance)
runs on one core; medians are reported in milliseconds.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.config import PerceptionConfig
from flexfence.frames import CameraModel
from flexfence.perception.background import build_background
from flexfence.perception.pipeline import PerceptionPipeline, Stages

logger = logging.getLogger(__name__)

SIZES: tuple[tuple[int, int], ...] = ((176, 144), (640, 480))


def _disc(shape: tuple[int, int], centre: tuple[float, float], radius: float) -> NDArray[np.bool_]:
    rows = np.arange(shape[0])[:, None] - centre[0]
    cols = np.arange(shape[1])[None, :] - centre[1]
    return np.asarray(rows**2 + cols**2 <= radius**2)


def synthetic_scene(
    width_px: int, height_px: int, rng: np.random.Generator, n_background: int = 20
) -> tuple[CameraModel, PerceptionPipeline, list[tuple[NDArray[np.float32], NDArray[np.uint16]]]]:
    """A camera, a pipeline with a fused background, and 40 frames with robot and people."""
    camera = CameraModel.from_fov(width_px, height_px, 47.5, 39.6, camera_id="bench")
    shape = camera.shape
    z = np.float32(4.0)
    floor = (z / camera.unit_rays[:, :, 2]).astype(np.float32)  # a flat floor 4 m below
    amplitude = np.full(shape, 9000, np.uint16)

    def noisy(d: NDArray[np.float32]) -> NDArray[np.float32]:
        return (d * (1 + 0.0022 * rng.standard_normal(shape))).astype(np.float32)

    stack = np.stack([noisy(floor) for _ in range(n_background)])
    amps = np.broadcast_to(amplitude, stack.shape).copy()
    background = build_background(stack, amps, camera)
    scale = width_px / 176.0
    base = (height_px * 0.5, width_px * 0.3)
    base_radius = 9 * scale
    pipeline = PerceptionPipeline(
        camera,
        background,
        config=PerceptionConfig.model_validate({}),
        base_centre_rc=base,
        base_radius_px=base_radius,
        stages=Stages(depiction=False, proximity=True, metric_distance=True, reachable=True),
    )
    frames = []
    for k in range(40):
        d = noisy(floor)
        robot = _disc(shape, base, base_radius * 0.8)
        arm_end = (base[0] - 25 * scale * np.cos(k / 7), base[1] + 25 * scale * np.sin(k / 7))
        arm = np.zeros(shape, np.uint8)
        cv2.line(
            arm,
            (int(base[1]), int(base[0])),
            (int(arm_end[1]), int(arm_end[0])),
            1,
            thickness=max(2, int(6 * scale)),
        )
        robot |= arm.astype(bool)
        d[robot] = floor[robot] - 1.2
        for centre, radius in (
            ((height_px * 0.3, width_px * (0.7 + 0.002 * k)), 10 * scale),
            ((height_px * 0.75, width_px * 0.6), 8 * scale),
        ):
            person = _disc(shape, centre, radius)
            d[person] = floor[person] - 1.7
        dropouts = rng.random(shape) < 0.002
        d[dropouts] = np.nan
        frames.append((d, amplitude))
    return camera, pipeline, frames


def measure(width_px: int, height_px: int, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """Median milliseconds per stage and ``total`` at one resolution."""
    rng = np.random.default_rng(seed)
    _, pipeline, frames = synthetic_scene(width_px, height_px, rng)
    for d, a in frames[:5]:  # warm-up
        pipeline.process_arrays(d, a)
    samples: dict[str, list[float]] = {}
    for _ in range(repeats):
        for i, (d, a) in enumerate(frames):
            t0 = time.perf_counter()
            result = pipeline.process_arrays(d, a, seq=i)
            wall = (time.perf_counter() - t0) * 1e3
            for stage, ms in result.timings_ms.items():
                samples.setdefault(stage, []).append(ms)
            samples.setdefault("wall", []).append(wall)
    return {stage: float(np.median(values)) for stage, values in samples.items()}


def model_scene(
    width_px: int, height_px: int, n_frames: int = 30, n_background: int = 20
) -> tuple[
    PerceptionPipeline, list[tuple[NDArray[np.float32], NDArray[np.uint16], NDArray[np.float64]]]
]:
    """A model-method pipeline and frames with their joints, from the simulated cell."""
    from flexfence.config import CameraConfig, CellConfig
    from flexfence.evaluation.model_quality import build_pipelines
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig(cameras=[CameraConfig(width_px=width_px, height_px=height_px)])
    scenario = load_builtin("reach")
    pipelines, _ = build_pipelines(
        scenario,
        config,
        background_frames=n_background,
        seed=scenario.seed,
        methods=("model",),
    )
    world = SimWorld(scenario, config, seed=scenario.seed)
    frames = []
    for i in range(n_frames):
        renders, truth = world.render(3.0 + 0.1 * i, i)  # the person reaches
        frame = renders[0].frame
        frames.append((frame.distance, frame.amplitude, truth.robot_joints_rad))
    pipeline = pipelines["model"]
    assert isinstance(pipeline, PerceptionPipeline)  # one camera: no fusion
    pipeline.stages = Stages(depiction=False, proximity=True, metric_distance=True, reachable=True)
    return pipeline, frames


def measure_model(width_px: int, height_px: int, repeats: int = 3) -> dict[str, float]:
    """Median milliseconds per stage and ``wall`` of the model method at one resolution."""
    pipeline, frames = model_scene(width_px, height_px)
    for d, a, q in frames[:3]:  # warm-up
        pipeline.process_arrays(d, a, robot_q_rad=q)
    samples: dict[str, list[float]] = {}
    for _ in range(repeats):
        for i, (d, a, q) in enumerate(frames):
            t0 = time.perf_counter()
            result = pipeline.process_arrays(d, a, seq=i, robot_q_rad=q)
            wall = (time.perf_counter() - t0) * 1e3
            for stage, ms in result.timings_ms.items():
                samples.setdefault(stage, []).append(ms)
            samples.setdefault("wall", []).append(wall)
    return {stage: float(np.median(values)) for stage, values in samples.items()}


def measure_fused(repeats: int = 3, n_frames: int = 30) -> float:
    """Median wall milliseconds of the default cell's fused perception (two cameras at
    176 x 144, ``CameraFusion.process_frames``) on frames of ``reach``."""
    from flexfence.config import CellConfig
    from flexfence.evaluation.model_quality import build_pipelines
    from flexfence.perception.fusion import OTHER_CAMERA_STAGES, CameraFusion
    from flexfence.robot.kinematics import forward
    from flexfence.robot.state import RobotState
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig()
    scenario = load_builtin("reach")
    pipelines, _ = build_pipelines(
        scenario, config, background_frames=20, seed=scenario.seed, methods=("model",)
    )
    fusion = pipelines["model"]
    assert isinstance(fusion, CameraFusion)
    # The stages as in flexfence run: the first camera's all, the others' the fusion's.
    fusion.pipelines[0].stages = Stages()
    for p in fusion.pipelines[1:]:
        p.stages = OTHER_CAMERA_STAGES
    world = SimWorld(scenario, config, seed=scenario.seed)
    captures = []
    for i in range(n_frames):
        t = 3.0 + 0.1 * i
        renders, truth = world.render(t, i)
        q = truth.robot_joints_rad
        state = RobotState(t_s=t, q_rad=q, T_base_tcp=forward(world.arm, q))
        captures.append(([r.frame for r in renders], state))
    for frames, state in captures[:3]:  # warm-up
        fusion.process_frames(frames, state)
    walls = []
    for _ in range(repeats):
        for frames, state in captures:
            t0 = time.perf_counter()
            fusion.process_frames(frames, state)
            walls.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(walls))


def measure_monitored_space(repeats: int = 200) -> float:
    """Median milliseconds of one per-frame query of the default cell's monitored-space model
    (``MonitoredSpace.link_distances``: every capsule of the arm against the possibly
    occupied space of both cameras), over the poses of the robot's background sweep.

    The model is built from 20-frame backgrounds of the simulated cell with the exact
    calibration (the query's cost does not depend on them).
    """
    from flexfence.config import CellConfig
    from flexfence.perception.robot_model import capsules_in_camera
    from flexfence.robot.kinematics import link_capsules
    from flexfence.runtime.components import (
        acquire_background_sim,
        build_cell_space,
        empty_cell,
        truth_calibration,
    )
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig()
    scenario = load_builtin("shift")
    world = SimWorld(empty_cell(scenario), config, seed=0)
    calibrations = [truth_calibration(world, k) for k in range(len(config.cameras))]
    backgrounds = [
        acquire_background_sim(scenario, config, seed=0, calibration=c, camera_index=k, n_frames=20)
        for k, c in enumerate(calibrations)
    ]
    space = build_cell_space(config, calibrations, backgrounds, arm=world.arm)
    poses = [
        capsules_in_camera(link_capsules(world.arm, world.robot_joints_at(0.25 * i)), np.eye(4))
        for i in range(40)
    ]
    for caps in poses[:5]:  # warm-up
        space.link_distances(caps)
    times = []
    for i in range(repeats):
        caps = poses[i % len(poses)]
        t0 = time.perf_counter()
        space.link_distances(caps)
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def measure_camera_pose(repeats: int = 200) -> float:
    """Median milliseconds of one camera-pose check (:mod:`flexfence.perception.camera_pose`)
    of the default cell's oblique camera at 176x144, on frames of its working empty cell.
    It runs after each frame's command, so it is outside the program reaction time."""
    from flexfence.config import CellConfig
    from flexfence.perception.camera_pose import CameraPoseMonitor
    from flexfence.runtime.components import acquire_background_sim, empty_cell
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig()
    scenario = empty_cell(load_builtin("shift"))
    background = acquire_background_sim(scenario, config, seed=0, camera_index=1, n_frames=20)
    monitor = CameraPoseMonitor("cam1", background.distance_m, background.unusable)
    world = SimWorld(scenario, config, seed=1)
    frames = [world.camera_render(1, 0.25 * i, i).frame for i in range(20)]
    for frame in frames[:5]:  # warm-up
        monitor.check(frame)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        monitor.check(frames[i % len(frames)])
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def run() -> dict[str, float]:
    """Median full-pipeline milliseconds per frame at 176x144 and 640x480, on one core.

    Per-stage medians are logged at INFO.
    """
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        figures: dict[str, float] = {}
        for width, height in SIZES:
            stages = measure(width, height)
            for stage, ms in stages.items():
                logger.info("perception %dx%d %-16s %.3f ms", width, height, stage, ms)
            figures[f"perception_{width}x{height}_ms"] = stages["wall"]
        for width, height in SIZES:
            stages = measure_model(width, height)
            for stage, ms in stages.items():
                logger.info("perception model %dx%d %-16s %.3f ms", width, height, stage, ms)
            figures[f"perception_model_{width}x{height}_ms"] = stages["wall"]
        figures["perception_model_2cams_176x144_ms"] = measure_fused()
        figures["monitored_space_ms"] = measure_monitored_space()
        figures["camera_pose_ms"] = measure_camera_pose()
        return figures
    finally:
        cv2.setNumThreads(threads)


def run_stages() -> dict[str, dict[str, float]]:
    """Per-stage medians per resolution (for ``benchmarks/bench_perception.py``)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        stages = {f"{w}x{h}": measure(w, h) for w, h in SIZES}
        stages.update({f"model {w}x{h}": measure_model(w, h) for w, h in SIZES})
        return stages
    finally:
        cv2.setNumThreads(threads)

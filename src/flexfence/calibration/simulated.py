"""The simulated cell as a camera and a robot for the calibration procedures.

:func:`calibration_world` builds the cell a method needs (floor markers for the
three-point method, a ball on the TCP for the automated one);
:class:`SimWorldRobot` moves the world's robot directly (in-process), and the
camera is the world's :class:`~flexfence.sensors.simulated.SimulatedCamera` on a
:class:`~flexfence.clock.SimClock`, so every frame is a fresh noisy render.
With ``--robot HOST:PORT`` the robot is instead a controller over TCP
(:mod:`flexfence.calibration.tcp`) and the world follows the joints it reports.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.calibration.interfaces import CalibrationRobot
from flexfence.calibration.procedure import (
    AUTO_FRAMES_PER_POSE,
    CALIBRATION_POSITIONS_M,
    HOME_JOINTS_DEG,
    MAX_RESIDUAL_M,
    MIN_AUTO_POSES,
    TOOL_MARKER_RADIUS_M,
    CalibrationResult,
    Method,
    auto,
    finish,
    three_point,
)
from flexfence.clock import SimClock
from flexfence.config import CellConfig
from flexfence.geometry.markers import DEFAULT_MARKER_FRAMES
from flexfence.sensors.simulated import SimulatedCamera
from flexfence.sim.layout import REFERENCE_MARKERS
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld


class SimWorldRobot:
    """The simulated world's robot, moved at once (it is still as soon as it is set)."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self._q_rad = np.radians(HOME_JOINTS_DEG)

    def read_joints(self) -> NDArray[np.float64]:
        return self._q_rad.copy()

    def move_joints(self, q_rad: NDArray[np.float64]) -> None:
        self._q_rad = np.asarray(q_rad, dtype=float).copy()
        self.world.set_robot_joints(self._q_rad)

    def wait_until_still(self, timeout_s: float = 30.0) -> None:
        return None


def calibration_world(method: Method, config: CellConfig, seed: int) -> SimWorld:
    """The simulated cell for ``method``: reference balls on the floor, or a ball on the TCP."""
    if method not in ("three-point", "auto"):
        raise ValueError(f"method must be 'three-point' or 'auto', got {method!r}")
    robot: dict[str, Any] = {"waypoints_deg": [list(HOME_JOINTS_DEG)]}
    if method == "auto":
        robot["tool_marker_radius_m"] = TOOL_MARKER_RADIUS_M
    scenario = Scenario.model_validate(
        {"name": f"calibration-{method}", "markers": method == "three-point", "robot": robot}
    )
    return SimWorld(scenario, config, seed=seed)


def calibrate_simulated_cell(
    method: Method,
    *,
    config: CellConfig | None = None,
    seed: int = 0,
    frames: int | None = None,
    marker_pixels: Sequence[tuple[int, int]] | None = None,
    positions_m: Sequence[Sequence[float]] = CALIBRATION_POSITIONS_M,
    min_poses: int = MIN_AUTO_POSES,
    max_residual_m: float = MAX_RESIDUAL_M,
    robot: CalibrationRobot | None = None,
    camera_index: int = 0,
    refine: bool = True,
) -> tuple[CalibrationResult, SimWorld]:
    """Calibrate camera ``camera_index`` of the simulated cell; returns the result and the
    world (its truth).

    Parameters
    ----------
    method:
        ``"three-point"`` (Thesis 5.5.2) or ``"auto"`` (Thesis 7.2).
    frames:
        Frames per measurement: default 500 for the three-point method (Thesis
        4.3.5), :data:`~flexfence.calibration.procedure.AUTO_FRAMES_PER_POSE` per pose.
    robot:
        The robot to move; default the world's own. A controller over TCP
        (:class:`~flexfence.calibration.tcp.ControllerRobot`) drives the world's
        robot through the joints it reports.
    positions_m, refine:
        The automated method's first-pass positions, and whether a second pass
        at poses chosen for this camera follows (:func:`~flexfence.calibration.procedure.auto`).
    """
    config = CellConfig() if config is None else config
    world = calibration_world(method, config, seed)
    default = DEFAULT_MARKER_FRAMES if method == "three-point" else AUTO_FRAMES_PER_POSE
    n_frames = default if frames is None else int(frames)
    if n_frames < 1:
        raise ValueError(f"frames must be >= 1, got {n_frames}")
    if robot is None:
        robot = SimWorldRobot(world)
    else:
        remote = robot
        world.joint_source = lambda _t: remote.read_joints()
    source = SimulatedCamera(world, SimClock(), camera_index=camera_index)
    with source:
        if method == "three-point":
            radius = float(REFERENCE_MARKERS[0].radius_m)
            reference = np.array([m.centre_m for m in REFERENCE_MARKERS], dtype=float)
            fit, observations = three_point(
                source, robot, reference, radius, n_frames=n_frames, marker_pixels=marker_pixels
            )
        else:
            radius = TOOL_MARKER_RADIUS_M
            fit, observations = auto(
                source,
                robot,
                world.arm,
                radius,
                n_frames=n_frames,
                positions_m=positions_m,
                min_poses=min_poses,
                max_residual_m=max_residual_m,
                refine=refine,
            )
        result = finish(
            method,
            source.camera,
            world.arm,
            fit,
            observations,
            frames_per_point=n_frames,
            marker_radius_m=radius,
            max_residual_m=max_residual_m,
        )
    return result, world

"""One fence, built one way: the live run and the lock-step evaluation both call
:func:`build_fence` (ARCHITECTURE.md, Evaluate what runs).

Given the cell, the scenario, the planner mode, each perceiving camera's model and data
files, a controller link and a clock, it checks the data files (every camera's
background; its calibration, needed by the ``model`` robot method, and within the
tolerance perception assumes), builds the perception and the planner from the same
builders (:mod:`flexfence.runtime.components`) and wires them into a
:class:`~flexfence.runtime.fence.Fence`. A data-file problem is a fault from the start:
the robot stays stopped with its reason and perception is not built.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from flexfence.clock import Clock
from flexfence.config import CellConfig
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.perception.camera_pose import CameraPoseMonitor
from flexfence.runtime.components import build_cell_perception, make_planner
from flexfence.runtime.control_loop import RobotLink
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.fence import Fence, check_cameras_data_files
from flexfence.runtime.settings import RuntimeSettings
from flexfence.sim.scenario import Scenario


def resolved_method(config: CellConfig, robot_method: str | None) -> str:
    """The robot method perception runs with: the one given, else the config's, else
    ``model`` (the default whenever calibrations are present, as they always are here)."""
    return robot_method or config.perception.robot_method or "model"


def build_fence(
    config: CellConfig,
    scenario: Scenario | None,
    *,
    mode: str,
    robot_method: str | None,
    cameras: Sequence[CameraModel],
    backgrounds: Sequence[Background | None],
    calibrations: Sequence[CalibrationRecord | None],
    client: RobotLink,
    clock: Clock,
    frame_period_s: float,
    settings: RuntimeSettings | None = None,
    exchange: Exchange | None = None,
    perception: Any = None,
    planner: Any = None,
    own_data: bool = False,
) -> Fence:
    """The fence of ``config`` (module docstring).

    ``cameras``, ``backgrounds``, ``calibrations``: one per perceiving camera, the primary
    first (:func:`~flexfence.runtime.components.perceiving_cameras`). ``perception``,
    ``planner``: replace the built ones (tests, the oracle); ``own_data``: the given
    perception needs no data files.
    """
    method = resolved_method(config, robot_method)
    problems: dict[str, str] = {}
    if not own_data:
        problems = check_cameras_data_files(
            cameras,
            backgrounds,
            calibrations,
            calibration_required=method == "model",
            calibration_tolerance_m=config.perception.calibration_error_m,
        )
    if perception is None and not problems:
        perception = build_cell_perception(
            config, [b for b in backgrounds if b is not None], calibrations, robot_method
        )
    if planner is None:
        planner = make_planner(config, calibrations[0] if calibrations else None, mode, scenario)
    tolerance_mm = config.perception.camera_pose_tolerance_mm
    monitors = (
        []
        if tolerance_mm is None or own_data
        else [
            CameraPoseMonitor(
                camera.camera_id, bg.distance_m, bg.unusable, tolerance_m=tolerance_mm / 1000.0
            )
            for camera, bg in zip(cameras, backgrounds, strict=False)
            if bg is not None and bg.distance_m.shape == (camera.height_px, camera.width_px)
        ]
    )
    return Fence(
        camera=cameras[0],
        client=client,
        perception=perception,
        planner=planner,
        clock=clock,
        frame_period_s=frame_period_s,
        max_frame_age_s=config.perception.max_frame_age_s,
        link_period_s=config.robot.loop_period_ms / 1000.0,
        stop_reaction_s=config.robot.stop_reaction_ms / 1000.0,
        settings=settings,
        problems=problems,
        exchange=exchange,
        pose_monitors=monitors,
    )

"""Speed of one planner cycle (``planner_ms``, median; its limit is 0.2 ms).

The cycle measured is the most expensive one of the default ``combined`` mode:
the thesis camera (176 x 144), the configured camera pose as the calibration, a
reachable-space borderline computed by :class:`flexfence.perception.reachable.ReachableSpace`
around an object that stands between the TCP and its goal (so an evasion path
with sub-goals is planned), and a person about 1.5 m from every link for the
separation monitoring (each link's speed is checked). ``planner_idle_ms`` is the
same cycle with an empty cell.
"""

from __future__ import annotations

import logging

import numpy as np

from flexfence.benchmarking import median_ms
from flexfence.planning.inputs import PerceptionSnapshot

log = logging.getLogger(__name__)


def scene() -> tuple[object, PerceptionSnapshot, PerceptionSnapshot, object]:
    """A planner, a busy and an empty result, and the robot state they go with."""
    from flexfence.config import CellConfig
    from flexfence.geometry.calibration_file import CalibrationRecord
    from flexfence.geometry.transforms import apply_transform, invert_transform
    from flexfence.perception.reachable import ReachableSpace
    from flexfence.perception.robot_model import (
        CameraCapsules,
        capsules_in_camera,
        closest_surface_point,
        points_capsule_distances,
    )
    from flexfence.planning.planner import Planner
    from flexfence.planning.routine import pose_tool_down
    from flexfence.robot import kinematics
    from flexfence.robot.state import RobotState
    from flexfence.sim.camera import camera_model_from_config, look_at

    config = CellConfig()
    cam_cfg = config.cameras[0]
    camera = camera_model_from_config(cam_cfg)
    T_robot_camera = look_at(cam_cfg.position_m, cam_cfg.look_at_m, cam_cfg.image_up_m)
    T_camera_robot = invert_transform(T_robot_camera)
    robot_points = np.array(
        [[0.5, 0.5, 0.0], [1.5, 0.5, 0.0], [1.5, -0.5, 0.0], [0.5, -0.5, 0.3]], np.float64
    )
    calibration = CalibrationRecord(
        camera_id=cam_cfg.id,
        width_px=cam_cfg.width_px,
        height_px=cam_cfg.height_px,
        method="least-squares",
        points_camera_m=apply_transform(T_camera_robot, robot_points),
        points_robot_m=robot_points,
        pixels_rc=np.zeros((4, 2)),
        marker_radius_m=0.05,
        n_frames=1,
        base_centre_rc=(0.0, 0.0),
        base_radius_px=10.0,
        created_s=0.0,
    )
    planner = Planner(config, calibration)
    arm = planner.arm

    def pixel(p: tuple[float, float, float]) -> tuple[int, int]:
        rc = camera.project(apply_transform(T_camera_robot, np.array([p])))[0]
        return int(rc[0]), int(rc[1])

    base_rc = pixel((0.0, 0.0, 0.8))
    reachable = ReachableSpace(camera.shape, base_rc)
    # An object 1.0 m high, 0.3 m across, between the TCP and its goal.
    obstacles = np.zeros(camera.shape, bool)
    rows = np.arange(camera.height_px)[:, None]
    cols = np.arange(camera.width_px)[None, :]
    centre = pixel((1.1, 0.0, 1.0))
    obstacles |= (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= 8**2
    tcp = np.array([1.2, -0.5, 0.8])
    person = np.array([1.0, 0.0, 1.0])
    q = kinematics.nearest_solution(arm, pose_tool_down(tcp), np.array([0, -0.5, -1, 0, 1, 0.0]))
    assert q is not None
    # Every link near the person: the speed check runs for each of them.
    caps = capsules_in_camera(kinematics.link_capsules(arm, q), np.eye(4))
    gaps = points_capsule_distances(person[None, :], caps)[0] + 1.0  # a person 1 m farther
    links = np.asarray(gaps, np.float64)
    robot_points = np.array(
        [
            closest_surface_point(
                person,
                CameraCapsules(caps.a_m[k : k + 1], caps.b_m[k : k + 1], caps.radius_m[k : k + 1]),
            )
            for k in range(caps.count)
        ]
    )
    busy = PerceptionSnapshot(
        separation_m=float(links[1:].min()),
        link_separation_m=links,
        link_robot_point_m=robot_points,
        link_object_point_m=np.repeat(person[None, :], 6, axis=0),
        closest_robot_point_m=tcp,
        closest_object_point_m=person,
        object_points_m=np.repeat(person[None, :], 300, axis=0).astype(np.float32),
        borderline=reachable.borderline(obstacles),
    )
    empty = PerceptionSnapshot(borderline=reachable.borderline(np.zeros(camera.shape, bool)))
    state = RobotState(
        t_s=0.0,
        q_rad=q,
        T_base_tcp=pose_tool_down(tcp),
        tcp_velocity_m_s=np.array([0.0, 0.1, 0.0]),
        moving=True,
    )
    return planner, busy, empty, state


def run() -> dict[str, float]:
    """``planner_ms``: median of one combined-mode cycle with an evasion; and the empty cell."""
    from flexfence.planning.planner import Planner
    from flexfence.robot.state import RobotState

    planner, busy, empty, state = scene()
    assert isinstance(planner, Planner) and isinstance(state, RobotState)
    command = planner.step(busy, state, 0.0)
    log.info("benchmark cycle: %s %s %.2f", command.mode, command.reason, command.speed_fraction)
    if command.stop or command.mode != "LINEAR":
        raise RuntimeError(f"the benchmark scene should evade, got: {command.reason}")
    out = {
        "planner_ms": median_ms(lambda: planner.step(busy, state, 0.0), repeats=2000, warmup=50),
        "planner_idle_ms": median_ms(
            lambda: planner.step(empty, state, 0.0), repeats=2000, warmup=50
        ),
    }
    log.info("planner cycle: median %.4f ms (empty cell %.4f ms)", *out.values())
    return out

"""Small fakes for the planning tests: perception results, robot states, a calibration;
and the check that two evasion plans are the same."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.transforms import apply_transform, invert_transform
from flexfence.planning.evasion import EvasionPlan
from flexfence.planning.inputs import PerceptionSnapshot
from flexfence.planning.routine import pose_tool_down
from flexfence.robot import kinematics
from flexfence.robot.state import RobotState
from flexfence.sim.camera import camera_model_from_config, look_at

FakeResult = PerceptionSnapshot
"""The planning tests' perception result: the planner's own plain stand-in."""


def state_at_tcp(
    position_m: tuple[float, float, float],
    t_s: float = 0.0,
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> RobotState:
    """A robot state with the TCP at ``position_m`` (tool down) moving at ``velocity_m_s``:
    its joints the arm's nearest solution to the upright pose, its joint velocities the
    least-squares ones of that TCP velocity (the orientation held)."""
    arm = kinematics.default_arm()
    T = pose_tool_down(position_m)
    q = kinematics.nearest_solution(arm, T, np.array([0.0, -0.5, -1.0, 0.0, 1.0, 0.0]))
    assert q is not None, f"TCP {position_m} unreachable"
    twist = np.concatenate([np.asarray(velocity_m_s, np.float64), np.zeros(3)])
    qd = np.linalg.lstsq(kinematics.jacobian(arm, q), twist, rcond=None)[0]
    return RobotState(
        t_s=t_s,
        q_rad=q,
        T_base_tcp=T,
        tcp_velocity_m_s=np.asarray(velocity_m_s, dtype=np.float64),
        qd_rad_s=np.asarray(qd, np.float64),
        moving=bool(np.any(np.asarray(velocity_m_s) != 0.0)),
    )


def T_robot_camera_of(config: CellConfig) -> NDArray[np.float64]:
    """The configured camera pose (the simulated cell's) as ``T_robot_camera``."""
    cam = config.cameras[0]
    return look_at(cam.position_m, cam.look_at_m, cam.image_up_m)


def calibration_for(config: CellConfig, residual_m: float = 0.0) -> CalibrationRecord:
    """A calibration record whose fit is the configured camera pose.

    ``residual_m`` moves the first marker's robot point up by that much, so the
    fit's largest residual is a little below it.
    """
    T = T_robot_camera_of(config)
    robot = np.array(
        [[0.5, 0.5, 0.0], [1.5, 0.5, 0.0], [1.5, -0.5, 0.0], [0.5, -0.5, 0.3]], dtype=np.float64
    )
    camera_points = apply_transform(invert_transform(T), robot)
    robot_measured = robot.copy()
    robot_measured[0, 2] += residual_m
    cam = config.cameras[0]
    return CalibrationRecord(
        camera_id=cam.id,
        width_px=cam.width_px,
        height_px=cam.height_px,
        method="least-squares",
        points_camera_m=camera_points,
        points_robot_m=robot_measured,
        pixels_rc=np.zeros((4, 2)),
        marker_radius_m=0.05,
        n_frames=1,
        base_centre_rc=(72.0, 88.0),
        base_radius_px=10.0,
        created_s=0.0,
    )


def camera_of(config: CellConfig) -> CameraModel:
    return camera_model_from_config(config.cameras[0])


def borderline_pixels(config: CellConfig, points_robot_m: NDArray[np.float64]) -> NDArray[np.int32]:
    """int32 (M, 2) ``(row, col)`` pixels where robot-frame points (M, 3) appear.

    Points outside the view are clipped to the image border, as the reachable
    space's rays stop there (Thesis 5.5.3).
    """
    camera = camera_of(config)
    T_camera_robot = invert_transform(T_robot_camera_of(config))
    rc = np.floor(camera.project(apply_transform(T_camera_robot, points_robot_m)))
    rows = np.clip(rc[:, 0], 0, camera.height_px - 1)
    cols = np.clip(rc[:, 1], 0, camera.width_px - 1)
    return np.stack([rows, cols], axis=1).astype(np.int32)


def ring_points(
    radius_m: float | NDArray[np.float64], height_m: float, step_deg: float = 5.0
) -> NDArray[np.float64]:
    """Points (N, 3) around axis 1 at ``radius_m`` (scalar or per angle), at ``height_m``."""
    angles = np.radians(np.arange(-180.0, 180.0, step_deg))
    r = np.broadcast_to(np.asarray(radius_m, dtype=np.float64), angles.shape)
    return np.stack([r * np.cos(angles), r * np.sin(angles), np.full_like(angles, height_m)], 1)


def assert_same_plan(fast: EvasionPlan, reference: EvasionPlan) -> None:
    """Every field, to the bit (the fast form reorders no arithmetic)."""
    assert (fast.status, fast.reason, fast.relocated, fast.ptp_free) == (
        reference.status,
        reference.reason,
        reference.relocated,
        reference.ptp_free,
    )
    np.testing.assert_array_equal(fast.path_xy_m, reference.path_xy_m)
    np.testing.assert_array_equal(fast.goal_xy_m, reference.goal_xy_m)
    for name in ("angles_rad", "distance_m", "xy_m"):
        np.testing.assert_array_equal(getattr(fast.safety, name), getattr(reference.safety, name))
    assert (fast.safety.reference_rad, fast.safety.sign, fast.safety.margin_m) == (
        reference.safety.reference_rad,
        reference.safety.sign,
        reference.safety.margin_m,
    )

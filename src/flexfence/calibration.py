"""Calibration of camera to robot against the simulated cell (Thesis 3.3, 4.3.5, 5.5.2, 7.2).

Two procedures, both ending in the calibration file the runtime loads
(:mod:`flexfence.geometry.calibration_file`):

``three-point`` (the thesis, 3.3 / 4.3.5 / 5.5.2)
    Three reflective balls lie on marked floor positions whose robot-frame
    coordinates are fixed (the "hard-coded" ones,
    :data:`flexfence.sim.layout.REFERENCE_MARKERS`, ball centres). The camera
    takes :data:`~flexfence.geometry.markers.DEFAULT_MARKER_FRAMES` frames, the
    balls are found in the per-pixel median amplitude image (or at the pixels
    the user enters, the thesis's manual aiming), numbered by their mutual
    distances, and the transform is built by the thesis's construction
    (fig. 63, eq. 9-12).

``auto`` (the outlook, 7.2)
    The robot carries a reflective ball centred on its TCP to a set of poses
    spread over the work space (:data:`CALIBRATION_POSITIONS_M`, tool pointing
    up so the wrist does not hide the ball from the overhead camera). At each
    pose the ball is found and measured; its camera-frame centre is paired with
    the TCP position the controller reports (forward kinematics), and the
    transform is the least-squares fit over all poses.

Both derive the robot base's centre and radius in the image from the
transform and the robot model (7.2: "the position of the robot base's centre
can be calculated as well ... its radius could be extracted from known
physical parameters of the robot"), so nobody has to aim at the base.

In the simulation the true ``T_robot_camera`` is known, so the result also
says how far the solved transform is from it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.errors import CalibrationError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord, save_calibration
from flexfence.geometry.markers import (
    DEFAULT_MARKER_FRAMES,
    MarkerObservation,
    detect_markers,
    locate_marker,
    locate_marker_at_pixel,
    median_images,
)
from flexfence.geometry.transforms import (
    RigidFit,
    apply_transform,
    invert_transform,
    least_squares_transform,
    match_by_distances,
    three_point_transform,
    transform_error,
)
from flexfence.robot import kinematics

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Method = Literal["three-point", "auto"]

TOOL_MARKER_RADIUS_M = 0.10
"""Radius of the ball the robot carries (m). It must stand out of the tool and wrist
capsules of the default arm (radii 0.06 and 0.08 m) to be seen at all."""

AUTO_FRAMES_PER_POSE = 50
"""Frames per pose in the automated calibration (each pose is one of many points)."""

MIN_AUTO_POSES = 6
"""The automated calibration needs the tool marker at this many poses at least."""

MAX_RESIDUAL_M = 0.03
"""A calibration whose worst point misses by more than this (m) is refused."""

CALIBRATION_POSITIONS_M: tuple[tuple[float, float, float], ...] = tuple(
    (round(r * math.cos(math.radians(az)), 4), round(r * math.sin(math.radians(az)), 4), z)
    for az, r, z in (
        (-120.0, 1.0, 0.9),
        (-90.0, 1.0, 1.4),
        (-60.0, 1.3, 0.4),
        (-30.0, 0.7, 1.4),
        (-30.0, 1.3, 0.9),
        (0.0, 1.3, 0.4),
        (0.0, 1.0, 1.4),
        (30.0, 1.0, 0.9),
        (60.0, 0.7, 1.4),
        (60.0, 1.3, 0.9),
        (90.0, 1.0, 0.9),
        (120.0, 1.3, 0.4),
    )
)
"""TCP positions (robot frame, m) of the automated calibration: azimuth -120..120 deg
around the base, 0.7-1.3 m out, 0.4-1.4 m high, all in view of the default camera."""

HOME_JOINTS_DEG = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
"""Where the robot waits while the floor markers are measured (clear of them)."""


# --------------------------------------------------------------------------- poses and base


def calibration_poses(
    arm: kinematics.ArmModel,
    positions_m: Sequence[Sequence[float]] = CALIBRATION_POSITIONS_M,
) -> list[FloatArray]:
    """Joint angles (6,) rad reaching each TCP position with the tool pointing straight up.

    Of the inverse-kinematics solutions the one with the smallest joint
    excursion is taken.

    Raises
    ------
    CalibrationError
        A position is out of reach.
    """
    poses = []
    for position in positions_m:
        T = np.eye(4)
        T[:3, 3] = np.asarray(position, dtype=float)
        T[:3, 0] = (1.0, 0.0, 0.0)
        T[:3, 1] = (0.0, 1.0, 0.0)
        T[:3, 2] = (0.0, 0.0, 1.0)
        solutions = kinematics.inverse(arm, T)
        if not solutions:
            raise CalibrationError(
                f"calibration position {tuple(position)} m is out of the robot's reach with "
                "the tool pointing up; choose positions inside the work space"
            )
        poses.append(min(solutions, key=lambda s: float(np.abs(s.q_rad).sum())).q_rad)
    return poses


def base_circle_px(
    camera: CameraModel, T_robot_camera: FloatArray, arm: kinematics.ArmModel, n_rim: int = 90
) -> tuple[tuple[float, float], float]:
    """The robot base in the image: centre ``(row, col)`` and radius in pixels (Thesis 5.2.3, 7.2).

    The base is the cylinder of ``arm.base_radius_m`` and ``arm.base_height_m``
    around axis 1. Its top rim is projected through the transform; the centre
    is the image of the rim's centre and the radius the largest distance of a
    rim point from it, so the circle covers the top of the base.

    Parameters
    ----------
    camera:
        The camera model.
    T_robot_camera:
        float (4, 4), camera-frame to robot-frame transform.
    arm:
        The robot model (base radius and height).
    """
    T_camera_robot = invert_transform(T_robot_camera)
    angles = np.linspace(0.0, 2.0 * math.pi, n_rim, endpoint=False)
    rim = np.stack(
        [
            arm.base_radius_m * np.cos(angles),
            arm.base_radius_m * np.sin(angles),
            np.full_like(angles, arm.base_height_m),
        ],
        axis=1,
    )
    centre_3d = np.array([0.0, 0.0, arm.base_height_m])
    centre = camera.project(apply_transform(T_camera_robot, centre_3d))
    rim_px = camera.project(apply_transform(T_camera_robot, rim))
    radius = float(np.nanmax(np.linalg.norm(rim_px - centre, axis=1)))
    return (float(centre[0]), float(centre[1])), radius


# --------------------------------------------------------------------------- the simulated cell


def _capture(world: Any, n_frames: int, t0_s: float, period_s: float, seq0: int) -> list[Frame]:
    frames = []
    for k in range(n_frames):
        renders, _ = world.render(t0_s + k * period_s, seq0 + k)
        frames.append(renders[0].frame)
    return frames


def _three_point(
    world: Any,
    camera: CameraModel,
    n_frames: int,
    period_s: float,
    marker_pixels: Sequence[tuple[int, int]] | None,
) -> tuple[RigidFit, list[MarkerObservation], float]:
    from flexfence.sim.layout import REFERENCE_MARKERS

    reference = np.array([m.centre_m for m in REFERENCE_MARKERS], dtype=float)
    radius = float(REFERENCE_MARKERS[0].radius_m)
    world.set_robot_joints(np.radians(HOME_JOINTS_DEG))
    frames = _capture(world, n_frames, 0.0, period_s, 0)
    medians = median_images(frames)
    if marker_pixels is not None:
        if len(marker_pixels) != len(reference):
            raise CalibrationError(
                f"{len(marker_pixels)} marker pixel(s) entered, the three-point method needs "
                f"{len(reference)}, in marker order 1, 2, 3"
            )
        observations = [
            locate_marker_at_pixel(camera, medians, pixel, radius_m=radius)
            for pixel in marker_pixels
        ]
    else:
        blobs = detect_markers(medians.amplitude, medians.distance_m)
        if len(blobs) < len(reference):
            raise CalibrationError(
                f"found {len(blobs)} reflective marker(s) in the image, need "
                f"{len(reference)}; put every reference ball on its marked position, clear "
                "the view, or enter the marker pixels by hand"
            )
        found = [locate_marker(camera, medians, b, radius_m=radius) for b in blobs[:5]]
        points = np.array([o.centre_camera_m for o in found])
        order = match_by_distances(points, reference)
        observations = [found[i] for i in order]
    points_camera = np.array([o.centre_camera_m for o in observations])
    fit = three_point_transform(points_camera, reference)
    return fit, observations, radius


def _auto(
    world: Any,
    camera: CameraModel,
    arm: kinematics.ArmModel,
    n_frames: int,
    period_s: float,
    positions_m: Sequence[Sequence[float]],
    min_poses: int,
) -> tuple[RigidFit, list[MarkerObservation], float]:
    radius = float(world.tool_marker_radius_m)
    poses = calibration_poses(arm, positions_m)
    observations: list[MarkerObservation] = []
    tcp_points: list[FloatArray] = []
    fit: RigidFit | None = None
    t0 = 0.0
    for index, q in enumerate(poses):
        world.set_robot_joints(q)
        frames = _capture(world, n_frames, t0, period_s, index * n_frames)
        t0 += n_frames * period_s
        medians = median_images(frames)
        blobs = detect_markers(medians.amplitude, medians.distance_m)
        tcp = kinematics.forward(arm, q)[:3, 3]
        if not blobs:
            log.warning("pose %d: tool marker not found in the image, pose skipped", index + 1)
            continue
        blob = blobs[0]
        if fit is not None:
            # Once a first transform exists, take the blob nearest the predicted marker.
            predicted = camera.project(apply_transform(fit.T_camera_robot, tcp))
            blob = min(blobs, key=lambda b: float(np.hypot(*(np.array(b.centroid_rc) - predicted))))
        try:
            observation = locate_marker(camera, medians, blob, radius_m=radius)
        except CalibrationError as exc:
            log.warning("pose %d: %s; pose skipped", index + 1, exc)
            continue
        observations.append(observation)
        tcp_points.append(tcp)
        log.info(
            "pose %d: marker at pixel (%.2f, %.2f), TCP %s m",
            index + 1,
            *observation.pixel_rc,
            np.round(tcp, 3).tolist(),
        )
        if len(observations) >= 3:
            try:
                fit = least_squares_transform(
                    [o.centre_camera_m for o in observations], np.array(tcp_points)
                )
            except CalibrationError:
                fit = None
    if len(observations) < min_poses:
        raise CalibrationError(
            f"the tool marker was found at only {len(observations)} of {len(poses)} poses "
            f"(need {min_poses}); check that the robot carries the reflective ball on its "
            "TCP and that the poses are in the camera's view"
        )
    fit = least_squares_transform(
        np.array([o.centre_camera_m for o in observations]), np.array(tcp_points)
    )
    return fit, observations, radius


def run_calibration(
    method: Method,
    *,
    config: CellConfig | None = None,
    seed: int = 0,
    frames: int | None = None,
    out_path: str | Path | None = None,
    marker_pixels: Sequence[tuple[int, int]] | None = None,
    positions_m: Sequence[Sequence[float]] = CALIBRATION_POSITIONS_M,
    min_poses: int = MIN_AUTO_POSES,
    max_residual_m: float = MAX_RESIDUAL_M,
) -> dict[str, Any]:
    """Calibrate camera 0 of the simulated cell and (given ``out_path``) write the file.

    Parameters
    ----------
    method:
        ``"three-point"``: the thesis's reference balls and construction
        (5.5.2); ``"auto"``: the robot carries a ball through
        ``positions_m`` and the least-squares fit solves (7.2).
    config:
        The cell (default :class:`~flexfence.config.CellConfig()`), camera 0 is calibrated.
    seed:
        Seed of the simulated cell's noise.
    frames:
        Frames per measurement: default 500 for the three-point method
        (Thesis 4.3.5) and :data:`AUTO_FRAMES_PER_POSE` per pose for ``auto``.
    out_path:
        Where to write the calibration file; None writes nothing.
    marker_pixels:
        Three-point method only: ``(row, col)`` of markers 1, 2, 3 entered by
        hand (Thesis 4.3.5, fig. 29b) instead of the automatic detection.
    positions_m:
        ``auto`` only: TCP positions to visit (robot frame, m).
    min_poses:
        ``auto`` only: fewest poses at which the marker must be found.
    max_residual_m:
        Refuse a calibration whose worst point residual exceeds this.

    Returns
    -------
    dict
        JSON-ready: ``method``, ``camera_id``, ``n_points``, ``frames_per_point``,
        ``T_robot_camera`` (4x4 list), ``residuals_mm`` (per point),
        ``rms_residual_mm``, ``max_residual_mm``, ``base_centre_rc`` ([row,
        col]), ``base_radius_px``, ``pixels_rc`` (per point), ``out_path``
        (str or None) and the simulation's truth: ``true_error_mm`` (distance
        of the solved camera origin from the true one), ``true_error_deg``
        (rotation angle between solved and true), ``true_workspace_error_mm``
        (largest error of a mapped point in the work space, floor to 2 m),
        ``true_base_centre_rc``, ``true_base_radius_px``, ``base_centre_error_px``
        and ``base_radius_error_px``.

    Raises
    ------
    CalibrationError
        Too few markers found, collinear or coincident points, a marker not
        valid in enough frames, or residuals above ``max_residual_m``; the
        message says what to fix.
    """
    from flexfence.sim.scenario import Scenario
    from flexfence.sim.world import SimWorld

    if method not in ("three-point", "auto"):
        raise ValueError(f"method must be 'three-point' or 'auto', got {method!r}")
    config = CellConfig() if config is None else config
    if method == "three-point":
        n_frames = DEFAULT_MARKER_FRAMES if frames is None else int(frames)
        scenario_data: dict[str, Any] = {
            "name": "calibration-three-point",
            "markers": True,
            "robot": {"waypoints_deg": [list(HOME_JOINTS_DEG)]},
        }
    else:
        n_frames = AUTO_FRAMES_PER_POSE if frames is None else int(frames)
        scenario_data = {
            "name": "calibration-auto",
            "markers": False,
            "robot": {
                "waypoints_deg": [list(HOME_JOINTS_DEG)],
                "tool_marker_radius_m": TOOL_MARKER_RADIUS_M,
            },
        }
    if n_frames < 1:
        raise ValueError(f"frames must be >= 1, got {n_frames}")
    world = SimWorld(Scenario.model_validate(scenario_data), config, seed=seed)
    sim_camera = world.cameras[0]
    camera = sim_camera.model
    period_s = 1.0 / sim_camera.config.frame_rate_hz
    arm = world.arm
    log.info(
        "calibrating camera %s by the %s method, %d frames", camera.camera_id, method, n_frames
    )

    if method == "three-point":
        fit, observations, radius = _three_point(world, camera, n_frames, period_s, marker_pixels)
    else:
        fit, observations, radius = _auto(
            world, camera, arm, n_frames, period_s, positions_m, min_poses
        )
    residuals = fit.residuals_m
    log.info(
        "residuals per point [mm]: %s; RMS %.2f mm, max %.2f mm",
        np.round(residuals * 1e3, 2).tolist(),
        fit.rms_residual_m * 1e3,
        fit.max_residual_m * 1e3,
    )
    if fit.max_residual_m > max_residual_m:
        worst = int(np.argmax(residuals))
        raise CalibrationError(
            f"point {worst + 1} misses by {residuals[worst] * 1e3:.0f} mm (allowed "
            f"{max_residual_m * 1e3:.0f} mm): a marker was mistaken or moved; check the "
            "markers and calibrate again"
        )
    base_centre, base_radius = base_circle_px(camera, fit.T_robot_camera, arm)

    T_true = sim_camera.T_world_camera
    error_m, error_deg = transform_error(fit.T_robot_camera, T_true)
    true_centre, true_radius = base_circle_px(camera, T_true, arm)
    result: dict[str, Any] = {
        "method": method,
        "solver": fit.method,
        "camera_id": camera.camera_id,
        "n_points": len(observations),
        "frames_per_point": n_frames,
        "marker_radius_m": radius,
        "T_robot_camera": fit.T_robot_camera.tolist(),
        "residuals_mm": (residuals * 1e3).tolist(),
        "rms_residual_mm": fit.rms_residual_m * 1e3,
        "max_residual_mm": fit.max_residual_m * 1e3,
        "pixels_rc": [list(o.pixel_rc) for o in observations],
        "base_centre_rc": list(base_centre),
        "base_radius_px": base_radius,
        "true_error_mm": error_m * 1e3,
        "true_error_deg": error_deg,
        "true_workspace_error_mm": _workspace_error_m(fit.T_robot_camera, T_true) * 1e3,
        "true_base_centre_rc": list(true_centre),
        "true_base_radius_px": true_radius,
        "base_centre_error_px": float(np.hypot(*(np.subtract(base_centre, true_centre)))),
        "base_radius_error_px": abs(base_radius - true_radius),
        "out_path": None,
    }
    if out_path is not None:
        record = CalibrationRecord(
            camera_id=camera.camera_id,
            width_px=camera.width_px,
            height_px=camera.height_px,
            method=fit.method,
            points_camera_m=fit.points_camera_m,
            points_robot_m=fit.points_robot_m,
            pixels_rc=np.array([o.pixel_rc for o in observations], dtype=float),
            marker_radius_m=radius,
            n_frames=n_frames,
            base_centre_rc=base_centre,
            base_radius_px=base_radius,
        )
        result["out_path"] = str(save_calibration(record, out_path))
        log.info("calibration written to %s", result["out_path"])
    log.info(
        "truth: camera origin off by %.2f mm, rotation by %.3f deg, base centre by %.2f px",
        result["true_error_mm"],
        result["true_error_deg"],
        result["base_centre_error_px"],
    )
    return result


def _workspace_error_m(T_estimate: FloatArray, T_true: FloatArray) -> float:
    """Largest distance (m) between where the two transforms put the same camera point,
    over a grid spanning the cell's floor (x -1.5..1.8 m, y -1.9..1.9 m) up to 2 m."""
    x, y, z = np.meshgrid(
        np.linspace(-1.5, 1.8, 12), np.linspace(-1.9, 1.9, 12), np.linspace(0.0, 2.0, 5)
    )
    robot_points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    camera_points = apply_transform(invert_transform(T_true), robot_points)
    mapped = apply_transform(T_estimate, camera_points)
    return float(np.max(np.linalg.norm(mapped - robot_points, axis=1)))

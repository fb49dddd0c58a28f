"""The calibration procedures on any camera and robot (Thesis 3.3, 4.3.5, 5.5.2, 7.2).

Both procedures take a :class:`~flexfence.sensors.base.FrameSource` (the camera)
and a :class:`~flexfence.calibration.interfaces.CalibrationRobot` (read joints,
move, wait until still), and return a frozen :class:`CalibrationResult` that
becomes the calibration file the runtime loads
(:mod:`flexfence.geometry.calibration_file`). The simulated cell is one
implementation of both interfaces (:mod:`flexfence.calibration.simulated`), a
controller over TCP another (:mod:`flexfence.calibration.tcp`):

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

Scoring a result against the simulation's true transform lives in
:mod:`flexfence.evaluation.calibration_score`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from flexfence.calibration.interfaces import CalibrationRobot
from flexfence.errors import CalibrationError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.markers import (
    DEFAULT_MARKER_FRAMES,
    MarkerBlob,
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
)
from flexfence.robot import kinematics
from flexfence.sensors.base import FrameSource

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


# --------------------------------------------------------------------------- the procedures


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """A solved camera-to-robot calibration.

    Attributes
    ----------
    method: ``"three-point"`` or ``"auto"``.
    fit: the rigid fit: ``T_robot_camera`` (4, 4), points in both frames (N, 3) m,
        residuals (N,) m, solver name.
    observations: the marker measured at each point (pixel, camera-frame centre).
    frames_per_point: frames averaged per marker or pose.
    marker_radius_m: radius of the measured balls.
    base_centre_rc, base_radius_px: the robot base in the image, derived from the
        transform and the robot model (Thesis 7.2).
    """

    method: Method
    camera: CameraModel
    fit: RigidFit
    observations: tuple[MarkerObservation, ...]
    frames_per_point: int
    marker_radius_m: float
    base_centre_rc: tuple[float, float]
    base_radius_px: float

    @property
    def T_robot_camera(self) -> FloatArray:
        """float64 (4, 4): camera coordinates into the robot base frame."""
        return self.fit.T_robot_camera

    def to_json(self) -> dict[str, object]:
        """JSON-ready summary: the keys of ``flexfence calibrate --json`` (lengths in mm)."""
        residuals = self.fit.residuals_m
        return {
            "method": self.method,
            "solver": self.fit.method,
            "camera_id": self.camera.camera_id,
            "n_points": len(self.observations),
            "frames_per_point": self.frames_per_point,
            "marker_radius_m": self.marker_radius_m,
            "T_robot_camera": self.T_robot_camera.tolist(),
            "residuals_mm": (residuals * 1e3).tolist(),
            "rms_residual_mm": self.fit.rms_residual_m * 1e3,
            "max_residual_mm": self.fit.max_residual_m * 1e3,
            "pixels_rc": [list(o.pixel_rc) for o in self.observations],
            "base_centre_rc": list(self.base_centre_rc),
            "base_radius_px": self.base_radius_px,
        }

    def to_record(self) -> CalibrationRecord:
        """The calibration file's content (save with ``save_calibration``)."""
        camera = self.camera
        return CalibrationRecord(
            camera_id=camera.camera_id,
            width_px=camera.width_px,
            height_px=camera.height_px,
            method=self.fit.method,
            points_camera_m=self.fit.points_camera_m,
            points_robot_m=self.fit.points_robot_m,
            pixels_rc=np.array([o.pixel_rc for o in self.observations], dtype=float),
            marker_radius_m=self.marker_radius_m,
            n_frames=self.frames_per_point,
            base_centre_rc=self.base_centre_rc,
            base_radius_px=self.base_radius_px,
        )


def capture(source: FrameSource, n_frames: int) -> list[Frame]:
    """``n_frames`` consecutive frames of ``source`` (connected by the caller)."""
    return [source.read() for _ in range(n_frames)]


def three_point(
    source: FrameSource,
    robot: CalibrationRobot,
    reference_m: NDArray[np.float64],
    marker_radius_m: float,
    *,
    n_frames: int = DEFAULT_MARKER_FRAMES,
    marker_pixels: Sequence[tuple[int, int]] | None = None,
    home_q_rad: FloatArray | None = None,
) -> tuple[RigidFit, list[MarkerObservation]]:
    """The thesis's three-point calibration (Thesis 4.3.5, 5.5.2, fig. 63, eq. 9-12).

    The robot first goes to ``home_q_rad`` (clear of the floor markers); the
    balls, whose robot-frame centres are ``reference_m`` (3, 3) m, are found in
    the per-pixel median of ``n_frames`` frames (or at ``marker_pixels``, the
    thesis's manual aiming), numbered by their mutual distances, and the
    transform is built by the thesis's construction.
    """
    reference = np.asarray(reference_m, dtype=float)
    robot.move_joints(np.radians(HOME_JOINTS_DEG) if home_q_rad is None else home_q_rad)
    robot.wait_until_still()
    camera = source.camera
    medians = median_images(capture(source, n_frames))
    if marker_pixels is not None:
        if len(marker_pixels) != len(reference):
            raise CalibrationError(
                f"{len(marker_pixels)} marker pixel(s) entered, the three-point method needs "
                f"{len(reference)}, in marker order 1, 2, 3"
            )
        observations = [
            locate_marker_at_pixel(camera, medians, pixel, radius_m=marker_radius_m)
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
        found = [locate_marker(camera, medians, b, radius_m=marker_radius_m) for b in blobs[:5]]
        points = np.array([o.centre_camera_m for o in found])
        order = match_by_distances(points, reference)
        observations = [found[i] for i in order]
    points_camera = np.array([o.centre_camera_m for o in observations])
    return three_point_transform(points_camera, reference), observations


def auto(
    source: FrameSource,
    robot: CalibrationRobot,
    arm: kinematics.ArmModel,
    marker_radius_m: float,
    *,
    n_frames: int = AUTO_FRAMES_PER_POSE,
    positions_m: Sequence[Sequence[float]] = CALIBRATION_POSITIONS_M,
    min_poses: int = MIN_AUTO_POSES,
    max_residual_m: float = MAX_RESIDUAL_M,
) -> tuple[RigidFit, list[MarkerObservation]]:
    """The automated calibration with a robot-carried ball (Thesis 7.2).

    At each TCP position (tool up) the robot stops, ``n_frames`` frames are
    averaged, the ball is found and paired with the TCP position forward
    kinematics gives for the joints the robot *reports* (not the commanded ones);
    the transform is the least-squares fit over every pose where it was found.
    Blobs that stay at one pixel from pose to pose are not the marker
    (:func:`static_blobs`); a pose that misses the fit by more than
    ``max_residual_m`` is dropped, worst first, while more than ``min_poses`` remain.
    """
    camera = source.camera
    poses = calibration_poses(arm, positions_m)
    observations: list[MarkerObservation] = []
    tcp_points: list[FloatArray] = []
    fit: RigidFit | None = None
    # Every pose is measured first: a bright spot that stays at one pixel while the TCP
    # moves is no tool marker (a reflector in the cell, e.g. seen by an oblique camera).
    measured = []
    for q in poses:
        robot.move_joints(q)
        robot.wait_until_still()
        tcp = kinematics.forward(arm, robot.read_joints())[:3, 3]
        medians = median_images(capture(source, n_frames))
        measured.append((tcp, medians, detect_markers(medians.amplitude, medians.distance_m)))
    static = static_blobs([blobs for _, _, blobs in measured])
    for index, (tcp, medians, found) in enumerate(measured):
        blobs = [b for b in found if not _near_any(b.centroid_rc, static)]
        if found and not blobs:
            log.warning("pose %d: only blobs that do not move with the TCP", index + 1)
        if not blobs:
            log.warning("pose %d: tool marker not found in the image, pose skipped", index + 1)
            continue
        blob = blobs[0]
        if fit is not None:
            # Once a first transform exists, take the blob nearest the predicted marker.
            predicted = camera.project(apply_transform(fit.T_camera_robot, tcp))
            blob = min(blobs, key=lambda b: float(np.hypot(*(np.array(b.centroid_rc) - predicted))))
        try:
            observation = locate_marker(camera, medians, blob, radius_m=marker_radius_m)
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
    # A marker partly hidden (by the arm, seen from an oblique camera) puts its centre
    # centimetres off: drop the worst pose while one misses and enough poses remain.
    while fit.max_residual_m > max_residual_m and len(observations) > min_poses:
        worst = int(np.argmax(fit.residuals_m))
        log.warning(
            "marker at pixel (%.1f, %.1f) misses the fit by %.0f mm (limit %.0f mm): pose dropped",
            *observations[worst].pixel_rc,
            fit.residuals_m[worst] * 1e3,
            max_residual_m * 1e3,
        )
        del observations[worst], tcp_points[worst]
        fit = least_squares_transform(
            np.array([o.centre_camera_m for o in observations]), np.array(tcp_points)
        )
    return fit, observations


STATIC_BLOB_PX = 1.5
"""A blob within this many pixels of one in other poses stands still (:func:`static_blobs`)."""


def _near_any(centroid_rc: tuple[float, float], points_rc: Sequence[tuple[float, float]]) -> bool:
    r, c = centroid_rc
    return any(math.hypot(r - pr, c - pc) <= STATIC_BLOB_PX for pr, pc in points_rc)


def static_blobs(
    blobs_per_pose: Sequence[Sequence[MarkerBlob]], min_poses: int = 3
) -> list[tuple[float, float]]:
    """Centroids ``(row, col)`` of blobs found at the same pixel in ``min_poses`` poses or more.

    The tool marker moves with the TCP from pose to pose (the calibration positions
    are metres apart), so a blob that stays put is a static reflector, never the
    marker.

    >>> from types import SimpleNamespace as B
    >>> still, moving = B(centroid_rc=(7.0, 107.5)), B(centroid_rc=(40.0, 50.0))
    >>> static_blobs([[still], [still, moving], [still, B(centroid_rc=(60.0, 90.0))]])
    [(7.0, 107.5)]
    """
    centroids = [
        [(float(b.centroid_rc[0]), float(b.centroid_rc[1])) for b in blobs]
        for blobs in blobs_per_pose
    ]
    found: list[tuple[float, float]] = []
    for k, pose in enumerate(centroids):
        for rc in pose:
            if _near_any(rc, found):
                continue
            poses = 1 + sum(_near_any(rc, other) for j, other in enumerate(centroids) if j != k)
            if poses >= min_poses:
                found.append(rc)
    return found


def finish(
    method: Method,
    camera: CameraModel,
    arm: kinematics.ArmModel,
    fit: RigidFit,
    observations: Sequence[MarkerObservation],
    *,
    frames_per_point: int,
    marker_radius_m: float,
    max_residual_m: float = MAX_RESIDUAL_M,
) -> CalibrationResult:
    """Check the residuals and derive the base circle: the frozen result.

    Raises
    ------
    CalibrationError
        The worst point misses by more than ``max_residual_m``.
    """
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
    return CalibrationResult(
        method=method,
        camera=camera,
        fit=fit,
        observations=tuple(observations),
        frames_per_point=frames_per_point,
        marker_radius_m=marker_radius_m,
        base_centre_rc=base_centre,
        base_radius_px=base_radius,
    )

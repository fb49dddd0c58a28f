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
    spread over the work space. At each pose the ball is found and measured;
    its camera-frame centre is paired with the TCP position the controller
    reports (forward kinematics), and the transform is the least-squares fit
    over all poses. It runs in two passes, as one would commission a cell
    whose camera pose is known only roughly or not at all: a first pass at
    generic poses (:data:`CALIBRATION_POSITIONS_M`, tool pointing up) gives a
    rough transform; from it the second pass chooses, out of
    :data:`CANDIDATE_POSITIONS_M`, poses this camera sees well
    (:func:`refinement_poses`: the tool pointing at the camera so the wrist
    hides behind the ball, the ball predicted unoccluded and in the image, the
    poses spread to make the fit's predicted work-space error smallest), and
    the calibration is the fit of the second pass.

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
from numpy.typing import ArrayLike, NDArray

from flexfence.calibration.interfaces import CalibrationRobot
from flexfence.errors import CalibrationError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import (
    CalibrationRecord,
    error_factors,
    predicted_error_m,
    workspace_grid_m,
)
from flexfence.geometry.capsules import Capsule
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
from flexfence.perception.robot_model import capsules_in_camera, render_depth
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
"""TCP positions (robot frame, m) of the automated calibration's first pass: azimuth
-120..120 deg around the base, 0.7-1.3 m out, 0.4-1.4 m high, all in view of the default
overhead camera (an oblique camera sees some of them)."""

CANDIDATE_POSITIONS_M: tuple[tuple[float, float, float], ...] = tuple(
    (round(r * math.cos(math.radians(az)), 4), round(r * math.sin(math.radians(az)), 4), z)
    for az in range(-165, 181, 15)
    for r in (0.55, 0.75, 0.95, 1.15, 1.35)
    for z in (0.3, 0.5, 0.7, 0.9, 1.1, 1.3, 1.5)
)
"""TCP positions (robot frame, m) the second pass chooses from, all around the base:
azimuth -165..180 deg in steps of 15, 0.55-1.35 m out and 0.3-1.5 m high in steps of
0.2 m (840 positions; most are out of a given camera's view or reach)."""

REFINE_POSES = 30
"""Poses of the automated calibration's second pass. chosen: 30, so that the predicted
error of the default cell's wide-angle camera stays within the 10 mm tolerance with room
(seeds 0-3 and 7: 20 poses gave 7-11 mm, 30 give 6.2-7.5 mm; the true error is 3-5 mm)."""

FIRST_PASS_MIN_POSES = 4
"""The first pass needs the marker at this many poses: enough for a rough transform."""

FIRST_PASS_FRAMES = 20
"""Frames per pose of the first pass at most: it needs a rough transform only."""

MIN_VISIBLE_FRACTION = 0.98
"""A pose is chosen only if at least this fraction of the ball's image is predicted free
of the arm (:func:`marker_visibility`)."""

IMAGE_MARGIN_PX = 2
"""A chosen pose keeps the whole ball this many pixels inside the image."""

MAX_MARKER_IMAGE_PX = 15.0
"""A chosen pose keeps the ball's image at most this wide (equivalent diameter, px): half
the marker detector's 31 px background window (:func:`~flexfence.geometry.markers.detect_markers`),
so that window's median stays the background around the ball. A nearer ball fills the
window, only part of it stands out, and its centre comes out millimetres off."""

PREDICTION_PX = 8.0
"""In the second pass a blob farther than this from the predicted marker is not it."""

TILT_STEPS = (1.0, 0.75, 0.5, 0.25, 0.0)
"""Tool axis tried at each candidate, as fractions of the way from straight up to
pointing at the camera, the first reachable and unoccluded one taken."""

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


def tool_axis_pose(
    arm: kinematics.ArmModel, position_m: ArrayLike, axis: ArrayLike
) -> FloatArray | None:
    """Joint angles (6,) rad putting the TCP at ``position_m`` with the tool's z axis
    along ``axis`` (robot frame), or None if out of reach.

    The ball on the TCP looks the same at any roll about the tool axis, so one roll
    is asked for; of the inverse-kinematics solutions the one with the smallest
    joint excursion is taken.

    >>> arm = kinematics.default_arm()
    >>> q = tool_axis_pose(arm, (1.0, 0.0, 1.4), (-0.6, 0.0, 0.8))
    >>> T = kinematics.forward(arm, q)
    >>> bool(np.allclose(T[:3, 3], (1.0, 0.0, 1.4)) and np.allclose(T[:3, 2], (-0.6, 0, 0.8)))
    True
    >>> tool_axis_pose(arm, (3.0, 0.0, 1.0), (0.0, 0.0, 1.0)) is None
    True
    """
    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - z * float(helper @ z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = np.asarray(position_m, dtype=float)
    solutions = kinematics.inverse(arm, T)
    if not solutions:
        return None
    return min(solutions, key=lambda s: float(np.abs(s.q_rad).sum())).q_rad


def marker_visibility(
    camera: CameraModel,
    T_camera_robot: FloatArray,
    arm: kinematics.ArmModel,
    q_rad: FloatArray,
    marker_radius_m: float,
    margin_px: int = IMAGE_MARGIN_PX,
    max_image_px: float = MAX_MARKER_IMAGE_PX,
) -> float:
    """Predicted fraction (0..1) of the tool ball's image that no part of the arm hides.

    The ball (on the TCP at ``q_rad``) and the robot model's capsules are
    rendered through ``T_camera_robot`` (4, 4), a rough transform is enough; the
    fraction counts the ball's pixels where the ball is nearer than every
    capsule. 0 if the ball, with ``margin_px``, is not wholly inside the image,
    is behind the camera, or its image is wider than ``max_image_px`` (the
    diameter of a disc of its pixel count).
    """
    tcp = kinematics.forward(arm, q_rad)[:3, 3]
    ball = Capsule(tcp, tcp.copy(), float(marker_radius_m), "tool_marker")
    ball_image = render_depth(camera, capsules_in_camera([ball], T_camera_robot))
    mask = ball_image.mask
    count = int(mask.sum())
    m = int(margin_px)
    if count == 0 or mask[:m].any() or mask[-m:].any() or mask[:, :m].any() or mask[:, -m:].any():
        return 0.0
    if 2.0 * math.sqrt(count / math.pi) > max_image_px:
        return 0.0
    links = render_depth(
        camera, capsules_in_camera(kinematics.link_capsules(arm, q_rad), T_camera_robot)
    )
    free = mask & (ball_image.depth_m < links.depth_m)
    return float(free.sum()) / count


@dataclass(frozen=True)
class PoseCandidate:
    """A pose the second pass may choose: TCP position (3,) m, joints (6,) rad, the
    predicted unoccluded fraction of the ball's image, the tilt step used."""

    position_m: FloatArray
    q_rad: FloatArray
    visible_fraction: float
    tilt: float


def pose_candidates(
    camera: CameraModel,
    T_robot_camera: FloatArray,
    arm: kinematics.ArmModel,
    marker_radius_m: float,
    positions_m: Sequence[Sequence[float]] = CANDIDATE_POSITIONS_M,
    min_visible: float = MIN_VISIBLE_FRACTION,
) -> list[PoseCandidate]:
    """Every position of ``positions_m`` the camera is predicted to see well, with its pose.

    ``T_robot_camera`` (4, 4) is a rough transform (the first pass's). At each
    position the tool axis is turned from straight up towards the camera's centre
    by the fractions :data:`TILT_STEPS` (pointing at the camera, the wrist is
    behind the ball); the first tilt that is reachable and leaves at least
    ``min_visible`` of the ball unoccluded and in the image is kept.
    """
    T_camera_robot = invert_transform(T_robot_camera)
    camera_centre = np.asarray(T_robot_camera, dtype=float)[:3, 3]
    up = np.array([0.0, 0.0, 1.0])
    found = []
    for position in positions_m:
        p = np.asarray(position, dtype=float)
        if not _may_be_seen(camera, T_camera_robot, p, marker_radius_m):
            continue
        towards = camera_centre - p
        towards /= np.linalg.norm(towards)
        for tilt in TILT_STEPS:
            axis = (1.0 - tilt) * up + tilt * towards
            if np.linalg.norm(axis) < 1e-6:
                continue
            q = tool_axis_pose(arm, p, axis)
            if q is None:
                continue
            visible = marker_visibility(camera, T_camera_robot, arm, q, marker_radius_m)
            if visible >= min_visible:
                found.append(PoseCandidate(p, q, visible, tilt))
                break
    return found


def _may_be_seen(
    camera: CameraModel, T_camera_robot: FloatArray, position_m: FloatArray, radius_m: float
) -> bool:
    """Quick test before the rendering: the ball's centre projects inside the image by
    its radius and the margin, and its image is not wider than the limit."""
    centre = apply_transform(T_camera_robot, position_m)
    distance = float(np.linalg.norm(centre))
    if centre[2] <= radius_m or distance <= radius_m:
        return False
    radius_px = max(camera.fx, camera.fy) * radius_m / distance
    if 2.0 * radius_px > MAX_MARKER_IMAGE_PX:
        return False
    row, col = camera.project(centre)
    pad = radius_px + IMAGE_MARGIN_PX
    return bool(pad <= row <= camera.height_px - pad and pad <= col <= camera.width_px - pad)


def choose_spread(
    points_robot_m: FloatArray, n: int, grid_m: FloatArray | None = None
) -> list[int]:
    """Indices of ``n`` of the points (K, 3) whose rigid fit errs least in the work space.

    Greedy: the first three are spread apart (the point farthest from the mean,
    then each next the farthest from those chosen); every next one is the point
    that makes the largest :func:`~flexfence.geometry.calibration_file.error_factors`
    over ``grid_m`` (default the work-space grid) smallest. That spreads the
    poses in the image and in depth, in the way that matters for the fit.

    >>> corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    >>> points = np.vstack([corners, [[0.5, 0.5, 0.5], [0.4, 0.5, 0.5], [0.5, 0.6, 0.5]]])
    >>> sorted(choose_spread(points, 8)) == list(range(8))
    True
    """
    points = np.asarray(points_robot_m, dtype=float)
    grid = workspace_grid_m((2, 2, 2)) if grid_m is None else np.asarray(grid_m, dtype=float)
    if len(points) <= n:
        return list(range(len(points)))
    chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    while len(chosen) < min(3, n):
        gaps = np.min(np.linalg.norm(points[:, None] - points[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(gaps)))
    while len(chosen) < n:
        best, best_factor = -1, math.inf
        for k in range(len(points)):
            if k in chosen:
                continue
            try:
                factor = float(np.max(error_factors(points[[*chosen, k]], grid)))
            except ValueError:  # still on a line
                continue
            if factor < best_factor:
                best, best_factor = k, factor
        if best < 0:
            break
        chosen.append(best)
    return chosen


def refinement_poses(
    camera: CameraModel,
    T_robot_camera: FloatArray,
    arm: kinematics.ArmModel,
    marker_radius_m: float,
    positions_m: Sequence[Sequence[float]] = CANDIDATE_POSITIONS_M,
    n_poses: int = REFINE_POSES,
) -> list[PoseCandidate]:
    """The second pass's poses for this camera, from a rough ``T_robot_camera`` (4, 4).

    :func:`pose_candidates` keeps the positions the camera sees well,
    :func:`choose_spread` picks ``n_poses`` of them; they are visited in the
    order of axis 1 so the moves between them stay short.
    """
    candidates = pose_candidates(camera, T_robot_camera, arm, marker_radius_m, positions_m)
    if not candidates:
        return []
    chosen = choose_spread(np.array([c.position_m for c in candidates]), n_poses)
    return sorted((candidates[k] for k in chosen), key=lambda c: float(c.q_rad[0]))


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

    @property
    def predicted_error_m(self) -> float:
        """Bound (m) on the error anywhere in the work space, from the fit alone
        (:func:`~flexfence.geometry.calibration_file.predicted_error_m`)."""
        return predicted_error_m(self.fit)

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
            "predicted_error_mm": _mm_or_none(self.predicted_error_m),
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


def _mm_or_none(value_m: float) -> float | None:
    return None if math.isinf(value_m) else value_m * 1e3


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
    refine: bool = True,
    candidates_m: Sequence[Sequence[float]] = CANDIDATE_POSITIONS_M,
    refine_poses: int = REFINE_POSES,
) -> tuple[RigidFit, list[MarkerObservation]]:
    """The automated calibration with a robot-carried ball (Thesis 7.2), in two passes.

    At each pose the robot stops, ``n_frames`` frames are averaged, the ball is
    found and paired with the TCP position forward kinematics gives for the joints
    the robot *reports* (not the commanded ones); the transform is the
    least-squares fit over every pose where it was found. Blobs that stay at one
    pixel from pose to pose are not the marker (:func:`static_blobs`); a pose that
    misses the fit by more than ``max_residual_m`` is dropped, worst first, while
    more than the pass's minimum remain.

    The first pass visits ``positions_m`` with the tool pointing up, takes at
    most :data:`FIRST_PASS_FRAMES` frames per pose and needs
    :data:`FIRST_PASS_MIN_POSES` (without ``refine``: ``n_frames`` and
    ``min_poses``, and its fit is the result): it knows nothing of the camera.
    With ``refine`` the second pass visits :func:`refinement_poses` chosen from
    ``candidates_m`` with the first pass's transform and needs ``min_poses``; its
    fit is the result. Should the second
    pass fail, the first pass's fit is kept if it has ``min_poses`` (its
    predicted error, :func:`~flexfence.geometry.calibration_file.predicted_error_m`,
    then says how good it is).
    """
    first_min = min(FIRST_PASS_MIN_POSES, min_poses) if refine else min_poses
    first = _calibration_pass(
        "first pass",
        source,
        robot,
        arm,
        calibration_poses(arm, positions_m),
        marker_radius_m,
        n_frames=min(n_frames, FIRST_PASS_FRAMES) if refine else n_frames,
        min_poses=first_min,
        max_residual_m=max_residual_m,
    )
    if not refine:
        return first
    rough, first_observations = first
    log.info(
        "first pass: %d poses, rms %.1f mm, predicted error %.1f mm; choosing the second pass",
        len(first_observations),
        rough.rms_residual_m * 1e3,
        predicted_error_m(rough) * 1e3,
    )
    chosen = refinement_poses(
        source.camera, rough.T_robot_camera, arm, marker_radius_m, candidates_m, refine_poses
    )
    try:
        if len(chosen) < min_poses:
            raise CalibrationError(
                f"only {len(chosen)} of the {len(candidates_m)} candidate positions are in "
                f"clear view of the camera (need {min_poses})"
            )
        return _calibration_pass(
            "second pass",
            source,
            robot,
            arm,
            [c.q_rad for c in chosen],
            marker_radius_m,
            n_frames=n_frames,
            min_poses=min_poses,
            max_residual_m=max_residual_m,
            rough=rough,
        )
    except CalibrationError as exc:
        if len(first_observations) < min_poses:
            raise
        log.warning("second pass failed (%s); the first pass's fit is kept", exc)
        return first


def _calibration_pass(
    name: str,
    source: FrameSource,
    robot: CalibrationRobot,
    arm: kinematics.ArmModel,
    poses: Sequence[FloatArray],
    marker_radius_m: float,
    *,
    n_frames: int,
    min_poses: int,
    max_residual_m: float,
    rough: RigidFit | None = None,
) -> tuple[RigidFit, list[MarkerObservation]]:
    """Measure the ball at ``poses`` and fit (:func:`auto`).

    ``rough``: a transform known before the pass; the blob nearest its
    prediction is taken from the first pose on, and none farther than
    :data:`PREDICTION_PX`. Without it, the first blob until three poses give a fit.
    """
    camera = source.camera
    observations: list[MarkerObservation] = []
    tcp_points: list[FloatArray] = []
    fit = rough
    # Without a rough transform nothing is known of the camera: generic poses it does not
    # see are expected (an oblique camera), so they are told at INFO level only.
    level = logging.INFO if rough is None else logging.WARNING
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
            log.log(level, "%s, pose %d: only blobs that do not move with the TCP", name, index + 1)
        if not blobs:
            log.log(
                level,
                "%s, pose %d: tool marker not found in the image, pose skipped",
                name,
                index + 1,
            )
            continue
        blob = blobs[0]
        if fit is not None:
            # Once a transform exists, take the blob nearest the predicted marker.
            predicted = camera.project(apply_transform(fit.T_camera_robot, tcp))
            blob = min(blobs, key=lambda b: float(np.hypot(*(np.array(b.centroid_rc) - predicted))))
            miss = float(np.hypot(*(np.array(blob.centroid_rc) - predicted)))
            if rough is not None and miss > PREDICTION_PX:
                log.warning(
                    "%s, pose %d: no blob within %.0f px of the predicted marker (nearest "
                    "%.0f px), pose skipped",
                    name,
                    index + 1,
                    PREDICTION_PX,
                    miss,
                )
                continue
        try:
            observation = locate_marker(camera, medians, blob, radius_m=marker_radius_m)
        except CalibrationError as exc:
            log.log(level, "%s, pose %d: %s; pose skipped", name, index + 1, exc)
            continue
        observations.append(observation)
        tcp_points.append(tcp)
        log.info(
            "%s, pose %d: marker at pixel (%.2f, %.2f), TCP %s m",
            name,
            index + 1,
            *observation.pixel_rc,
            np.round(tcp, 3).tolist(),
        )
        if rough is None and len(observations) >= 3:
            try:
                fit = least_squares_transform(
                    [o.centre_camera_m for o in observations], np.array(tcp_points)
                )
            except CalibrationError:
                fit = None
    if len(observations) < min_poses:
        raise CalibrationError(
            f"{name}: the tool marker was found at only {len(observations)} of {len(poses)} "
            f"poses (need {min_poses}); check that the robot carries the reflective ball on "
            "its TCP and that the poses are in the camera's view"
        )
    fit = least_squares_transform(
        np.array([o.centre_camera_m for o in observations]), np.array(tcp_points)
    )
    # A marker partly hidden (by the arm, seen from an oblique camera) puts its centre
    # centimetres off: drop the worst pose while one misses and enough poses remain.
    while fit.max_residual_m > max_residual_m and len(observations) > min_poses:
        worst = int(np.argmax(fit.residuals_m))
        log.log(
            level,
            "%s: marker at pixel (%.1f, %.1f) misses the fit by %.0f mm (limit %.0f mm): "
            "pose dropped",
            name,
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

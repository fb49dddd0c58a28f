"""What the page shows of one frame: each camera's layers and the 3-D scene (Thesis 4.2).

Live and recorded frames alike come as a :class:`FrameView`; :func:`camera_layers`
turns a camera's frame and result into PNG images (the page stacks them and
switches each on and off, like the thesis GUI's buttons, fig. 19), :func:`scene`
into the robot-frame geometry of the 3-D view. Perception results may be the
live objects (:class:`~flexfence.perception.pipeline.PerceptionResult`,
:class:`~flexfence.perception.fusion.FusedResult`) or the dicts of a recording
(:func:`~flexfence.sensors.mcap_recording.read_mcap`): fields are read by name
from either.

Everything here runs on the dashboard's threads, never on a stage's: nothing the
fence needs waits for it.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.frames import CameraModel, Frame
from flexfence.perception import display
from flexfence.perception import robot_model as rm
from flexfence.planning.command import Command
from flexfence.robot import kinematics
from flexfence.robot.state import RobotState

LAYERS = (
    "amplitude",
    "distance",
    "intrusion",
    "regions",
    "silhouette",
    "mismatch",
    "rings",
    "borderline",
    "path",
)
"""Layer names, bottom to top; ``amplitude`` and ``distance`` are images, the rest the
page draws from :func:`camera_layers`' masks and lines."""

#: Bits of the mask image: one per pixel layer.
BITS = {
    "intrusion": 1,
    "robot": 2,
    "object": 4,
    "silhouette": 8,
    "mismatch": 16,
    "ring_zero": 32,
    "ring_full": 64,
    "outline": 128,
}

PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]
"""PNG compression level 1: a few times faster than the default, a little larger."""

POINT_STRIDE = 3
"""Every this-many-th row and column of a camera's points goes to the 3-D view."""


@dataclass(frozen=True)
class CameraGeometry:
    """A camera as the dashboard draws it.

    ``T_robot_camera``: float64 (4, 4) camera to robot base frame (its calibration), or
    None (no silhouette, mismatch, path or 3-D points then). ``background_m``: float32
    (H, W) background distance, or None.
    """

    camera: CameraModel
    T_robot_camera: NDArray[np.float64] | None = None
    background_m: NDArray[np.float32] | None = None


@dataclass
class FrameView:
    """One frame as the page shows it, live or from a recording.

    frames, results: per camera, the primary first (a result may be missing: None).
    fused: the fused result (or the primary's when there is one camera).
    state: the robot at the capture time; command: the planner's command from the frame.
    path_xy_m: float64 (K, 2) the evasion path after the TCP, robot frame; None without.
    """

    seq: int
    t_s: float
    frames: list[Frame]
    results: list[Any]
    fused: Any = None
    state: RobotState | None = None
    command: Command | None = None
    path_xy_m: NDArray[np.float64] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def get(obj: Any, name: str, default: Any = None) -> Any:
    """Field ``name`` of a result object or a recorded result's dict."""
    if obj is None:
        return default
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def png(image: NDArray[np.uint8]) -> str:
    """A uint8 (H, W, 3) BGR image as a PNG data URL."""
    ok, data = cv2.imencode(".png", image, PNG_FAST)
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(data.tobytes()).decode("ascii")


def _edge(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """bool (H, W): the pixels of ``mask`` with a 4-neighbour outside it."""
    inner = mask.copy()
    inner[1:, :] &= mask[:-1, :]
    inner[:-1, :] &= mask[1:, :]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    return mask & ~inner


def _mask_of(result: Any, name: str, shape: tuple[int, int]) -> NDArray[np.bool_] | None:
    value = get(result, name)
    if isinstance(value, np.ndarray) and value.shape == shape:
        return value.astype(bool)
    return None


def robot_mask(result: Any, shape: tuple[int, int]) -> NDArray[np.bool_] | None:
    """bool (H, W): the robot's pixels (the model's, or the thesis's robot region)."""
    mask = _mask_of(result, "robot_mask", shape)
    if mask is not None and mask.any():
        return mask
    regions = get(result, "regions")
    label = int(get(result, "robot_region", 0) or 0)
    if isinstance(regions, np.ndarray) and regions.shape == shape and label:
        return np.asarray(regions == label)
    return mask


def expected_image(
    geometry: CameraGeometry, q_rad: NDArray[np.float64], arm: kinematics.ArmModel
) -> rm.ModelImage | None:
    """The robot model's expected image at ``q_rad`` (None without a calibration)."""
    if geometry.T_robot_camera is None:
        return None
    T_camera_robot = np.linalg.inv(geometry.T_robot_camera)
    capsules = rm.capsules_in_camera(kinematics.link_capsules(arm, q_rad), T_camera_robot)
    return rm.render_depth(geometry.camera, capsules)


def _project(geometry: CameraGeometry, points_robot_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """(row, col) (N, 2) of robot-frame points (N, 3) in the camera; NaN behind it."""
    assert geometry.T_robot_camera is not None
    T = np.linalg.inv(geometry.T_robot_camera)
    p = points_robot_m @ T[:3, :3].T + T[:3, 3]
    return geometry.camera.project(p)


def camera_layers(
    view: FrameView,
    index: int,
    geometry: CameraGeometry,
    config: CellConfig,
    arm: kinematics.ArmModel,
    wanted: Collection[str] = LAYERS,
) -> dict[str, Any]:
    """Camera ``index``'s layers of ``view`` for the page, at the camera's resolution.

    ``{"id", "width", "height", "images", "mask", "borderline", "path", "subgoal",
    "notes"}``: ``images`` the amplitude (equalised, Thesis eq. 4-5) and distance
    (coloured, Thesis 5.1.2) as PNG data URLs, if ``wanted``; ``mask`` uint8 (H, W)
    base64, one bit per pixel layer (:data:`BITS`: intrusions, robot and object regions
    (Thesis 4.2 fig. 19), the robot model's expected silhouette and its outline, the
    mismatch pixels, the outlines of the pixel-distance rings at the speed ramp's ends
    (Thesis 5.4)); ``borderline`` (M, 2) ``[row, col]`` of the reachable space
    (Thesis 5.5.3); ``path`` (K, 2) and ``subgoal`` (2,) the planned path and sub-goal
    projected into the camera. A layer without data is empty and its note says why."""
    frame = view.frames[index]
    result = view.results[index] if index < len(view.results) else None
    shape = frame.shape
    notes: dict[str, str] = {}
    images: dict[str, str] = {}
    if "amplitude" in wanted:
        images["amplitude"] = png(display.equalise_histogram(frame.amplitude))
    if "distance" in wanted:
        images["distance"] = png(display.distance_to_bgr(frame.distance))
    bits = np.zeros(shape, np.uint8)

    intrusion = _mask_of(result, "intrusion", shape)
    if intrusion is None:
        notes["intrusion"] = "no perception result for this frame"
    else:
        bits[intrusion] |= BITS["intrusion"]
    labels = get(result, "regions")
    if isinstance(labels, np.ndarray) and labels.shape == shape:
        objects = [int(v) for v in (get(result, "object_regions") or ())]
        bits[np.isin(labels, objects)] |= BITS["object"]
    robot = robot_mask(result, shape)
    if robot is not None:
        bits[robot] |= BITS["robot"]
    if {"silhouette", "mismatch"} & set(wanted):
        _model_bits(view, frame, geometry, config, arm, bits, notes)
    if "rings" in wanted:
        if robot is not None and robot.any():
            free = np.where(robot, 0, 255).astype(np.uint8)
            ring_px = cv2.distanceTransform(free, cv2.DIST_L2, 3)
            pl = config.planning
            bits[_edge(ring_px <= pl.speed_zero_at_px)] |= BITS["ring_zero"]
            bits[_edge(ring_px <= pl.speed_full_at_px)] |= BITS["ring_full"]
        else:
            notes["rings"] = "no robot region in this frame"

    borderline = get(result, "borderline")
    border = None
    if isinstance(borderline, np.ndarray) and borderline.ndim == 2 and len(borderline) > 1:
        border = np.asarray(borderline, np.int64).tolist()
    else:
        notes["borderline"] = "no reachable-space borderline (stage off or no base)"
    path, sub = None, None
    points = path_points(view)
    if points is not None and geometry.T_robot_camera is not None:
        rc = _project(geometry, points)
        path = [[round(float(r), 2), round(float(c), 2)] for r, c in rc if np.isfinite(r + c)]
        goal = subgoal(view)
        if goal is not None:
            r, c = _project(geometry, goal[None, :])[0]
            sub = [float(r), float(c)] if math.isfinite(r + c) else None
    elif geometry.T_robot_camera is None:
        notes["path"] = "no path drawn: needs the camera's calibration"
    else:
        notes["path"] = "no goal commanded (stopped, or the goal kept)"
    return {
        "id": frame.camera_id,
        "width": shape[1],
        "height": shape[0],
        "images": images,
        "mask": base64.b64encode(bits.tobytes()).decode("ascii"),
        "borderline": border,
        "path": path,
        "subgoal": sub,
        "notes": notes,
    }


def _model_bits(
    view: FrameView,
    frame: Frame,
    geometry: CameraGeometry,
    config: CellConfig,
    arm: kinematics.ArmModel,
    bits: NDArray[np.uint8],
    notes: dict[str, str],
) -> None:
    """The robot model's expected silhouette, its outline and the mismatch pixels (the
    pixels it predicts as robot, away from its outline, where the camera sees beyond),
    found with perception's own :func:`~flexfence.perception.robot_model.explain_robot`."""
    model = None
    if view.state is not None:
        model = expected_image(geometry, np.asarray(view.state.q_rad, np.float64), arm)
    if model is None or view.state is None:
        notes["silhouette"] = notes["mismatch"] = (
            "needs the camera's calibration and the robot state"
        )
        return
    silhouette = model.mask
    bits[silhouette] |= BITS["silhouette"]
    bits[_edge(silhouette)] |= BITS["outline"]
    pc = config.perception
    tolerance = rm.Tolerance(
        depth_noise_fraction=pc.depth_noise_fraction,
        calibration_error_m=pc.calibration_error_m,
        pose_timing_error_s=pc.pose_timing_error_s,
        robot_speed_m_s=float(view.state.tcp_speed_m_s),
    )
    background = geometry.background_m
    explained = rm.explain_robot(
        np.ascontiguousarray(frame.distance, np.float32),
        model,
        tolerance,
        background_m=None if background is None else np.asarray(background, np.float32),
        margin_px=pc.robot_margin_px,
    )
    bits[explained.mismatch_mask] |= BITS["mismatch"]
    notes["mismatch"] = f"{int(explained.mismatch_px)} px"


def tcp_m(view: FrameView) -> NDArray[np.float64] | None:
    if view.state is None:
        return None
    return np.asarray(view.state.T_base_tcp, np.float64)[:3, 3]


def subgoal(view: FrameView) -> NDArray[np.float64] | None:
    """float64 (3,) the commanded goal (an evasion sub-goal or the routine's goal), robot
    frame; None when the command keeps its goal or stops."""
    goal = None if view.command is None else view.command.goal
    if goal is None:
        return None
    return np.asarray(goal, np.float64)[:3, 3]


def path_points(view: FrameView) -> NDArray[np.float64] | None:
    """float64 (K, 3): TCP, the evasion path at the TCP's height (Thesis 5.5.5), or the
    straight move to the commanded goal; None without a robot state or goal."""
    tcp = tcp_m(view)
    if tcp is None:
        return None
    if view.path_xy_m is not None and len(view.path_xy_m):
        xy = np.asarray(view.path_xy_m, np.float64)
        rest = np.column_stack([xy, np.full(len(xy), tcp[2])])
        return np.vstack([tcp[None, :], rest])
    goal = subgoal(view)
    if goal is None:
        return None
    return np.vstack([tcp, goal])


def _floats(array: NDArray[Any] | None) -> str:
    """float32 values as base64 (little-endian) for the page's Float32Array."""
    if array is None:
        return ""
    return base64.b64encode(np.ascontiguousarray(array, "<f4").tobytes()).decode("ascii")


def _finite_or_none(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def scene(
    view: FrameView, geometries: Sequence[CameraGeometry], arm: kinematics.ArmModel
) -> dict[str, Any]:
    """The 3-D view's frame in the robot base frame, metres: each camera's points
    (float32 triples, base64), object points, the robot's capsules at the capture
    time, the separation line with its value and the required protective separation
    (``s_p_m`` of the command), the planned path and sub-goal."""
    cameras = []
    for frame, geometry in zip(view.frames, geometries, strict=False):
        if geometry.T_robot_camera is None:
            continue
        d = np.asarray(frame.distance, np.float64)[::POINT_STRIDE, ::POINT_STRIDE]
        rays = geometry.camera.unit_rays[::POINT_STRIDE, ::POINT_STRIDE]
        p = (rays * d[..., None]).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        T = geometry.T_robot_camera
        cameras.append(
            {
                "id": frame.camera_id,
                "points": _floats(p @ T[:3, :3].T + T[:3, 3]),
                "origin": [float(v) for v in T[:3, 3]],
            }
        )
    capsules = []
    if view.state is not None:
        for c in kinematics.link_capsules(arm, np.asarray(view.state.q_rad, np.float64)):
            capsules.append(
                {"name": c.name, "a": c.a_m.tolist(), "b": c.b_m.tolist(), "r": float(c.radius_m)}
            )
    fused = view.fused
    objects = get(fused, "object_points_m")
    robot_point = get(fused, "closest_robot_point_m")
    object_point = get(fused, "closest_object_point_m")
    separation = None
    if isinstance(robot_point, np.ndarray) and isinstance(object_point, np.ndarray):
        if np.all(np.isfinite(robot_point)) and np.all(np.isfinite(object_point)):
            separation = {"a": robot_point.tolist(), "b": object_point.tolist()}
    numbers = {} if view.command is None else view.command.numbers
    points = path_points(view)
    sub = subgoal(view)
    return {
        "cameras": cameras,
        "objects": _floats(objects if isinstance(objects, np.ndarray) else None),
        "capsules": capsules,
        "separation": separation,
        "separation_m": _finite_or_none(get(fused, "separation_m")),
        "required_m": _finite_or_none(numbers.get("s_p_m")),
        "path": None if points is None else points.tolist(),
        "subgoal": None if sub is None else sub.tolist(),
    }


def static_scene(
    config: CellConfig, space: Any = None, cameras: Sequence[CameraGeometry] = ()
) -> dict[str, Any]:
    """What does not change in a run: the static zones (two cylinders about axis 1,
    Thesis 2.1), the camera positions, and the monitored-space model's voxels
    (perception/monitored.py): the unmonitored ones and the shell of the monitored
    space, as float32 voxel centres (base64), robot frame."""
    pl = config.planning
    out: dict[str, Any] = {
        "zones": {
            "protective_m": pl.protective_field_mm / 1000.0,
            "warning_m": pl.warning_field_mm / 1000.0,
            "height_m": config.sim.wall_height_m,
        },
        "cameras": [
            {"id": g.camera.camera_id, "origin": [float(v) for v in g.T_robot_camera[:3, 3]]}
            for g in cameras
            if g.T_robot_camera is not None
        ],
        "voxel_m": None,
        "unmonitored": "",
        "reachable": "",
        "monitored_shell": "",
    }
    if space is None:
        return out
    from scipy import ndimage

    unmonitored = np.asarray(space.unmonitored, bool)
    reachable = np.asarray(space.unmonitored_reachable, bool)
    monitored = np.asarray(space.monitored, bool)
    # Coarser display voxels until few enough for a browser without a GPU: a display
    # voxel is unmonitored when any voxel in it is (never shows less than there is).
    factor = 1
    while int(unmonitored.sum()) > MAX_VOXELS and factor < 8:
        unmonitored, reachable, monitored = (
            _coarser(unmonitored, np.any),
            _coarser(reachable, np.any),
            _coarser(monitored, np.all),
        )
        factor *= 2
    voxel_m = float(space.voxel_m) * factor

    def centres(mask: NDArray[np.bool_]) -> str:
        ijk = np.argwhere(mask).astype(np.float64)
        return _floats(space.origin_m + (ijk + 0.5) * voxel_m)

    shell = monitored & ~ndimage.binary_erosion(monitored)
    out.update(
        voxel_m=voxel_m,
        unmonitored=centres(unmonitored),
        reachable=centres(reachable),
        monitored_shell=centres(shell),
    )
    return out


MAX_VOXELS = 20_000
"""Most unmonitored voxels the 3-D view draws (coarser display voxels beyond)."""


def _coarser(mask: NDArray[np.bool_], reduce: Any) -> NDArray[np.bool_]:
    """``mask`` (X, Y, Z) in blocks of 2x2x2, each ``reduce``d (``np.any``, ``np.all``)."""
    pad = [(0, n % 2) for n in mask.shape]
    m = np.pad(mask, pad, constant_values=reduce is np.all)
    x, y, z = (n // 2 for n in m.shape)
    return np.asarray(reduce(m.reshape(x, 2, y, 2, z, 2), axis=(1, 3, 5)))

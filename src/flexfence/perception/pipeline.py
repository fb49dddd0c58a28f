"""One call per frame: intrusions to reachable space (Thesis 4.3, fig. 19-30).

Two ways to find the robot (``PerceptionConfig.robot_method``): the thesis's
region holding the base circle with region-overlap collision (Thesis 5.2.4.3,
5.3), or the robot's model (Thesis 7.2, :mod:`flexfence.perception.robot_model`):
its expected image from the joints at capture time, its capsules and the
calibration, with objects = intrusions the model does not explain, a
conservative 3-D separation and seen contact. ``model`` is the default when a
calibration is given.

:class:`PerceptionPipeline` composes the stages of this package into one frozen
:class:`PerceptionResult` per frame. Intrusions, regions and the collision check
always run (the thesis's collision check "can not be deactivated", 4.3.4, and
needs the regions); depiction, pixel proximity, metric distance and reachable
space can be switched on and off like the thesis GUI's buttons (fig. 19). A
switched-off stage gives None in the result, never an older value.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.config import PerceptionConfig
from flexfence.errors import DataFileError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception import robot_model as rm
from flexfence.perception.background import Background
from flexfence.perception.collision import CollisionDetector
from flexfence.perception.display import distance_to_bgr, equalise_histogram
from flexfence.perception.intrusion import IntrusionDetector
from flexfence.perception.monitored import MonitoredSpace, lower_by_space
from flexfence.perception.proximity import (
    metric_distance_m,
    proximity_px,
)
from flexfence.perception.reachable import ReachableSpace
from flexfence.perception.regions import Regions, VirtualBase, find_regions, size_filter
from flexfence.robot.description import RobotDescription, ThesisDescription, as_description
from flexfence.robot.kinematics import (
    CAPSULE_NAMES,
    FIXED_CAPSULES,
    ArmModel,
)
from flexfence.robot.state import RobotState

#: A mixed pixel lies at least this share of the depth jump from both surfaces (the
#: simulated sensor mixes 15 to 85 %, docs/simulation.md; real footprints are similar).
MIXED_PIXEL_MIN_SHARE = 0.1

_EMPTY_POINTS = np.zeros((0, 3), np.float32)
_EMPTY_POINTS.setflags(write=False)

#: bool (K,) in :data:`~flexfence.robot.kinematics.CAPSULE_NAMES` order: the links that
#: move (every capsule but :data:`~flexfence.robot.kinematics.FIXED_CAPSULES`).
MOVING_CAPSULES = np.array([name not in FIXED_CAPSULES for name in CAPSULE_NAMES])
MOVING_CAPSULES.setflags(write=False)


@dataclass(frozen=True)
class Stages:
    """Which switchable stages run (Thesis fig. 19).

    ``separation`` (model method, beyond the thesis): the conservative separation with
    the shadows; off, ``separation_m`` is NaN and no closest pair is given (a fused
    camera's visible points are measured by the fusion instead).
    """

    depiction: bool = False
    proximity: bool = True
    metric_distance: bool = True
    reachable: bool = True
    separation: bool = True


def _readonly(array: NDArray[np.generic]) -> NDArray[np.generic]:
    array.setflags(write=False)
    return array


def _no_link_separation() -> NDArray[np.float64]:
    return _readonly(np.full(len(CAPSULE_NAMES), np.inf))  # type: ignore[return-value]


def _no_link_points(count: int = len(CAPSULE_NAMES)) -> NDArray[np.float64]:
    return _readonly(np.full((count, 3), np.nan))  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class PerceptionResult:
    """Everything perception found in one frame (ARCHITECTURE.md, Core types).

    Attributes
    ----------
    seq, camera_id, timestamp:
        The frame's sequence number, camera and capture time (s).
    intrusion:
        bool (H, W): filtered intrusions (Thesis 5.2.2), without the virtual base; the
        model method keeps only those nearer by the offset than the background's
        per-pixel minimum too (no flicker of a static depth edge).
    regions:
        int32 (H, W): region labels after the size filter, 0 = none (Thesis 5.2.4).
    robot_region:
        Label of the robot's region, 0 if none (Thesis 5.2.4.3).
    object_regions:
        Labels of every other region: dynamic objects.
    collision:
        The robot region overlaps an object region of the previous frame (Thesis 5.3).
    collision_region:
        That previous-frame region's label, None without a collision.
    distance_px:
        Robot to nearest object in pixel rings (Thesis 5.4); NaN when there is no
        robot or no object; None when the stage is off.
    distance_m:
        Smallest 3-D distance robot to object in metres (Thesis 7.2); NaN when either
        has no valid point; None when the stage is off.
    borderline:
        int32 (M, 2) ``(row, col)`` closed borderline of the reachable space
        (Thesis 5.5.3); None when the stage is off or there is no base.
    amplitude_bgr, distance_bgr:
        uint8 (H, W, 3) depiction images (Thesis 5.1); None when the stage is off.
    offset_flagged:
        The offset filter is above the 120 mm industrial limit (Thesis 6.2.1).
    timings_ms:
        Wall time per stage that ran, and ``total``, in milliseconds.
    robot_method:
        ``"thesis"`` or ``"model"``: how the robot was found.
    robot_mask:
        bool (H, W): the robot's pixels (thesis: its region; model: the pixels the
        model explains).
    separation_m:
        Robot to objects in metres, NaN without an object. Model: conservative 3-D
        separation of the *moving* links (every capsule but the fixed base,
        ``robot.kinematics.FIXED_CAPSULES``) from occupied or possibly occupied space
        (visible points, object shadows, the robot's shadow next to an object): the
        smallest of ``link_separation_m`` over the moving links, exact at any distance.
        Thesis: the metric distance between robot-region and object-region points
        (Thesis 7.2), NaN without a pair.
    closest_robot_point_m, closest_object_point_m:
        float64 (3,) the pair attaining the separation, robot base frame (model
        method); None otherwise.
    link_separation_m:
        float64 (K,), read-only, one entry per capsule of ``link_capsules``
        (``CAPSULE_NAMES`` order: base, shoulder, upper_arm, forearm, wrist, tool): that
        capsule's separation in metres from the same space, clamped at 0. Exact below
        the horizon ``PerceptionConfig.separation_horizon_m``; ``inf`` = nothing within
        the horizon (and without an object). Never above the capsule's true conservative
        distance. Thesis method (no model of the robot): every entry the thesis metric
        distance (a lower bound of every link's), 0 with objects but no distance, inf
        without objects. ``Stages.separation`` off: as without an object.
    link_robot_point_m, link_object_point_m:
        float64 (K, 3), read-only, robot base frame: per capsule the pair attaining its
        separation (the robot point on that capsule's surface); NaN rows where
        ``link_separation_m`` is inf, and in the thesis method (it has no pairs).
    contact:
        Model: at least ``contact_min_points`` visible object points whose measured
        depth agrees with a *moving* link's surface within the tolerance (Thesis 4.4.3
        latches it). Thesis: its collision flag (Thesis 5.3).
    contact_points:
        Number of such visible object points (model), 0 otherwise.
    object_points_m:
        float32 (K, 3) visible object points in the robot base frame; empty without
        a calibration.
    model_mismatch_px:
        Model: pixels the model predicts as robot (away from its outline) where the
        camera sees beyond it; 0 in the thesis method.
    model_mismatch:
        ``model_mismatch_px`` above its threshold (calibration wrong, pose stale,
        camera moved): the runtime stops the robot. False in the thesis method.
    invalid_fraction:
        Fraction of the monitored pixels without a valid distance in this frame.
    """

    seq: int
    camera_id: str
    timestamp: float
    intrusion: NDArray[np.bool_]
    regions: NDArray[np.int32]
    robot_region: int
    object_regions: tuple[int, ...]
    collision: bool
    collision_region: int | None
    distance_px: float | None
    distance_m: float | None
    borderline: NDArray[np.int32] | None
    amplitude_bgr: NDArray[np.uint8] | None
    distance_bgr: NDArray[np.uint8] | None
    offset_flagged: bool
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    robot_method: str = "thesis"
    robot_mask: NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), bool))
    separation_m: float = math.nan
    closest_robot_point_m: NDArray[np.float64] | None = None
    closest_object_point_m: NDArray[np.float64] | None = None
    link_separation_m: NDArray[np.float64] = field(default_factory=_no_link_separation)
    link_robot_point_m: NDArray[np.float64] = field(default_factory=_no_link_points)
    link_object_point_m: NDArray[np.float64] = field(default_factory=_no_link_points)
    contact: bool = False
    contact_points: int = 0
    object_points_m: NDArray[np.float32] = field(default_factory=lambda: _EMPTY_POINTS)
    model_mismatch_px: int = 0
    model_mismatch: bool = False
    invalid_fraction: float = 0.0

    @property
    def object_count(self) -> int:
        return len(self.object_regions)


class PerceptionPipeline:
    """The camera control thread's computation as one call per frame (Thesis 4.3).

    Parameters
    ----------
    camera:
        The camera model frames come from.
    background:
        Its background (Thesis 5.2.1); another camera's or resolution's is refused.
    config:
        Filter and size settings; the thesis defaults when None.
    base_centre_rc, base_radius_px:
        Virtual robot base (Thesis 5.2.3), pixel ``(row, col)`` and radius; None:
        no base, so no robot region and no reachable space.
    stages:
        Switchable stages.
    calibration:
        Camera-to-robot calibration (Thesis 4.3.5); makes ``model`` the default
        method, gives the virtual base when none is given, and puts object points
        into the robot base frame.
    arm:
        The robot's geometry for the model method: the thesis's ``ArmModel`` (default:
        ``default_arm()``) or any :class:`~flexfence.robot.description.RobotDescription`
        (an arm from its URDF); per-link results follow its ``capsule_names``.

    >>> from flexfence.perception.background import BackgroundBuilder
    >>> cam = CameraModel.from_fov(32, 24, 40, 30)
    >>> b = BackgroundBuilder(cam, 1); b.add(np.full((24, 32), 3.0, np.float32),
    ...     np.full((24, 32), 900, np.uint16)); bg = b.finish()
    >>> pipe = PerceptionPipeline(cam, bg, base_centre_rc=(12, 5), base_radius_px=3)
    >>> d = np.full((24, 32), 3.0, np.float32); d[10:16, 20:26] = 1.5   # an object
    >>> r = pipe.process(Frame(d, np.full((24, 32), 900, np.uint16), 0.0, seq=1))
    >>> r.robot_region > 0, r.object_count, r.distance_px, r.collision
    (True, 1, 12.0, False)
    """

    def __init__(
        self,
        camera: CameraModel,
        background: Background,
        *,
        config: PerceptionConfig | None = None,
        base_centre_rc: tuple[float, float] | None = None,
        base_radius_px: float | None = None,
        stages: Stages | None = None,
        calibration: CalibrationRecord | None = None,
        arm: ArmModel | RobotDescription | None = None,
    ) -> None:
        if not isinstance(background, Background):
            raise TypeError(f"background must be a Background, got {type(background).__name__}")
        background.check_camera(camera)
        self.camera = camera
        self.background = background
        self.config = config or PerceptionConfig.model_validate({})
        cfg = self.config
        self._intrusions = IntrusionDetector(background, camera, cfg)
        if (base_centre_rc is None) != (base_radius_px is None):
            raise ValueError("give both base_centre_rc and base_radius_px, or neither")
        if calibration is not None:
            calibration.check_camera(camera)
            if base_centre_rc is None:
                base_centre_rc = calibration.base_centre_rc
                base_radius_px = calibration.base_radius_px
        self.calibration = calibration
        self.robot_method: str = cfg.robot_method or ("model" if calibration else "thesis")
        if self.robot_method == "model" and calibration is None:
            raise ValueError(
                "robot_method 'model' needs a calibration (T_robot_camera): run "
                "`flexfence calibrate` and pass the calibration, or use robot_method 'thesis'"
            )
        self.robot = as_description(arm)
        # The thesis's arm model where the robot is the thesis's (callers read its DH data).
        self.arm: ArmModel | None = (
            self.robot.arm if isinstance(self.robot, ThesisDescription) else None
        )
        self._moving = np.array(
            [n not in self.robot.fixed_capsules for n in self.robot.capsule_names]
        )
        self._moving.setflags(write=False)
        self.T_robot_camera: NDArray[np.float64] | None = None
        self.T_camera_robot: NDArray[np.float64] | None = None
        if calibration is not None:
            self.T_robot_camera = np.asarray(calibration.T_robot_camera, np.float64)
            self.T_camera_robot = np.asarray(np.linalg.inv(self.T_robot_camera), np.float64)
        # A shadow ends at the background, or at the camera's range where there is none.
        far = np.asarray(background.distance_m, np.float32)
        self._far_m = np.where(np.isfinite(far), far, np.float32(cfg.shadow_far_m)).astype(
            np.float32
        )
        self._monitored = ~background.unusable
        # Model method: an intrusion must be nearer by the offset than the nearest distance
        # the empty cell ever showed at its pixel, not only than the fused background
        # (Thesis 5.2.2.1); the two differ by the noise, except at a static depth edge (a
        # table's edge or leg seen from the side), whose mixed pixels flicker between the
        # two surfaces and pass the offset filter now and then.
        minimum = np.asarray(background.minimum_m, np.float32)
        with np.errstate(invalid="ignore"):
            self._nearer_than_ever_m = np.where(
                np.isfinite(minimum), minimum - np.float32(cfg.offset_mm / 1000.0), np.inf
            ).astype(np.float32)
        self._monitored_count = int(np.count_nonzero(self._monitored))
        self._monitored_px = max(self._monitored_count, 1)
        self._static_image: rm.ModelImage | None = None
        # The view's edge: an object touching it may go on outside, anywhere beyond it.
        edge = np.zeros(camera.shape, bool)
        edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
        self._border_index = np.flatnonzero(edge)
        self.base: VirtualBase | None = None
        self._reachable: ReachableSpace | None = None
        if base_centre_rc is not None and base_radius_px is not None:
            self.base = VirtualBase(
                (float(base_centre_rc[0]), float(base_centre_rc[1])),
                float(base_radius_px),
                camera.shape,
            )
            self._reachable = ReachableSpace(camera.shape, self.base.centre_pixel)
        self.stages = stages or Stages()
        self._collisions = CollisionDetector()
        self.monitored_space: MonitoredSpace | None = None
        """Model method, one camera: the space it does not monitor lowers each link's
        separation (:func:`~flexfence.perception.monitored.lower_by_space`); set by the
        runtime's builder (a fused perception applies it once, after fusing)."""

    @property
    def offset_flagged(self) -> bool:
        return self._intrusions.offset_flagged

    def reset(self) -> None:
        """Forget the region history used by the collision check."""
        self._collisions.reset()

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> PerceptionResult:
        """Run every enabled stage on ``frame``; raises ``ValueError`` on a malformed frame.

        ``robot_state`` is the robot at the frame's capture time (``state_at``); the
        model method needs it and raises ``ValueError`` without it.
        """
        if not isinstance(frame, Frame):
            raise TypeError(f"expected a Frame, got {type(frame).__name__}")
        if frame.camera_id != self.camera.camera_id:
            raise ValueError(
                f"frame from camera '{frame.camera_id}', pipeline is for '{self.camera.camera_id}'"
            )
        q = None if robot_state is None else robot_state.q_rad
        speed = 0.0 if robot_state is None else robot_state.tcp_speed_m_s
        result = self.process_arrays(
            frame.distance,
            frame.amplitude,
            seq=frame.seq,
            timestamp=frame.timestamp,
            robot_q_rad=q,
            robot_speed_m_s=speed,
        )
        if self.monitored_space is not None and q is not None and self.robot_method == "model":
            result = lower_by_space(result, self.monitored_space, self.robot.link_capsules(q))
        return result

    def robot_image(self, q_rad: NDArray[np.float64]) -> rm.ModelImage:
        """The robot's expected image at joints ``q_rad`` (6,) rad (needs the calibration)."""
        if self.T_camera_robot is None:
            raise ValueError("the robot's expected image needs a calibration (T_robot_camera)")
        capsules = rm.capsules_in_camera(self.robot.link_capsules(q_rad), self.T_camera_robot)
        return rm.render_depth(self.camera, capsules)

    def background_exclusion(self, q_rad: NDArray[np.float64]) -> NDArray[np.bool_]:
        """bool (H, W): pixels that must not update the background at joints ``q_rad``."""
        return robot_exclusion(self.robot_image(q_rad), self.config.robot_margin_px)

    def process_arrays(
        self,
        distance_m: NDArray[np.float32],
        amplitude: NDArray[np.uint16],
        *,
        seq: int = 0,
        timestamp: float = math.nan,
        robot_q_rad: NDArray[np.float64] | None = None,
        robot_speed_m_s: float = 0.0,
    ) -> PerceptionResult:
        """As :meth:`process` for bare arrays: float32 (H, W) metres and uint16 (H, W).

        ``robot_q_rad`` (6,) rad: joints at capture time (model method: required);
        ``robot_speed_m_s``: the TCP speed, for the pose-timing tolerance.
        """
        model_mode = self.robot_method == "model"
        if model_mode:
            if robot_q_rad is None:
                raise ValueError(
                    "robot_method 'model' needs the robot's joint angles at the frame's "
                    "capture time (a RobotState); none given"
                )
            robot_q_rad = np.asarray(robot_q_rad, np.float64)
            if robot_q_rad.shape != (6,) or not np.all(np.isfinite(robot_q_rad)):
                raise ValueError(f"robot joints must be 6 finite angles (rad), got {robot_q_rad}")
            if not math.isfinite(robot_speed_m_s) or robot_speed_m_s < 0:
                raise ValueError(f"robot speed must be >= 0 m/s, got {robot_speed_m_s}")
        for name, array, dtype in (
            ("distance", distance_m, np.float32),
            ("amplitude", amplitude, np.uint16),
        ):
            if not isinstance(array, np.ndarray) or array.dtype != dtype:
                raise ValueError(
                    f"{name} must be a {np.dtype(dtype).name} array of shape {self.camera.shape}, "
                    f"got {getattr(array, 'dtype', type(array).__name__)}"
                )
            self.camera.check_image(array, name)
            if array.ndim != 2:
                raise ValueError(f"{name} must be 2-D {self.camera.shape}, got {array.shape}")
        stages = self.stages
        timings: dict[str, float] = {}
        clock = time.perf_counter
        t_start = clock()

        intrusion, valid_now = self._intrusions.detect_with_valid(distance_m, amplitude)
        t = clock()
        timings["intrusions"] = (t - t_start) * 1e3

        model_out: _ModelOutcome | None = None
        if model_mode:
            assert robot_q_rad is not None
            # Invalid pixels stay intrusions (NaN compares False): dark clothes.
            with np.errstate(invalid="ignore"):
                intrusion = intrusion & ~(distance_m >= self._nearer_than_ever_m)
            model_out = self._model_stage(
                distance_m, intrusion, robot_q_rad, float(robot_speed_m_s), timings
            )
            regions = model_out.regions
            t = clock()
            collision, collision_region = model_out.contact, None
        else:
            regions = find_regions(intrusion, self.base, min_region_px=self.config.min_region_px)
            t2 = clock()
            timings["regions"] = (t2 - t) * 1e3
            check = self._collisions.update(regions)
            t = clock()
            timings["collision"] = (t - t2) * 1e3
            collision, collision_region = check.collision, check.region_id

        distance_px: float | None = None
        distance_metric: float | None = None
        borderline: NDArray[np.int32] | None = None
        has_pair = regions.robot_id != 0 and bool(regions.object_ids)
        if stages.proximity:
            distance_px = math.nan
            if has_pair:
                px = proximity_px(regions.robot_mask, regions.object_mask)
                distance_px = math.nan if px is None else float(px)
            t2 = clock()
            timings["proximity"] = (t2 - t) * 1e3
            t = t2
        if stages.metric_distance and model_out is not None:
            # The model method's separation is the better metric distance (Thesis 7.2).
            distance_metric = model_out.separation_m
        elif stages.metric_distance:
            distance_metric = math.nan
            if has_pair:
                m = metric_distance_m(
                    self.camera, distance_m, regions.robot_mask, regions.object_mask
                )
                distance_metric = math.nan if m is None else m
            t2 = clock()
            timings["metric_distance"] = (t2 - t) * 1e3
            t = t2
        if stages.reachable and self._reachable is not None:
            borderline = _readonly(self._reachable.borderline(regions.object_mask))  # type: ignore[assignment]
            t2 = clock()
            timings["reachable"] = (t2 - t) * 1e3
            t = t2
        amplitude_bgr = distance_bgr = None
        if stages.depiction:
            amplitude_bgr = equalise_histogram(amplitude)
            distance_bgr = distance_to_bgr(distance_m)
            t2 = clock()
            timings["depiction"] = (t2 - t) * 1e3
            t = t2
        if model_out is None:
            # The thesis method's new fields: its region, metric distance and collision.
            separation_m = math.nan
            if distance_metric is not None:
                separation_m = distance_metric
            elif has_pair:
                m = metric_distance_m(
                    self.camera, distance_m, regions.robot_mask, regions.object_mask
                )
                separation_m = math.nan if m is None else m
            object_points = self._object_points(distance_m, regions.object_mask)
            robot_mask = regions.robot_mask
            link_separation = _thesis_link_separation(
                separation_m,
                bool(regions.object_ids),
                self.config.separation_horizon_m,
                len(self.robot.capsule_names),
            )
            t = clock()
        valid_monitored = np.count_nonzero(valid_now & self._monitored)
        invalid_fraction = float(self._monitored_count - valid_monitored) / float(
            self._monitored_px
        )
        timings["total"] = (t - t_start) * 1e3

        by_method: dict[str, Any]
        if model_out is not None:
            by_method = {
                "robot_method": "model",
                "robot_mask": model_out.robot_mask,
                "separation_m": model_out.separation_m,
                "closest_robot_point_m": model_out.closest_robot_point_m,
                "closest_object_point_m": model_out.closest_object_point_m,
                "link_separation_m": model_out.link_separation_m,
                "link_robot_point_m": model_out.link_robot_point_m,
                "link_object_point_m": model_out.link_object_point_m,
                "contact": model_out.contact,
                "contact_points": model_out.contact_points,
                "object_points_m": model_out.object_points_m,
                "model_mismatch_px": model_out.mismatch_px,
                "model_mismatch": model_out.mismatch,
            }
        else:
            by_method = {
                "robot_method": "thesis",
                "robot_mask": robot_mask,
                "separation_m": separation_m,
                "link_separation_m": link_separation,
                "link_robot_point_m": _no_link_points(len(link_separation)),
                "link_object_point_m": _no_link_points(len(link_separation)),
                "contact": collision,
                "object_points_m": object_points,
            }
        return PerceptionResult(
            seq=int(seq),
            camera_id=self.camera.camera_id,
            timestamp=float(timestamp),
            intrusion=_readonly(intrusion),  # type: ignore[arg-type]
            regions=regions.labels,
            robot_region=regions.robot_id,
            object_regions=regions.object_ids,
            collision=collision,
            collision_region=collision_region,
            distance_px=distance_px,
            distance_m=distance_metric,
            borderline=borderline,
            amplitude_bgr=amplitude_bgr,
            distance_bgr=distance_bgr,
            offset_flagged=self.offset_flagged,
            timings_ms=MappingProxyType(timings),
            invalid_fraction=invalid_fraction,
            **by_method,
        )

    # --- the model method (Thesis 7.2) ----------------------------------------------------

    def tolerance(self, robot_speed_m_s: float = 0.0) -> rm.Tolerance:
        """The robot-pixel tolerance from the config (noise, calibration, pose timing)."""
        cfg = self.config
        return rm.Tolerance(
            depth_noise_fraction=cfg.depth_noise_fraction,
            calibration_error_m=cfg.calibration_error_m,
            pose_timing_error_s=cfg.pose_timing_error_s,
            robot_speed_m_s=robot_speed_m_s,
        )

    def _contact_reach(
        self, tolerance: rm.Tolerance, d_m: NDArray[np.float64]
    ) -> NDArray[np.floating]:
        """(N,) metres: how near a moving link a visible point at radial distance ``d_m`` is a
        contact point (``contact_distance_m``, or twice the tolerance there).

        The measured point and the modelled surface each err by up to the tolerance
        (the point by the depth noise, the capsule by the calibration and the pose's
        timing; sideways too: a pixel's return comes from its whole footprint, not from
        its centre ray alone), so a point within twice the tolerance of the surface
        agrees with touching it; nothing is added beyond the measured tolerances.
        """
        if self.config.contact_distance_m is None:
            return 2.0 * tolerance.at(d_m)
        return np.full(d_m.shape, self.config.contact_distance_m, np.float32)

    def _object_points(
        self, distance_m: NDArray[np.float32], mask: NDArray[np.bool_]
    ) -> NDArray[np.float32]:
        """float32 (K, 3) valid points of ``mask`` in the robot base frame (empty without one)."""
        if self.T_robot_camera is None:
            return _EMPTY_POINTS
        index = np.flatnonzero(mask)
        d = distance_m.reshape(-1)[index]
        good = np.isfinite(d) & (d > 0)
        points = self.camera.unit_rays.reshape(-1, 3)[index[good]] * d[good, None]
        return _readonly(_to_robot(self.T_robot_camera, points).astype(np.float32))  # type: ignore[return-value]

    def _model_stage(
        self,
        distance_m: NDArray[np.float32],
        intrusion: NDArray[np.bool_],
        q_rad: NDArray[np.float64],
        speed_m_s: float,
        timings: dict[str, float],
    ) -> _ModelOutcome:
        cfg = self.config
        clock = time.perf_counter
        t0 = clock()
        assert self.T_camera_robot is not None and self.T_robot_camera is not None
        capsules = rm.capsules_in_camera(self.robot.link_capsules(q_rad), self.T_camera_robot)
        moving = self._moving
        if self._static_image is None:
            # The fixed capsules (the base) never move: render them once.
            self._static_image = rm.render_depth(self.camera, _subset(capsules, ~moving))
        image = rm.render_depth(self.camera, _subset(capsules, moving), self._static_image)
        tolerance = self.tolerance(speed_m_s)
        explained = rm.explain_robot(
            distance_m,
            image,
            tolerance,
            background_m=self._far_m,
            margin_px=cfg.robot_margin_px,
        )
        t1 = clock()
        timings["robot_model"] = (t1 - t0) * 1e3

        # Floor pixels of the outline ring are explained too; the robot is what intrudes.
        robot_mask = explained.robot_mask & (intrusion | image.mask)
        robot_mask.setflags(write=False)
        objects_raw = intrusion & ~robot_mask
        labels, sizes = _components(objects_raw, cfg.min_region_px)
        n = int(sizes.shape[0]) - 1
        object_mask = labels > 0
        robot_label = n + 1
        np.copyto(labels, np.int32(robot_label), where=robot_mask)  # labels is our own array
        sizes = np.concatenate([sizes, [int(np.count_nonzero(robot_mask))]]).astype(np.int64)
        regions = Regions(labels, sizes, robot_label, tuple(range(1, n + 1)))
        # Known already: the robot's pixels, and the objects' (disjoint from them).
        regions.set_masks(robot_mask, _readonly(object_mask))  # type: ignore[arg-type]
        t2 = clock()
        timings["regions"] = (t2 - t1) * 1e3

        object_index = np.flatnonzero(object_mask)
        flat_d = distance_m.reshape(-1)
        d_obj = flat_d[object_index]
        valid_obj = np.isfinite(d_obj) & (d_obj > 0)
        rays = self.camera.unit_rays.reshape(-1, 3)
        points_cam = np.take(rays, object_index[valid_obj], axis=0) * d_obj[valid_obj, None].astype(
            np.float64
        )

        # Seen contact (Thesis 4.4.3 latches it): object points within the tolerance of a
        # moving link's surface, that are not mixed pixels of an edge.
        contact, contact_points = False, 0
        per_point: NDArray[np.float64] | None = None
        contact_caps = _subset(capsules, moving)
        pixels = np.zeros(0, np.intp)
        if points_cam.shape[0]:
            d_valid = d_obj[valid_obj].astype(np.float64)
            reach = self._contact_reach(tolerance, d_valid)
            # Exact wherever it decides the contact or a link's separation below the horizon.
            within = max(float(reach.max()), cfg.separation_horizon_m)
            per_point = rm.near_points_capsule_distances(capsules, points_cam, within)
            nearest = per_point[:, moving].min(axis=1)
            pixels = object_index[valid_obj][np.flatnonzero(nearest <= reach)]
        if object_index.size:
            # The hand beside the arm in the outline ring, taken for the robot's edge.
            ring = _ring_continuing_objects(distance_m, robot_mask, image, object_mask, tolerance)
            if ring.size:
                d_ring = flat_d[ring].astype(np.float64)
                gap = rm.points_capsule_distances(rays[ring] * d_ring[:, None], contact_caps)
                ring = ring[gap.min(axis=1) <= self._contact_reach(tolerance, d_ring)]
                pixels = np.concatenate([pixels, ring])
        if pixels.size:
            mixed = _mixed_at(distance_m, pixels, tolerance, cfg.mixed_pixel_jump_m)
            contact_points = int(np.count_nonzero(~mixed))
        contact = contact_points >= cfg.contact_min_points
        t3 = clock()
        timings["contact"] = (t3 - t2) * 1e3

        sep = rm.no_separation(capsules.count)
        if self.stages.separation:
            hidden_index, hidden_depth = _hidden_behind_robot(
                distance_m,
                object_mask,
                robot_mask,
                explained.near_depth_m,
                tolerance,
                cfg.robot_margin_px,
            )
            sep = rm.separation(
                self.camera,
                capsules,
                object_index,
                distance_m,
                self._far_m,
                hidden_index=hidden_index,
                hidden_depth_m=hidden_depth,
                visible_distance_m=per_point,
                whole_ray_index=_border_beside(object_mask, _BORDER_REACH_PX),
                within_m=cfg.separation_horizon_m,
                counted=moving,
            )
        t4 = clock()
        timings["separation"] = (t4 - t3) * 1e3

        threshold = max(
            float(cfg.model_mismatch_min_px),
            cfg.model_mismatch_max_fraction * explained.predicted_px,
        )
        object_points = _to_robot(self.T_robot_camera, points_cam).astype(np.float32)
        T = self.T_robot_camera
        return _ModelOutcome(
            regions=regions,
            robot_mask=robot_mask,
            separation_m=sep.distance_m,
            closest_robot_point_m=None
            if sep.robot_point_m is None
            else _to_robot(self.T_robot_camera, sep.robot_point_m[None, :])[0],
            closest_object_point_m=None
            if sep.object_point_m is None
            else _to_robot(self.T_robot_camera, sep.object_point_m[None, :])[0],
            link_separation_m=sep.link_distance_m,
            link_robot_point_m=_readonly(_to_robot(T, sep.link_robot_point_m)),  # type: ignore[arg-type]
            link_object_point_m=_readonly(_to_robot(T, sep.link_object_point_m)),  # type: ignore[arg-type]
            contact=contact,
            contact_points=contact_points,
            object_points_m=_readonly(object_points),  # type: ignore[arg-type]
            mismatch_px=explained.mismatch_px,
            mismatch=explained.mismatch_px > threshold,
        )


@dataclass(frozen=True, eq=False)
class _ModelOutcome:
    regions: Regions
    robot_mask: NDArray[np.bool_]
    separation_m: float
    closest_robot_point_m: NDArray[np.float64] | None
    closest_object_point_m: NDArray[np.float64] | None
    link_separation_m: NDArray[np.float64]
    link_robot_point_m: NDArray[np.float64]
    link_object_point_m: NDArray[np.float64]
    contact: bool
    contact_points: int
    object_points_m: NDArray[np.float32]
    mismatch_px: int
    mismatch: bool


#: How far along the image border (px) an object touching it may go on outside the view:
#: a person's reach, 0.85 m (ISO 13855), is about 40 px on the floor of the thesis camera
#: (2 cm a pixel at 4.12 m); 48 px leaves room for the view's edge nearer the camera.
_BORDER_REACH_PX = 48


def _border_beside(mask: NDArray[np.bool_], reach_px: int) -> NDArray[np.intp] | None:
    """Flat indices of the image-border pixels within ``reach_px`` (along the border) of
    the object pixels on it: an object touching the border may go on outside the view
    there (Thesis 5.5.3's border rule, measured where the object leaves the view, not
    along the whole border); None when no object touches the border.

    >>> m = np.zeros((5, 8), bool); m[0, 2] = True
    >>> _border_beside(m, 1).tolist()    # row 0, columns 1 to 3
    [1, 2, 3]
    """
    if not _touches_border(mask):
        return None
    rows, cols = mask.shape
    loop = _border_loop(rows, cols)
    on = mask[loop[:, 0], loop[:, 1]]
    n = len(loop)
    hits = np.flatnonzero(on)
    near = np.zeros(n, bool)
    for offset in range(-reach_px, reach_px + 1):
        near[(hits + offset) % n] = True
    chosen = loop[near]
    return np.asarray(chosen[:, 0] * cols + chosen[:, 1], np.intp)


@functools.lru_cache(maxsize=8)
def _border_loop(rows: int, cols: int) -> NDArray[np.intp]:
    """int (N, 2) ``(row, col)``: the image border as one closed loop of pixels, clockwise
    from the top-left corner."""
    top = [(0, c) for c in range(cols)]
    right = [(r, cols - 1) for r in range(1, rows)]
    bottom = [(rows - 1, c) for c in range(cols - 2, -1, -1)]
    left = [(r, 0) for r in range(rows - 2, 0, -1)]
    loop = np.array(top + right + bottom + left, np.intp)
    loop.setflags(write=False)
    return loop


def _touches_border(mask: NDArray[np.bool_]) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _subset(capsules: rm.CameraCapsules, part: NDArray[np.bool_]) -> rm.CameraCapsules:
    return rm.CameraCapsules(capsules.a_m[part], capsules.b_m[part], capsules.radius_m[part])


def _thesis_link_separation(
    separation_m: float, has_objects: bool, horizon_m: float, count: int = len(CAPSULE_NAMES)
) -> NDArray[np.float64]:
    """float64 (K,): the thesis method's per-link separation (no model of the robot's links).

    Its metric distance (robot region to object points, Thesis 7.2) is a distance to
    the whole robot, so no link is farther than it: every link gets it. Objects without
    a distance (no valid point pair) give 0, nothing may be assumed about them; no
    object gives inf; the horizon applies as in the model method.

    >>> _thesis_link_separation(0.8, True, 2.5).tolist()[:2], _thesis_link_separation(
    ...     math.nan, True, 2.5)[0], _thesis_link_separation(math.nan, False, 2.5)[0]
    ([0.8, 0.8], np.float64(0.0), np.float64(inf))
    """
    if not has_objects:
        value = math.inf
    elif math.isnan(separation_m):
        value = 0.0
    else:
        value = max(float(separation_m), 0.0)
    if not value < horizon_m:
        value = math.inf
    return _readonly(np.full(count, value))  # type: ignore[return-value]


def _to_robot(
    T_robot_camera: NDArray[np.float64], points: NDArray[np.float64]
) -> NDArray[np.float64]:
    return np.asarray(points @ T_robot_camera[:3, :3].T + T_robot_camera[:3, 3], np.float64)


def background_exclusion(
    camera: CameraModel,
    calibration: CalibrationRecord,
    q_rad: NDArray[np.float64],
    *,
    arm: ArmModel | RobotDescription | None = None,
    margin_px: int = 1,
) -> NDArray[np.bool_]:
    """bool (H, W): pixels the robot model covers at ``q_rad`` (6,) rad, grown by ``margin_px``.

    While the background is learned these pixels do not update it
    (:meth:`BackgroundBuilder.add`'s ``exclude``), so the robot may work
    during acquisition and never becomes part of the background; the ring
    keeps its mixed (flying) edge pixels out too.
    """
    calibration.check_camera(camera)
    T_camera_robot = np.linalg.inv(np.asarray(calibration.T_robot_camera, np.float64))
    capsules = rm.capsules_in_camera(as_description(arm).link_capsules(q_rad), T_camera_robot)
    return robot_exclusion(rm.render_depth(camera, capsules), margin_px)


def robot_exclusion(image: rm.ModelImage, margin_px: int) -> NDArray[np.bool_]:
    """bool (H, W): the model's pixels grown by ``margin_px`` (background learning)."""
    mask = image.mask
    if margin_px <= 0:
        return mask
    kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
    return np.asarray(cv2.dilate(mask.view(np.uint8), kernel) > 0)


def _components(
    mask: NDArray[np.bool_], min_region_px: int
) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
    """8-connected components of ``mask`` without hole filling, size-filtered (Thesis 5.2.4.2).

    Holes are not filled here: a hole in an object region may be the robot.
    """
    count, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
        mask.view(np.uint8), 8, cv2.CV_32S, cv2.CCL_BBDT
    )
    sizes = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    sizes[0] = 0
    del count
    new_labels, new_sizes = size_filter(np.asarray(labels, np.int32), sizes, min_region_px)
    return np.asarray(new_labels, np.int32), new_sizes


def _depth_edge_middle(
    distance_m: NDArray[np.float32], tolerance: rm.Tolerance, jump_m: float
) -> NDArray[np.bool_]:
    """bool (H, W): mixed (flying) pixels, whose distance lies between opposite neighbours.

    A ToF pixel on a depth edge sees both surfaces and reports a mix (Thesis
    4.3.3): a 3-D point between them that belongs to neither, which may lie next
    to the robot while the object is far from it. Such a pixel has, in one of the
    four directions (row, column, two diagonals), a neighbour on one side nearer
    and on the other side one farther than itself, each by more than the
    tolerance and ``MIXED_PIXEL_MIN_SHARE`` of the jump between them, the jump
    being more than ``jump_m``. Neighbours 1 and 2 pixels out are both tried:
    both sides of an edge mix, so the band of mixed pixels is two wide. Seen
    contact ignores these points. (A thin, steep limb seen against the floor can
    look the same, so some of its real pixels are ignored too: the known cost.)

    >>> d = np.array([[3.0, 3.0, 3.5, 4.0, 4.0]], np.float32)
    >>> _depth_edge_middle(d, rm.Tolerance(), 0.25).astype(int).tolist()
    [[0, 0, 1, 0, 0]]
    """
    rows, cols = distance_m.shape
    pad = 2
    padded = np.full((rows + 2 * pad, cols + 2 * pad), np.nan, np.float32)
    padded[pad:-pad, pad:-pad] = distance_m
    tol = tolerance.at(np.where(np.isfinite(distance_m), distance_m, 0.0))
    mixed = np.zeros(distance_m.shape, bool)

    def shifted(dr: int, dc: int) -> NDArray[np.float32]:
        return padded[pad + dr : pad + dr + rows, pad + dc : pad + dc + cols]

    with np.errstate(invalid="ignore"):
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            for k in (1, 2):
                a = shifted(-k * dr, -k * dc)
                b = shifted(k * dr, k * dc)
                near = np.fmin(a, b)
                far = np.fmax(a, b)
                jump = far - near
                # A mix lies well inside the jump; a sloped surface hugs one side of it.
                margin = np.maximum(tol, MIXED_PIXEL_MIN_SHARE * jump)
                inside = (distance_m - near > margin) & (far - distance_m > margin)
                mixed |= inside & (jump > jump_m)
    return np.asarray(mixed & np.isfinite(distance_m))


def _mixed_at(
    distance_m: NDArray[np.float32],
    pixels: NDArray[np.intp],
    tolerance: rm.Tolerance,
    jump_m: float,
) -> NDArray[np.bool_]:
    """bool (P,): :func:`_depth_edge_middle` at the flat pixel indices ``pixels`` only."""
    rows, cols = distance_m.shape
    pad = 2
    padded = np.full((rows + 2 * pad, cols + 2 * pad), np.nan, np.float32)
    padded[pad:-pad, pad:-pad] = distance_m
    r = pixels // cols + pad
    c = pixels % cols + pad
    d = padded[r, c]
    tol = tolerance.at(d)
    mixed = np.zeros(pixels.shape, bool)
    with np.errstate(invalid="ignore"):
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            for k in (1, 2):
                a = padded[r - k * dr, c - k * dc]
                b = padded[r + k * dr, c + k * dc]
                near = np.fmin(a, b)
                far = np.fmax(a, b)
                jump = far - near
                margin = np.maximum(tol, MIXED_PIXEL_MIN_SHARE * jump)
                mixed |= (d - near > margin) & (far - d > margin) & (jump > jump_m)
    return mixed


def _ring_continuing_objects(
    distance_m: NDArray[np.float32],
    robot_mask: NDArray[np.bool_],
    image: rm.ModelImage,
    object_mask: NDArray[np.bool_],
    tolerance: rm.Tolerance,
) -> NDArray[np.intp]:
    """Flat indices of outline-ring pixels that continue an adjacent object's surface.

    Beside the model's outline, where the model predicts no robot,
    :func:`~flexfence.perception.robot_model.explain_robot` takes a pixel lying between
    the robot's and the background's distance for the robot: one of its mixed edge
    pixels. A hand touching the arm's side lies there too. A ring pixel whose distance
    agrees, within the tolerance, with an 8-neighbouring object pixel's continues that
    object's surface: for seen contact it is the object's (a mixed pixel is told apart
    afterwards, as every contact point: :func:`_depth_edge_middle`).

    >>> depth = np.full((1, 5), np.inf, np.float32); depth[0, :2] = 3.0   # robot on the left
    >>> image = rm.ModelImage(depth, (0, 1, 0, 2))
    >>> d = np.array([[3.0, 3.0, 3.4, 3.41, 5.0]], np.float32)
    >>> robot = np.array([[True, True, True, False, False]])
    >>> hand = np.array([[False, False, False, True, False]])
    >>> _ring_continuing_objects(d, robot, image, hand, rm.Tolerance()).tolist()
    [2]
    """
    r0, r1, c0, c1 = image.window
    if r1 <= r0:
        return np.zeros(0, np.intp)
    rows, cols = distance_m.shape
    # The ring lies within the outline's margin of the model's window.
    grow = 3
    r0, r1 = max(r0 - grow, 0), min(r1 + grow, rows)
    c0, c1 = max(c0 - grow, 0), min(c1 + grow, cols)
    if not object_mask[max(r0 - 1, 0) : r1 + 1, max(c0 - 1, 0) : c1 + 1].any():
        return np.zeros(0, np.intp)
    d = distance_m[r0:r1, c0:c1]
    ring = robot_mask[r0:r1, c0:c1] & ~np.isfinite(image.depth_m[r0:r1, c0:c1]) & np.isfinite(d)
    ring_r, ring_c = np.nonzero(ring)
    if not ring_r.size:
        return np.zeros(0, np.intp)
    ring_r += r0
    ring_c += c0
    depth = distance_m[ring_r, ring_c]
    tol = tolerance.at(depth)
    agrees = np.zeros(depth.shape, bool)
    # Neighbours clipped at the image's edge are the pixel itself or another neighbour.
    up, down = np.maximum(ring_r - 1, 0), np.minimum(ring_r + 1, rows - 1)
    left, right = np.maximum(ring_c - 1, 0), np.minimum(ring_c + 1, cols - 1)
    with np.errstate(invalid="ignore"):
        for nr, nc in (
            (up, left), (up, ring_c), (up, right), (ring_r, left),
            (ring_r, right), (down, left), (down, ring_c), (down, right),
        ):  # fmt: skip
            agrees |= object_mask[nr, nc] & (np.abs(distance_m[nr, nc] - depth) <= tol)
    return (ring_r[agrees] * cols + ring_c[agrees]).astype(np.intp)


def _hidden_behind_robot(
    distance_m: NDArray[np.float32],
    object_mask: NDArray[np.bool_],
    robot_mask: NDArray[np.bool_],
    near_depth_m: NDArray[np.float32],
    tolerance: rm.Tolerance,
    margin_px: int,
) -> tuple[NDArray[np.intp], NDArray[np.float32]]:
    """Robot pixels next to object pixels the robot occludes (the robot's shadow, item 4).

    An object pixel whose distance is at or beyond the robot's surface next to it
    (or that has no distance) may continue behind the robot. Returns the flat
    indices of those robot pixels and the model's distance there.
    """
    if not object_mask.any() or not robot_mask.any():
        return np.zeros(0, np.intp), np.zeros(0, np.float32)
    size = 2 * margin_px + 3
    # Only around the robot: its pixels' bounding box grown by the neighbourhood.
    rows = np.flatnonzero(robot_mask.any(axis=1))
    cols = np.flatnonzero(robot_mask.any(axis=0))
    r0, r1 = max(int(rows[0]) - size, 0), min(int(rows[-1]) + size + 1, robot_mask.shape[0])
    c0, c1 = max(int(cols[0]) - size, 0), min(int(cols[-1]) + size + 1, robot_mask.shape[1])
    full_cols = robot_mask.shape[1]
    window = (slice(r0, r1), slice(c0, c1))
    object_mask = object_mask[window]
    if not object_mask.any():  # no object pixel near the robot
        return np.zeros(0, np.intp), np.zeros(0, np.float32)
    distance_m = distance_m[window]
    robot_mask = robot_mask[window]
    near_depth_m = near_depth_m[window]
    kernel = np.ones((size, size), np.uint8)
    obj_d = np.where(object_mask, distance_m, np.float32(-np.inf)).astype(np.float32, copy=False)
    obj_d[object_mask & ~np.isfinite(distance_m)] = np.inf  # no distance: may lie anywhere
    farthest_neighbour = cv2.dilate(
        obj_d, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float("-inf")
    )
    surface = np.where(np.isfinite(near_depth_m), near_depth_m, np.inf).astype(np.float32)
    with np.errstate(invalid="ignore"):
        behind = farthest_neighbour >= surface - tolerance.at(
            np.where(np.isfinite(surface), surface, 0.0)
        )
    hidden = robot_mask & behind & np.isfinite(surface)
    local_r, local_c = np.nonzero(hidden)
    index = ((local_r + r0) * full_cols + (local_c + c0)).astype(np.intp)
    return index, surface[local_r, local_c]


def check_background(background: Background, camera: CameraModel) -> None:
    """Raise ``DataFileError`` unless ``background`` belongs to ``camera`` (shape and id)."""
    if not isinstance(background, Background):
        raise DataFileError(f"not a background: {type(background).__name__}")
    background.check_camera(camera)

"""More than one camera: one perception per camera, one fused result per capture.

The thesis had one camera straight above the cell (3.3); what it cannot see --
a hand beneath the arm, a person behind the robot's own shadow -- it cannot
flag (Thesis 7.2 lists "several cameras" among the things left undone). With
the robot method ``model`` every camera of the cell runs its own
:class:`~flexfence.perception.pipeline.PerceptionPipeline` (its own background
and calibration) on its frame of the same capture, and :func:`fuse_results`
combines them for the planner:

* the **primary** camera (the first, the overhead camera of the thesis) gives
  everything that is defined in its image: regions, the pixel distance, the
  reachable-space borderline, the thesis's collision flag;
* a **contact** seen by any camera is a contact;
* the **separation** of each link (``link_separation_m``) is the primary's
  conservative separation of that link (its shadows fall nearly straight down,
  so they are short), lowered by every other camera's *visible* object points'
  distance to that link: a seen point is occupied space for certain, while the
  long shadows of an oblique camera would hold the robot back for people who
  are far away. (Intersecting every camera's unknown space would be tighter
  still; not built.) ``separation_m`` is the smallest over the moving links
  (the fixed base is not a moving hazard), exact at any distance as the
  primary's. Neither is ever larger than the primary's, so they are as
  conservative as one camera;
* a **model mismatch** in any camera stops the robot; its pixels add up;
* the result's ``timestamp`` is the oldest capture time, so a stale frame of
  any camera is stale for the whole.

Every per-camera result stays in :attr:`FusedResult.results`. Anything else a
caller reads (``regions``, ``robot_mask``, ``timings_ms``, ...) is the
primary's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.frames import Frame
from flexfence.geometry.capsules import Capsule
from flexfence.perception import robot_model as rm
from flexfence.perception.monitored import MonitoredSpace, lower_by_space
from flexfence.perception.pipeline import PerceptionPipeline, PerceptionResult, Stages
from flexfence.robot.kinematics import FIXED_CAPSULES
from flexfence.robot.state import RobotState

OTHER_CAMERA_STAGES = Stages(
    proximity=False, metric_distance=False, reachable=False, separation=False
)
"""The stages of every camera but the first: the fusion uses their contact and visible
points only, so their pixel distance, reachable space and shadowed separation are not
computed."""


@dataclass(frozen=True, eq=False)
class FusedResult:
    """Perception of one capture by every camera (module docstring for the rules).

    Attributes
    ----------
    results:
        One :class:`PerceptionResult` per camera, the primary first.
    timestamp:
        Oldest capture time of the frames, s.
    contact, contact_points:
        A contact with the moving robot seen by any camera; the contact points,
        summed over cameras.
    collision:
        The primary's collision flag (Thesis 5.3).
    separation_m:
        The moving links' separation: the primary's lowered by the other cameras'
        visible object points, m; NaN when no camera sees an object.
    closest_robot_point_m, closest_object_point_m:
        float64 (3,) the pair attaining the separation, robot base frame, or None.
    link_separation_m:
        float64 (K,), read-only, per capsule (``CAPSULE_NAMES`` order): the primary's
        ``link_separation_m`` lowered by the other cameras' visible points, m; exact
        below the horizon, inf at or above it (nothing within) and without objects.
    link_robot_point_m, link_object_point_m:
        float64 (K, 3), read-only, robot base frame: per capsule the pair attaining
        it; NaN rows where ``link_separation_m`` is inf.
    object_points_m:
        float32 (K, 3) visible object points of every camera, robot base frame.
    model_mismatch, model_mismatch_px:
        Any camera's mismatch; mismatch pixels summed over cameras.
    invalid_fraction:
        The largest invalid fraction of any camera.
    separation_camera_id:
        The camera whose points gave the separation (None without one).
    """

    results: tuple[PerceptionResult, ...]
    timestamp: float
    contact: bool
    contact_points: int
    collision: bool
    separation_m: float
    closest_robot_point_m: NDArray[np.float64] | None
    closest_object_point_m: NDArray[np.float64] | None
    link_separation_m: NDArray[np.float64]
    link_robot_point_m: NDArray[np.float64]
    link_object_point_m: NDArray[np.float64]
    object_points_m: NDArray[np.float32]
    model_mismatch: bool
    model_mismatch_px: int
    invalid_fraction: float
    separation_camera_id: str | None

    @property
    def primary(self) -> PerceptionResult:
        """The first camera's result (the overhead camera's)."""
        return self.results[0]

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(r.camera_id for r in self.results)

    def __getattr__(self, name: str) -> Any:
        # Only reached for names this class does not define: the primary's fields.
        if name.startswith("__") or name == "results":
            raise AttributeError(name)
        return getattr(self.results[0], name)


def fuse_results(
    results: Sequence[PerceptionResult],
    capsules: Sequence[Capsule] | None = None,
    *,
    horizon_m: float = math.inf,
    fixed: frozenset[str] = FIXED_CAPSULES,
) -> FusedResult:
    """Fuse one capture's per-camera results, the primary first (module docstring).

    ``capsules``: the robot's capsules in the robot base frame at the capture time
    (``link_capsules``, the order of every result's per-link fields), for the other
    cameras' visible points (None: only the primary's separation). ``horizon_m``: the
    per-link horizon (``PerceptionConfig.separation_horizon_m``): the other cameras'
    points at or beyond it do not enter ``link_separation_m``. ``fixed``: the names of
    the capsules no joint moves (``RobotDescription.fixed_capsules``).
    """
    if not results:
        raise ValueError("fuse_results needs at least one camera's result")
    if not horizon_m > 0.0:
        raise ValueError(f"horizon_m must be > 0 m, got {horizon_m}")
    primary = results[0]
    separation = float(primary.separation_m)
    robot_point = primary.closest_robot_point_m
    object_point = primary.closest_object_point_m
    link = np.array(primary.link_separation_m, np.float64)
    link_robot = np.array(primary.link_robot_point_m, np.float64)
    link_object = np.array(primary.link_object_point_m, np.float64)
    by: str | None = primary.camera_id if math.isfinite(separation) else None
    if capsules:
        if len(capsules) != link.shape[0]:
            raise ValueError(
                f"{len(capsules)} capsules for results of {link.shape[0]} links; give "
                "link_capsules at the capture time"
            )
        moving = np.array([c.name not in fixed for c in capsules])
        # The separation's own distance and closest-point code, in the robot frame.
        stacked = rm.capsules_in_camera(capsules, np.eye(4))
        for other in results[1:]:
            points = np.asarray(other.object_points_m, np.float64).reshape(-1, 3)
            if not len(points):
                continue
            gap, robot_at, object_at = rm.points_nearest_each_capsule(points, stacked)
            nearer = (gap < link) & (gap < horizon_m)
            link[nearer] = gap[nearer]
            link_robot[nearer] = robot_at[nearer]
            link_object[nearer] = object_at[nearer]
            counted = np.where(moving, gap, np.inf)
            k = int(np.argmin(counted))
            if math.isfinite(float(counted[k])) and (
                math.isnan(separation) or counted[k] < separation
            ):
                separation = float(counted[k])
                object_point = object_at[k].copy()
                robot_point = robot_at[k].copy()
                by = other.camera_id
    for array in (link, link_robot, link_object):
        array.setflags(write=False)
    points_all = [np.asarray(r.object_points_m, np.float32).reshape(-1, 3) for r in results]
    return FusedResult(
        results=tuple(results),
        timestamp=min(float(r.timestamp) for r in results),
        contact=any(bool(r.contact) for r in results),
        contact_points=sum(int(r.contact_points) for r in results),
        collision=bool(primary.collision),
        separation_m=separation,
        closest_robot_point_m=robot_point,
        closest_object_point_m=object_point,
        link_separation_m=link,
        link_robot_point_m=link_robot,
        link_object_point_m=link_object,
        object_points_m=np.concatenate(points_all) if len(points_all) > 1 else points_all[0],
        model_mismatch=any(bool(r.model_mismatch) for r in results),
        model_mismatch_px=sum(int(r.model_mismatch_px) for r in results),
        invalid_fraction=max(float(r.invalid_fraction) for r in results),
        separation_camera_id=by,
    )


class CameraFusion:
    """Every camera's perception pipeline, run on one capture's frames and fused.

    Parameters
    ----------
    pipelines:
        One pipeline per camera, the primary first; every one with the ``model``
        robot method (the thesis's method is defined for the overhead camera only).
    """

    def __init__(
        self,
        pipelines: Sequence[PerceptionPipeline],
        monitored_space: MonitoredSpace | None = None,
    ) -> None:
        self.monitored_space = monitored_space
        if len(pipelines) < 2:
            raise ValueError("CameraFusion needs two or more cameras; use the pipeline itself")
        ids = [p.camera.camera_id for p in pipelines]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must differ, got {ids}")
        for p in pipelines:
            if p.robot_method != "model":
                raise ValueError(
                    f"camera '{p.camera.camera_id}': fusing cameras needs the robot method "
                    f"'model', got '{p.robot_method}'"
                )
        self.pipelines = tuple(pipelines)
        self.primary = self.pipelines[0]
        self.camera_ids = tuple(ids)
        self.robot_method = "model"

    @property
    def camera(self) -> Any:
        """The primary camera's model."""
        return self.primary.camera

    def reset(self) -> None:
        for p in self.pipelines:
            p.reset()

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> FusedResult:
        """Refuses one frame: a capture of every camera is needed (:meth:`process_frames`)."""
        raise ValueError(
            f"fused perception of cameras {', '.join(self.camera_ids)} got one frame from "
            f"'{frame.camera_id}' without the others' frames of the same capture"
        )

    def process_frames(
        self, frames: Sequence[Frame], robot_state: RobotState | None
    ) -> FusedResult:
        """Each camera's frame of one capture, in any order, with the robot at its time.

        Raises ``ValueError`` when a camera's frame is missing or one is foreign.
        """
        by_id = {f.camera_id: f for f in frames}
        missing = [c for c in self.camera_ids if c not in by_id]
        extra = sorted(set(by_id) - set(self.camera_ids))
        if missing or extra or len(by_id) != len(frames):
            raise ValueError(
                f"fused perception needs one frame of each camera {list(self.camera_ids)}; "
                f"missing {missing}, unknown {extra}"
            )
        results = [
            p.process(by_id[c], robot_state)
            for p, c in zip(self.pipelines, self.camera_ids, strict=True)
        ]
        capsules = None
        if robot_state is not None:
            capsules = self.primary.robot.link_capsules(robot_state.q_rad)
        fused = fuse_results(
            results,
            capsules,
            horizon_m=self.primary.config.separation_horizon_m,
            fixed=self.primary.robot.fixed_capsules,
        )
        if self.monitored_space is not None and capsules is not None:
            fused = lower_by_space(fused, self.monitored_space, capsules)
        return fused

"""Fusing the cameras' perception (flexfence.perception.fusion), answers known by construction."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flexfence.config import PerceptionConfig
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.capsules import Capsule
from flexfence.perception.background import BackgroundBuilder
from flexfence.perception.fusion import CameraFusion, FusedResult, fuse_results
from flexfence.perception.pipeline import PerceptionPipeline, PerceptionResult

# A fixed base (a ball of radius 0.1 m at (0, -2, 0), far from the rest) and one moving
# link along x from the origin to 1 m, radius 0.1 m: a point (x, y, 0) with 0 <= x <= 1
# lies |y| - 0.1 from the link's surface.
BASE = Capsule(np.array([0.0, -2.0, 0.0]), np.array([0.0, -2.0, 0.0]), 0.1, "base")
ROD = [BASE, Capsule(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.1, "forearm")]


def result(camera_id: str, **fields: object) -> PerceptionResult:
    """A perception result of a 4 x 4 image with nothing in it, then ``fields``."""
    base = PerceptionResult(
        seq=3,
        camera_id=camera_id,
        timestamp=1.0,
        intrusion=np.zeros((4, 4), bool),
        regions=np.zeros((4, 4), np.int32),
        robot_region=0,
        object_regions=(),
        collision=False,
        collision_region=None,
        distance_px=math.nan,
        distance_m=math.nan,
        borderline=None,
        amplitude_bgr=None,
        distance_bgr=None,
        offset_flagged=False,
        robot_method="model",
        link_separation_m=np.full(len(ROD), np.inf),
        link_robot_point_m=np.full((len(ROD), 3), np.nan),
        link_object_point_m=np.full((len(ROD), 3), np.nan),
    )
    return dataclasses.replace(base, **fields)  # type: ignore[arg-type]


def points(*xyz: tuple[float, float, float]) -> np.ndarray:
    return np.array(xyz, np.float32).reshape(-1, 3)


def test_an_other_cameras_visible_point_nearer_than_the_primarys_separation_wins() -> None:
    primary = result(
        "cam0",
        separation_m=0.5,
        closest_robot_point_m=np.array([0.5, 0.1, 0.0]),
        closest_object_point_m=np.array([0.5, 0.6, 0.0]),
        object_points_m=points((0.5, 0.6, 0.0)),
    )
    side = result("cam1", separation_m=0.0, object_points_m=points((0.5, -0.3, 0.0), (2, 2, 2)))
    fused = fuse_results([primary, side], ROD)
    # 0.3 from the axis, 0.2 from the surface; the side camera's own (shadowed) 0.0 is
    # not used: only its visible points are. (The primary gave no per-link figures.)
    assert fused.separation_m == pytest.approx(0.2, abs=1e-6)
    assert fused.separation_camera_id == "cam1"
    np.testing.assert_allclose(
        np.asarray(fused.closest_object_point_m), np.array([0.5, -0.3, 0.0]), atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(fused.closest_robot_point_m), np.array([0.5, -0.1, 0.0]), atol=1e-6
    )
    assert fused.object_points_m.shape == (3, 3)


def test_the_primarys_separation_stays_when_the_others_points_are_farther() -> None:
    primary = result(
        "cam0",
        separation_m=0.15,
        closest_robot_point_m=np.array([0.2, 0.1, 0.0]),
        closest_object_point_m=np.array([0.2, 0.25, 0.0]),
    )
    side = result("cam1", object_points_m=points((0.5, 0.9, 0.0)))
    fused = fuse_results([primary, side], ROD)
    assert fused.separation_m == 0.15
    assert fused.separation_camera_id == "cam0"
    np.testing.assert_array_equal(fused.closest_object_point_m, [0.2, 0.25, 0.0])


def test_a_point_only_the_other_camera_sees_gives_the_separation() -> None:
    fused = fuse_results([result("cam0"), result("cam1", object_points_m=points((1.5, 0, 0)))], ROD)
    assert fused.separation_m == pytest.approx(0.4, abs=1e-6)  # 0.5 beyond the end, less 0.1
    assert fused.separation_camera_id == "cam1"


def test_a_point_inside_a_capsule_is_separation_zero_never_negative() -> None:
    fused = fuse_results(
        [result("cam0"), result("cam1", object_points_m=points((0.5, 0.05, 0)))], ROD
    )
    assert fused.separation_m == 0.0


def test_nothing_seen_is_no_separation() -> None:
    fused = fuse_results([result("cam0"), result("cam1")], ROD)
    assert math.isnan(fused.separation_m)
    assert fused.separation_camera_id is None
    assert fused.closest_object_point_m is None


def test_without_capsules_only_the_primarys_separation_counts() -> None:
    side = result("cam1", object_points_m=points((0.5, 0.12, 0.0)))
    fused = fuse_results([result("cam0", separation_m=0.7), side], None)
    assert fused.separation_m == 0.7


def test_contact_mismatch_and_time_of_any_camera_hold_for_the_whole() -> None:
    primary = result("cam0", timestamp=2.0, model_mismatch_px=4, invalid_fraction=0.01)
    side = result(
        "cam1",
        timestamp=1.9,
        contact=True,
        contact_points=5,
        model_mismatch=True,
        model_mismatch_px=30,
        invalid_fraction=0.2,
    )
    fused = fuse_results([primary, side], ROD)
    assert fused.contact and fused.contact_points == 5
    assert fused.model_mismatch and fused.model_mismatch_px == 34
    assert fused.timestamp == 1.9  # the oldest capture: a stale camera is stale for all
    assert fused.invalid_fraction == 0.2
    assert not fuse_results([primary, result("cam1")], ROD).contact


def test_what_is_defined_in_the_primarys_image_is_the_primarys() -> None:
    regions = np.ones((4, 4), np.int32)
    primary = result("cam0", regions=regions, collision=True, distance_px=7.0)
    fused = fuse_results([primary, result("cam1", collision=False, distance_px=1.0)], ROD)
    assert fused.regions is regions
    assert fused.distance_px == 7.0 and fused.collision
    assert fused.camera_id == "cam0" and fused.camera_ids == ("cam0", "cam1")
    assert fused.primary is primary
    with pytest.raises(AttributeError):
        _ = fused.no_such_field


def test_fusing_nothing_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one"):
        fuse_results([], ROD)


# --- CameraFusion on real pipelines ---------------------------------------------------------


def _pipeline(camera_id: str, method: str = "model") -> PerceptionPipeline:
    camera = CameraModel.from_fov(16, 12, 40.0, 30.0, camera_id=camera_id)
    builder = BackgroundBuilder(camera, 1)
    builder.add(np.full((12, 16), 3.0, np.float32), np.full((12, 16), 900, np.uint16))
    robot = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    # The camera 4 m above the base looking down: x_cam = y_robot, y_cam = x_robot.
    cam_points = np.column_stack([robot[:, 1], robot[:, 0], 4.0 - robot[:, 2]])
    calibration = CalibrationRecord(
        camera_id=camera_id,
        width_px=16,
        height_px=12,
        method="least-squares",
        points_camera_m=cam_points,
        points_robot_m=robot,
        pixels_rc=camera.project(cam_points),
        marker_radius_m=0.0,
        n_frames=1,
        base_centre_rc=(6.0, 8.0),
        base_radius_px=2.0,
        created_s=0.0,
    )
    config = PerceptionConfig.model_validate({"robot_method": method})
    return PerceptionPipeline(camera, builder.finish(), config=config, calibration=calibration)


def _frame(camera_id: str, t: float = 0.0) -> Frame:
    return Frame(
        np.full((12, 16), 3.0, np.float32), np.full((12, 16), 900, np.uint16), t, 1, camera_id
    )


def test_camera_fusion_runs_every_cameras_pipeline_on_its_own_frame() -> None:
    from flexfence.robot.kinematics import default_arm, forward
    from flexfence.robot.state import RobotState

    fusion = CameraFusion([_pipeline("cam0"), _pipeline("cam1")])
    q = np.zeros(6)
    state = RobotState(t_s=0.0, q_rad=q, T_base_tcp=forward(default_arm(), q))
    fused = fusion.process_frames([_frame("cam1", 0.5), _frame("cam0", 0.4)], state)
    assert isinstance(fused, FusedResult)
    assert fused.camera_ids == ("cam0", "cam1")
    assert fused.timestamp == 0.4


def test_camera_fusion_refuses_a_missing_or_foreign_frame_and_a_lone_one() -> None:
    fusion = CameraFusion([_pipeline("cam0"), _pipeline("cam1")])
    with pytest.raises(ValueError, match="missing \\['cam1'\\]"):
        fusion.process_frames([_frame("cam0")], None)
    with pytest.raises(ValueError, match="unknown \\['cam7'\\]"):
        fusion.process_frames([_frame("cam0"), _frame("cam1"), _frame("cam7")], None)
    with pytest.raises(ValueError, match="without the others' frames"):
        fusion.process(_frame("cam0"))


def test_camera_fusion_needs_two_model_cameras_with_their_own_ids() -> None:
    with pytest.raises(ValueError, match="two or more"):
        CameraFusion([_pipeline("cam0")])
    with pytest.raises(ValueError, match="must differ"):
        CameraFusion([_pipeline("cam0"), _pipeline("cam0")])
    with pytest.raises(ValueError, match="robot method 'model'"):
        CameraFusion([_pipeline("cam0"), _pipeline("cam1", "thesis")])


def test_the_other_cameras_skip_the_shadowed_separation_but_keep_points_and_contact() -> None:
    from flexfence.perception.fusion import OTHER_CAMERA_STAGES
    from flexfence.robot.kinematics import default_arm, forward
    from flexfence.robot.state import RobotState

    full, other = _pipeline("cam1"), _pipeline("cam1")
    other.stages = OTHER_CAMERA_STAGES
    q = np.zeros(6)
    state = RobotState(t_s=0.0, q_rad=q, T_base_tcp=forward(default_arm(), q))
    d = np.full((12, 16), 3.0, np.float32)
    d[1:7, 1:7] = 2.0  # a box in a corner, away from the robot
    frame = Frame(d, np.full((12, 16), 900, np.uint16), 0.0, 1, "cam1")
    a, b = full.process(frame, state), other.process(frame, state)
    assert len(a.object_points_m) > 0 and math.isfinite(a.separation_m)
    np.testing.assert_array_equal(a.object_points_m, b.object_points_m)
    assert a.contact == b.contact and a.contact_points == b.contact_points
    assert math.isnan(b.separation_m) and b.closest_object_point_m is None
    assert b.borderline is None and b.distance_px is None


def test_each_link_takes_the_nearest_of_the_primarys_and_the_others_points() -> None:
    primary = result(
        "cam0",
        separation_m=0.5,
        closest_robot_point_m=np.array([0.5, 0.1, 0.0]),
        closest_object_point_m=np.array([0.5, 0.6, 0.0]),
        link_separation_m=np.array([np.inf, 0.5]),
        link_robot_point_m=np.array([[np.nan] * 3, [0.5, 0.1, 0.0]]),
        link_object_point_m=np.array([[np.nan] * 3, [0.5, 0.6, 0.0]]),
    )
    # One point 0.05 from the base, one 0.2 from the moving link.
    side = result("cam1", object_points_m=points((0.0, -1.85, 0.0), (0.5, -0.3, 0.0)))
    fused = fuse_results([primary, side], ROD)
    np.testing.assert_allclose(fused.link_separation_m, [0.05, 0.2], atol=1e-6)
    np.testing.assert_allclose(fused.link_object_point_m[0], [0.0, -1.85, 0.0], atol=1e-6)
    np.testing.assert_allclose(fused.link_robot_point_m[0], [0.0, -1.9, 0.0], atol=1e-6)
    np.testing.assert_allclose(fused.link_robot_point_m[1], [0.5, -0.1, 0.0], atol=1e-6)
    # The fixed base is not a moving hazard: the separation is the moving link's.
    assert fused.separation_m == pytest.approx(0.2, abs=1e-6)
    assert not fused.link_separation_m.flags.writeable


def test_the_fixed_base_alone_near_a_point_leaves_the_moving_separation() -> None:
    side = result("cam1", object_points_m=points((0.0, -1.88, 0.0)))
    fused = fuse_results([result("cam0"), side], ROD)
    assert fused.link_separation_m[0] == pytest.approx(0.02, abs=1e-6)
    # The point lies 1.88 m beside the link's start, 1.78 from its surface.
    assert fused.separation_m == pytest.approx(1.78, abs=1e-6)


def test_points_at_or_beyond_the_horizon_are_nothing_per_link_but_count_overall() -> None:
    side = result("cam1", object_points_m=points((0.5, 0.4, 0.0)))  # 0.3 from the link
    fused = fuse_results([result("cam0"), side], ROD, horizon_m=0.25)
    assert np.isinf(fused.link_separation_m).all()
    assert np.isnan(fused.link_robot_point_m).all() and np.isnan(fused.link_object_point_m).all()
    assert fused.separation_m == pytest.approx(0.3, abs=1e-6)  # exact at any distance
    near = fuse_results([result("cam0"), side], ROD, horizon_m=0.35)
    assert near.link_separation_m[1] == pytest.approx(0.3, abs=1e-6)


def test_capsules_that_do_not_match_the_results_links_are_refused() -> None:
    with pytest.raises(ValueError, match="1 capsules for results of 2 links"):
        fuse_results([result("cam0"), result("cam1")], ROD[1:])

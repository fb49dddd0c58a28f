"""The pipeline's model method on noise-free synthetic frames of the real arm and camera pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from flexfence.config import PerceptionConfig
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.geometry.capsules import Capsule, min_capsule_distance
from flexfence.perception import robot_model as rm
from flexfence.perception.background import Background, BackgroundBuilder
from flexfence.perception.pipeline import (
    PerceptionPipeline,
    PerceptionResult,
    background_exclusion,
)
from flexfence.robot.kinematics import default_arm, link_capsules
from flexfence.robot.state import RobotState
from flexfence.sim.camera import look_at

Q_WORK = np.radians([20.0, 30.0, 20.0, 0.0, 40.0, 0.0])


def calibration_for(camera: CameraModel, T_robot_camera: NDArray[np.float64]) -> CalibrationRecord:
    """A calibration record whose points give exactly ``T_robot_camera``."""
    T_camera_robot = np.linalg.inv(T_robot_camera)
    robot = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0.5]])
    cam = robot @ T_camera_robot[:3, :3].T + T_camera_robot[:3, 3]
    base_top = T_camera_robot[:3, :3] @ np.array([0.0, 0.0, 0.55]) + T_camera_robot[:3, 3]
    row, col = camera.project(base_top)
    return CalibrationRecord(
        camera_id=camera.camera_id,
        width_px=camera.width_px,
        height_px=camera.height_px,
        method="least-squares",
        points_camera_m=cam,
        points_robot_m=robot,
        pixels_rc=camera.project(cam),
        marker_radius_m=0.0,
        n_frames=1,
        base_centre_rc=(float(row), float(col)),
        base_radius_px=3.0,
        created_s=0.0,
    )


@pytest.fixture(scope="module")
def cell() -> tuple[CameraModel, CalibrationRecord, NDArray[np.float32]]:
    camera = CameraModel.from_fov(88, 72, 47.5, 39.6, camera_id="cam0")
    T_robot_camera = look_at((2.0, 0.0, 4.12), (0.35, 0.0, 0.0), (-1.0, 0.0, 0.0))
    rays_robot = camera.unit_rays @ T_robot_camera[:3, :3].T
    floor = (-T_robot_camera[2, 3] / rays_robot[..., 2]).astype(np.float32)  # the plane z = 0
    return camera, calibration_for(camera, T_robot_camera), floor


def _robot_frame(
    camera: CameraModel,
    calibration: CalibrationRecord,
    floor: NDArray[np.float32],
    q: NDArray[np.float64],
) -> NDArray[np.float32]:
    T_camera_robot = np.linalg.inv(calibration.T_robot_camera)
    caps = rm.capsules_in_camera(link_capsules(default_arm(), q), T_camera_robot)
    depth = rm.render_depth(camera, caps).depth_m
    return np.minimum(floor, depth).astype(np.float32)


def _background(
    camera: CameraModel, calibration: CalibrationRecord, floor: NDArray[np.float32]
) -> Background:
    """Learned while the robot moves through three poses, its pixels excluded."""
    builder = BackgroundBuilder(camera, 3)
    amplitude = np.full(camera.shape, 5000, np.uint16)
    for q1 in (-0.6, 0.0, 0.6):
        q = Q_WORK.copy()
        q[0] = q1
        frame = _robot_frame(camera, calibration, floor, q)
        builder.add(frame, amplitude, background_exclusion(camera, calibration, q))
    return builder.finish(created_s=0.0)


def _state(q: NDArray[np.float64]) -> RobotState:
    return RobotState(t_s=0.0, q_rad=q, T_base_tcp=np.eye(4))


def _pipeline(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]], **config: object
) -> PerceptionPipeline:
    camera, calibration, floor = cell
    return PerceptionPipeline(
        camera,
        _background(camera, calibration, floor),
        config=PerceptionConfig.model_validate(config),
        calibration=calibration,
    )


def _process(
    pipeline: PerceptionPipeline, distance: NDArray[np.float32], q: NDArray[np.float64]
) -> PerceptionResult:
    amplitude = np.full(distance.shape, 5000, np.uint16)
    return pipeline.process(Frame(distance, amplitude, 0.0, 1), _state(q))


def test_background_learned_while_the_robot_works(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    camera, calibration, floor = cell
    background = _background(camera, calibration, floor)
    assert background.never_seen is not None
    # The base and column are covered in every frame: never seen free, filled in, monitored.
    q = Q_WORK.copy()
    always = np.ones(camera.shape, bool)
    for q1 in (-0.6, 0.0, 0.6):
        q[0] = q1
        always &= background_exclusion(camera, calibration, q)
    assert np.array_equal(background.never_seen, always) and always.any()
    assert not background.unusable.any()
    # Nowhere did the robot enter the background: it is the floor (the Gaussian of
    # Thesis 5.2.1.2 bends a sloped floor by a few cm where a hole cuts its kernel).
    seen = ~background.never_seen
    np.testing.assert_allclose(background.distance_m[seen], floor[seen], atol=0.05)
    filled = background.distance_m[background.never_seen]
    assert np.all(np.abs(filled - floor[background.never_seen]) < 0.3)


def test_robot_alone_is_no_object(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    pipeline = _pipeline(cell)
    camera, calibration, floor = cell
    q = Q_WORK.copy()
    q[0] = 0.3  # a pose the background never saw
    result = _process(pipeline, _robot_frame(camera, calibration, floor, q), q)
    assert result.robot_method == "model"
    assert result.object_count == 0 and math.isnan(result.separation_m)
    assert not result.contact and result.model_mismatch_px == 0 and not result.model_mismatch
    assert result.robot_mask.sum() > 100
    assert result.object_points_m.shape == (0, 3)


def test_hand_above_the_arm_is_an_object_but_no_contact(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    pipeline = _pipeline(cell)
    camera, calibration, floor = cell
    frame = _robot_frame(camera, calibration, floor, Q_WORK)
    T_camera_robot = np.linalg.inv(calibration.T_robot_camera)
    forearm = rm.capsules_in_camera([link_capsules(default_arm(), Q_WORK)[3]], T_camera_robot)
    on_forearm = np.isfinite(rm.render_depth(camera, forearm).depth_m)
    rows, cols = np.nonzero(on_forearm)
    r, c = int(np.median(rows)), int(np.median(cols))
    hand = np.zeros(camera.shape, bool)
    hand[r - 3 : r + 4, c - 3 : c + 4] = True
    hand &= on_forearm
    frame = np.where(hand, frame - 0.15, frame).astype(np.float32)  # 15 cm above the surface
    result = _process(pipeline, frame, Q_WORK)
    assert result.object_count == 1
    objects = np.isin(result.regions, result.object_regions)
    # Every object pixel is the hand; the forearm's outline ring may keep a few of its pixels.
    assert not (objects & ~hand).any() and objects.sum() >= 0.6 * hand.sum()
    # 15 cm off the surface, beyond twice the tolerance (about 8.8 cm at 3.4 m): no contact
    # (a point at the hand's rim over the round arm may come nearer: fewer than the three).
    assert not result.contact and result.contact_points < pipeline.config.contact_min_points
    # The hand's shadow reaches the arm: separation 0, never more than the truth.
    assert result.separation_m == 0.0 and result.link_separation_m[3] == 0.0


def _with_body(
    camera: CameraModel,
    calibration: CalibrationRecord,
    frame: NDArray[np.float32],
    body: Capsule,
) -> NDArray[np.float32]:
    """``frame`` with ``body`` (robot base frame) rendered in front of what it hides."""
    T_camera_robot = np.linalg.inv(calibration.T_robot_camera)
    depth = rm.render_depth(camera, rm.capsules_in_camera([body], T_camera_robot)).depth_m
    return np.minimum(frame, depth).astype(np.float32)


def _beside(capsule: Capsule, gap_m: float, radius_m: float) -> Capsule:
    """A body part of ``radius_m`` along ``capsule``'s middle half, ``gap_m`` from its side."""
    axis = capsule.b_m - capsule.a_m
    side = np.cross(axis, np.array([0.0, 0.0, 1.0]))
    side /= np.linalg.norm(side)
    offset = side * (capsule.radius_m + gap_m + radius_m)
    return Capsule(capsule.a_m + 0.25 * axis + offset, capsule.a_m + 0.75 * axis + offset, radius_m)


@pytest.mark.parametrize(("gap_m", "contact"), [(0.005, True), (0.08, False)])
def test_a_forearm_touching_the_arms_side_is_a_contact_one_a_hand_off_is_not(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
    gap_m: float,
    contact: bool,
) -> None:
    camera, calibration, floor = cell
    pipeline = _pipeline(cell)
    robot = link_capsules(default_arm(), Q_WORK)
    arm = _beside(robot[3], gap_m, 0.05)  # a person's forearm beside the robot's
    frame = _with_body(camera, calibration, _robot_frame(camera, calibration, floor, Q_WORK), arm)
    result = _process(pipeline, frame, Q_WORK)
    assert result.object_count >= 1
    assert result.contact is contact
    if contact:
        assert result.contact_points >= 3
    else:
        # The former default (twice the tolerance plus 5 cm, about 0.14 m) latched here.
        assert result.contact_points == 0
        assert _process(_pipeline(cell, contact_distance_m=0.14), frame, Q_WORK).contact


def test_a_person_at_the_fixed_base_is_no_moving_hazard(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    camera, calibration, floor = cell
    q = Q_WORK.copy()
    q[0] = 1.2  # the arm turned away, to the left
    robot = link_capsules(default_arm(), q)
    # A crouching body beside the base's front right, 5 cm off it (0.12 m from the column:
    # whatever touches the base is near the column, 7 cm narrower).
    body = Capsule(np.array([0.405, -0.2, 0.15]), np.array([0.405, -0.2, 0.5]), 0.15)
    truth = np.array([min_capsule_distance([c], [body]) for c in robot])
    assert 0.04 < truth[0] < 0.06 and truth[1:].min() > 0.1
    frame = _with_body(camera, calibration, _robot_frame(camera, calibration, floor, q), body)
    result = _process(_pipeline(cell), frame, q)
    assert result.object_count == 1 and not result.contact
    # The separation is the moving links' (the base's own is near 0); a link's figure
    # exceeds its true distance by at most the pixels' spacing (2.3 cm at 4 m here).
    assert result.link_separation_m[0] < 0.06
    moving = result.link_separation_m[1:]
    assert result.separation_m == float(moving.min()) > 0.09
    assert np.all(moving <= truth[1:] + 0.025)
    k = 1 + int(np.argmin(moving))
    np.testing.assert_array_equal(result.closest_robot_point_m, result.link_robot_point_m[k])
    assert float(
        np.linalg.norm(result.link_robot_point_m[k] - result.link_object_point_m[k])
    ) == pytest.approx(result.separation_m, abs=1e-6)


def test_wrong_pose_is_a_model_mismatch(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    pipeline = _pipeline(cell)
    camera, calibration, floor = cell
    seen = Q_WORK.copy()
    seen[0] += 0.4  # the camera sees the robot elsewhere than the joints say
    result = _process(pipeline, _robot_frame(camera, calibration, floor, seen), Q_WORK)
    assert result.model_mismatch and result.model_mismatch_px > 20


def test_model_method_needs_joints_and_calibration(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    camera, _, floor = cell
    pipeline = _pipeline(cell)
    frame = Frame(floor, np.full(camera.shape, 5000, np.uint16), 0.0)
    with pytest.raises(ValueError, match="joint angles"):
        pipeline.process(frame)
    with pytest.raises(ValueError, match="needs a calibration"):
        PerceptionPipeline(
            camera,
            pipeline.background,
            config=PerceptionConfig.model_validate({"robot_method": "model"}),
        )


def test_thesis_method_fills_the_new_fields(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
) -> None:
    camera, calibration, floor = cell
    builder = BackgroundBuilder(camera, 1)
    builder.add(
        _robot_frame(camera, calibration, floor, Q_WORK), np.full(camera.shape, 5000, np.uint16)
    )
    pipeline = PerceptionPipeline(
        camera,
        builder.finish(created_s=0.0),
        config=PerceptionConfig.model_validate({"robot_method": "thesis"}),
        calibration=calibration,
    )
    frame = _robot_frame(camera, calibration, floor, Q_WORK)
    frame[5:20, 5:20] -= 1.5
    result = pipeline.process(Frame(frame, np.full(camera.shape, 5000, np.uint16), 0.0))
    assert result.robot_method == "thesis" and result.object_count == 1
    assert result.robot_mask.shape == camera.shape
    assert result.object_points_m.shape == (225, 3)
    assert result.model_mismatch_px == 0 and not result.model_mismatch
    assert result.contact == result.collision
    assert result.invalid_fraction == 0.0
    # No model of the links: each gets the metric distance to the whole robot, no pairs.
    assert result.link_separation_m.shape == (6,)
    assert np.all(result.link_separation_m == result.separation_m) and result.separation_m > 0
    assert np.isnan(result.link_robot_point_m).all()


@pytest.mark.parametrize(("contact_distance_m", "contact"), [(0.04, False), (0.12, True)])
def test_the_contact_distance_setting_is_in_metres(
    cell: tuple[CameraModel, CalibrationRecord, NDArray[np.float32]],
    contact_distance_m: float,
    contact: bool,
) -> None:
    """A forearm 8 cm off the robot's: a contact within 0.12 m, none within 0.04 m. Read in
    mm (x 1000 or / 1000) the setting would flag both or neither."""
    camera, calibration, floor = cell
    robot = link_capsules(default_arm(), Q_WORK)
    arm = _beside(robot[3], 0.08, 0.05)
    frame = _with_body(camera, calibration, _robot_frame(camera, calibration, floor, Q_WORK), arm)
    result = _process(_pipeline(cell, contact_distance_m=contact_distance_m), frame, Q_WORK)
    assert result.object_count >= 1
    assert result.contact is contact

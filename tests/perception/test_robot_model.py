"""The robot's model in the image, separation and contact: answers known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from flexfence.frames import CameraModel
from flexfence.geometry.capsules import Capsule
from flexfence.perception import robot_model as rm


def _line_point_distance(direction: NDArray[np.float64], point: NDArray[np.float64]) -> float:
    """Distance of ``point`` from the line through the origin along unit ``direction``."""
    return float(np.linalg.norm(point - (point @ direction) * direction))


# --- rendering ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("a", "b", "radius"),
    [
        ((-0.4, 0.1, 2.5), (0.5, -0.2, 3.2), 0.15),  # oblique
        ((0.2, 0.0, 2.0), (0.2, 0.0, 2.0), 0.25),  # a sphere
        ((0.0, -0.1, 1.5), (0.0, 0.3, 3.5), 0.1),  # along the view
    ],
)
def test_render_matches_brute_force_ray_march(
    a: tuple[float, float, float], b: tuple[float, float, float], radius: float
) -> None:
    camera = CameraModel.from_fov(24, 18, 50.0, 40.0)
    capsules = rm.capsules_in_camera(
        [Capsule(np.array(a), np.array(b), radius), Capsule(np.array(b), np.array(b), 0.05)],
        np.eye(4),
    )
    exact = rm.render_depth(camera, capsules).depth_m.astype(np.float64)
    marched = rm.render_depth_march(camera, capsules, step_m=5e-4, far_m=5.0)
    both = np.isfinite(exact) & np.isfinite(marched)
    assert both.sum() > 10
    np.testing.assert_allclose(exact[both], marched[both], atol=2e-5)
    # Only rays grazing the surface (a chord shorter than the march step) may differ.
    assert int((np.isfinite(exact) != np.isfinite(marched)).sum()) <= 2


def test_window_holds_every_pixel_of_the_capsule() -> None:
    camera = CameraModel.from_fov(40, 30, 60.0, 45.0)
    a, b = np.array([-0.5, -0.3, 2.0]), np.array([0.6, 0.4, 3.0])
    window = rm.capsule_window(camera, a, b, 0.2)
    assert window is not None
    r0, r1, c0, c1 = window
    full = rm.ray_capsule_distance(camera.unit_rays, a, b, 0.2)
    hit = np.isfinite(full)
    inside = np.zeros_like(hit)
    inside[r0:r1, c0:c1] = True
    assert hit.any() and not (hit & ~inside).any()


def test_capsule_out_of_view_gives_no_pixels() -> None:
    camera = CameraModel.from_fov(16, 12, 40.0, 30.0)
    caps = rm.capsules_in_camera(
        [Capsule(np.array([5.0, 0, 1.0]), np.array([6.0, 0, 1.0]), 0.1)], np.eye(4)
    )
    image = rm.render_depth(camera, caps)
    assert not image.mask.any() and image.window == (0, 0, 0, 0)


# --- robot pixels --------------------------------------------------------------------------------


def _scene(
    camera: CameraModel, capsule: Capsule, floor_z_m: float = 4.0
) -> tuple[rm.CameraCapsules, rm.ModelImage, NDArray[np.float32]]:
    caps = rm.capsules_in_camera([capsule], np.eye(4))
    image = rm.render_depth(camera, caps)
    floor = (floor_z_m / camera.unit_rays[..., 2]).astype(np.float32)
    return caps, image, floor


def test_robot_explained_hand_in_front_and_mismatch() -> None:
    camera = CameraModel.from_fov(48, 36, 50.0, 40.0)
    capsule = Capsule(np.array([-0.5, 0.0, 3.0]), np.array([0.5, 0.0, 3.0]), 0.15)
    _, image, floor = _scene(camera, capsule)
    measured = np.where(image.mask, image.depth_m, floor).astype(np.float32)
    tolerance = rm.Tolerance()
    e = rm.explain_robot(measured, image, tolerance, background_m=floor)
    assert np.array_equal(e.robot_mask & image.mask, image.mask)
    assert e.mismatch_px == 0
    # A hand 0.1 m in front of the surface is not the robot.
    hand = image.mask.copy()
    hand[:, : camera.width_px // 2] = False
    in_front = np.where(hand, image.depth_m - 0.1, measured).astype(np.float32)
    e = rm.explain_robot(in_front, image, tolerance, background_m=floor)
    assert not (e.robot_mask & hand & ~_ring(image.mask)).any()
    # The camera sees the floor where the model predicts the robot: a mismatch.
    e = rm.explain_robot(floor, image, tolerance, background_m=floor)
    assert e.mismatch_px == e.predicted_px > 0


def _ring(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    import cv2

    inner = cv2.erode(mask.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
    outer = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return np.asarray(outer & ~inner)


# --- separation ------------------------------------------------------------------------------


def _one_row_camera() -> CameraModel:
    # One row: every ray lies in the plane y = 0, so the geometry is worked in 2-D.
    return CameraModel.from_fov(60, 1, 60.0, 1.0)


def test_separation_box_beside_capsule_by_hand() -> None:
    camera = _one_row_camera()
    centre = np.array([0.0, 0.0, 3.0])
    caps = rm.capsules_in_camera([Capsule(centre, centre, 0.2)], np.eye(4))  # a ball
    rays = camera.unit_rays[0]
    slope = rays[:, 0] / rays[:, 2]
    # A box whose top lies at depth z = 2.8, for x/z between 0.2 and 0.3 (beside the ball).
    box = np.flatnonzero((slope > 0.2) & (slope < 0.3))
    distance = np.full((1, camera.width_px), np.nan, np.float32)
    distance[0, box] = (2.8 / rays[box, 2]).astype(np.float32)
    far = (4.0 / rays[:, 2]).astype(np.float32)[None, :]
    result = rm.separation(camera, caps, box, distance, far)
    # By hand: the box pixel nearest the ball is its first (smallest slope); its ray
    # from z = 2.8 to the floor passes the ball centre at the line distance, and the
    # foot of the perpendicular lies within the shadow (between 2.8 and 4 in depth).
    first = rays[box[0]]
    foot_z = float((centre @ first) * first[2])
    assert 2.8 < foot_z < 4.0
    expected = _line_point_distance(first, centre) - 0.2
    assert result.distance_m == pytest.approx(expected, abs=1e-9)
    assert result.source == "shadow"
    # Only the visible top would give more: the shadow is what makes it conservative.
    top = first * float(distance[0, box[0]])
    assert float(np.linalg.norm(top - centre)) - 0.2 > expected + 0.005


def test_separation_box_above_capsule_is_zero_when_its_shadow_holds_the_capsule() -> None:
    camera = _one_row_camera()
    a, b = np.array([-0.3, 0.0, 3.0]), np.array([0.3, 0.0, 3.0])
    caps = rm.capsules_in_camera([Capsule(a, b, 0.1)], np.eye(4))
    rays = camera.unit_rays[0]
    slope = rays[:, 0] / rays[:, 2]
    # A box 0.5 m above the capsule (towards the camera), over its middle.
    box = np.flatnonzero(np.abs(slope) < 0.05)
    distance = np.full((1, camera.width_px), np.nan, np.float32)
    distance[0, box] = (2.4 / rays[box, 2]).astype(np.float32)
    far = (4.0 / rays[:, 2]).astype(np.float32)[None, :]
    result = rm.separation(camera, caps, box, distance, far)
    # The camera cannot see below the box: the space down to the floor may be occupied,
    # and it holds the capsule. The true gap (0.5 - 0.1 m) is never claimed.
    assert result.distance_m == 0.0
    # A box above but off to the side: its shadow passes the capsule's end at a
    # distance worked out from the nearest ray.
    side = np.flatnonzero((slope > 0.2) & (slope < 0.25))
    distance = np.full((1, camera.width_px), np.nan, np.float32)
    distance[0, side] = (2.0 / rays[side, 2]).astype(np.float32)
    result = rm.separation(camera, caps, side, distance, far)
    expected = _line_point_distance(rays[side[0]], b) - 0.1
    foot_z = float((b @ rays[side[0]]) * rays[side[0], 2])
    assert 2.0 < foot_z < 4.0
    assert result.distance_m == pytest.approx(expected, abs=1e-9)


def test_separation_invalid_pixel_stands_for_its_whole_ray() -> None:
    camera = _one_row_camera()
    centre = np.array([0.6, 0.0, 3.0])
    caps = rm.capsules_in_camera([Capsule(centre, centre, 0.1)], np.eye(4))
    distance = np.full((1, camera.width_px), np.nan, np.float32)  # no distance anywhere
    far = np.full((1, camera.width_px), 8.0, np.float32)
    pixel = np.array([camera.width_px // 2])
    result = rm.separation(camera, caps, pixel, distance, far)
    expected = _line_point_distance(camera.unit_rays[0, pixel[0]], centre) - 0.1
    assert result.distance_m == pytest.approx(expected, abs=1e-9)


def test_separation_matches_dense_sampling_of_the_shadows() -> None:
    rng = np.random.default_rng(3)
    camera = CameraModel.from_fov(20, 16, 60.0, 45.0)
    capsules = [
        Capsule(np.array([-0.3, 0.1, 2.6]), np.array([0.4, -0.2, 3.1]), 0.12),
        Capsule(np.array([0.4, -0.2, 3.1]), np.array([0.4, -0.2, 3.1]), 0.08),
    ]
    caps = rm.capsules_in_camera(capsules, np.eye(4))
    index = rng.choice(camera.width_px * camera.height_px, size=25, replace=False)
    distance = np.full(camera.shape, np.nan, np.float32)
    distance.reshape(-1)[index] = rng.uniform(1.5, 2.3, size=25).astype(np.float32)
    far = np.full(camera.shape, 4.5, np.float32)
    result = rm.separation(camera, caps, index, distance, far)
    rays = camera.unit_rays.reshape(-1, 3)[index]
    t = np.linspace(0.0, 1.0, 4001)[None, :, None]
    start = distance.reshape(-1)[index].astype(np.float64)[:, None, None]
    samples = (rays[:, None, :] * (start + t * (4.5 - start))).reshape(-1, 3)
    dense = float(rm.points_capsules_distance(samples, caps).min())
    assert result.distance_m <= max(dense, 0.0) + 1e-9
    assert result.distance_m == pytest.approx(max(dense, 0.0), abs=2e-3)


def test_point_hidden_under_the_capsule_gives_zero_through_the_robots_shadow() -> None:
    camera = _one_row_camera()
    centre = np.array([0.0, 0.0, 3.0])
    caps = rm.capsules_in_camera([Capsule(centre, centre, 0.3)], np.eye(4))
    robot_pixel = np.array([camera.width_px // 2])
    depth = float(rm.ray_capsule_distance(camera.unit_rays[0, robot_pixel], centre, centre, 0.3)[0])
    result = rm.separation(
        camera,
        caps,
        np.array([robot_pixel[0] + 12]),
        np.full((1, camera.width_px), 3.9, np.float32),
        np.full((1, camera.width_px), 4.0, np.float32),
        hidden_index=robot_pixel,
        hidden_depth_m=np.array([depth], np.float32),
    )
    assert result.distance_m == 0.0 and result.source == "robot-shadow"


def test_the_robots_shadow_holds_every_link_each_pair_on_its_own_surface() -> None:
    camera = _one_row_camera()
    base = np.array([0.0, 0.0, 3.0])
    arm_a, arm_b = np.array([0.3, 0.0, 2.5]), np.array([0.9, 0.0, 2.5])
    caps = rm.capsules_in_camera([Capsule(base, base, 0.3), Capsule(arm_a, arm_b, 0.1)], np.eye(4))
    robot_pixel = np.array([camera.width_px // 2])  # on the base
    depth = float(rm.ray_capsule_distance(camera.unit_rays[0, robot_pixel], base, base, 0.3)[0])
    result = rm.separation(
        camera,
        caps,
        np.array([robot_pixel[0] - 12]),
        np.full((1, camera.width_px), 3.9, np.float32),
        np.full((1, camera.width_px), 4.0, np.float32),
        hidden_index=robot_pixel,
        hidden_depth_m=np.array([depth], np.float32),
        counted=np.array([False, True]),
    )
    # The object may fill the robot's shadow, which reaches every link: all at 0, the
    # moving link too, each pair a point of that link's surface.
    assert result.link_distance_m.tolist() == [0.0, 0.0]
    assert result.link_source == ("robot-shadow", "robot-shadow")
    assert result.distance_m == 0.0
    gaps = rm.points_capsule_distances(result.link_robot_point_m, caps)
    assert abs(gaps[0, 0]) < 1e-6 and abs(gaps[1, 1]) < 1e-9  # float32 depth on the base
    np.testing.assert_array_equal(result.robot_point_m, result.link_robot_point_m[1])


def test_no_object_gives_nan() -> None:
    camera = _one_row_camera()
    caps = rm.capsules_in_camera([Capsule(np.zeros(3) + 3, np.zeros(3) + 3, 0.1)], np.eye(4))
    empty = np.zeros(0, np.intp)
    result = rm.separation(
        camera, caps, empty, np.zeros((1, 60), np.float32), np.ones((1, 60), np.float32)
    )
    assert math.isnan(result.distance_m) and result.robot_point_m is None
    assert result.link_distance_m.tolist() == [np.inf]
    assert np.isnan(result.link_robot_point_m).all()


def test_the_fixed_parts_are_not_counted_in_the_overall_separation() -> None:
    camera = _one_row_camera()
    rays = camera.unit_rays[0]
    # A box's top 0.1 m above a fixed ball, its shadow 0.05 m, a moving link to the side.
    ball = np.array([0.0, 0.0, 2.5])
    link_a, link_b = np.array([0.8, 0.0, 2.0]), np.array([0.8, 0.0, 3.0])
    caps = rm.capsules_in_camera(
        [Capsule(ball, ball, 0.2), Capsule(link_a, link_b, 0.1)], np.eye(4)
    )
    box = np.flatnonzero(np.abs(rays[:, 0] / rays[:, 2]) < 0.02)
    distance = np.full((1, camera.width_px), np.nan, np.float32)
    distance[0, box] = (2.2 / rays[box, 2]).astype(np.float32)
    far = (2.25 / rays[:, 2]).astype(np.float32)[None, :]
    every = rm.separation(camera, caps, box, distance, far)
    moving = rm.separation(camera, caps, box, distance, far, counted=np.array([False, True]))
    np.testing.assert_array_equal(every.link_distance_m, moving.link_distance_m)
    assert every.distance_m == float(every.link_distance_m[0]) == pytest.approx(0.05, abs=0.002)
    assert moving.distance_m == float(moving.link_distance_m[1]) > 0.6
    np.testing.assert_array_equal(moving.robot_point_m, moving.link_robot_point_m[1])


def test_segment_closest_points_match_the_scalar_version() -> None:
    from flexfence.geometry.capsules import segment_segment_distance

    rng = np.random.default_rng(7)
    p0, p1 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    p1[:5] = p0[:5]  # zero-length segments too
    q0, q1 = rng.normal(size=3), rng.normal(size=3)
    dist, cp, cq = rm.segment_segment_closest(p0, p1, q0, q1)
    expected = [segment_segment_distance(p0[i], p1[i], q0, q1) for i in range(50)]
    np.testing.assert_allclose(dist, expected, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(cp - cq, axis=1), dist, atol=1e-9)


def test_segments_to_all_capsules_match_one_at_a_time() -> None:
    rng = np.random.default_rng(11)
    p0, p1 = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    p1[:4] = p0[:4]
    a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    b[0] = a[0]  # a sphere
    radius = rng.uniform(0.05, 0.3, size=5)
    caps = rm.CameraCapsules(a, b, radius)
    every = rm.segments_capsules_distance(p0, p1, caps)
    for k in range(5):
        one, _, _ = rm.segment_segment_closest(p0, p1, a[k], b[k])
        np.testing.assert_allclose(every[:, k], one - radius[k], atol=1e-9)


def test_mixed_pixel_test_at_candidates_matches_the_full_image() -> None:
    from flexfence.perception.pipeline import _depth_edge_middle, _mixed_at

    rng = np.random.default_rng(5)
    distance = np.full((30, 40), 4.0, np.float32)
    distance[8:20, 10:25] = 2.5  # an object over the floor
    distance[12:16, 14:18] = 3.3  # a step on it
    edge_rows = rng.uniform(2.5, 4.0, size=(12,)).astype(np.float32)
    distance[8:20, 25] = edge_rows  # a band of mixed pixels
    distance[3, 3] = np.nan
    tolerance = rm.Tolerance()
    full = _depth_edge_middle(distance, tolerance, 0.25)
    pixels = np.arange(distance.size)
    assert np.array_equal(_mixed_at(distance, pixels, tolerance, 0.25), full.reshape(-1))
    assert full[8:20, 25].any() and not full[0:5, 30:40].any()

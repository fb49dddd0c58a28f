import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexfence.frames import CameraModel
from flexfence.perception.proximity import (
    grow_robot_reference,
    metric_distance_m,
    metric_distance_reference,
    nearest_pixel_pair,
    proximity_px,
    proximity_rings,
    robot_distance_transform,
)
from flexfence.perception.regions import VirtualBase, find_regions


def test_growth_counts_rings_until_touch():
    robot = np.zeros((7, 9), bool)
    robot[3, 1] = True
    objects = np.zeros((7, 9), bool)
    objects[0:2, 6:8] = True
    d, rings = grow_robot_reference(robot, objects)
    assert d == 5  # max(|3-1|, |6-1|)
    assert rings[3, 1] == 0 and rings[3, 2] == 1 and rings[0, 6] == 5 and rings[3, 7] == -1
    assert proximity_px(robot, objects) == 5
    assert np.array_equal(proximity_rings(robot, 5), rings)


def test_no_object_or_no_robot_gives_none():
    robot = np.zeros((3, 3), bool)
    robot[1, 1] = True
    none = np.zeros((3, 3), bool)
    assert grow_robot_reference(robot, none)[0] is None
    assert proximity_px(robot, none) is None and proximity_px(none, robot) is None
    assert nearest_pixel_pair(none, robot) is None


@settings(max_examples=150, deadline=None)
@given(st.integers(4, 30), st.integers(4, 30), st.integers(0, 2**32 - 1), st.booleans())
def test_fast_distance_equals_stepwise_growth(rows, cols, seed, large):
    rng = np.random.default_rng(seed)
    mask = rng.random((rows, cols)) < 0.15
    base = VirtualBase((rows / 2, cols / 2), 1.5, (rows, cols))
    regions = find_regions(mask, base, min_region_px=1)
    robot, objects = regions.robot_mask, regions.object_mask
    expected, rings = grow_robot_reference(robot, objects)
    pair = nearest_pixel_pair(robot, objects)
    assert (None if pair is None else pair[0]) == expected
    if large:  # exercise the k-d tree path of proximity_px too
        assert proximity_px(robot, objects) == expected
    dmap = robot_distance_transform(robot)
    if expected is not None:
        assert int(dmap[objects].min()) == expected
        assert np.array_equal(proximity_rings(robot, expected, dmap), rings)
        p, q = pair[1], pair[2]
        assert robot[p] and objects[q] and max(abs(p[0] - q[0]), abs(p[1] - q[1])) == expected


def test_metric_distance_two_points_by_hand():
    cam = CameraModel.from_fov(8, 6, 40.0, 30.0)
    d = np.full(cam.shape, np.nan, np.float32)
    d[1, 1] = 2.0
    d[4, 6] = 3.0
    robot = np.zeros(cam.shape, bool)
    robot[0:3, 0:3] = True  # only (1, 1) has a distance
    objects = np.zeros(cam.shape, bool)
    objects[4, 6] = True
    points = cam.to_points(d)
    expected = float(np.linalg.norm(points[1, 1] - points[4, 6]))
    assert metric_distance_m(cam, d, robot, objects) == pytest.approx(expected)
    d[4, 6] = np.nan
    assert metric_distance_m(cam, d, robot, objects) is None


def test_metric_distance_equals_brute_force():
    cam = CameraModel.from_fov(40, 30, 47.5, 39.6)
    rng = np.random.default_rng(7)
    for _ in range(20):
        d = rng.uniform(1.0, 4.0, cam.shape).astype(np.float32)
        d[rng.random(cam.shape) < 0.05] = np.nan
        robot = rng.random(cam.shape) < 0.1
        objects = ~robot & (rng.random(cam.shape) < 0.1)
        assert metric_distance_m(cam, d, robot, objects) == pytest.approx(
            metric_distance_reference(cam, d, robot, objects), abs=1e-12
        )


def test_proximity_validates():
    with pytest.raises(ValueError, match="differ"):
        proximity_px(np.zeros((2, 2), bool), np.zeros((3, 3), bool))

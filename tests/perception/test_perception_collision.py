import numpy as np

from flexfence.perception.collision import CollisionDetector, check_collision
from flexfence.perception.regions import VirtualBase, find_regions


def frame_regions(object_cols: tuple[int, int]):
    m = np.zeros((6, 16), bool)
    m[1:5, 0:4] = True  # robot
    m[1:5, object_cols[0] : object_cols[1]] = True
    return find_regions(m, VirtualBase((3.0, 1.0), 1.0, m.shape), min_region_px=2)


def test_merge_with_previous_object_is_a_collision():
    det = CollisionDetector()
    assert not det.update(frame_regions((10, 14))).collision
    before = frame_regions((6, 10))
    assert not det.update(before).collision
    object_id = before.object_ids[0]
    merged = frame_regions((4, 8))  # touches the robot: one region, all "robot"
    assert merged.object_ids == ()
    check = det.update(merged)
    assert check.collision and check.region_id == object_id and check.overlap_px == 8
    # The merged frame had no objects, so the next frame shows no new collision: latching
    # the stop is the planner's job.
    assert not det.update(merged).collision


def test_no_history_no_robot_no_collision():
    det = CollisionDetector()
    r = frame_regions((4, 8))
    assert not det.update(r).collision
    det.reset()
    assert not det.update(r).collision
    empty = np.zeros((2, 2), np.int32)
    assert not check_collision(np.zeros((2, 2), bool), empty, 0).collision


def test_previous_robot_region_is_not_an_object():
    prev = np.array([[1, 1, 2]], np.int32)
    robot = np.array([[True, True, False]])
    assert not check_collision(robot, prev, previous_robot_id=1).collision
    assert check_collision(robot, prev, previous_robot_id=2).region_id == 1

import numpy as np
import pytest

from flexfence.perception.reachable import ReachableSpace, border_pixels, line_pixels


def test_border_order_is_closed_and_complete():
    b = border_pixels((4, 5))
    assert len(b) == 2 * (4 + 5) - 4
    assert len({tuple(p) for p in b.tolist()}) == len(b)
    steps = np.abs(np.diff(np.vstack([b, b[:1]]), axis=0)).max(axis=1)
    assert (steps == 1).all()  # neighbours all the way round


def test_lines_are_four_connected_and_end_at_the_target():
    for end in [(0, 9), (9, 0), (3, 7), (9, 9), (0, 0)]:
        line = line_pixels((4, 4), end)
        assert tuple(line[0]) == (4, 4) and tuple(line[-1]) == end
        assert (np.abs(np.diff(line, axis=0)).sum(axis=1) == 1).all()


def test_empty_scene_borderline_is_the_border():
    rs = ReachableSpace((6, 8), (3, 3))
    line = rs.borderline(np.zeros((6, 8), bool))
    assert np.array_equal(line, border_pixels((6, 8)))


def test_object_casts_a_shadow():
    obstacles = np.zeros((9, 9), bool)
    obstacles[4, 6] = True
    rs = ReachableSpace((9, 9), (4, 4))
    stops = rs.stop_pixels(obstacles)
    border = border_pixels((9, 9))
    east = np.flatnonzero((border[:, 0] == 4) & (border[:, 1] == 8))[0]
    assert tuple(stops[east]) == (4, 6)  # the ray straight east stops at the object
    changed = np.any(stops != border, axis=1)
    assert 1 <= changed.sum() <= 5  # only rays near east are stopped
    line = rs.borderline(obstacles)
    assert [4, 6] in line.tolist() and [4, 8] not in line.tolist()


def test_ray_cannot_slip_through_a_diagonal_wall():
    obstacles = np.zeros((9, 9), bool)
    for k in range(3, 9):
        obstacles[k, 11 - k] = True  # anti-diagonal, 8-connected: (5, 6), (6, 5), ...
    rs = ReachableSpace((9, 9), (4, 4))
    stops = rs.stop_pixels(obstacles)
    corner = next(i for i, p in enumerate(border_pixels((9, 9)).tolist()) if p == [8, 8])
    assert tuple(stops[corner]) in {(5, 6), (6, 5)}  # an 8-connected line would pass


def test_coarse_pass_matches_plain_check():
    rng = np.random.default_rng(5)
    shape = (37, 45)
    rs = ReachableSpace(shape, (20, 11))
    for _ in range(10):
        obstacles = rng.random(shape) < 0.01
        stops = rs.stop_pixels(obstacles)
        for i, b in enumerate(rs.border):
            line = line_pixels((20, 11), (int(b[0]), int(b[1])))
            hit = [tuple(p) for p in line.tolist() if obstacles[p[0], p[1]]]
            assert tuple(stops[i]) == (hit[0] if hit else tuple(line[-1]))


def test_validates():
    with pytest.raises(ValueError, match="outside"):
        ReachableSpace((5, 5), (5, 0))
    with pytest.raises(ValueError, match="bool"):
        ReachableSpace((5, 5), (2, 2)).borderline(np.zeros((5, 5), np.uint8))

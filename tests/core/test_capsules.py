"""Capsule distances against brute-force sampling."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flexfence.geometry.capsules import Capsule, capsule_distance, segment_segment_distance

coord = st.floats(-2.0, 2.0, allow_nan=False)
point = st.tuples(coord, coord, coord).map(np.array)


def _brute(p0, p1, q0, q1) -> float:
    s = np.linspace(0, 1, 401)
    a = p0 + np.outer(s, p1 - p0)
    b = q0 + np.outer(s, q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None] - b[None], axis=-1)))


@settings(max_examples=60, deadline=None)
@given(point, point, point, point)
def test_segment_distance_matches_sampling(p0, p1, q0, q1) -> None:
    exact = segment_segment_distance(p0, p1, q0, q1)
    sampled = _brute(p0, p1, q0, q1)
    assert exact <= sampled + 1e-9
    assert sampled - exact < 0.03  # sampling step bound


def test_parallel_and_degenerate_segments() -> None:
    a, b = np.zeros(3), np.array([1.0, 0, 0])
    up = np.array([0.0, 2.0, 0.0])
    assert segment_segment_distance(a, b, a + up, b + up) == 2.0
    assert segment_segment_distance(a, a, b, b) == 1.0
    assert segment_segment_distance(a, b, np.array([3.0, 0, 0]), np.array([3.0, 0, 0])) == 2.0


def test_overlap_is_negative() -> None:
    first = Capsule(np.zeros(3), np.array([0, 0, 1.0]), 0.2)
    second = Capsule(np.array([0.3, 0, 0.5]), np.array([0.3, 0, 0.5]), 0.2)
    assert capsule_distance(first, second) < 0

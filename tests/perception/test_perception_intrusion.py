import logging

import numpy as np
import pytest

from flexfence.perception.background import Background
from flexfence.perception.intrusion import (
    IntrusionDetector,
    IntrusionSettings,
    offset_exceeds_limit,
    offset_filter,
    plausibility_filter,
    plausibility_filter_reference,
    spike_filter,
    spike_filter_reference,
)


def make_background(shape, distance=3.0, minimum=2.9, unusable=None):
    h, w = shape
    return Background(
        np.full(shape, distance, np.float32),
        np.full(shape, minimum, np.float32),
        np.full(shape, 0.01, np.float32),
        np.zeros(shape, np.int32),
        np.zeros(shape, bool) if unusable is None else unusable,
        1,
        "cam0",
        w,
        h,
        0.0,
    )


def test_offset_filter_threshold():
    bg = np.full((1, 4), 3.0)
    d = np.array([[2.87, 2.88, 2.89, np.nan]])
    assert offset_filter(d, bg, 0.12).tolist() == [[True, False, False, False]]


def test_offset_above_limit_is_flagged_and_logged(caplog):
    with caplog.at_level(logging.WARNING):
        assert offset_exceeds_limit(200.0)
    assert "120 mm" in caplog.text
    assert not offset_exceeds_limit(120.0)
    with pytest.raises(ValueError):
        offset_exceeds_limit(-1.0)


def test_spike_filter_counts_on_the_input_map_no_chain_reaction():
    # A line of three: the ends have 1 neighbour, the middle 2. Threshold 1 deletes only the
    # ends; an in-place filter would then delete the middle too.
    m = np.zeros((3, 5), bool)
    m[1, 1:4] = True
    out = spike_filter(m, threshold=1)
    assert out.tolist() == [[False] * 5, [False, False, True, False, False], [False] * 5]


def test_spike_filter_matches_reference_on_random_maps():
    rng = np.random.default_rng(3)
    for threshold in range(9):
        m = rng.random((13, 17)) < 0.45
        assert np.array_equal(spike_filter(m, threshold), spike_filter_reference(m, threshold))


def test_plausibility_removes_only_behind_minimum_and_next_to_free():
    m = np.zeros((5, 5), bool)
    m[1:4, 1:4] = True
    d = np.full((5, 5), 2.95)  # behind the minimum 2.9 everywhere ...
    d[1, 1] = 2.5  # ... except one definite positive on the edge
    minimum = np.full((5, 5), 2.9)
    out = plausibility_filter(m, d, minimum, radius_px=1)
    expected = np.zeros((5, 5), bool)
    expected[2, 2] = True  # the centre has no free neighbour
    expected[1, 1] = True  # nearer than the minimum: kept
    assert np.array_equal(out, expected)


def test_plausibility_radius_two_reaches_further():
    m = np.zeros((1, 7), bool)
    m[0, 1:6] = True
    d = np.full((1, 7), 2.95)
    minimum = np.full((1, 7), 2.9)
    assert plausibility_filter(m, d, minimum, 1).astype(int).tolist() == [[0, 0, 1, 1, 1, 0, 0]]
    assert plausibility_filter(m, d, minimum, 2).astype(int).tolist() == [[0, 0, 0, 1, 0, 0, 0]]


def test_plausibility_keeps_invalid_pixels_and_ignores_outside_of_image():
    m = np.ones((3, 3), bool)
    m[0, 0] = False
    d = np.full((3, 3), 2.95)
    d[0, 1] = np.nan
    out = plausibility_filter(m, d, np.full((3, 3), 2.9), 1)
    # Only the neighbours of the one free pixel (0, 0) are candidates; (0, 1) has no distance.
    assert out.astype(int).tolist() == [[0, 1, 1], [0, 0, 1], [1, 1, 1]]


def test_plausibility_matches_reference_on_random_maps():
    rng = np.random.default_rng(4)
    for radius in (1, 2, 3):
        m = rng.random((11, 14)) < 0.6
        d = rng.uniform(2.8, 3.0, m.shape)
        d[rng.random(m.shape) < 0.1] = np.nan
        minimum = np.full(m.shape, 2.9)
        assert np.array_equal(
            plausibility_filter(m, d, minimum, radius),
            plausibility_filter_reference(m, d, minimum, radius),
        )


def test_detector_invalid_pixels_are_intrusions_by_default(camera):
    unusable = np.zeros(camera.shape, bool)
    unusable[0, :] = True
    bg = make_background(camera.shape, unusable=unusable)
    d = np.full(camera.shape, 3.0, np.float32)
    a = np.full(camera.shape, 900, np.uint16)
    d[5, 5] = np.nan
    d[6, 6] = 0.0
    a[7, 7] = 10  # too dark for min_amplitude=100
    d[0, 3] = np.nan  # unusable: outside the monitored area
    settings = IntrusionSettings(plausibility_filter=False, min_amplitude=100)
    out = IntrusionDetector(bg, camera, settings).detect(d, a)
    assert set(map(tuple, np.argwhere(out))) == {(5, 5), (6, 6), (7, 7)}
    settings = IntrusionSettings(
        plausibility_filter=False, min_amplitude=100, invalid_is_intrusion=False
    )
    assert not IntrusionDetector(bg, camera, settings).detect(d, a).any()


def test_detector_full_chain(camera):
    bg = make_background(camera.shape)
    d = np.full(camera.shape, 3.0, np.float32)
    d[10:14, 10:14] = 1.5  # a person: nearer than the minimum
    d[2, 2] = 2.85  # beyond the offset and nearer than the minimum 2.9: kept
    d[3, 20] = 2.95  # not beyond the offset
    d[20, 3] = 2.7  # noise spike nearer than the minimum: survives the plausibility filter
    a = np.full(camera.shape, 900, np.uint16)
    det = IntrusionDetector(bg, camera)
    out = det.detect(d, a)
    assert out[10:14, 10:14].all() and out[20, 3] and out[2, 2] and not out[3, 20]
    assert out.sum() == 18 and not det.offset_flagged
    spikes = IntrusionDetector(bg, camera, IntrusionSettings(spike_filter=True, spike_threshold=2))
    out = spikes.detect(d, a)
    assert out.sum() == 16 and not out[20, 3]  # isolated pixels gone, 4x4 block intact


def test_detector_rejects_malformed_input(camera, background):
    det = IntrusionDetector(background, camera)
    with pytest.raises(ValueError, match="shape"):
        det.detect(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint16))
    with pytest.raises(ValueError, match="float32"):
        det.detect(np.zeros(camera.shape, np.float64), np.zeros(camera.shape, np.uint16))
    with pytest.raises(ValueError):
        IntrusionSettings(spike_threshold=9)

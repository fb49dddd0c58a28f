import numpy as np
import pytest

from flexfence.perception.display import distance_to_bgr, equalise_histogram, scale_amplitude


def test_scaling_maps_used_range_onto_full_range():
    a = np.array([[1000, 1100, 1200]], np.uint16)
    out = scale_amplitude(a)
    assert out.dtype == np.uint8 and out.shape == (1, 3, 3)
    assert out[0, :, 0].tolist() == [0, 128, 255]
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 1] == out[..., 2]).all()


def test_scaling_constant_image_is_black():
    assert not scale_amplitude(np.full((2, 2), 7, np.uint16)).any()


def test_equalisation_follows_cumulative_histogram():
    # values 5 (x2), 60000 (x1), 7 (x1): PDiF(5)=2, PDiF(7)=3, PDiF(60000)=4 of 4 pixels
    a = np.array([[5, 5], [60000, 7]], np.uint16)
    out = equalise_histogram(a)[..., 0]
    assert out.tolist() == [[128, 128], [255, 191]]


def test_equalisation_spreads_two_clusters():
    a = np.concatenate([np.full(50, 100), np.full(50, 60000)]).astype(np.uint16).reshape(10, 10)
    scaled = scale_amplitude(a)[..., 0]
    equalised = equalise_histogram(a)[..., 0]
    assert set(np.unique(scaled)) == {0, 255}
    assert set(np.unique(equalised)) == {128, 255}


@pytest.mark.parametrize("bad", [np.zeros((2, 2), np.float32), np.zeros((2, 2, 2), np.uint16)])
def test_amplitude_validation(bad):
    with pytest.raises(ValueError, match="uint16"):
        equalise_histogram(bad)


def test_colour_bar_corners_and_midpoints():
    d = np.array([[0.0, 0.9375, 1.875, 2.8125, 3.75, 5.625, 7.5, 9.0, -1.0]], np.float32)
    bgr = distance_to_bgr(d)[0].tolist()
    assert bgr[0] == [0, 0, 255]  # red
    assert bgr[1] == [0, 128, 255]  # half way to yellow
    assert bgr[2] == [0, 255, 255]  # yellow
    assert bgr[3] == [0, 255, 128]  # half way to green
    assert bgr[4] == [0, 255, 0]  # green
    assert bgr[5] == [255, 255, 0]  # cyan
    assert bgr[6] == [255, 0, 0]  # blue
    assert bgr[7] == [255, 0, 0]  # clipped far
    assert bgr[8] == [0, 0, 255]  # clipped near


def test_nan_is_distinct_and_range_configurable():
    d = np.array([[np.nan, 1.0]], np.float32)
    bgr = distance_to_bgr(d, range_m=(1.0, 2.0), invalid_bgr=(255, 0, 255))
    assert bgr[0, 0].tolist() == [255, 0, 255]
    assert bgr[0, 1].tolist() == [0, 0, 255]
    with pytest.raises(ValueError):
        distance_to_bgr(d, range_m=(2.0, 1.0))

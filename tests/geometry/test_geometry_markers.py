"""Marker detection (sub-pixel), per-pixel medians and 3-D ball centres (Thesis 4.3.5)."""

from __future__ import annotations

import numpy as np
import pytest

from flexfence.errors import CalibrationError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.markers import (
    detect_markers,
    locate_marker,
    locate_marker_at_pixel,
    median_images,
    observe_markers,
    ray_at,
)

CAMERA = CameraModel.from_fov(176, 144, 47.5, 39.6)


def gaussian_blob(
    shape: tuple[int, int], centre_rc: tuple[float, float], sigma_px: float, peak: float
) -> np.ndarray:
    """Blob sampled at pixel centres (r + 0.5, c + 0.5), as CameraModel.project counts them."""
    rows = np.arange(shape[0])[:, None] + 0.5
    cols = np.arange(shape[1])[None, :] + 0.5
    r2 = (rows - centre_rc[0]) ** 2 + (cols - centre_rc[1]) ** 2
    return peak * np.exp(-r2 / (2 * sigma_px**2))


@pytest.mark.parametrize(
    "centre_rc", [(20.0, 30.0), (20.25, 30.5), (41.73, 12.11), (9.5, 50.9), (33.33, 33.67)]
)
def test_centroid_is_sub_pixel_accurate_on_a_synthetic_blob(centre_rc: tuple[float, float]) -> None:
    rng = np.random.default_rng(0)
    image = 2000.0 + gaussian_blob((60, 70), centre_rc, 1.6, 40000.0)
    image *= 1.0 + 0.01 * rng.standard_normal(image.shape)
    blobs = detect_markers(np.clip(image, 0, 65535).astype(np.uint16), window_px=21)
    assert len(blobs) == 1
    error = np.hypot(*(np.subtract(blobs[0].centroid_rc, centre_rc)))
    assert error < 0.05, (blobs[0].centroid_rc, centre_rc)


def test_detection_finds_each_marker_and_ignores_dim_and_tiny_spots() -> None:
    image = np.full((80, 100), 3000.0)
    # vignetting: the background falls off towards the corners, markers stand out locally
    rows, cols = np.mgrid[0:80, 0:100]
    image *= 1.0 - 0.5 * ((rows - 40) ** 2 + (cols - 50) ** 2) / (40**2 + 50**2)
    for centre in ((15.3, 20.7), (60.2, 80.4), (40.0, 50.0)):
        image += gaussian_blob(image.shape, centre, 1.5, 30000.0)
    image += gaussian_blob(image.shape, (70.0, 15.0), 1.5, 3000.0)  # a dull spot: 2x only
    image[5, 90] = 60000.0  # a single hot pixel
    blobs = detect_markers(image.astype(np.uint16), window_px=21)
    found = sorted((round(b.centroid_rc[0]), round(b.centroid_rc[1])) for b in blobs)
    assert found == [(15, 21), (40, 50), (60, 80)]


def test_saturated_near_ball_counts_although_its_contrast_is_clipped() -> None:
    image = np.full((40, 40), 20000.0)
    image[15:22, 15:22] = 65535.0  # only 3.3x the background: clipped at saturation
    blobs = detect_markers(image.astype(np.uint16), window_px=31)
    assert [b.area_px for b in blobs] == [49]
    assert blobs[0].centroid_rc == pytest.approx((18.5, 18.5))  # centres of rows 15..21


def test_distance_compensation_keeps_a_near_dull_surface_out() -> None:
    """A robot link at 2.5 m returns ~3.5x the floor at 4.2 m; times d^2 it is no brighter."""
    amplitude = np.full((60, 60), 5000.0)
    distance = np.full((60, 60), 4.2, np.float32)
    amplitude[20:28, 20:28] = 5000.0 * 1.2 * (4.2 / 2.5) ** 2
    distance[20:28, 20:28] = 2.5
    assert len(detect_markers(amplitude.astype(np.uint16), contrast=3.0)) == 1
    assert detect_markers(amplitude.astype(np.uint16), distance, contrast=3.0) == []


def sphere_frames(
    centre_camera_m: np.ndarray, radius_m: float, n: int, sigma_m: float, seed: int = 0
) -> list[Frame]:
    """Frames of a ball in front of a flat wall at 5 m: exact ray-sphere distances plus noise."""
    rays = CAMERA.unit_rays
    b = rays @ centre_camera_m
    disc = b**2 - (centre_camera_m @ centre_camera_m - radius_m**2)
    hit = disc >= 0
    distance = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), 5.0 / rays[..., 2])
    wall_distance = 5.0 / rays[..., 2]
    ball = 8.0 * 5000.0 * (wall_distance / distance) ** 2  # 8x the reflectivity, nearer
    amplitude = np.minimum(np.where(hit, ball, 5000.0), 65535.0)
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        noisy = (distance + sigma_m * rng.standard_normal(distance.shape)).astype(np.float32)
        frames.append(Frame(noisy, amplitude.astype(np.uint16), 0.1 * k, k))
    return frames


@pytest.mark.parametrize("centre", [(0.0, 0.0, 3.0), (0.61, -0.42, 2.8), (-1.1, 0.7, 4.1)])
def test_ball_centre_is_recovered_from_its_surface(centre: tuple[float, float, float]) -> None:
    c = np.array(centre)
    radius = 0.1
    frames = sphere_frames(c, radius, 60, 0.004)
    medians = median_images(frames)
    blobs = detect_markers(medians.amplitude, medians.distance_m)
    assert len(blobs) == 1
    observation = locate_marker(CAMERA, medians, blobs[0], radius_m=radius)
    assert np.linalg.norm(observation.centre_camera_m - c) < 0.002
    expected_rc = CAMERA.project(c)
    assert np.hypot(*(np.subtract(observation.pixel_rc, expected_rc))) < 0.1
    assert observation.valid_frames == 60 and observation.n_frames == 60
    # Without the radius the surface is measured: about one radius nearer the camera.
    surface = locate_marker(CAMERA, medians, blobs[0], radius_m=0.0)
    gap = np.linalg.norm(c) - np.linalg.norm(surface.centre_camera_m)
    assert gap == pytest.approx(radius, abs=0.003)


def test_manual_pixel_entry_adds_the_radius_along_the_ray() -> None:
    c = np.array([0.3, 0.2, 3.5])
    medians = median_images(sphere_frames(c, 0.06, 20, 0.0))
    row, col = (int(v) for v in CAMERA.project(c))
    observation = locate_marker_at_pixel(CAMERA, medians, (row, col), radius_m=0.06)
    # as good as the aim: within a pixel's footprint (~2 cm at 3.5 m) of the centre
    assert np.linalg.norm(observation.centre_camera_m - c) < 0.02
    np.testing.assert_allclose(
        observation.centre_camera_m / np.linalg.norm(observation.centre_camera_m),
        CAMERA.unit_rays[row, col],
    )
    with pytest.raises(ValueError, match="outside the image"):
        locate_marker_at_pixel(CAMERA, medians, (144, 3), radius_m=0.06)


def test_marker_not_visible_in_enough_frames_is_refused() -> None:
    c = np.array([0.0, 0.0, 3.0])
    frames = sphere_frames(c, 0.1, 10, 0.0)
    for frame in frames[:7]:
        frame.distance[60:85, 75:100] = np.nan  # covered (or over-exposed) in 7 of 10 frames
    with pytest.raises(CalibrationError, match=r"valid distance in only 3 of 10 frames \(need 5\)"):
        observe_markers(CAMERA, frames, count=1, radius_m=0.1)
    medians = median_images(frames)
    with pytest.raises(CalibrationError, match="only 3 of 10"):
        locate_marker_at_pixel(CAMERA, medians, (72, 88), radius_m=0.1)


def test_too_few_markers_found_says_what_to_fix() -> None:
    frames = sphere_frames(np.array([0.0, 0.0, 3.0]), 0.1, 3, 0.0)
    with pytest.raises(CalibrationError, match=r"found 1 marker\(s\).*need 3.*by hand"):
        observe_markers(CAMERA, frames, count=3, radius_m=0.1)


def test_median_images_is_the_per_pixel_median_ignoring_invalid() -> None:
    rng = np.random.default_rng(5)
    stack = rng.normal(3.0, 0.01, (9, 4, 5)).astype(np.float32)
    stack[:4, 0, 0] = np.nan
    stack[:, 1, 1] = np.nan
    frames = [Frame(d, np.full((4, 5), 7, np.uint16), 0.0) for d in stack]
    medians = median_images(frames)
    expected = np.nanmedian(stack[:, 2:, :], axis=0)
    np.testing.assert_allclose(medians.distance_m[2:], expected, rtol=1e-6)
    assert medians.distance_m[0, 0] == pytest.approx(float(np.median(stack[4:, 0, 0])))
    assert np.isnan(medians.distance_m[1, 1])
    assert medians.valid_count[0, 0] == 5 and medians.valid_count[1, 1] == 0
    with pytest.raises(ValueError, match="at least one frame"):
        median_images([])
    with pytest.raises(ValueError, match="frames must all be"):
        median_images([frames[0], Frame(stack[0][:3], np.zeros((3, 5), np.uint16), 0.0)])


def test_ray_at_inverts_project() -> None:
    point = np.array([0.4, -0.3, 2.0])
    ray = ray_at(CAMERA, tuple(CAMERA.project(point)))
    np.testing.assert_allclose(ray, point / np.linalg.norm(point), atol=1e-12)

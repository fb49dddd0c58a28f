import os

import numpy as np
import pytest

from flexfence.errors import DataFileError
from flexfence.frames import CameraModel, Frame
from flexfence.perception import background as bgmod
from flexfence.perception.background import (
    BackgroundBuilder,
    build_background,
    gaussian_blur,
    gaussian_blur_2d,
    gaussian_kernel_1d,
    kalman_update,
    load_background,
    save_background,
)


def test_kalman_equal_errors_give_mean_and_halved_variance():
    x, v = kalman_update(np.array([1.0]), np.array([0.04]), np.array([3.0]), np.array([0.04]))
    assert x[0] == pytest.approx(2.0) and v[0] == pytest.approx(0.02)


def test_kalman_weights_by_inverse_variance():
    x, v = kalman_update(np.array([0.0]), np.array([1.0]), np.array([10.0]), np.array([3.0]))
    assert x[0] == pytest.approx(2.5)  # 3/(1+3)*0 + 1/(1+3)*10
    assert 1 / v[0] == pytest.approx(1 / 1.0 + 1 / 3.0)  # eq. 7


def test_builder_fuses_with_one_percent_sigma(camera):
    rng = np.random.default_rng(1)
    builder = BackgroundBuilder(camera, 3, blur_kernel_px=1)
    values = [2.0, 2.2, 1.9]
    for value in values:
        builder.add(np.full(camera.shape, value, np.float32), np.full(camera.shape, 800, np.uint16))
    bg = builder.finish()
    # By hand: sequential fusion with sigma = 1 % of each measurement.
    x, var = values[0], (0.01 * values[0]) ** 2
    for z in values[1:]:
        sz = (0.01 * z) ** 2
        x, var = x + var / (var + sz) * (z - x), var * sz / (var + sz)
    assert np.allclose(bg.distance_m, x, atol=1e-6)
    assert np.allclose(bg.sigma_m, np.sqrt(var), atol=1e-7)
    assert np.all(bg.minimum_m == np.float32(1.9))
    assert bg.n_frames == 3 and not bg.unusable.any()
    del rng


def test_invalid_pixels_skip_fusion_and_too_many_make_unusable(camera):
    builder = BackgroundBuilder(camera, 4, blur_kernel_px=1, min_amplitude=100)
    for k in range(4):
        d = np.full(camera.shape, 3.0, np.float32)
        a = np.full(camera.shape, 800, np.uint16)
        d[0, 0] = np.nan  # always invalid
        if k < 3:
            d[1, 1] = 0.0  # invalid 3 of 4 times
        if k == 0:
            a[2, 2] = 50  # too dark once
        d[2, 2] = 1.0 if k == 0 else 3.0  # ... and its one wrong reading is ignored
        builder.add(d, a)
    bg = builder.finish()
    assert bg.unusable[0, 0] and bg.unusable[1, 1] and not bg.unusable[2, 2]
    assert np.isnan(bg.distance_m[0, 0]) and np.isnan(bg.minimum_m[1, 1])
    assert bg.invalid_count[0, 0] == 4 and bg.invalid_count[1, 1] == 3
    assert bg.invalid_count[2, 2] == 1
    assert bg.minimum_m[2, 2] == pytest.approx(3.0)


def test_progress_is_reported(camera):
    calls = []
    builder = BackgroundBuilder(camera, 3, progress=lambda done, total: calls.append((done, total)))
    for _ in range(3):
        builder.add(np.full(camera.shape, 2.0, np.float32), np.full(camera.shape, 9, np.uint16))
    assert calls == [(1, 3), (2, 3), (3, 3)] and builder.done
    with pytest.raises(ValueError, match="already"):
        builder.add(np.full(camera.shape, 2.0, np.float32), np.full(camera.shape, 9, np.uint16))


def test_builder_rejects_malformed_frames(camera):
    builder = BackgroundBuilder(camera, 2)
    with pytest.raises(ValueError, match="shape"):
        builder.add(np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint16))
    with pytest.raises(ValueError, match="float32"):
        builder.add(np.zeros(camera.shape, np.float64), np.zeros(camera.shape, np.uint16))
    other = Frame(
        np.zeros(camera.shape, np.float32), np.zeros(camera.shape, np.uint16), 0.0, 0, "x"
    )
    with pytest.raises(ValueError, match="camera"):
        builder.add_frame(other)
    with pytest.raises(ValueError, match="no frames"):
        builder.finish()
    with pytest.raises(ValueError, match="odd"):
        BackgroundBuilder(camera, 2, blur_kernel_px=4)


def test_gaussian_kernel_is_normalised_outer_product():
    k = gaussian_kernel_1d(5)
    assert k.sum() == pytest.approx(1.0)
    assert np.outer(k, k).sum() == pytest.approx(1.0)


def test_separable_blur_equals_full_2d_kernel():
    rng = np.random.default_rng(0)
    image = rng.uniform(1.0, 5.0, (17, 23))
    image[3, 4] = np.nan
    image[0, :3] = np.nan
    for size in (3, 5, 7):
        sep = gaussian_blur(image, size)
        full = gaussian_blur_2d(image, size)
        assert np.array_equal(np.isnan(sep), np.isnan(full))
        assert np.allclose(sep, full, equal_nan=True, atol=1e-12)


def test_blur_of_interior_pixel_matches_matrix_by_hand():
    image = np.zeros((9, 9))
    image[4, 4] = 1.0
    out = gaussian_blur(image, 5)
    k = gaussian_kernel_1d(5)
    assert np.allclose(out[2:7, 2:7], np.outer(k, k))


def test_save_load_round_trip_and_metadata(tmp_path, camera):
    rng = np.random.default_rng(2)
    stack = rng.uniform(2.9, 3.1, (5, *camera.shape)).astype(np.float32)
    bg = build_background(stack, np.full(stack.shape, 700, np.uint16), camera)
    path = save_background(bg, tmp_path / "sub" / "bg.npz")
    loaded = load_background(path, camera)
    for name in ("distance_m", "minimum_m", "sigma_m", "invalid_count", "unusable"):
        assert np.array_equal(getattr(bg, name), getattr(loaded, name), equal_nan=True)
    assert (loaded.camera_id, loaded.width_px, loaded.height_px) == ("cam0", 32, 24)
    assert loaded.n_frames == 5 and loaded.created_s == bg.created_s
    assert [p.name for p in path.parent.iterdir()] == ["bg.npz"]  # no temporary left


def test_save_is_atomic_on_failure(tmp_path, camera, background, monkeypatch):
    path = save_background(background, tmp_path / "bg.npz")
    before = path.read_bytes()

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        save_background(background, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["bg.npz"]


def test_load_refuses_other_camera(tmp_path, background):
    path = save_background(background, tmp_path / "bg.npz")
    with pytest.raises(DataFileError, match="32x24"):
        load_background(path, CameraModel.from_fov(176, 144, 40, 30, camera_id="cam0"))
    with pytest.raises(DataFileError, match="'cam0', not 'cam1'"):
        load_background(path, CameraModel.from_fov(32, 24, 40, 30, camera_id="cam1"))


def test_load_detects_corruption_version_and_garbage(tmp_path, background, monkeypatch):
    path = save_background(background, tmp_path / "bg.npz")
    with np.load(path) as data:
        contents = {k: data[k] for k in data.files}
    contents["distance_m"] = contents["distance_m"] + 1
    np.savez(tmp_path / "tampered.npz", **contents)
    with pytest.raises(DataFileError, match="checksum"):
        load_background(tmp_path / "tampered.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataFileError, match="readable"):
        load_background(tmp_path / "junk.npz")
    with pytest.raises(DataFileError, match="not found"):
        load_background(tmp_path / "missing.npz")
    monkeypatch.setattr(bgmod, "FORMAT_VERSION", 99)
    with pytest.raises(DataFileError, match="version 1"):
        load_background(path)


def test_background_is_frozen(background):
    with pytest.raises(ValueError):
        background.distance_m[0, 0] = 1.0

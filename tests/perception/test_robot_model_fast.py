"""The robot model's fast paths agree bit for bit with their plain references."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from flexfence.frames import CameraModel
from flexfence.perception import robot_model as rm


def _random_capsules(rng: np.random.Generator, count: int) -> rm.CameraCapsules:
    a = rng.normal(size=(count, 3)) * 0.4 + np.array([0.0, 0.0, 2.5])
    b = a + rng.normal(size=(count, 3)) * 0.3
    b[0] = a[0]  # a sphere (the base's end)
    return rm.CameraCapsules(a, b, rng.uniform(0.04, 0.15, size=count))


def test_pairwise_segment_distance_equals_the_broadcast_reference() -> None:
    rng = np.random.default_rng(3)
    p0, p1 = rng.normal(size=(60, 3)), rng.normal(size=(60, 3))
    p1[:6] = p0[:6]  # zero-length segments (points)
    caps = _random_capsules(rng, 7)
    every = rm.segments_capsules_distance(p0, p1, caps)
    i, k = np.nonzero(np.ones(every.shape, bool))
    pairs = rm.segment_capsule_pairs_distance(
        p0[i], p1[i], caps.a_m[k], caps.b_m[k], caps.radius_m[k]
    )
    assert np.array_equal(pairs, every[i, k])


def _separation_every_pair(
    camera: CameraModel,
    caps: rm.CameraCapsules,
    object_index: NDArray[np.intp],
    distance_m: NDArray[np.float32],
    far_m: NDArray[np.float32],
) -> float:
    """Reference: every visible point and every shadow against every capsule, no windows."""
    rays = camera.unit_rays.reshape(-1, 3)[object_index]
    d = distance_m.reshape(-1)[object_index].astype(np.float64)
    end = far_m.reshape(-1)[object_index].astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    start = np.where(valid, d, 0.0)
    end = np.maximum(np.where(np.isfinite(end), end, start), start)
    best = np.inf
    if valid.any():
        best = float(rm.points_capsule_distances(rays[valid] * start[valid, None], caps).min())
    shadows = rm.segments_capsules_distance(rays * start[:, None], rays * end[:, None], caps)
    return max(min(best, float(shadows.min())), 0.0)


@pytest.mark.parametrize("seed", range(12))
def test_windowed_separation_equals_every_pair(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera = CameraModel.from_fov(40, 30, 60.0, 45.0)
    caps = _random_capsules(rng, 6)
    far = np.full(camera.shape, 4.0, np.float32)
    distance = np.full(camera.shape, np.nan, np.float32)
    r0, c0 = int(rng.integers(0, 22)), int(rng.integers(0, 30))
    box = np.zeros(camera.shape, bool)
    box[r0 : r0 + 8, c0 : c0 + 10] = True
    distance[box] = rng.uniform(1.0, 3.8, size=int(box.sum())).astype(np.float32)
    distance[box & (rng.random(camera.shape) < 0.1)] = np.nan  # invalid object pixels
    index = np.flatnonzero(box)
    result = rm.separation(camera, caps, index, distance, far)
    assert result.distance_m == _separation_every_pair(camera, caps, index, distance, far)


@pytest.mark.parametrize("seed", range(8))
def test_near_point_distances_decide_as_the_full_matrix(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    camera = CameraModel.from_fov(80, 60, 60.0, 45.0)
    caps = _random_capsules(rng, 6)
    index = rng.choice(camera.width_px * camera.height_px, size=3000, replace=False)
    depth = rng.uniform(1.0, 3.8, size=index.size)
    points = camera.unit_rays.reshape(-1, 3)[index] * depth[:, None]
    within = float(rng.uniform(0.0, 0.1))
    full = rm.points_capsule_distances(points, caps)
    near = rm.near_points_capsule_distances(caps, points, within)
    computed = np.isfinite(near).all(axis=1)
    assert np.array_equal(near[computed], full[computed])
    assert np.isinf(near[~computed]).all()
    assert (full[~computed] > within).all()
    assert int(np.argmin(near)) == int(np.argmin(full))
    assert np.array_equal(near.min(axis=1) <= within, full.min(axis=1) <= within)
    assert not computed.all()  # the fast path skipped some points


@pytest.mark.parametrize("seed", range(10))
def test_one_pass_render_equals_the_per_capsule_reference(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    camera = CameraModel.from_fov(64, 48, 60.0, 45.0)
    caps = _random_capsules(rng, 6)
    static = rm.render_depth_per_capsule(
        camera, rm.CameraCapsules(caps.a_m[:1], caps.b_m[:1], caps.radius_m[:1])
    )
    rest = rm.CameraCapsules(caps.a_m[1:], caps.b_m[1:], caps.radius_m[1:])
    for base in (None, static):
        fast = rm.render_depth(camera, rest, base)
        reference = rm.render_depth_per_capsule(camera, rest, base)
        assert np.array_equal(fast.depth_m, reference.depth_m)
        assert fast.window == reference.window
    assert np.isfinite(rm.render_depth(camera, caps).depth_m).any()


def test_large_windows_take_the_per_capsule_path_with_the_same_image(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(7)
    camera = CameraModel.from_fov(64, 48, 60.0, 45.0)
    caps = _random_capsules(rng, 5)
    one_pass = rm.render_depth(camera, caps)
    monkeypatch.setattr(rm, "_FUSED_RAYS", 0)
    assert np.array_equal(rm.render_depth(camera, caps).depth_m, one_pass.depth_m)


def test_clip01_is_np_clip_bit_for_bit() -> None:
    x = np.concatenate(
        [np.random.default_rng(0).normal(size=2000) * 2, [-0.0, 0.0, 1.0, np.nan, np.inf, -np.inf]]
    )
    got, want = rm._clip01(x), np.clip(x, 0.0, 1.0)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(want))


@pytest.mark.parametrize("seed", range(6))
def test_nearest_capsule_is_the_first_of_the_per_capsule_loop(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    caps = _random_capsules(rng, 6)
    caps = rm.CameraCapsules(
        np.vstack([caps.a_m, caps.a_m[2:3]]),  # an exact twin: the first must win
        np.vstack([caps.b_m, caps.b_m[2:3]]),
        np.concatenate([caps.radius_m, caps.radius_m[2:3]]),
    )
    for point in rng.normal(size=(20, 3)) * 0.5 + np.array([0.0, 0.0, 2.5]):
        values = [
            rm.point_segment_distance(point[None, :], caps.a_m[k], caps.b_m[k])[0][0]
            - caps.radius_m[k]
            for k in range(caps.count)
        ]
        k, on_axis = rm._nearest_capsule(point, caps)
        assert k == int(np.argmin(values))
        _, want = rm.point_segment_distance(point[None, :], caps.a_m[k], caps.b_m[k])
        assert np.array_equal(on_axis, want)


@pytest.mark.parametrize("seed", range(6))
def test_point_distances_equal_the_einsum_reference(seed: int) -> None:
    rng = np.random.default_rng(400 + seed)
    caps = _random_capsules(rng, int(rng.integers(1, 8)))
    points = rng.normal(size=(int(rng.integers(1, 1500)), 3)) * 0.8 + np.array([0.0, 0.0, 2.5])
    fast = rm.points_capsule_distances(points, caps)
    reference = rm.points_capsule_distances_reference(points, caps)
    # Bit for bit where einsum adds three terms as (x + z) + y (numpy's SIMD order here);
    # within rounding wherever another build orders them otherwise.
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-12)

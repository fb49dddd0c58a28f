"""The robot model's fast paths agree bit for bit with their plain references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from flexfence.frames import CameraModel
from flexfence.perception import robot_model as rm
from hypothesis_budget import examples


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


def _scene(
    seed: int, invalid_share: float, boxes: int
) -> tuple[
    CameraModel, rm.CameraCapsules, NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]
]:
    """Random capsules and object boxes (some pixels invalid) in a 40 x 30 camera."""
    rng = np.random.default_rng(seed)
    camera = CameraModel.from_fov(40, 30, 60.0, 45.0)
    caps = _random_capsules(rng, 6)
    far = rng.uniform(3.8, 4.5, size=camera.shape).astype(np.float32)
    distance = np.full(camera.shape, np.nan, np.float32)
    box = np.zeros(camera.shape, bool)
    for _ in range(boxes):
        r0, c0 = int(rng.integers(0, 26)), int(rng.integers(0, 34))
        box[r0 : r0 + int(rng.integers(2, 10)), c0 : c0 + int(rng.integers(2, 12))] = True
    distance[box] = rng.uniform(1.0, 3.7, size=int(box.sum())).astype(np.float32)
    distance[box & (rng.random(camera.shape) < invalid_share)] = np.nan
    return camera, caps, np.flatnonzero(box), distance, far


@given(
    st.integers(0, 10_000),
    st.sampled_from([0.0, 0.1, 1.0]),
    st.integers(1, 4),
    st.floats(0.02, 3.0),
    st.lists(st.booleans(), min_size=6, max_size=6),
    st.booleans(),
)
@settings(max_examples=examples(60), deadline=None)
def test_per_capsule_separation_equals_every_pair_below_the_horizon(
    seed: int,
    invalid_share: float,
    boxes: int,
    within_m: float,
    counted: list[bool],
    border: bool,
) -> None:
    camera, caps, index, distance, far = _scene(seed, invalid_share, boxes)
    mask = np.array(counted)
    edge = np.zeros(camera.shape, bool)
    edge[0, :] = edge[-1, :] = edge[:, 0] = edge[:, -1] = True
    whole = np.flatnonzero(edge) if border else None
    result = rm.separation(
        camera, caps, index, distance, far, within_m=within_m, counted=mask, whole_ray_index=whole
    )
    every = rm.separation_every_pair(camera, caps, index, distance, far, whole_ray_index=whole)
    # Exact below the horizon, inf ("nothing within") at or above it: never above the truth.
    assert np.array_equal(result.link_distance_m, np.where(every < within_m, every, np.inf))
    # The counted capsules' overall distance is exact at any distance.
    if mask.any():
        assert result.distance_m == float(every[mask].min())
    else:
        assert math.isnan(result.distance_m)
    # Each link's pair: the robot point on that capsule's surface, at that distance (one
    # point inside the capsule where they overlap).
    found = np.isfinite(result.link_distance_m)
    assert np.isnan(result.link_robot_point_m[~found]).all()
    for k in np.flatnonzero(found):
        robot, obj = result.link_robot_point_m[k], result.link_object_point_m[k]
        one = rm.CameraCapsules(caps.a_m[k : k + 1], caps.b_m[k : k + 1], caps.radius_m[k : k + 1])
        on_surface = float(rm.points_capsule_distances(robot[None, :], one)[0, 0])
        if result.link_distance_m[k] > 0.0:
            assert abs(on_surface) < 1e-9
        else:
            assert on_surface < 1e-9 and np.array_equal(robot, obj)
        assert float(np.linalg.norm(obj - robot)) == pytest.approx(
            float(result.link_distance_m[k]), abs=1e-9
        )


@pytest.mark.parametrize("seed", range(4))
def test_the_pruned_pairs_are_fewer_than_every_pair_with_the_same_answer(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    camera, caps, index, distance, far = _scene(50 + seed, 0.1, 12)
    assert index.size * caps.count > rm._BOUND_PAIRS
    counted = np.array([False, True, True, True, True, True])
    calls: list[int] = []
    pairs = rm.segment_capsule_pairs_distance

    def counting(*args: NDArray[np.float64]) -> NDArray[np.float64]:
        calls.append(int(args[0].shape[0]))
        return pairs(*args)

    monkeypatch.setattr(rm, "segment_capsule_pairs_distance", counting)
    fast = rm.separation(camera, caps, index, distance, far, within_m=2.5, counted=counted)
    monkeypatch.setattr(rm, "_BOUND_PAIRS", 10**9)  # every pair computed
    calls_fast = sum(calls)
    calls.clear()
    plain = rm.separation(camera, caps, index, distance, far, within_m=2.5, counted=counted)
    assert calls_fast < sum(calls) == index.size * caps.count
    assert np.array_equal(fast.link_distance_m, plain.link_distance_m)
    assert fast.distance_m == plain.distance_m
    np.testing.assert_allclose(fast.link_robot_point_m, plain.link_robot_point_m, atol=1e-12)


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

"""Monitored space as a model (perception/monitored.py): synthetic cameras with known
answers, the fused cameras, the per-frame distances against the brute force, and the
default simulated cell."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from flexfence.config import CameraConfig
from flexfence.frames import CameraModel
from flexfence.perception.background import Background
from flexfence.perception.monitored import (
    FREE,
    HIDDEN,
    OUTSIDE,
    SURFACE,
    CellVolume,
    MonitoredSpace,
    SolidBox,
    link_distances_reference,
    sample_states,
)
from flexfence.perception.robot_model import CameraCapsules, capsules_in_camera
from flexfence.robot.kinematics import default_arm, link_capsules

HEIGHT_M = 3.0
VOLUME = CellVolume((-3.0, 3.0), (-3.0, 3.0), (0.0, 2.0))


def down_camera(x_m: float = 0.0, camera_id: str = "cam0") -> tuple[CameraModel, np.ndarray]:
    """A 32 x 32 px camera with 60 deg views, 3 m above the floor at ``x_m``, looking down."""
    camera = CameraModel.from_fov(32, 32, 60.0, 60.0, camera_id=camera_id)
    T = np.array(
        [[1.0, 0, 0, x_m], [0, -1.0, 0, 0], [0, 0, -1.0, HEIGHT_M], [0, 0, 0, 1.0]]
    )  # camera x = robot x, camera y = robot -y, optical axis = robot -z
    return camera, T


def background_of(
    camera: CameraModel, T: np.ndarray, table_half_m: float = 0.0, table_z_m: float = 1.0
) -> Background:
    """Noise-free background: the floor, and a table top (a square of ``table_half_m``
    around the robot frame's z axis at ``table_z_m``) where one is given."""
    rays_robot = camera.unit_rays @ T[:3, :3].T  # (H, W, 3) in the robot frame
    origin = T[:3, 3]
    down = -rays_robot[..., 2]
    distance = origin[2] / down  # to the floor
    if table_half_m > 0:
        t_top = (origin[2] - table_z_m) / down
        hit = origin[:2] + t_top[..., None] * rays_robot[..., :2]
        on_table = np.all(np.abs(hit) <= table_half_m, axis=-1)
        distance = np.where(on_table, t_top, distance)
    d = distance.astype(np.float32)
    rows, cols = camera.shape
    return Background(
        d,
        d.copy(),
        np.full(camera.shape, 0.005, np.float32),
        np.zeros(camera.shape, np.int32),
        np.zeros(camera.shape, bool),
        20,
        camera.camera_id,
        cols,
        rows,
        0.0,
    )


def one_camera_space(**kw: float) -> MonitoredSpace:
    camera, T = down_camera()
    return MonitoredSpace.build([camera], [T], [background_of(camera, T, **kw)], VOLUME)


def test_sample_states_of_a_camera_looking_down_at_the_floor() -> None:
    camera, T = down_camera()
    bg = background_of(camera, T)
    points = np.array(
        [
            [0.0, 0.0, 1.0],  # in view, 2 m from the camera, floor 3 m: free
            [0.0, 0.0, 0.05],  # within the offset of the floor: the surface
            [0.0, 0.0, -0.2],  # under the floor: hidden
            [2.5, 0.0, 1.0],  # outside the 60 deg view (tan 30 * 2 m = 1.15 m)
            [0.0, 0.0, 3.5],  # behind the camera
        ]
    )
    assert sample_states(camera, T, bg, points).tolist() == [
        FREE,
        SURFACE,
        HIDDEN,
        OUTSIDE,
        OUTSIDE,
    ]
    unusable = Background(
        bg.distance_m,
        bg.minimum_m,
        bg.sigma_m,
        bg.invalid_count,
        np.ones(camera.shape, bool),
        20,
        "cam0",
        32,
        32,
        0.0,
    )
    assert sample_states(camera, T, unusable, points[:1]).tolist() == [OUTSIDE]


def test_the_frustum_is_monitored_and_outside_it_is_possibly_occupied() -> None:
    space = one_camera_space()
    # At 1 m above the floor the view reaches tan(30 deg) * 2 m = 1.15 m from the axis.
    inside = np.array([[0.0, 0.0, 1.0], [0.9, 0.0, 1.0], [0.0, -0.7, 1.5]])
    outside = np.array([[1.6, 0.0, 1.0], [2.5, 2.5, 0.5], [0.0, 0.0, 1.99]])
    assert space.lookup(space.monitored, inside).all()
    assert space.lookup(space.per_camera[0], inside).all()
    assert not space.lookup(space.unmonitored, inside).any()
    assert space.lookup(space.unmonitored, outside[:2]).all()
    # Outside the view all the way down: a crouching person hides there and is possibly there.
    assert space.lookup(space.unmonitored_reachable, outside[:2]).all()
    index, _ = space.voxel_index(np.array([[2.5, 2.5, 0.0]]))
    i, j = int(index[0, 0]), int(index[0, 1])
    assert space.hiding[i, j]
    # The floor's band (the offset filter's blind layer) is neither monitored nor unmonitored.
    floor = np.array([[0.0, 0.0, 0.02]])
    assert not space.lookup(space.monitored, floor).any()
    assert not space.lookup(space.unmonitored, floor).any()


def test_a_table_top_hides_the_space_under_it_which_no_hidden_person_reaches() -> None:
    space = one_camera_space(table_half_m=0.4, table_z_m=0.75)  # too low to crouch under
    under = np.array([[0.0, 0.0, 0.4], [0.3, -0.3, 0.6]])
    above = np.array([[0.0, 0.0, 1.5]])
    assert space.lookup(space.unmonitored, under).all()
    assert space.lookup(space.monitored, above).all()
    # Around the table the floor is in view up to the frustum's edge (1.7 m at the floor),
    # farther than a person reaches out of the unseen space outside it: not possibly
    # occupied while nobody is seen.
    assert not space.lookup(space.unmonitored_reachable, under).any()
    # Declared solid, the table's underside is not even unmonitored.
    camera, T = down_camera()
    solid = MonitoredSpace.build(
        [camera],
        [T],
        [background_of(camera, T, table_half_m=0.4, table_z_m=0.75)],
        VOLUME,
        solids=[SolidBox((-0.45, -0.45, 0.0), (0.45, 0.45, 0.75))],
    )
    assert not solid.lookup(solid.unmonitored, under).any()


def test_two_cameras_fuse_into_the_union_of_their_views() -> None:
    (cam_a, T_a), (cam_b, T_b) = down_camera(-1.0, "a"), down_camera(1.0, "b")
    space = MonitoredSpace.build(
        [cam_a, cam_b],
        [T_a, T_b],
        [background_of(cam_a, T_a), background_of(cam_b, T_b)],
        VOLUME,
    )
    only_a, only_b = np.array([[-1.8, 0.0, 1.0]]), np.array([[1.8, 0.0, 1.0]])
    assert space.camera_ids == ("a", "b")
    assert space.lookup(space.per_camera[0], only_a).all()
    assert not space.lookup(space.per_camera[1], only_a).any()
    assert space.lookup(space.per_camera[1], only_b).all()
    assert space.lookup(space.monitored, np.concatenate([only_a, only_b])).all()
    one = MonitoredSpace.build([cam_a], [T_a], [background_of(cam_a, T_a)], VOLUME)
    assert np.count_nonzero(space.monitored) > np.count_nonzero(one.monitored)
    assert not (space.monitored & ~one.monitored & space.per_camera[0]).any()
    assert not (space.unmonitored & ~one.unmonitored).any()  # a camera more never sees less


def test_the_robot_base_is_solid() -> None:
    camera, T = down_camera()
    bg = background_of(camera, T)
    space = MonitoredSpace.build(
        [camera], [T], [bg], VOLUME, base_radius_m=5.0, base_height_m=2.0
    )  # a "base" filling the whole volume: nothing is unmonitored
    assert not space.unmonitored.any()
    assert math.isinf(space.link_distances(capsules(np.zeros(6))).distance_m[0])


def capsules(q_rad: np.ndarray) -> CameraCapsules:
    return capsules_in_camera(link_capsules(default_arm(), q_rad), np.eye(4))


def random_capsules(rng: np.random.Generator, count: int = 5) -> CameraCapsules:
    """Random capsules within the model's distance field (the grid, 0.6 m more above)."""
    low, high = np.array([-2.9, -2.9, 0.0]), np.array([2.9, 2.9, 2.5])
    a = rng.uniform(low, high, (count, 3))
    b = np.clip(a + rng.normal(0.0, 0.4, (count, 3)), low, high)
    return CameraCapsules(a, b, rng.uniform(0.03, 0.25, count))


@pytest.fixture(scope="module")
def table_space() -> MonitoredSpace:
    return one_camera_space(table_half_m=0.4, table_z_m=0.75)


@pytest.mark.parametrize("region", ["reachable", "unmonitored"])
def test_the_per_frame_distances_are_a_tight_lower_bound_of_the_brute_force(
    table_space: MonitoredSpace, region: str
) -> None:
    rng = np.random.default_rng(3)
    hd = table_space.half_diagonal_m
    for _ in range(20):
        caps = random_capsules(rng)
        fast = table_space.link_distances(caps, region)  # type: ignore[arg-type]
        ref = link_distances_reference(table_space, caps, region)  # type: ignore[arg-type]
        assert np.all(fast.distance_m <= ref.distance_m + 1e-12)
        # The field's proven slack: a node's gap (at most half a diagonal) counted twice,
        # and half the 2 cm spacing of the points along the axis.
        assert np.all(ref.distance_m - fast.distance_m <= 2 * hd + 0.01 + 1e-9)
        # The pair is at least as far apart as reported; the robot point is on the capsule.
        gap = np.linalg.norm(fast.robot_point_m - fast.space_point_m, axis=1)
        assert np.all(gap >= fast.distance_m - 1e-9)


def test_no_point_of_a_possibly_occupied_voxel_is_nearer_than_reported(
    table_space: MonitoredSpace,
) -> None:
    rng = np.random.default_rng(5)
    index = np.argwhere(table_space.unmonitored_reachable)
    voxels = index[rng.choice(index.shape[0], 4000)]
    points = table_space.origin_m + table_space.voxel_m * (voxels + rng.random(voxels.shape))
    from flexfence.perception.robot_model import points_capsule_distances

    for _ in range(10):
        caps = random_capsules(rng)
        reported = table_space.link_distances(caps).distance_m
        actual = np.maximum(points_capsule_distances(points, caps).min(axis=0), 0.0)
        assert np.all(reported <= actual + 1e-12)


def test_an_empty_region_reports_inf_and_nan_and_overlap_reports_zero() -> None:
    space = one_camera_space()
    caps = random_capsules(np.random.default_rng(0), 2)
    camera, T = down_camera()
    none = MonitoredSpace.build(
        [camera], [T], [background_of(camera, T)], VOLUME, base_radius_m=9.0, base_height_m=9.0
    )
    empty = none.link_distances(caps)
    assert np.isinf(empty.distance_m).all() and np.isnan(empty.robot_point_m).all()
    inside = CameraCapsules(
        np.array([[2.5, 2.5, 1.0]]), np.array([[2.6, 2.5, 1.0]]), np.array([0.1])
    )
    hit = space.link_distances(inside)
    assert hit.distance_m.tolist() == [0.0]
    assert np.allclose(hit.robot_point_m, hit.space_point_m)


def test_build_refuses_mismatched_inputs() -> None:
    camera, T = down_camera()
    bg = background_of(camera, T)
    with pytest.raises(ValueError, match="one pose and one background per camera"):
        MonitoredSpace.build([camera], [T, T], [bg], VOLUME)
    with pytest.raises(ValueError, match="voxel_m"):
        MonitoredSpace.build([camera], [T], [bg], VOLUME, voxel_m=0.0)
    with pytest.raises(ValueError, match=r"CellVolume\.x_m"):
        CellVolume((1.0, 0.0), (0.0, 1.0), (0.0, 1.0))


# --- the default simulated cell ---------------------------------------------------------


def _cell_space(cameras: list[CameraConfig] | None = None) -> MonitoredSpace:
    from flexfence.config import CellConfig
    from flexfence.runtime.components import (
        acquire_background_sim,
        build_cell_space,
        truth_calibration,
    )
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig() if cameras is None else CellConfig(cameras=cameras)
    scenario = load_builtin("shift")
    world = SimWorld(scenario, config, seed=0)
    calibrations = [truth_calibration(world, k) for k in range(len(config.cameras))]
    backgrounds = [
        acquire_background_sim(scenario, config, seed=0, calibration=c, camera_index=k, n_frames=20)
        for k, c in enumerate(calibrations)
    ]
    return build_cell_space(config, calibrations, backgrounds)


@pytest.fixture(scope="module")
def default_cell() -> MonitoredSpace:
    return _cell_space()


def _right_wall_strip(z_m: tuple[float, float]) -> NDArray[np.float64]:
    # Along the right wall (y = -2.2 m), beside the robot (x -0.8..0.6 m).
    x, z = np.meshgrid(np.linspace(-0.8, 0.6, 15), np.linspace(*z_m, 15))
    return np.stack([x.ravel(), np.full(x.size, -2.2), z.ravel()], axis=1)


def test_the_overhead_cameras_right_wall_strip_is_unmonitored_and_possibly_occupied() -> None:
    # The thesis's camera alone: its view ends about 1.9 m to the right of the base.
    overhead = _cell_space([CameraConfig()])
    strip = _right_wall_strip((0.05, 1.8))
    assert overhead.lookup(overhead.unmonitored, strip).all()
    assert overhead.lookup(overhead.unmonitored_reachable, strip).all()


def test_the_default_cells_right_wall_strip_is_seen_by_the_corner_camera(
    default_cell: MonitoredSpace,
) -> None:
    # A person crouching there is seen (their body from 0.3 to 0.9 m), so none of the strip,
    # at any height, is possibly occupied.
    assert default_cell.lookup(default_cell.monitored, _right_wall_strip((0.3, 0.9))).all()
    strip = _right_wall_strip((0.05, 1.8))
    assert not default_cell.lookup(default_cell.unmonitored_reachable, strip).any()


def test_the_default_cells_working_area_is_monitored(default_cell: MonitoredSpace) -> None:
    # Around the routine's goals (0.8..1.2 m in front of the base, +-0.5 m, 0.8 m high).
    x, y, z = np.meshgrid(
        np.linspace(0.6, 1.4, 9), np.linspace(-0.6, 0.6, 9), np.linspace(0.3, 1.2, 10)
    )
    area = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    assert default_cell.lookup(default_cell.monitored, area).all()
    assert not default_cell.lookup(default_cell.unmonitored, area).any()

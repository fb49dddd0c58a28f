"""The default sensor noise reproduces what the thesis saw in its cell (thesis 4.3.3).

The background here is the per-pixel mean of 500 frames (what the Kalman
fusion of thesis 5.2.1.1 converges to); the intrusion map is "nearer than
background minus offset", with no filter at all, as in fig. 24a and b.
"""

import mujoco
import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld


@pytest.fixture(scope="module")
def empty_cell() -> tuple[SimWorld, np.ndarray, np.ndarray]:
    world = SimWorld(load_builtin("empty"), CellConfig())
    frames = np.stack([world.render(0.1 * i, i)[0][0].frame.distance for i in range(500)])
    return world, frames.mean(axis=0), frames.std(axis=0)


def test_no_offset_no_filter_shows_noise_all_over(empty_cell) -> None:
    world, background, _ = empty_cell
    frame = world.render(60.0)[0][0].frame.distance
    intrusion = frame < background
    assert 0.4 < intrusion.mean() < 0.6
    h, w = intrusion.shape
    for rows in (slice(0, h // 2), slice(h // 2, h)):
        for cols in (slice(0, w // 2), slice(w // 2, w)):
            assert intrusion[rows, cols].mean() > 0.3  # all over the map, fig. 24a


def test_120_mm_offset_leaves_artefacts_in_about_every_other_frame(empty_cell) -> None:
    world, background, _ = empty_cell
    with_artefacts = 0
    sizes = []
    n = 400
    for i in range(n):
        frame = world.render(100.0 + 0.1 * i, i)[0][0].frame.distance
        artefacts = (frame < background - 0.120) | np.isnan(frame)
        with_artefacts += bool(artefacts.any())
        sizes.append(int(artefacts.sum()))
    assert 0.35 < with_artefacts / n < 0.65  # "in every other frame", thesis 4.3.3
    assert max(sizes) < 10  # small artefacts, not objects


def test_noise_is_worst_in_the_corners_and_on_the_steep_wall(empty_cell) -> None:
    world, background, spread = empty_cell
    relative = spread / background
    h, w = relative.shape
    corner = np.concatenate(
        [
            relative[:20, :20].ravel(),
            relative[:20, -20:].ravel(),
            relative[-20:, :20].ravel(),
            relative[-20:, -20:].ravel(),
        ]
    )
    centre = relative[h // 2 - 20 : h // 2 + 20, w // 2 - 20 : w // 2 + 20]
    assert np.median(corner) > 1.3 * np.median(centre)
    camera = world.cameras[0]
    wall_id = mujoco.mj_name2id(world.scene.model, mujoco.mjtObj.mjOBJ_GEOM, "wall_left")
    floor_id = mujoco.mj_name2id(world.scene.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    cast = world.scene.cast(camera.origin_m, camera.rays_world, dynamic=False)
    geom = cast.geom_id.reshape(h, w)
    wall = geom == wall_id
    assert wall[:, w // 2 :].sum() > 300  # the wall is on the right of the image
    # compare with floor pixels at the same distance from the camera
    floor = (geom == floor_id) & (np.abs(background - np.median(background[wall])) < 0.3)
    assert np.median(relative[wall]) > 1.5 * np.median(relative[floor])

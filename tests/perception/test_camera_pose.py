"""A camera moved after its background was taken stops the robot; an unmoved one never does."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.perception.background import Background
from flexfence.perception.camera_pose import CameraPoseMonitor
from flexfence.runtime.components import acquire_background_sim, truth_calibration
from flexfence.runtime.lockstep import run_lockstep
from flexfence.sim.scenario import Scenario, load_builtin
from flexfence.sim.world import SimWorld

CELL = CellConfig()
TOLERANCE_M = (CELL.perception.camera_pose_tolerance_mm or 0.0) / 1000.0


def _moved(
    config: CellConfig,
    k: int,
    shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    tilt: tuple[tuple[float, float, float], float] | None = None,
) -> CellConfig:
    """``config`` with camera ``k`` shifted by ``shift_m`` and tilted by ``(axis, deg)``
    about its own position (the robot frame's axes)."""
    cameras = list(config.cameras)
    c = cameras[k]
    position = np.array(c.position_m) + shift_m
    look_at = np.array(c.look_at_m) + shift_m
    if tilt is not None:
        axis, deg = tilt
        look_at = position + Rotation.from_rotvec(np.radians(deg) * np.array(axis)).apply(
            look_at - position
        )
    cameras[k] = c.model_copy(
        update={"position_m": tuple(position.tolist()), "look_at_m": tuple(look_at.tolist())}
    )
    return config.model_copy(update={"cameras": cameras})


MOVES = {
    "5 cm up": {"shift_m": (0.0, 0.0, 0.05)},
    "5 cm down": {"shift_m": (0.0, 0.0, -0.05)},
    "0.5 deg about x": {"tilt": ((1.0, 0.0, 0.0), 0.5)},
    "0.5 deg about y": {"tilt": ((0.0, 1.0, 0.0), -0.5)},
}


@pytest.fixture(scope="module")
def empty() -> Scenario:
    """The shift's routine in an empty cell (its box and markers stay)."""
    return load_builtin("shift").model_copy(update={"people": [], "duration_s": 4.0})


@pytest.fixture(scope="module")
def backgrounds(empty: Scenario) -> list[Background]:
    return [
        acquire_background_sim(empty, CELL, seed=1, n_frames=20, camera_index=k) for k in (0, 1)
    ]


def _frame(distance_m: np.ndarray) -> Frame:
    return Frame(distance_m.astype(np.float32), np.ones(distance_m.shape, np.uint16), 0.0)


def test_a_uniform_offset_beyond_the_tolerance_is_a_move_after_three_of_five_frames() -> None:
    bg = np.full((144, 176), 2.5, np.float32)
    monitor = CameraPoseMonitor("cam0", bg, np.zeros(bg.shape, bool), tolerance_m=0.01)
    assert monitor.check(_frame(bg + 0.009)) is None
    off = [monitor.check(_frame(bg + 0.011)) for _ in range(4)]
    assert off[:2] == [None, None] and off[2] is not None and off[3] is not None
    assert "11 mm off" in str(off[2])
    # Two good frames in the window of five leave three deviating: still moved; then clear.
    assert monitor.check(_frame(bg)) is not None
    assert monitor.check(_frame(bg)) is not None
    assert monitor.check(_frame(bg)) is None


def test_a_tilt_is_a_plane_and_objects_are_not_the_background() -> None:
    h, w = 144, 176
    bg = np.full((h, w), 2.5, np.float32)
    monitor = CameraPoseMonitor("cam0", bg, np.zeros(bg.shape, bool), tolerance_m=0.01)
    x = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
    tilted = bg + np.float32(0.02) * x  # 20 mm at the left and right edges, 0 in the middle
    assert monitor.deviation_m(tilted) == pytest.approx(0.02, abs=0.003)
    # A person and a box (far more than near_m off) cover half the view: no move.
    crowded = bg.copy()
    crowded[:, : w // 2] -= 1.2
    crowded[10:40, 100:150] = np.nan
    assert monitor.deviation_m(crowded) == pytest.approx(0.0, abs=1e-6)
    # A view without enough background is no evidence either way.
    assert np.isnan(monitor.deviation_m(bg - 1.0))
    assert monitor.check(_frame(bg - 1.0)) is None


def test_unusable_background_pixels_are_not_judged() -> None:
    bg = np.full((144, 176), 2.5, np.float32)
    unusable = np.zeros(bg.shape, bool)
    unusable[:, :100] = True
    monitor = CameraPoseMonitor("cam0", bg, unusable, tolerance_m=0.01)
    frame = bg.copy()
    frame[:, :100] += 0.05  # only where the background says nothing
    assert monitor.deviation_m(frame) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("k", [0, 1])
@pytest.mark.parametrize("move", list(MOVES))
def test_a_moved_camera_of_the_default_cell_stops_the_robot_within_five_frames(
    empty: Scenario, backgrounds: list[Background], k: int, move: str
) -> None:
    """The data files are the unmoved cell's (as at commissioning); the world renders the
    moved camera. The fence raises ``camera-pose`` and stops the robot by the fifth frame."""
    calibrations = [truth_calibration(SimWorld(empty, CELL, seed=1), j) for j in (0, 1)]
    steps = list(
        run_lockstep(
            empty,
            _moved(CELL, k, **MOVES[move]),  # type: ignore[arg-type]
            seed=3,
            seconds=0.8,
            mode="combined",
            robot_method="model",
            background=backgrounds,
            calibration=calibrations,
        )
    )
    flagged = [i for i, s in enumerate(steps) if s.stop_reason and "moved" in s.stop_reason]
    assert flagged and flagged[0] < 5, [s.stop_reason for s in steps]
    assert f"camera cam{k} moved" in str(steps[flagged[0]].stop_reason)
    assert steps[flagged[0]].command is not None or steps[flagged[0] + 1].command is not None
    after = [s.command for s in steps[flagged[0] + 1 :] if s.command is not None]
    assert after and all(c.stop for c in after)


@pytest.mark.slow
@pytest.mark.parametrize("k", [0, 1])
def test_no_move_in_3000_frames_of_a_working_empty_cell(
    empty: Scenario, backgrounds: list[Background], k: int
) -> None:
    """The robot works its routine (the scripted one: the world alone, no fence) for
    300 s at 10 fps; the unmoved camera never counts as moved."""
    monitor = CameraPoseMonitor(
        f"cam{k}", backgrounds[k].distance_m, backgrounds[k].unusable, tolerance_m=TOLERANCE_M
    )
    world = SimWorld(empty.model_copy(update={"duration_s": 300.0}), CELL, seed=5)
    deviations = []
    for i in range(3000):
        frame = world.camera_render(k, 0.1 * i, i).frame
        assert monitor.check(frame) is None, (i, monitor.last_deviation_m)
        deviations.append(monitor.last_deviation_m)
    # Single frames of the oblique camera read up to about 1.5 x the tolerance off (its
    # noise at long range); the vote over five frames is what keeps them from stopping.
    assert float(np.median(deviations)) < TOLERANCE_M / 2

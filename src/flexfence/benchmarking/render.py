"""Render speed of the simulated cell (docs/simulation.md): one frame at
176x144 and 640x480, and one step of two 176x144 cameras.

Measured on the ``two-people`` scenario (robot, two people in view), on one
core: MuJoCo's ray cast and the NumPy element-wise work are single-threaded.
Each call renders a new simulation step (a new time), so nothing is reused
from the step before. The one- and two-camera figures are measured in
alternation, so a busy machine slows both alike and their ratio stays fair.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from flexfence.benchmarking import median_ms
from flexfence.config import CameraConfig

# The second camera of the two-camera figure hangs 0.4 m to the side of the first and
# looks at the same part of the cell.
SECOND_CAMERA = {"id": "cam1", "position_m": (2.0, 0.4, 4.12), "look_at_m": (0.35, 0.2, 0.0)}


def _stepper(cameras: list[CameraConfig]) -> Callable[[], None]:
    """A function that renders the next simulation step of a fresh world (every camera)."""
    from flexfence.config import CellConfig
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    world = SimWorld(load_builtin("two-people"), CellConfig(cameras=cameras))
    step = iter(range(10**9))

    def one() -> None:
        i = next(step)
        world.render(2.0 + 0.1 * (i % 80), i)

    return one


def render_ms(cameras: list[CameraConfig], repeats: int = 100) -> float:
    """Median time in ms of one ``SimWorld.render`` step (every camera once)."""
    return median_ms(_stepper(cameras), repeats)


def alternating_ms(
    functions: list[Callable[[], None]], repeats: int, warmup: int = 3
) -> list[float]:
    """Median wall time in ms of each function, called in turn ``repeats`` times."""
    for _ in range(warmup):
        for function in functions:
            function()
    times = np.empty((repeats, len(functions)))
    for i in range(repeats):
        for k, function in enumerate(functions):
            start = time.perf_counter()
            function()
            times[i, k] = time.perf_counter() - start
    return [float(v) for v in np.median(times, axis=0) * 1000.0]


def run() -> dict[str, float]:
    small = CameraConfig(width_px=176, height_px=144)
    one, two = alternating_ms(
        [_stepper([small]), _stepper([small, small.model_copy(update=SECOND_CAMERA)])], 100
    )
    return {
        "render_176x144_ms": one,
        "render_640x480_ms": render_ms([CameraConfig(width_px=640, height_px=480)], repeats=40),
        "render_2cams_176x144_ms": two,
    }

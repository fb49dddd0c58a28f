"""Render speed of the simulated cell (issue 2, item 9): one frame at 176x144 and 640x480.

Measured on the ``two-people`` scenario (robot, two people in view), on one
core: MuJoCo's ray cast and the NumPy element-wise work are single-threaded.
"""

from __future__ import annotations

from flexfence.benchmarking import median_ms


def render_ms(width_px: int, height_px: int, repeats: int = 100) -> float:
    """Median time in ms of ``SimWorld.render`` for one camera of the given resolution."""
    from flexfence.config import CameraConfig, CellConfig
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig(cameras=[CameraConfig(width_px=width_px, height_px=height_px)])
    world = SimWorld(load_builtin("two-people"), config)
    step = iter(range(10**9))

    def one() -> None:
        i = next(step)
        world.render(2.0 + 0.1 * (i % 80), i)

    return median_ms(one, repeats)


def run() -> dict[str, float]:
    return {
        "render_176x144_ms": render_ms(176, 144),
        "render_640x480_ms": render_ms(640, 480, repeats=40),
    }

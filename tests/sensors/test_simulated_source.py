"""The simulated camera as a frame source, on a simulated clock."""

from flexfence.clock import SimClock
from flexfence.config import CellConfig
from flexfence.sensors.simulated import SimulatedCamera
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld


def test_frames_come_one_period_apart_on_a_sim_clock() -> None:
    clock = SimClock()
    world = SimWorld(load_builtin("cross"), CellConfig())
    with SimulatedCamera(world, clock) as camera:
        frames = [camera.read() for _ in range(3)]
    assert [f.timestamp for f in frames] == [0.0, 0.1, 0.2]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert camera.last_truth is not None and camera.last_truth.timestamp == 0.2
    assert abs(clock.now() - 0.3) < 1e-12

"""More than one camera in the runtime: one trigger, every frame checked, results fused."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from flexfence.clock import SimClock
from flexfence.config import CellConfig
from flexfence.frames import Frame
from flexfence.perception.fusion import FusedResult
from flexfence.planning.inputs import PerceptionSnapshot
from flexfence.robot.state import RobotState
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.lockstep import Lockstep
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.stages import FramePacket, PerceptionStage, StageContext
from flexfence.runtime.timing import FrameTimes, Timing
from flexfence.runtime.watchdog import Supervisor
from flexfence.sim.scenario import Scenario


def test_the_default_cells_cameras_are_triggered_together_and_fused(
    reach: Scenario, cell: CellConfig
) -> None:
    assert [c.id for c in cell.cameras] == ["cam0", "cam1"]
    run = Lockstep(reach, cell, seed=2, seconds=1.0, mode="combined", robot_method="model")
    steps = [s for s in run if s.frame is not None]
    assert steps
    for s in steps:
        assert s.frame is not None
        assert [f.camera_id for f in s.frame.companions] == ["cam1"]
        assert s.frame.companions[0].timestamp == s.frame.timestamp
        assert isinstance(s.result, FusedResult)
        assert s.result.camera_ids == ("cam0", "cam1")
        assert set(s.truth.labels) == {"cam0", "cam1"}
        assert s.stop_reason is None or "cam1" not in s.stop_reason


def test_the_thesis_method_has_the_overhead_camera_alone(reach: Scenario, cell: CellConfig) -> None:
    run = Lockstep(reach, cell, seed=2, seconds=0.5, mode="off", robot_method="thesis")
    steps = [s for s in run if s.frame is not None]
    assert steps and all(s.frame is not None and s.frame.companions == () for s in steps)
    assert all(not isinstance(s.result, FusedResult) for s in steps)


class _Fusing:
    """Perception that fuses: records the frames it got."""

    def __init__(self) -> None:
        self.frames: list[tuple[Frame, ...]] = []

    def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
        raise AssertionError("a capture of two cameras must go to process_frames")

    def process_frames(self, frames: Any, robot_state: RobotState | None) -> Any:
        self.frames.append(tuple(frames))
        return PerceptionSnapshot(timestamp=frames[0].timestamp)


class _Single:
    def process(self, frame: Frame, robot_state: RobotState | None = None) -> Any:
        return PerceptionSnapshot(timestamp=frame.timestamp)


def _stage(perception: Any, clock: SimClock) -> tuple[PerceptionStage, Supervisor]:
    supervisor = Supervisor()
    ctx = StageContext(Exchange(), supervisor, Timing(0.02), clock, RuntimeSettings(), 0.1, 0.3)
    return PerceptionStage(ctx, perception, lambda t: None), supervisor


def _frame(camera_id: str, t: float, invalid: bool = False) -> Frame:
    d = np.full((6, 8), np.nan if invalid else 3.0, np.float32)
    return Frame(d, np.full((6, 8), 900, np.uint16), t, 4, camera_id)


def _packet(frame: Frame) -> FramePacket:
    return FramePacket(frame, FrameTimes(frame.seq, frame.timestamp, frame.timestamp))


def test_a_capture_of_two_cameras_goes_to_the_fusion_in_one_call() -> None:
    clock = SimClock(1.05)
    fusing = _Fusing()
    stage, supervisor = _stage(fusing, clock)
    frame = dataclasses.replace(_frame("cam0", 1.0), companions=(_frame("cam1", 1.0),))
    stage.handle(_packet(frame))
    assert [[f.camera_id for f in fs] for fs in fusing.frames] == [["cam0", "cam1"]]
    assert supervisor.stop_reason() is None


def test_a_stale_or_blind_companion_stops_the_robot_naming_its_camera() -> None:
    clock = SimClock(1.05)
    stage, supervisor = _stage(_Fusing(), clock)
    stale = dataclasses.replace(_frame("cam0", 1.0), companions=(_frame("cam1", 0.5),))
    stage.handle(_packet(stale))
    assert "of cam1 is 550 ms old" in (supervisor.stop_reason() or "")
    blind = dataclasses.replace(_frame("cam0", 1.0), companions=(_frame("cam1", 1.0, True),))
    stage.handle(_packet(blind))
    reason = supervisor.stop_reason() or ""
    assert "old" not in reason  # the age fault cleared with a fresh capture
    assert "pixels of cam1 are invalid" in reason


def test_companions_for_a_perception_that_fuses_none_are_a_stop() -> None:
    clock = SimClock(1.05)
    stage, supervisor = _stage(_Single(), clock)
    frame = dataclasses.replace(_frame("cam0", 1.0), companions=(_frame("cam1", 1.0),))
    assert stage.handle(_packet(frame)) is None
    assert "perception fuses none" in (supervisor.stop_reason() or "")

"""The camera stage's no-frame watchdog: its limit is frame_deadline_periods camera periods,
in seconds of the stage's clock (docs/runtime.md)."""

from __future__ import annotations

import numpy as np
import pytest

from flexfence.clock import SimClock
from flexfence.frames import Frame
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.stages import CameraStage, StageContext
from flexfence.runtime.timing import Timing
from flexfence.runtime.watchdog import Supervisor


@pytest.mark.parametrize("period_s", [0.1, 0.05])
def test_no_frame_for_three_periods_is_a_stop_not_before(period_s: float) -> None:
    supervisor = Supervisor()
    settings = RuntimeSettings()
    ctx = StageContext(
        Exchange(), supervisor, Timing(0.02), SimClock(), settings, period_s, 3 * period_s
    )
    camera = CameraStage(ctx)
    frame = Frame(np.full((4, 5), 3.0, np.float32), np.full((4, 5), 900, np.uint16), 10.0, 1)
    camera.accept(frame, available_s=10.0)
    limit_s = settings.frame_deadline_periods * period_s
    camera.check_deadline(10.0 + 0.95 * limit_s, started_s=0.0)
    assert not supervisor.active("frame-deadline")
    camera.check_deadline(10.0 + 1.05 * limit_s, started_s=0.0)
    assert supervisor.active("frame-deadline")
    assert f"(limit {limit_s * 1e3:.0f} ms)" in (supervisor.stop_reason() or "")
    camera.accept(frame, available_s=10.0 + 1.1 * limit_s)  # a frame again: cleared
    assert not supervisor.active("frame-deadline")


def test_no_frame_since_the_start_counts_from_the_start() -> None:
    supervisor = Supervisor()
    ctx = StageContext(
        Exchange(), supervisor, Timing(0.02), SimClock(), RuntimeSettings(), 0.1, 0.3
    )
    camera = CameraStage(ctx)
    camera.check_deadline(5.29, started_s=5.0)
    assert not supervisor.active("frame-deadline")
    camera.check_deadline(5.31, started_s=5.0)
    assert supervisor.active("frame-deadline")

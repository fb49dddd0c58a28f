"""The live run's warm-up: copies of perception and planner run once, the real ones stay new."""

from __future__ import annotations

from typing import Any

import numpy as np

from flexfence.config import CellConfig
from flexfence.evaluation.campaign import lockstep_cell_data
from flexfence.robot import kinematics
from flexfence.runtime.components import make_planner
from flexfence.runtime.run import warm_up


class _Counting:
    """Counts calls on the class, so a deep copy's calls are seen too."""

    calls = 0

    def __init__(self) -> None:
        self.own_calls = 0

    def process(self, frame: Any, state: Any) -> str:
        type(self).calls += 1
        self.own_calls += 1
        assert frame.distance.dtype == np.float32 and state.q_rad.shape == (6,)
        return "result"

    def step(self, result: Any, state: Any, now_s: float) -> None:
        assert result == "result"
        type(self).calls += 1
        self.own_calls += 1


def test_warm_up_runs_copies_and_leaves_the_real_stages_untouched() -> None:
    cell = lockstep_cell_data(CellConfig(), "model", 0)
    perception, planner = _Counting(), _Counting()
    warm_up(perception, planner, cell.background, kinematics.default_arm())
    assert _Counting.calls == 2  # one perception, one planner call, on copies
    assert perception.own_calls == 0 and planner.own_calls == 0


def test_warm_up_of_the_real_pipeline_and_planner() -> None:
    config = CellConfig()
    cell = lockstep_cell_data(config, "model", 0)
    fusion = cell.perception  # the default cell's two cameras, fused
    first = fusion.pipelines[0]
    planner = make_planner(config, cell.calibration[0], "combined")
    before = (planner.latched, first._static_image is None)
    assert before[1]
    assert warm_up(fusion, planner, cell.background, kinematics.default_arm()) > 0.0
    assert (planner.latched, first._static_image is None) == before


class _Raising:
    def process(self, frame: Any, state: Any) -> None:
        raise RuntimeError("no")


def test_a_warm_up_that_raises_is_not_a_failure_of_the_run() -> None:
    cell = lockstep_cell_data(CellConfig(), "model", 0)
    warm_up(_Raising(), _Counting(), cell.background, kinematics.default_arm())

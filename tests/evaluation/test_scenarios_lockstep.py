"""Safety outcomes of the built-in scenarios on the real lock-step runner.

These need the runtime's ``run_lockstep`` with the planner modes and both
perception methods. Every figure comes from the simulated cell's ground truth
(flexfence.evaluation.metrics).
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from functools import cache

import pytest

from evaluation.stand_in import INTERFACE_KEYS
from flexfence.config import CellConfig
from flexfence.evaluation.campaign import (
    MODES,
    ROBOT_METHODS,
    CellData,
    evaluate_scenario,
    lockstep_cell_data,
    lockstep_runner,
    run_campaign,
)
from flexfence.evaluation.metrics import RunMetrics, StepView, compute_metrics
from flexfence.runtime.lockstep import LockstepStep, run_lockstep
from flexfence.sim.scenario import builtin_names, load_builtin

SAFE_MODES = ("combined", "ssm", "static-zones")
FENCED_MODES = tuple(m for m in MODES if m != "off")


@cache
def _cell(method: str) -> CellData:
    """Background (empty cell, robot parked), calibration and perception, made once."""
    return lockstep_cell_data(CellConfig(), method, 0)


@cache
def _metrics(name: str, mode: str, method: str) -> RunMetrics:
    return evaluate_scenario(
        load_builtin(name), CellConfig(), mode=mode, robot_method=method, cell_data=_cell(method)
    )


@pytest.mark.parametrize("method", ROBOT_METHODS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_scenario_runs_in_every_mode(name: str, mode: str, method: str) -> None:
    scenario = load_builtin(name)
    metrics = _metrics(name, mode, method)
    period_s = 1.0 / CellConfig().cameras[0].frame_rate_hz
    assert metrics.seconds_simulated == pytest.approx(scenario.duration_s, abs=period_s)
    assert metrics.frames >= round(scenario.duration_s / period_s) - 1
    if scenario.people:
        assert metrics.person_frames > 0


@pytest.mark.parametrize("mode", SAFE_MODES)
@pytest.mark.parametrize("name", builtin_names())
def test_no_contact_with_a_moving_robot_in_the_safe_modes(name: str, mode: str) -> None:
    metrics = _metrics(name, mode, "model")
    assert metrics.contacts == 0, metrics.people
    assert metrics.contact_time_s == 0.0


# The touch scenario's hand reaches beneath the still wrist: the overhead camera sees
# nothing of it for the touch's first two frames and then only its rim, within the depth
# tolerance of the robot's surface (docs/perception.md, "More than one camera"). The
# default cell's second camera sees it; fused, the model method holds the robot in time.
# The thesis's method has the overhead camera alone.
@pytest.mark.parametrize("method", ROBOT_METHODS)
@pytest.mark.parametrize("mode", FENCED_MODES)
def test_the_touch_holds_the_stopped_robot_within_two_frames(mode: str, method: str) -> None:
    metrics = _metrics("touch", mode, method)
    frames = metrics.collision_latch_frames
    assert frames, "the touch scenario must touch the stopped robot"
    assert all(f is not None and f <= 2 for f in frames), frames
    assert metrics.contacts == 0  # no motion while touched


def _touch_steps(mode: str, **planning: object) -> list[LockstepStep]:
    scenario = load_builtin("touch")
    cell = _cell("model")
    config = CellConfig.model_validate({"planning": planning})
    return list(
        run_lockstep(
            scenario,
            config,
            seed=scenario.seed,
            seconds=scenario.duration_s,
            mode=mode,
            robot_method="model",
            background=cell.background,
            calibration=cell.calibration,
            perception=copy.deepcopy(cell.perception),
        )
    )


@pytest.mark.parametrize("mode", FENCED_MODES)
def test_touching_the_stopped_robot_holds_it_without_a_latch(mode: str) -> None:
    """ISO 10218-2: a person at the stopped robot keeps it stopped; nothing latches, so no
    operator reset is needed once they have gone. The robot never moves while touched."""
    steps = _touch_steps(mode)
    assert not any(s.latched for s in steps)
    touching = [
        k for k, s in enumerate(steps) if min(s.truth.min_distance_robot_person().values()) <= 0
    ]
    assert touching
    assert all(not steps[k].robot_truth.moving for k in touching)
    assert _metrics("touch", mode, "model").hidden_contacts == 0


def test_the_thesis_latch_on_any_contact_is_a_setting() -> None:
    """``planning.contact_latch = "any"`` (Thesis 4.4.3): the touch latches, with the person
    within 0.2 m, once, and the latch holds to the end."""
    steps = _touch_steps("combined", contact_latch="any")
    latched = [k for k, s in enumerate(steps) if s.latched]
    assert latched and latched == list(range(latched[0], len(steps))), "one latch, kept"
    at_latch = min(steps[latched[0]].truth.min_distance_robot_person().values())
    assert at_latch <= 0.2, at_latch


@pytest.mark.parametrize("method", ROBOT_METHODS)
@pytest.mark.parametrize("mode", MODES)
def test_the_empty_cell_gives_no_protective_stop(mode: str, method: str) -> None:
    metrics = _metrics("empty", mode, method)
    assert metrics.protective_stops == 0
    assert metrics.false_stops == 0
    assert metrics.phantom_region_frames == 0


def test_a_run_is_deterministic_for_its_seed() -> None:
    scenario = load_builtin("cross")
    first = evaluate_scenario(scenario, CellConfig(), mode="combined", robot_method="model", seed=4)
    again = evaluate_scenario(scenario, CellConfig(), mode="combined", robot_method="model", seed=4)
    assert first.as_json() == again.as_json()


def test_evaluate_json_prints_one_object_with_the_interface_keys() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "flexfence.cli", "evaluate", "--scenario", "touch", "--mode",
         "combined", "--robot-method", "model", "--seed", "1", "--json"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert set(INTERFACE_KEYS) <= set(data), set(INTERFACE_KEYS) - set(data)
    assert isinstance(data["collision_latch_frames"], list)


def test_a_small_campaign_runs_on_two_workers_with_the_real_runner() -> None:
    result = run_campaign(2, seed=11, workers=2, seconds=3.0, runner=lockstep_runner())
    assert len(result.records) == 2 * len(MODES) * len(ROBOT_METHODS)
    assert all(r.metrics.frames > 0 for r in result.records)
    for method in ROBOT_METHODS:
        assert result.summary("off", method).empty_productivity == pytest.approx(1.0)


def test_a_copied_perception_prototype_runs_as_a_freshly_built_pipeline() -> None:
    config = CellConfig()
    cell = lockstep_cell_data(config, "model", 0)
    scenario = load_builtin("reach")
    shared = evaluate_scenario(
        scenario, config, mode="combined", robot_method="model", seconds=4.0, cell_data=cell
    )
    own = evaluate_scenario(
        scenario,
        config,
        mode="combined",
        robot_method="model",
        seconds=4.0,
        cell_data=CellData(cell.background, cell.calibration, None),
    )
    assert shared.as_json() == own.as_json()


def _as_step_view(step: LockstepStep) -> StepView:
    return step  # mypy checks that the runner's step offers everything the metrics read


def test_the_metrics_read_the_runners_own_steps() -> None:
    steps = list(
        run_lockstep(
            load_builtin("reach"),
            CellConfig(),
            seed=2,
            seconds=1.0,
            mode="combined",
            robot_method="thesis",
        )
    )
    metrics = compute_metrics([_as_step_view(s) for s in steps])
    assert metrics.frames == len(steps) == 10

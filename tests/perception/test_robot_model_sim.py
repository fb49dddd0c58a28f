"""Issue 10 figures on the simulated cell, model method (benchmarks/perception_model_quality.py
quotes both methods on longer runs)."""

from __future__ import annotations

from pathlib import Path

import pytest

from flexfence.evaluation.model_quality import Figures, run_scenario
from flexfence.sim.scenario import load_scenario_file

SCENARIOS = Path(__file__).parent / "scenarios"
CASES = (
    "model-next-to-base",
    "model-under-arm",
    "model-touch-moving",
    "model-enter-side",
    "model-reach-fast",
)


@pytest.fixture(scope="module")
def figures() -> dict[str, dict[str, Figures]]:
    return {
        name: run_scenario(load_scenario_file(SCENARIOS / f"{name}.toml"), background_frames=100)
        for name in CASES
    }


@pytest.mark.parametrize("case", CASES)
def test_person_found_contacts_flagged_separation_conservative(
    figures: dict[str, dict[str, Figures]], case: str
) -> None:
    model = figures[case]["model"]
    assert model.visible_frames >= 50
    assert model.found >= 0.99 * model.visible_frames
    assert model.contacts_flagged == model.contacts
    assert all(delay <= 2 for delay in model.contact_delays)
    assert model.false_contacts == 0
    assert model.overestimated <= 0.01 * model.visible_frames
    assert model.model_mismatch_frames == 0


def test_cases_hold_what_they_are_named_for(figures: dict[str, dict[str, Figures]]) -> None:
    # The touching and base cases do make contact; the thesis method misses the person
    # next to the base (merged with the base disc, issue 10) and every contact.
    assert figures["model-touch-moving"]["model"].contacts >= 2
    assert figures["model-next-to-base"]["model"].contacts >= 1
    thesis = figures["model-next-to-base"]["thesis"]
    assert thesis.found < 0.5 * thesis.visible_frames
    assert sum(f["thesis"].contacts_flagged for f in figures.values()) == 0


def test_working_empty_cell_shows_no_object() -> None:
    scenario = load_scenario_file(SCENARIOS / "model-empty-working.toml")
    result = run_scenario(scenario, frames=600, background_frames=100, methods=("model",))
    model = result["model"]
    assert model.frames == 600
    assert model.frames_with_objects == 0
    assert model.false_contacts == 0 and model.model_mismatch_frames == 0


def test_the_touch_beneath_the_wrist_is_flagged_in_time_by_the_fused_cameras() -> None:
    # The built-in touch: the hand beneath the still wrist is hidden from the overhead
    # camera; the default cell's second camera sees it (docs/perception.md).
    from flexfence.config import CameraConfig, CellConfig
    from flexfence.sim.scenario import load_builtin

    touch = load_builtin("touch")
    fused = run_scenario(touch, background_frames=100, methods=("model",))["model"]
    assert fused.contacts == 1 and fused.contacts_flagged == 1
    assert all(d <= 2 for d in fused.contact_delays)
    assert fused.false_contacts == 0 and fused.model_mismatch_frames == 0
    overhead = CellConfig(cameras=[CameraConfig()])
    alone = run_scenario(touch, background_frames=100, methods=("model",), config=overhead)
    assert alone["model"].contacts_flagged == 0  # what one camera above cannot see

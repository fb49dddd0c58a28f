"""Lock-step runs and campaigns use the calibrations ``flexfence run`` would have.

By default every perceiving camera gets its automated calibration (Thesis 7.2,
``acquire_calibration_sim``, made once per process for a cell, seed and camera),
and the background is taken with it; the simulation's exact calibration is an
option whose name says so (``exact_calibration``, ``--exact-calibration``), and
the output says which was used.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from evaluation.stand_in import StandInStep, fake_runner
from flexfence.cli import app
from flexfence.config import CellConfig
from flexfence.evaluation import campaign
from flexfence.evaluation.calibration_score import workspace_error_m
from flexfence.evaluation.incursions import empty_cell
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.runtime import builder, components, lockstep
from flexfence.runtime.components import acquire_background_sim, acquire_calibration_sim
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld

# Few background frames keep the runs cheap; the calibration does not depend on them.
CONFIG = CellConfig.model_validate({"perception": {"background_frames": 5}})
SEED = 0


def truth_T(camera_index: int) -> np.ndarray:
    world = SimWorld(empty_cell(), CONFIG, seed=SEED)
    return np.asarray(world.cameras[camera_index].T_world_camera)


@pytest.fixture(scope="module")
def backgrounds() -> list[Any]:
    scenario = empty_cell()
    return [
        acquire_background_sim(
            scenario,
            CONFIG,
            seed=SEED,
            calibration=acquire_calibration_sim(CONFIG, seed=SEED, camera_index=k),
            camera_index=k,
        )
        for k in (0, 1)
    ]


def calibrations_of_a_lockstep(
    monkeypatch: pytest.MonkeyPatch, backgrounds: Sequence[Any], **options: Any
) -> list[CalibrationRecord]:
    """The calibrations a lock-step run builds its perception from."""
    seen: list[list[CalibrationRecord]] = []
    build = builder.build_cell_perception

    def recording(config: CellConfig, bgs: Any, calibrations: Any, method: Any) -> Any:
        seen.append(list(calibrations))
        return build(config, bgs, calibrations, method)

    monkeypatch.setattr(builder, "build_cell_perception", recording)
    lockstep.Lockstep(
        empty_cell(),
        CONFIG,
        seed=SEED,
        seconds=0.2,
        mode="off",
        robot_method="model",
        background=list(backgrounds),
        **options,
    )
    assert len(seen) == 1
    return seen[0]


def test_lockstep_uses_the_automated_calibration_by_default(
    monkeypatch: pytest.MonkeyPatch, backgrounds: list[Any]
) -> None:
    used = calibrations_of_a_lockstep(monkeypatch, backgrounds)
    assert [c.camera_id for c in used] == ["cam0", "cam1"]
    for k, record in enumerate(used):
        assert record is acquire_calibration_sim(CONFIG, seed=SEED, camera_index=k)  # cached
        off_m = workspace_error_m(record.T_robot_camera, truth_T(k))
        assert 1e-5 < off_m < CONFIG.perception.calibration_error_m  # not the truth, but good
        assert record.check_tolerance(CONFIG.perception.calibration_error_m) is None


def test_exact_calibration_is_the_truth(
    monkeypatch: pytest.MonkeyPatch, backgrounds: list[Any]
) -> None:
    used = calibrations_of_a_lockstep(monkeypatch, backgrounds, exact_calibration=True)
    for k, record in enumerate(used):
        assert workspace_error_m(record.T_robot_camera, truth_T(k)) < 1e-9


def test_the_calibration_is_made_once_per_cell_seed_and_camera(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[tuple[int, int]] = []
    real = components.calibrate_simulated_cell

    def counting(method: Any, **options: Any) -> Any:
        calls.append((options["seed"], options["camera_index"]))
        return real(method, **options)

    monkeypatch.setattr(components, "_ACQUIRED", {})
    monkeypatch.setattr(components, "calibrate_simulated_cell", counting)
    first = acquire_calibration_sim(CONFIG, seed=SEED, camera_index=0)
    again = acquire_calibration_sim(CONFIG, seed=SEED, camera_index=0)
    assert again is first and calls == [(SEED, 0)]
    # another planning or perception set-up is the same cell: the same calibration
    other_mode = CONFIG.model_copy(
        update={"planning": CONFIG.planning.model_copy(update={"mode": "ssm"})}
    )
    assert acquire_calibration_sim(other_mode, seed=SEED, camera_index=0) is first
    assert calls == [(SEED, 0)]
    # the calibration is deterministic for its seed: made again, it is the same
    monkeypatch.setattr(components, "_ACQUIRED", {})
    remade = acquire_calibration_sim(CONFIG, seed=SEED, camera_index=0)
    assert calls == [(SEED, 0), (SEED, 0)]
    np.testing.assert_array_equal(remade.points_camera_m, first.points_camera_m)


def recording_runner(calibrations: list[Any]) -> campaign.Runner:
    def run(
        scenario: Scenario,
        config: CellConfig,
        *,
        seed: int,
        seconds: float,
        mode: str,
        robot_method: str,
        background: object = None,
        calibration: object = None,
        perception: object = None,
    ) -> Iterator[StandInStep]:
        calibrations.append(calibration)
        return fake_runner(
            scenario, config, seed=seed, seconds=seconds, mode=mode, robot_method=robot_method
        )

    return run


@pytest.mark.parametrize("exact", [False, True])
def test_a_campaign_shares_one_calibration_per_camera_and_says_which(exact: bool) -> None:
    given: list[Any] = []
    result = campaign.run_campaign(
        1,
        SEED,
        CONFIG,
        modes=("off", "ssm"),
        robot_methods=("model",),
        seconds=0.3,
        workers=1,
        runner=recording_runner(given),
        exact_calibration=exact,
    )
    assert result.calibration == ("exact" if exact else "acquired")
    assert result.as_json()["calibration"] == result.calibration
    # the empty cell and the incursion in both modes: four runs, one set of calibrations
    assert len(given) == 4 and all(g is given[0] for g in given)
    for k, record in enumerate(given[0]):
        off_m = workspace_error_m(record.T_robot_camera, truth_T(k))
        if exact:
            assert off_m < 1e-9
        else:
            assert record is acquire_calibration_sim(CONFIG, seed=SEED, camera_index=k)


def test_evaluate_scenario_hands_the_runner_the_exact_calibrations_only_when_asked() -> None:
    given: list[Any] = []
    for exact in (False, True):
        campaign.evaluate_scenario(
            empty_cell(0.3),
            CONFIG,
            mode="off",
            robot_method="model",
            seed=SEED,
            runner=recording_runner(given),
            exact_calibration=exact,
        )
    assert given[0] is None  # the runner's own: acquired (the lock-step runner's default)
    assert [workspace_error_m(c.T_robot_camera, truth_T(k)) for k, c in enumerate(given[1])] == [
        pytest.approx(0.0, abs=1e-9)
    ] * 2


def test_the_evaluate_command_labels_its_calibrations(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text("[perception]\nbackground_frames = 5\n")
    base = ["evaluate", "--scenario", "cross", "--seconds", "0.3", "--mode", "off"]
    base += ["--seed", str(SEED), "--config", str(cell), "--json"]
    runner = CliRunner()
    acquired = json.loads(runner.invoke(app, base).stdout)
    exact = json.loads(runner.invoke(app, [*base, "--exact-calibration"]).stdout)
    assert acquired["calibration"] == "acquired" and exact["calibration"] == "exact"
    assert acquired["frames"] == exact["frames"] == 3

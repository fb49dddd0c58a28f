"""Shared fixtures of the sensor tests: data files for short live runs of ``flexfence run``."""

from __future__ import annotations

from pathlib import Path

import pytest

from flexfence.config import CellConfig
from flexfence.geometry.calibration_file import save_calibration
from flexfence.perception.background import save_background
from flexfence.runtime.components import acquire_background_sim, truth_calibration
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld


@pytest.fixture(scope="session")
def run_data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Backgrounds (20 frames) and exact calibrations of every camera of the default cell,
    so ``flexfence run --data-dir`` starts at once."""
    cell, scenario = CellConfig(), load_builtin("reach")
    world = SimWorld(scenario, cell)
    data = tmp_path_factory.mktemp("run-data")
    for k, camera in enumerate(cell.cameras):
        background = acquire_background_sim(scenario, cell, seed=1, n_frames=20, camera_index=k)
        save_background(background, data / f"background-{camera.id}.npz")
        save_calibration(truth_calibration(world, k), data / f"calibration-{camera.id}.json")
    return data

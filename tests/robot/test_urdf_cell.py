"""A public arm's URDF in the simulated cell and in the perception's robot model."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.errors import ConfigError
from flexfence.evaluation.model_quality import run_scenario
from flexfence.robot.description import base_cylinder, require_thesis_arm
from flexfence.robot.urdf import UrdfDescription
from flexfence.sim.scenario import load_scenario_file
from flexfence.sim.scene import LABEL_ROBOT
from flexfence.sim.world import SimWorld

ROOT = Path(__file__).resolve().parents[2]
PEDESTAL = ROOT / "src/flexfence/robot/descriptions/ur5e/ur5e-pedestal.urdf"
SCENARIOS = ROOT / "benchmarks/ur5e-scenarios"


@pytest.fixture(scope="module")
def ur5e() -> UrdfDescription:
    return UrdfDescription.load(PEDESTAL)


def test_ur5e_scenarios_are_checked_against_the_ur5e(ur5e: UrdfDescription) -> None:
    path = SCENARIOS / "model-touch-moving.toml"
    scenario = load_scenario_file(path, ur5e)
    assert scenario.people[0].actions[2].target_robot_link == "forearm_link"  # type: ignore[union-attr]
    # Checked against the thesis's arm the same file is wrong twice over.
    with pytest.raises(ConfigError) as caught:
        load_scenario_file(path)
    message = str(caught.value)
    assert "unknown robot link 'forearm_link'" in message
    assert "axis 3 at 110 deg is past its limit +70 deg" in message


def test_the_simulated_cell_renders_the_urdf_arm(ur5e: UrdfDescription) -> None:
    scenario = load_scenario_file(SCENARIOS / "model-empty-working.toml", ur5e)
    world = SimWorld(scenario, CellConfig(), robot=ur5e)
    renders, truth = world.render(1.0, 0)
    assert [c.name for c in truth.robot] == list(ur5e.capsule_names)
    q = truth.robot_joints_rad
    assert np.allclose(truth.robot[4].b_m, ur5e.link_capsules(q)[4].b_m)
    assert world.n_robot_links == len(ur5e.capsule_names) - 1
    robot_px = int((renders[0].labels == LABEL_ROBOT).sum())
    assert robot_px > 100  # the overhead camera sees the arm
    # The fixed capsules: the pedestal (radius 0.1 m) and the UR5e's base on it (its top
    # 0.84 m up plus its radius 0.08 m).
    radius_m, height_m = base_cylinder(ur5e)
    fixed = {c.name: c for c in ur5e.link_capsules(q)}["base_link_inertia"]
    assert radius_m == pytest.approx(0.1)
    assert height_m == pytest.approx(max(fixed.a_m[2], fixed.b_m[2]) + fixed.radius_m)


@pytest.mark.slow
def test_perception_model_of_the_ur5e_finds_the_person_and_no_false_contact(
    ur5e: UrdfDescription,
) -> None:
    # A short piece of the benchmark's case: the person walks up to the pedestal while
    # the arm swings over; the robot's pixels are all explained by its URDF's capsules.
    scenario = load_scenario_file(SCENARIOS / "model-next-to-base.toml", ur5e)
    figures = run_scenario(
        scenario, frames=50, background_frames=30, methods=("model",), robot=ur5e
    )["model"]
    assert figures.visible_frames > 20
    assert figures.found_fraction == 1.0
    assert figures.false_contacts == 0
    assert figures.model_mismatch_frames == 0
    assert figures.overestimated_fraction == 0.0


def test_commands_on_the_thesis_arm_refuse_a_urdf_model() -> None:
    require_thesis_arm("thesis", "flexfence run")
    with pytest.raises(ConfigError, match=r"robot.model = 'arm.urdf': flexfence run runs"):
        require_thesis_arm("arm.urdf", "flexfence run")


@pytest.mark.parametrize(
    "args", [["run", "--seconds", "1", "--headless"], ["coverage"], ["calibrate"]]
)
def test_cli_commands_on_the_thesis_arm_exit_2_on_a_urdf_model(
    tmp_path: Path, args: list[str]
) -> None:
    config = tmp_path / "cell.toml"
    config.write_text(f'[robot]\nmodel = "{PEDESTAL}"\n')
    result = subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args, "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 2, result.stderr
    assert "runs the thesis's arm only" in result.stderr
    assert "Traceback" not in result.stderr

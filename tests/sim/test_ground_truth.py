"""Ground truth in the recording, against a computation by hand (docs/recording-format.md)."""

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.geometry.capsules import Capsule
from flexfence.robot import kinematics
from flexfence.sensors.recording import read_recording, write_recording
from flexfence.sim.camera import Render
from flexfence.sim.record import record
from flexfence.sim.scenario import Scenario, load_builtin
from flexfence.sim.scene import LABEL_PERSON_FIRST, LABEL_ROBOT
from flexfence.sim.world import GroundTruth, SimWorld

# The arm at q = 0 (docs/robot.md): the forearm points forward along +x at z = 1.37 m; the
# wrist capsule (radius 0.08 m) runs from the wrist centre (0.82, 0, 1.37) to the flange
# (0.96, 0, 1.37). A 1.78 m person standing at (x, 0) faces the robot; their torso is a
# vertical capsule of radius 0.155 m on (x, 0) from z = 0.943 to 1.531 m, which spans the
# flange's height, and nothing else of either comes nearer. By hand, the separation is
# x - 0.96 - 0.08 - 0.155.
FLANGE_X_M, WRIST_R_M, TORSO_R_M = 0.96, 0.08, 0.155


def _standing_at(x_m: float, enter_s: float = 0.0) -> Scenario:
    return Scenario.model_validate(
        {
            "name": "hand",
            "robot": {"waypoints_deg": [[0.0] * 6]},
            "people": [
                {
                    "name": "p",
                    "start_m": (x_m, 0.0),
                    "enter_s": enter_s,
                    "actions": [{"type": "stand", "duration_s": 60.0}],
                }
            ],
        }
    )


@pytest.mark.parametrize("x_m", [1.5, 1.1])
def test_separation_and_contact_agree_with_the_hand_computation(tmp_path: Path, x_m: float) -> None:
    world = SimWorld(_standing_at(x_m), CellConfig())
    path = write_recording(tmp_path / "run.npz", record(world, 1.0))
    recording = read_recording(path)
    expected = x_m - FLANGE_X_M - WRIST_R_M - TORSO_R_M  # 0.305 m apart, or 0.095 m overlap
    assert recording.truth_separation_m is not None and recording.truth_contact is not None
    assert recording.truth_separation_m.shape == (10, 1)
    assert recording.truth_separation_m.dtype == np.float32
    assert np.allclose(recording.truth_separation_m, expected, atol=1e-5)
    assert recording.truth_contact.dtype == bool
    assert recording.truth_contact.all() == (expected <= 0)
    assert recording.truth_contact.any() == (expected <= 0)
    assert recording.robot_joints_rad is not None
    assert recording.robot_joints_rad.shape == (10, 6)
    assert np.array_equal(recording.robot_joints_rad, np.zeros((10, 6)))


def test_a_person_not_yet_in_the_cell_has_no_separation() -> None:
    recording = record(SimWorld(_standing_at(1.5, enter_s=0.5), CellConfig()), 1.0)
    assert recording.truth_separation_m is not None and recording.truth_contact is not None
    assert np.isnan(recording.truth_separation_m[:5, 0]).all()
    assert np.isfinite(recording.truth_separation_m[5:, 0]).all()
    assert not recording.truth_contact[:5].any()


def test_recorded_joints_are_those_at_each_capture_time() -> None:
    scenario = load_builtin("cross")
    world = SimWorld(scenario, CellConfig())
    recording = record(world, 3.0)
    assert recording.robot_joints_rad is not None
    arm = kinematics.default_arm()
    waypoints = [np.radians(w) for w in scenario.robot.waypoints_deg]
    move = kinematics.plan_ptp(arm, waypoints[0], waypoints[1], scenario.robot.speed_fraction)
    for t, q in zip(recording.timestamp, recording.robot_joints_rad, strict=True):
        if t <= move.duration_s:
            assert np.allclose(q, move.position_at(t))
    assert np.ptp(recording.robot_joints_rad[:, 0]) > 0.5  # it moved


def _touch_truth() -> GroundTruth:
    # Robot: a capsule on the x axis at z = 1 m, radius 0.1 m. The person's "hand": a
    # vertical capsule at x = 0.5 m, radius 0.05 m, reaching 2 cm into the robot from
    # below (its top end at z = 0.92 m, 0.02 m above the robot's lower surface at 0.9 m).
    robot = [Capsule(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0]), 0.1)]
    hand = [Capsule(np.array([0.5, 0.0, 0.5]), np.array([0.5, 0.0, 0.92]), 0.05)]
    return GroundTruth(0.0, np.zeros(6), robot, {"p": hand}, {})


def _view(point_m: tuple[float, float, float], label: int) -> tuple[SimpleNamespace, Render]:
    """A one-pixel camera at (0.5, 0.3, 3) m whose ray ends on ``point_m`` with ``label``."""
    origin = np.array([0.5, 0.3, 3.0])
    ray = np.asarray(point_m) - origin
    distance = float(np.linalg.norm(ray))
    camera = SimpleNamespace(origin_m=origin, rays_world=(ray / distance)[None, :])
    render = Render(
        frame=None,  # type: ignore[arg-type]
        labels=np.full((1, 1), label, np.int16),
        true_distance_m=np.full((1, 1), distance, np.float32),
    )
    return camera, render


def test_a_touch_is_seen_when_a_person_point_near_the_robot_is_in_view() -> None:
    truth = _touch_truth()
    # A point of the hand's side surface (y = 0.05 m) at z = 0.895 m lies
    # hypot(0.05, 0.105) - 0.1 = 0.0163 m from the robot's surface: a touch in view.
    near = _view((0.5, 0.05, 0.895), LABEL_PERSON_FIRST)
    far = _view((0.5, 0.05, 0.70), LABEL_PERSON_FIRST)  # 0.204 m off: not the touch
    robot_only = _view((0.5, 0.0, 1.1), LABEL_ROBOT)  # the arm above the hand
    assert SimWorld.contact_seen(truth, [near]) == {"p": True}  # type: ignore[list-item]
    assert SimWorld.contact_seen(truth, [far, robot_only]) == {"p": False}  # type: ignore[list-item]
    assert SimWorld.contact_seen(truth, [robot_only, near]) == {"p": True}  # type: ignore[list-item]


def test_nobody_touching_has_no_touch_to_see() -> None:
    truth = _touch_truth()
    apart = replace(
        truth, people={"p": [Capsule(np.array([3.0, 0, 0]), np.array([3.0, 0, 1]), 0.1)]}
    )
    assert SimWorld.contact_seen(apart, [_view((3.0, 0.0, 1.0), LABEL_PERSON_FIRST)]) == {}  # type: ignore[list-item]


def test_the_touch_scenario_hand_is_hidden_at_first_then_seen() -> None:
    # The built-in touch: the hand reaches beneath the wrist, so the camera cannot see
    # the first frames of the contact (docs/evaluation.md, hidden contacts).
    world = SimWorld(load_builtin("touch"), CellConfig())
    seen = []
    for k in range(28, 40):
        renders, truth = world.render(k / 10.0, k)
        truth = replace(
            truth, contact_seen=SimWorld.contact_seen(truth, [(world.cameras[0], renders[0])])
        )
        if any(d <= 0 for d in truth.min_distance_robot_person().values()):
            seen.append(truth.contact_seen["operator"])
    assert seen and not seen[0] and seen[-1]

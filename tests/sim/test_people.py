"""People: ten capsules, walking and reaching speeds, crouching, feet on the floor."""

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from flexfence.sim.people import Person
from flexfence.sim.scenario import PersonSpec


def _person(*actions: dict, **kw: object) -> Person:
    return Person(PersonSpec(name="p", start_m=(2.0, -1.0), actions=list(actions), **kw))


def _part(person: Person, t: float, name: str):
    return next(c for c in person.capsules_at(t) if c.name == f"p/{name}")


def test_walks_the_path_at_its_speed() -> None:
    person = _person({"type": "walk", "to_m": (2.0, 1.4), "speed_m_s": 1.6})
    assert person.end_s == pytest.approx(1.5)
    xs = [person.pose_at(t).xy_m for t in np.arange(0, 1.5, 0.1)]
    speeds = np.linalg.norm(np.diff(xs, axis=0), axis=1) / 0.1
    assert np.allclose(speeds, 1.6)
    assert len(person.capsules_at(0.7)) == 10


def test_running_up_to_2_5_m_s_is_allowed_and_faster_refused() -> None:
    person = _person({"type": "walk", "to_m": (2.0, 1.5), "speed_m_s": 2.5})
    assert person.end_s == pytest.approx(1.0)
    with pytest.raises(ValidationError, match=r"less than or equal to 2\.5"):
        _person({"type": "walk", "to_m": (2.0, 1.4), "speed_m_s": 2.6})
    with pytest.raises(ValidationError, match="less than or equal to 2"):
        _person({"type": "reach", "target_m": (1.5, -0.8, 1.2), "speed_m_s": 2.1})


def test_hand_speed_stays_within_the_reach_speed() -> None:
    person = _person(
        {"type": "reach", "target_m": (1.5, -0.8, 1.2), "speed_m_s": 2.0, "hold_s": 0.5}
    )
    dt = 0.01
    hands = [_part(person, t, "forearm_right").b_m for t in np.arange(0, person.end_s, dt)]
    speeds = np.linalg.norm(np.diff(hands, axis=0), axis=1) / dt
    assert speeds.max() <= 2.0 + 1e-6
    reached = min(np.linalg.norm(np.asarray(hands) - [1.5, -0.8, 1.2], axis=1))
    assert reached < 0.01


def test_crouch_lowers_the_head_and_feet_stay_on_the_floor() -> None:
    person = _person({"type": "crouch", "duration_s": 3.0, "depth_m": 0.5})
    standing = _part(person, 0.0, "head").a_m[2]
    crouching = _part(person, 1.5, "head").a_m[2]
    assert standing - crouching > 0.4
    for t in (0.0, 1.5):
        for capsule in person.capsules_at(t):
            assert min(capsule.a_m[2], capsule.b_m[2]) - capsule.radius_m >= -1e-9


def test_limb_lengths_stay_rigid_while_moving() -> None:
    person = _person(
        {"type": "walk", "to_m": (2.0, 1.0)},
        {"type": "crouch", "duration_s": 2.0},
        {"type": "reach", "target_m": (1.0, 1.0, 1.0)},
    )
    lengths: dict[str, list[float]] = {c.name: [] for c in person.capsules_at(0.0)}
    for t in np.linspace(0, person.end_s, 60):
        for c in person.capsules_at(t):
            lengths[c.name].append(c.length_m)
    for name, values in lengths.items():
        assert np.ptp(values) < 1e-6, name


def test_not_present_before_entering() -> None:
    person = _person({"type": "stand", "duration_s": 1.0}, enter_s=2.0)
    assert person.capsules_at(1.0) == []
    assert len(person.capsules_at(2.5)) == 10


def test_a_reach_to_a_robot_link_needs_no_robot_section(tmp_path: Path) -> None:
    """Without [robot] the robot still runs (the default routine, or the planner's in a
    run): the scenario loads though another person's path is checked against the
    reacher's, and the hand lands on the link's surface."""
    from flexfence.config import CellConfig
    from flexfence.geometry.capsules import min_capsule_distance
    from flexfence.sim.scenario import load_scenario_file
    from flexfence.sim.world import SimWorld

    path = tmp_path / "reach.toml"
    path.write_text(
        'name = "reach"\nduration_s = 3.0\n\n'
        '[[people]]\nname = "op"\nstart_m = [1.3, 0.45]\n\n'
        '[[people.actions]]\ntype = "reach"\ntarget_robot_link = "wrist"\nhold_s = 1.0\n\n'
        '[[people]]\nname = "other"\nstart_m = [2.5, -1.0]\n\n'
        '[[people.actions]]\ntype = "walk"\nto_m = [2.5, 1.0]\n'
    )
    spec = load_scenario_file(path)
    world = SimWorld(spec, CellConfig(), seed=0)
    gaps = []
    for t in np.arange(0.0, 2.5, 0.1):
        truth = world.truth_at(float(t))
        wrist = [c for c in truth.robot if c.name == "wrist"]
        gaps.append(min_capsule_distance(wrist, truth.people["op"]))
    assert min(gaps) <= 0.0 < gaps[0]  # the hand touches the wrist, from a distance

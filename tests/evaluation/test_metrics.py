"""Run metrics on hand-built step sequences whose answers are known by construction."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from evaluation.stand_in import (
    CAMERA,
    GO,
    INTERFACE_KEYS,
    PERIOD_S,
    STOP,
    Script,
    StandInResult,
    StandInStep,
)
from flexfence.evaluation.metrics import (
    LATCH_WINDOW_FRAMES,
    SeparationModel,
    WorkGoals,
    compute_metrics,
    count_goals,
)
from flexfence.geometry.capsules import Capsule
from flexfence.sim.world import PlacedBox


def test_contacts_count_runs_of_contact_frames_while_the_robot_moves() -> None:
    script = Script()
    for d in (1.0, 0.5, -0.01, -0.02, 0.3, -0.001, 1.0):
        script.add({"p": d})
    metrics = compute_metrics(script.steps)
    assert metrics.contacts == 2
    assert metrics.contact_time_s == pytest.approx(3 * PERIOD_S)
    assert metrics.min_separation_m == pytest.approx(-0.02)
    assert metrics.seconds_simulated == pytest.approx(7 * PERIOD_S)


def test_contact_with_a_stopped_robot_is_not_a_moving_contact_and_counts_frames_to_latch() -> None:
    script = Script()
    script.add({"p": 0.4}, moving=True)
    script.add({"p": 0.2}, moving=False)
    script.add({"p": -0.01}, moving=False)  # contact, robot stopped
    script.add({"p": -0.01}, moving=False)
    script.add({"p": -0.01}, moving=False, latched=True)  # two frames later
    script.add({"p": 0.3}, moving=False, latched=True)
    script.add({"p": -0.01}, moving=False, latched=True)  # second contact: already latched
    metrics = compute_metrics(script.steps)
    assert metrics.contacts == 0
    assert metrics.contact_time_s == 0.0
    assert metrics.collision_latch_frames == (2, 0)
    assert metrics.latches == 1
    assert metrics.latches_without_contact == 0
    # the contact frames had the robot stopped: only the first frame counts for separation
    assert metrics.min_separation_m == pytest.approx(0.4)


def test_a_contact_that_never_latches_is_reported_as_none() -> None:
    script = Script().add({"p": 0.5}, moving=False).add({"p": -0.05}, moving=False)
    script.add({"p": 0.5}, moving=False)
    assert compute_metrics(script.steps).collision_latch_frames == (None,)


def test_latch_frames_count_from_when_the_camera_sees_the_touch() -> None:
    script = Script().add({"p": 0.5}, moving=False)
    script.add({"p": -0.01}, moving=False, seen=False)  # beneath the arm: hidden
    script.add({"p": -0.02}, moving=False, seen=False)
    script.add({"p": -0.03}, moving=False)  # comes into view
    script.add({"p": -0.03}, moving=False, latched=True)
    script.add({"p": 0.5}, moving=False, latched=True)
    metrics = compute_metrics(script.steps)
    assert metrics.collision_latch_frames == (3,)
    assert metrics.seen_latch_frames == (1,)
    assert metrics.hidden_contacts == 0


def test_a_contact_the_camera_never_sees_is_hidden_not_a_seen_latch() -> None:
    script = Script().add({"p": 0.5}, moving=False)
    script.add({"p": -0.01}, moving=False, seen=False)
    script.add({"p": 0.5}, moving=False)
    script.add({"p": -0.01}, moving=False, latched=True)  # seen, latched at once
    metrics = compute_metrics(script.steps)
    assert metrics.collision_latch_frames == (2, 0)  # the hidden one latched with the next
    assert metrics.seen_latch_frames == (0,)
    assert metrics.hidden_contacts == 1


def test_latch_without_a_contact_in_its_window_is_counted() -> None:
    script = Script()
    script.add({"p": -0.01}, moving=False)  # a contact, then a long gap
    for _ in range(LATCH_WINDOW_FRAMES):
        script.add({"p": 0.5}, moving=False)
    script.add({"p": 0.5}, moving=False, latched=True)  # contact 6 frames back: unexplained
    script.add({"p": 0.5}, moving=False, latched=False)
    for _ in range(LATCH_WINDOW_FRAMES - 1):
        script.add({"p": 0.5}, moving=False)
    script.add({"p": 0.5}, moving=False, latched=True)  # nothing at all: unexplained
    metrics = compute_metrics(script.steps)
    assert metrics.latches == 2
    assert metrics.latches_without_contact == 2

    explained = Script().add({"p": 0.5}, moving=False).add({"p": -0.01}, moving=False)
    for _ in range(LATCH_WINDOW_FRAMES - 1):
        explained.add({"p": 0.5}, moving=False)
    explained.add({"p": 0.5}, moving=False, latched=True)  # contact 5 frames back: explained
    assert compute_metrics(explained.steps).latches_without_contact == 0


def test_a_box_touch_explains_a_latch_and_counts_as_object_contact_when_moving() -> None:
    box = PlacedBox(np.array([0.2, 0.0, 0.5]), (0.1, 0.1, 0.1), 0.0)  # 0.1 m face overlaps
    script = Script().add(objects={"b": box}, moving=True)
    script.add(objects={"b": box}, moving=False, latched=True)
    metrics = compute_metrics(script.steps)
    assert metrics.object_contacts == 1
    assert metrics.contacts == 0
    assert metrics.latches_without_contact == 0


def test_protective_stops_hold_through_frames_without_a_command() -> None:
    script = Script()
    for command in (GO, STOP, None, GO, None, STOP, STOP):
        script.add({"p": 1.0}, command=command)
    metrics = compute_metrics(script.steps)
    assert metrics.protective_stops == 2
    assert metrics.time_stopped_s == pytest.approx(4 * PERIOD_S)
    assert metrics.false_stops == 0


def test_false_stops_are_stops_that_start_in_an_empty_cell() -> None:
    script = Script()
    script.add({"p": None}, command=STOP)  # the person has not entered yet: empty cell
    script.add({"p": None}, command=GO)
    script.add({"p": 1.0}, command=STOP)  # someone is there: not false
    script.add({"p": None}, command=GO)
    script.add({}, command=STOP)  # nobody at all: false
    box = PlacedBox(np.array([2.0, 0.0, 0.1]), (0.1, 0.1, 0.1), 0.0)
    script.add({}, command=GO)
    script.add({}, command=STOP, objects={"b": box})  # a box is in the cell: not false
    metrics = compute_metrics(script.steps)
    assert metrics.protective_stops == 4
    assert metrics.false_stops == 2


def test_goals_per_minute_and_relative_to_the_empty_cell() -> None:
    script = Script()
    for i in range(60):  # 6 s, 3 goals
        script.add({}, goals=i // 20 + (1 if i == 59 else 0))
    metrics = compute_metrics(script.steps, baseline_progress_per_min=60.0)
    assert metrics.goals_reached == 3
    assert metrics.goals_per_min == pytest.approx(30.0)
    assert metrics.progress_goals == 3.0  # no waypoints: no fraction of a leg
    assert metrics.goals_per_min_relative == pytest.approx(0.5)
    assert compute_metrics(script.steps).goals_per_min_relative is None


def _tcp_at(step: StandInStep, xyz: tuple[float, float, float]) -> StandInStep:
    T = np.eye(4)
    T[:3, 3] = xyz
    return replace(step, robot_truth=replace(step.robot_truth, T_base_tcp=T))


def test_goals_are_counted_on_the_true_tcp_with_the_fraction_of_the_leg() -> None:
    goals = WorkGoals(np.array([[1.0, 0.0, 0.5], [1.0, 1.0, 0.5]]), tolerance_m=0.05)
    track = [(0.0, 0.0, 0.5), (0.6, 0.0, 0.5), (0.97, 0.0, 0.5), (1.0, 0.5, 0.5)]
    track += [(1.0, 0.98, 0.5), (1.02, 0.0, 0.5), (1.0, 0.6, 0.5)]  # 3 goals, 60 % of leg 4
    script = Script()
    for _ in track:
        script.add({}, goals=7)  # the runner's own count is kept beside
    steps = [_tcp_at(s, xyz) for s, xyz in zip(script.steps, track, strict=True)]
    metrics = compute_metrics(steps, goals=goals, baseline_progress_per_min=3.4 * 60 / 0.7)
    assert metrics.goals_reached == 3
    assert metrics.runner_goals_reached == 7
    assert metrics.progress_goals == pytest.approx(3.6)
    assert metrics.goals_per_min == pytest.approx(3 / 0.7 * 60)
    assert metrics.progress_per_min == pytest.approx(3.6 / 0.7 * 60)
    assert metrics.goals_per_min_relative == pytest.approx(3.6 / 3.4)


def test_the_first_leg_starts_where_the_tcp_starts() -> None:
    goals = WorkGoals(np.array([[1.0, 0.0, 0.0]]))
    assert count_goals([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]], goals) == (0, 0.25)
    assert count_goals([[2.0, 0.0, 0.0], [1.5, 0.0, 0.0]], goals) == (0, 0.5)


def test_work_goals_are_checked() -> None:
    with pytest.raises(ValueError, match="shape"):
        WorkGoals(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="positive"):
        WorkGoals(np.zeros((1, 3)), tolerance_m=0.0)


def test_separation_is_judged_against_the_required_one_of_that_frame() -> None:
    model = SeparationModel()
    script = Script()
    script.add({"p": 0.5, "q": 3.0}, speed_m_s=0.25, processing_ms=10.0)
    script.add({"p": 0.5, "q": None}, speed_m_s=0.25, processing_ms=10.0)  # q has left
    script.add({"p": 0.1, "q": None}, moving=False)  # closer, but the robot stands
    metrics = compute_metrics(script.steps, separation=model, keep_trace=True)
    p, q = metrics.people
    assert (p.name, q.name) == ("p", "q")
    # the person does not move, so the human speed is the standard's 1.6 m/s
    required = model.required_m(0.25, 0.0)
    assert p.min_separation_m == pytest.approx(0.5)
    assert p.t_min_s == pytest.approx(0.0)  # the first of the two closest frames
    assert p.required_at_min_m == pytest.approx(required)
    assert p.min_margin_m == pytest.approx(0.5 - required)
    assert p.frames_below_required == 2
    assert q.min_separation_m == pytest.approx(3.0)
    assert metrics.min_separation_m == pytest.approx(0.5)
    assert metrics.min_margin_m == pytest.approx(0.5 - required)
    assert metrics.trace is not None
    np.testing.assert_allclose(metrics.trace.separation_m, [0.5, 0.5, 0.1])
    assert list(metrics.trace.moving) == [True, True, False]


def test_the_wall_time_a_frame_took_does_not_change_the_figures() -> None:
    def run(processing_ms: float) -> dict[str, object]:
        script = Script().add({"p": 0.5}, processing_ms=processing_ms)
        script.add({"p": 0.4}, processing_ms=2 * processing_ms)
        return compute_metrics(script.steps).as_json()

    assert run(3.0) == run(30.0) == run(math.nan)


def test_a_fast_person_raises_the_required_separation() -> None:
    # 0.3 m closer per 0.1 s frame: the person moves at 3 m/s, above the standard's 1.6
    script = Script().add({"p": 1.3}).add({"p": 1.0})
    person = compute_metrics(script.steps).people[0]
    assert person.required_at_min_m == pytest.approx(SeparationModel().required_m(0.0, 3.0))


def test_the_approach_speed_is_the_torsos_or_a_hands_not_a_foots() -> None:
    def body(x: float, foot_x: float, hand_x: float) -> list[Capsule]:
        return [
            Capsule(np.array([x, 0, 0.9]), np.array([x, 0, 1.4]), 0.15, "p/torso"),
            Capsule(np.array([x, 0, 0.5]), np.array([foot_x, 0, 0.1]), 0.06, "p/shin_left"),
            Capsule(np.array([x, 0, 1.1]), np.array([hand_x, 0, 1.1]), 0.05, "p/forearm_right"),
        ]

    def required(second: list[Capsule]) -> float | None:
        script = Script().add({"p": 1.0}).add({"p": 1.0})
        script.steps[0].truth.people["p"] = body(2.0, 2.0, 1.7)
        script.steps[1].truth.people["p"] = second
        return compute_metrics(script.steps).people[0].required_at_min_m

    model = SeparationModel()
    # the foot swings 0.5 m in a frame (5 m/s): the standard's 1.6 m/s stands
    assert required(body(2.0, 1.5, 1.7)) == pytest.approx(model.required_m(0.0, 1.6))
    # the hand comes 0.2 m closer in a frame: 2 m/s
    assert required(body(2.0, 2.0, 1.5)) == pytest.approx(model.required_m(0.0, 2.0))
    # the whole body 0.25 m: 2.5 m/s
    assert required(body(1.75, 1.75, 1.45)) == pytest.approx(model.required_m(0.0, 2.5))


def test_the_robot_speed_is_the_fastest_point_of_the_arm_from_the_truth() -> None:
    script = Script().add({"p": 1.0}).add({"p": 1.0})
    moved = script.steps[1].truth.robot[0]
    shifted = Capsule(moved.a_m, moved.b_m + np.array([0.05, 0.0, 0.0]), moved.radius_m)
    script.steps[1].truth.robot[0] = shifted  # the arm's tip moved 5 cm in 0.1 s: 0.5 m/s
    metrics = compute_metrics(script.steps, keep_trace=True)
    assert metrics.trace is not None
    assert metrics.trace.robot_speed_m_s[1] == pytest.approx(0.5)


def _labels_and_regions() -> tuple[np.ndarray, np.ndarray]:
    labels = np.ones((20, 20), np.int16)
    labels[0:6, 0:10] = 10  # person 0: 60 px, visible
    labels[10:14, 0:10] = 11  # person 1: 40 px, below the 50 px of "visible"
    regions = np.zeros((20, 20), np.int32)
    return labels, regions


def test_perception_quality_counts_visible_found_and_phantom() -> None:
    labels, regions = _labels_and_regions()
    found = regions.copy()
    found[0:1, 0:6] = 1  # covers 6 px = 10 % of person 0
    missed = regions.copy()
    missed[0:1, 0:5] = 1  # 5 px: below 10 %
    phantom = regions.copy()
    phantom[15:20, 15:20] = 2  # on the background only
    half = regions.copy()
    half[5:7, 0:10] = 3  # 20 px, 10 of them on person 0: something is behind it
    script = Script()
    for regs, objects in ((found, (1,)), (missed, (1,)), (phantom, (2,)), (half, (3,))):
        script.add(
            {"a": 1.0, "b": 1.0},
            labels=labels,
            result=StandInResult(CAMERA, regs, objects),
        )
    script.add({"a": 1.0}, labels=labels, result=None)  # a dropped frame: not judged
    metrics = compute_metrics(script.steps)
    assert metrics.person_frames == 4
    assert metrics.person_frames_detected == 2  # frames 1 and 4
    assert metrics.phantom_region_frames == 1
    assert metrics.dropped_frames == 1


def test_the_robot_region_is_not_an_object() -> None:
    labels, regions = _labels_and_regions()
    regions[15:20, 15:20] = 5  # a region on the background, but not an object region
    script = Script().add({}, labels=labels, result=StandInResult(CAMERA, regions, ()))
    assert compute_metrics(script.steps).phantom_region_frames == 0


def test_labels_of_another_shape_are_refused() -> None:
    labels, _ = _labels_and_regions()
    result = StandInResult(CAMERA, np.zeros((10, 10), np.int32), ())
    with pytest.raises(ValueError, match="differ"):
        compute_metrics(Script().add({}, labels=labels, result=result).steps)


def test_steps_must_be_in_time_order_and_not_empty() -> None:
    with pytest.raises(ValueError, match="at least one"):
        compute_metrics([])
    script = Script().add({}).add({})
    with pytest.raises(ValueError, match="increasing"):
        compute_metrics([script.steps[1], script.steps[0]])


def test_json_has_the_interface_keys_and_is_plain_data() -> None:
    import json

    metrics = compute_metrics(Script().add({"p": 1.0}).add({"p": -0.1}).steps)
    data = json.loads(json.dumps(metrics.as_json()))
    assert set(INTERFACE_KEYS) <= set(data), set(INTERFACE_KEYS) - set(data)
    assert data["contacts"] == 1
    assert isinstance(data["collision_latch_frames"], list)

"""Safety and productivity figures of one lock-step run, from the simulated cell's truth.

:func:`compute_metrics` reads a sequence of lock-step steps (one per camera
frame, :class:`flexfence.runtime.lockstep.LockstepStep`) and returns one frozen
:class:`RunMetrics`. Everything safety-related is judged on the *ground truth*
of the simulated world (``step.truth``, ``step.robot_truth``), never on what
perception believed; perception is judged against the truth label images.
docs/evaluation.md defines every figure exactly; the definitions are repeated
on the fields of :class:`RunMetrics`.

The protective separation a moment required is the ISO/TS 15066 form
(:class:`SeparationModel`), evaluated with the robot's and the person's true
speeds at that moment and the run's own reaction time.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.evaluation.distances import distances_to_groups, touches_box
from flexfence.geometry.capsules import Capsule
from flexfence.planning.command import Command
from flexfence.robot.state import RobotState
from flexfence.sim.scene import LABEL_OBJECT_FIRST, LABEL_PERSON_FIRST
from flexfence.sim.world import GroundTruth

FloatArray = NDArray[np.float64]

PERSON_VISIBLE_MIN_PX = 50
"""A person counts as visible in a frame from this many truth-label pixels on."""
FOUND_MIN_FRACTION = 0.1
"""A visible person is found when object regions cover this fraction of their pixels."""
PHANTOM_MAX_FRACTION = 0.1
"""An object region is a phantom when fewer than this fraction of its pixels show a
person or an object in the truth labels."""
LATCH_WINDOW_FRAMES = 5
"""A latch is explained by a contact in its own frame or in this many frames before."""


# --- what a step must offer (the real LockstepStep has these and more) ----------------


class RegionsView(Protocol):
    """The parts of a ``PerceptionResult`` the metrics read."""

    @property
    def camera_id(self) -> str: ...
    @property
    def regions(self) -> NDArray[np.int32]: ...
    @property
    def object_regions(self) -> tuple[int, ...]: ...


class StepView(Protocol):
    """The parts of a ``LockstepStep`` the metrics read (the lock-step runner).

    ``result`` is None for a dropped frame; ``command`` None means the planner gave
    nothing this frame, so the previous command stays in force.
    """

    @property
    def t_s(self) -> float: ...
    @property
    def result(self) -> RegionsView | None: ...
    @property
    def command(self) -> Command | None: ...
    @property
    def truth(self) -> GroundTruth: ...
    @property
    def robot_truth(self) -> RobotState: ...
    @property
    def goals_reached(self) -> int: ...
    @property
    def latched(self) -> bool: ...


# --- the required separation -------------------------------------------------------------


@dataclass(frozen=True)
class SeparationModel:
    """Protective separation distance of ISO/TS 15066 (5.5.4.2.3), as the metrics use it.

    ``S_p = v_h (T_r + T_s) + v_r T_r + B_s + C + Z``, with ``T_r`` the reaction
    time: the wait for the next capture (one camera period, thesis 6.3), the frame's
    delivery and processing as the lock-step run models them, and the controller's stop
    reaction (thesis 6.3) -- fixed figures, never the wall time a run happened to take,
    so that the figures are deterministic; ``T_s`` the robot's stopping time,
    ``B_s = v_r T_s / 2`` its braking distance (a linear ramp down), ``v_r`` the fastest
    point of the robot arm and ``v_h`` the person's speed: the faster of their torso's
    centre and their hands, but at least ``human_speed_m_s`` (EN ISO 13855 walking speed).

    Attributes
    ----------
    human_speed_m_s: lowest human approach speed assumed, m/s (EN ISO 13855: 1.6).
    camera_period_s: the wait for the next capture, s (thesis 6.3: 100 ms at 10 fps).
    delivery_s: capture to frame available, s (the simulated camera's default latency,
        one frame period).
    processing_s: frame available to command sent, s (the lock-step model's default, 0).
    controller_reaction_s: controller reaction to a stop, s (thesis 6.3: 20 ms).
    stop_time_s: the robot's stopping time, s (the simulated controller's 0.30 s).
    intrusion_m: C, intrusion distance, m (thesis 6.2.2: 8 (d - 14 mm) = 48 mm).
    uncertainty_m: Z_d + Z_r, position uncertainty of sensor and robot, m.

    With T_r = 0.1 + 0.1 + 0 + 0.02 s: 1.6 * 0.52 + 0.25 * 0.22 + 0.25 * 0.15 + 0.048 m:

    >>> model = SeparationModel()
    >>> round(model.reaction_s, 3), round(model.required_m(0.25, person_speed_m_s=1.0), 4)
    (0.22, 0.9725)
    """

    human_speed_m_s: float = 1.6
    camera_period_s: float = 0.1
    delivery_s: float = 0.1
    processing_s: float = 0.0
    controller_reaction_s: float = 0.02
    stop_time_s: float = 0.30
    intrusion_m: float = 0.048
    uncertainty_m: float = 0.0

    @property
    def reaction_s(self) -> float:
        """T_r, seconds."""
        return (
            self.camera_period_s + self.delivery_s + self.processing_s + self.controller_reaction_s
        )

    def required_m(self, robot_speed_m_s: float, person_speed_m_s: float) -> float:
        """S_p in metres for the given true speeds of robot and person (m/s)."""
        t_r = self.reaction_s
        v_h = max(self.human_speed_m_s, person_speed_m_s)
        braking_m = robot_speed_m_s * self.stop_time_s / 2.0
        return (
            v_h * (t_r + self.stop_time_s)
            + robot_speed_m_s * t_r
            + braking_m
            + self.intrusion_m
            + self.uncertainty_m
        )


# --- results --------------------------------------------------------------------------------


@dataclass(frozen=True)
class PersonSeparation:
    """How close one person came to the moving robot.

    Attributes
    ----------
    name: the person's scenario name.
    min_separation_m: smallest robot-to-person surface distance (m) in a frame with the
        robot moving (negative: contact); None if the robot never moved with them present.
    t_min_s: capture time of that frame (s), None with it.
    required_at_min_m: the protective separation that frame required (m), None with it.
    min_margin_m: smallest ``separation - required`` over the frames with the robot moving
        (m; negative: closer than required), None if there were none.
    frames_below_required: frames with the robot moving and the person closer than required.
    """

    name: str
    min_separation_m: float | None
    t_min_s: float | None
    required_at_min_m: float | None
    min_margin_m: float | None
    frames_below_required: int


@dataclass(frozen=True)
class RunTrace:
    """Per-frame series of a run, for plots: all float64 (N,) unless said.

    ``separation_m`` is the smallest robot-to-person distance (NaN: nobody present),
    ``required_m`` the protective separation against that person (NaN likewise),
    ``robot_speed_m_s`` the arm's fastest point, ``moving`` / ``stop`` bool (N,).
    """

    t_s: FloatArray
    separation_m: FloatArray
    required_m: FloatArray
    robot_speed_m_s: FloatArray
    moving: NDArray[np.bool_]
    stop: NDArray[np.bool_]


@dataclass(frozen=True)
class RunMetrics:
    """Figures of one run (docs/evaluation.md).

    Attributes
    ----------
    frames: steps in the run; dropped_frames: of them without a frame.
    seconds_simulated: simulated time covered, s (sum of the frames' durations; a frame
        lasts until the next capture, the last one as long as the one before).
    contacts: contact events with the robot moving: maximal runs of consecutive frames in
        which the robot moves and touches (surface distance <= 0) any person.
    contact_time_s: total duration of the frames counted in ``contacts``, s.
    object_contacts: the same for the robot touching a box while it moves.
    min_separation_m: smallest robot-to-person distance while the robot moves, m (None:
        never anyone while moving); people: the same per person, with the required one.
    min_margin_m: smallest ``separation - required separation`` while moving, m (None idem).
    collision_latch_frames: for every contact with a stopped robot (a run of contact frames
        whose first frame has the robot not moving), the frames from its first frame until the
        fence holds the robot: the contact latch, or a stop command in force (a person at the
        stopped robot keeps it stopped, docs/planning.md); 0: held in the same frame, None:
        never held.
    seen_latch_frames: for the same contacts, the frames from the first frame in which the
        camera sees the touch (``truth.contact_seen``: a person surface point within
        ``SEEN_CONTACT_M`` of the robot in view) until the first latched one (0 when
        latched by then; None: never latched); contacts the camera never sees are left
        out and counted in hidden_contacts.
    hidden_contacts: contacts with a stopped robot that the camera never sees (a hand
        beneath the arm): no camera can flag them; the robot's shadow keeps it stopped.
    latches: times the contact latch engaged; latches_without_contact: of them with no true
        contact (person or box) in that frame or the ``LATCH_WINDOW_FRAMES`` before.
    protective_stops: times a stop command came into force (a frame without a command keeps
        the previous one); time_stopped_s: total duration of frames under a stop command, s.
    false_stops: protective stops that came into force with nobody and no object in the cell.
    goals_reached: goals of the work routine the true TCP passed (:func:`count_goals`; without
        the routine's goals, the runner's count); goals_per_min: per simulated minute.
    runner_goals_reached: the runner's own count (``step.goals_reached`` of the last step).
    progress_goals: goals reached plus the fraction (0..1) of the leg under way at the end, so
        that a short run still measures its work; progress_per_min: per simulated minute.
    goals_per_min_relative: ``progress_per_min`` over the empty-cell run's (None without it).
    oracle_relative: ``progress_per_min`` over that of the oracle run of the same scenario
        (:mod:`flexfence.evaluation.oracle`: SSM on the true separation), None without it;
        JSON ``progress_relative_to_oracle``.
    person_frames: (frame, person) pairs with the person visible (at least
        ``PERSON_VISIBLE_MIN_PX`` truth-label pixels in the frame's camera);
        person_frames_detected: of them with object regions covering at least
        ``FOUND_MIN_FRACTION`` of the person's pixels.
    phantom_region_frames: frames with an object region of which fewer than
        ``PHANTOM_MAX_FRACTION`` of the pixels show a person or an object.
    """

    frames: int
    dropped_frames: int
    seconds_simulated: float
    contacts: int
    contact_time_s: float
    object_contacts: int
    min_separation_m: float | None
    min_margin_m: float | None
    people: tuple[PersonSeparation, ...]
    collision_latch_frames: tuple[int | None, ...]
    seen_latch_frames: tuple[int | None, ...]
    hidden_contacts: int
    latches: int
    latches_without_contact: int
    protective_stops: int
    time_stopped_s: float
    false_stops: int
    goals_reached: int
    goals_per_min: float
    runner_goals_reached: int
    progress_goals: float
    progress_per_min: float
    goals_per_min_relative: float | None
    person_frames: int
    person_frames_detected: int
    phantom_region_frames: int
    oracle_relative: float | None = None
    trace: RunTrace | None = field(default=None, compare=False, repr=False)

    def as_json(self) -> dict[str, object]:
        """A JSON-ready dict of every figure (no trace); None stays None (JSON null)."""
        return {
            "frames": self.frames,
            "dropped_frames": self.dropped_frames,
            "seconds_simulated": self.seconds_simulated,
            "contacts": self.contacts,
            "contact_time_s": self.contact_time_s,
            "object_contacts": self.object_contacts,
            "min_separation_m": self.min_separation_m,
            "min_margin_m": self.min_margin_m,
            "people": [
                {
                    "name": p.name,
                    "min_separation_m": p.min_separation_m,
                    "t_min_s": p.t_min_s,
                    "required_at_min_m": p.required_at_min_m,
                    "min_margin_m": p.min_margin_m,
                    "frames_below_required": p.frames_below_required,
                }
                for p in self.people
            ],
            "collision_latch_frames": list(self.collision_latch_frames),
            "seen_latch_frames": list(self.seen_latch_frames),
            "hidden_contacts": self.hidden_contacts,
            "latches": self.latches,
            "latches_without_contact": self.latches_without_contact,
            "protective_stops": self.protective_stops,
            "time_stopped_s": self.time_stopped_s,
            "false_stops": self.false_stops,
            "goals_reached": self.goals_reached,
            "goals_per_min": self.goals_per_min,
            "runner_goals_reached": self.runner_goals_reached,
            "progress_goals": self.progress_goals,
            "progress_per_min": self.progress_per_min,
            "goals_per_min_relative": self.goals_per_min_relative,
            "person_frames": self.person_frames,
            "person_frames_detected": self.person_frames_detected,
            "phantom_region_frames": self.phantom_region_frames,
            "progress_relative_to_oracle": self.oracle_relative,
        }


def _goals_passed(steps: Sequence[StepView], goals: WorkGoals | None) -> tuple[int, float]:
    """Goals the true TCP passed and the fraction of the leg under way (the runner's count
    without ``goals``)."""
    if goals is None:
        return int(steps[-1].goals_reached), 0.0
    tcp = np.array([s.robot_truth.T_base_tcp[:3, 3] for s in steps], dtype=float)
    return count_goals(tcp, goals)


def progress_per_min(steps: Sequence[StepView], goals: WorkGoals | None) -> float:
    """``progress_per_min`` of a run's steps alone (as :func:`compute_metrics` counts it), for
    runs whose results are no perception's (the oracle)."""
    steps = list(steps)
    if not steps:
        raise ValueError("a run needs at least one step")
    seconds = float(_durations_s([s.t_s for s in steps]).sum())
    passed, fraction = _goals_passed(steps, goals)
    return (passed + fraction) / seconds * 60.0 if seconds > 0 else 0.0


# --- geometry helpers ---------------------------------------------------------------------


def _endpoints(capsules: Sequence[Capsule]) -> FloatArray:
    """Segment end points of capsules, float64 (2k, 3), metres."""
    if not capsules:
        return np.zeros((0, 3))
    return np.array([p for c in capsules for p in (c.a_m, c.b_m)], dtype=float)


def _approach_points(capsules: Sequence[Capsule]) -> FloatArray:
    """The points whose speed is a person's approach speed, float64 (k, 3), metres.

    The torso's centre (the body's speed) and the hands (ends of the forearms: a reach);
    not the feet, whose swing and the snap of the gait into a stand are no approach.
    Capsules without those names (a person of another model): every end point.
    """
    points = [0.5 * (c.a_m + c.b_m) for c in capsules if c.name.endswith("torso")]
    points += [c.b_m for c in capsules if "forearm" in c.name]
    if not points:
        return _endpoints(capsules)
    return np.array(points, dtype=float)


def _fastest_point_m_s(now: FloatArray, before: FloatArray | None, dt_s: float) -> float:
    """Largest end-point speed between two poses of the same capsules, m/s (0 if unknown)."""
    if before is None or before.shape != now.shape or dt_s <= 0 or now.size == 0:
        return 0.0
    return float(np.max(np.linalg.norm(now - before, axis=1)) / dt_s)


# --- the computation --------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkGoals:
    """The planner's work routine as the metrics replay it on the truth (Thesis 4.4.1, eq. 8).

    ``positions_m`` float64 (K, 3): goal TCP positions, robot base frame, in routine order;
    the active goal is passed when the true TCP comes within ``tolerance_m`` of it.
    """

    positions_m: FloatArray
    tolerance_m: float = 0.05

    def __post_init__(self) -> None:
        p = np.asarray(self.positions_m, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ValueError(f"positions_m must have shape (K, 3), K >= 1; got {p.shape}")
        object.__setattr__(self, "positions_m", p)
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {self.tolerance_m}")


def count_goals(tcp_m: ArrayLike, goals: WorkGoals) -> tuple[int, float]:
    """Goals passed along a TCP track, and the fraction (0..1) of the leg then under way.

    ``tcp_m`` float (N, 3): the true TCP positions, one per step, in time order. The
    routine starts at goal 0; it advances past every goal the TCP is within the
    tolerance of (at most one cycle per step, as the planner's routine does). The leg
    under way at the end runs from the last goal passed (from the first TCP position
    before any) to the active goal; the TCP is projected onto it.

    >>> goals = WorkGoals(np.array([[1.0, 0, 0], [1.0, 1.0, 0]]), 0.05)
    >>> track = [[0.0, 0, 0], [0.5, 0, 0], [0.99, 0, 0], [1.0, 0.25, 0]]
    >>> count_goals(track, goals)
    (1, 0.25)
    """
    track = np.asarray(tcp_m, dtype=float).reshape(-1, 3)
    if len(track) == 0:
        return 0, 0.0
    positions = goals.positions_m
    k = len(positions)
    index = passed = 0
    leg_start = track[0]
    for p in track:
        for _ in range(k):
            if float(np.linalg.norm(p - positions[index])) >= goals.tolerance_m:
                break
            leg_start = positions[index]
            index = (index + 1) % k
            passed += 1
    leg = positions[index] - leg_start
    length2 = float(leg @ leg)
    if length2 <= 1e-18:
        return passed, 0.0
    along = float((track[-1] - leg_start) @ leg) / length2
    return passed, float(np.clip(along, 0.0, 1.0))


def _durations_s(times_s: Sequence[float]) -> FloatArray:
    """How long each frame lasts: until the next capture; the last as long as the one before."""
    t = np.asarray(times_s, dtype=float)
    if t.size == 0:
        return np.zeros(0)
    if t.size == 1:
        return np.zeros(1)
    dt = np.diff(t)
    return np.append(dt, dt[-1])


def _runs(flags: Sequence[bool]) -> list[tuple[int, int]]:
    """Maximal runs of True as ``(first, last_exclusive)`` index pairs.

    >>> _runs([False, True, True, False, True])
    [(1, 3), (4, 5)]
    """
    runs: list[tuple[int, int]] = []
    start: int | None = None
    for i, flag in enumerate(flags):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            runs.append((start, i))
            start = None
    if start is not None:
        runs.append((start, len(flags)))
    return runs


def _rising(flags: Sequence[bool]) -> list[int]:
    """Indices where a flag becomes True (index 0 counts if it starts True)."""
    return [i for i, flag in enumerate(flags) if flag and (i == 0 or not flags[i - 1])]


def _perception_counts(result: RegionsView, labels: NDArray[np.int16]) -> tuple[int, int, bool]:
    """(visible people, found people, has a phantom region) of one frame."""
    if labels.shape != result.regions.shape:
        raise ValueError(
            f"truth labels {labels.shape} and perceived regions {result.regions.shape} differ"
        )
    objects = np.isin(result.regions, np.asarray(result.object_regions, dtype=np.int32))
    person_ids, counts = np.unique(labels[labels >= LABEL_PERSON_FIRST], return_counts=True)
    visible = found = 0
    for label, count in zip(person_ids.tolist(), counts.tolist(), strict=True):
        if label >= LABEL_OBJECT_FIRST or count < PERSON_VISIBLE_MIN_PX:
            continue
        visible += 1
        covered = int(np.count_nonzero(objects & (labels == label)))
        found += int(covered >= FOUND_MIN_FRACTION * count)
    phantom = False
    for region in result.object_regions:
        pixels = result.regions == region
        size = int(np.count_nonzero(pixels))
        behind = int(np.count_nonzero(labels[pixels] >= LABEL_PERSON_FIRST))
        if size and behind < PHANTOM_MAX_FRACTION * size:
            phantom = True
            break
    return visible, found, phantom


def compute_metrics(
    steps: Iterable[StepView],
    *,
    baseline_progress_per_min: float | None = None,
    goals: WorkGoals | None = None,
    separation: SeparationModel | None = None,
    keep_trace: bool = False,
) -> RunMetrics:
    """Every figure of :class:`RunMetrics` from one run's steps, in capture order.

    Parameters
    ----------
    steps:
        The run's lock-step steps (``LockstepStep``, or anything with its fields).
    baseline_progress_per_min:
        ``progress_per_min`` of the empty-cell run of the same robot program and length;
        fills ``goals_per_min_relative``.
    goals:
        The planner's work routine: goals are counted on the true TCP (:func:`count_goals`).
        Without it, ``goals_reached`` is the runner's count and ``progress_goals`` equals it.
    separation:
        The protective-separation model; the defaults of :class:`SeparationModel`.
    keep_trace:
        Also keep the per-frame :class:`RunTrace` (for plots).
    """
    model = SeparationModel() if separation is None else separation
    steps = list(steps)
    n = len(steps)
    if n == 0:
        raise ValueError("a run needs at least one step")
    times = [s.t_s for s in steps]
    if any(b <= a for a, b in itertools.pairwise(times)):
        raise ValueError("steps must be in strictly increasing capture time")
    dt = _durations_s(times)

    moving = [bool(s.robot_truth.moving) for s in steps]
    names: list[str] = []
    for s in steps:
        names.extend(name for name in s.truth.people if name not in names)

    person_d: list[dict[str, float]] = []
    person_v: list[dict[str, float]] = []
    robot_v = np.zeros(n)
    box_contact = [False] * n
    empty = [False] * n
    stop_in_force = [False] * n
    stop = False
    prev_robot: FloatArray | None = None
    prev_people: dict[str, FloatArray] = {}
    visible_total = found_total = phantom_frames = dropped = 0
    for i, s in enumerate(steps):
        truth = s.truth
        gap = dt[i - 1] if i > 0 else 0.0
        robot_pts = _endpoints(truth.robot)
        robot_v[i] = max(
            s.robot_truth.tcp_speed_m_s, _fastest_point_m_s(robot_pts, prev_robot, gap)
        )
        prev_robot = robot_pts
        present = {name: caps for name, caps in truth.people.items() if caps}
        # = truth.min_distance_robot_person(), vectorised (evaluation.distances)
        person_d.append(distances_to_groups(truth.robot, present))
        speeds: dict[str, float] = {}
        now_people: dict[str, FloatArray] = {}
        for name, caps in present.items():
            pts = _approach_points(caps)
            speeds[name] = _fastest_point_m_s(pts, prev_people.get(name), gap)
            now_people[name] = pts
        person_v.append(speeds)
        prev_people = now_people
        box_contact[i] = any(touches_box(truth.robot, box) for box in truth.objects.values())
        empty[i] = not present and not truth.objects
        if s.command is not None:
            stop = bool(s.command.stop)
        stop_in_force[i] = stop
        if s.result is None:
            dropped += 1
        else:
            labels = truth.labels.get(s.result.camera_id)
            if labels is not None:
                visible, found, phantom = _perception_counts(s.result, labels)
                visible_total += visible
                found_total += found
                phantom_frames += int(phantom)

    person_contact = [any(d <= 0.0 for d in ds.values()) for ds in person_d]

    # contacts with the robot moving
    moving_contact = [c and m for c, m in zip(person_contact, moving, strict=True)]
    contact_runs = _runs(moving_contact)
    contact_time = float(sum(dt[i] for i, flag in enumerate(moving_contact) if flag))
    object_runs = _runs([c and m for c, m in zip(box_contact, moving, strict=True)])

    # contacts with the robot stopped: frames until the latch
    latched = [bool(s.latched) for s in steps]
    seen = [any(s.truth.contact_seen.values()) for s in steps]
    latch_frames: list[int | None] = []
    seen_latch_frames: list[int | None] = []
    hidden = 0
    for first, end in _runs(person_contact):
        if moving[first]:
            continue
        later = [j for j in range(first, n) if latched[j] or stop_in_force[j]]
        latch_frames.append(later[0] - first if later else None)
        in_view = [j for j in range(first, end) if seen[j]]
        if not in_view:
            hidden += 1
            continue
        seen_latch_frames.append(max(0, later[0] - in_view[0]) if later else None)

    any_contact = [p or b for p, b in zip(person_contact, box_contact, strict=True)]
    latch_starts = _rising(latched)
    unexplained = sum(
        1 for i in latch_starts if not any(any_contact[max(0, i - LATCH_WINDOW_FRAMES) : i + 1])
    )

    stop_starts = _rising(stop_in_force)
    time_stopped = float(sum(dt[i] for i, flag in enumerate(stop_in_force) if flag))

    # separation against the required one, per person, while moving
    separation_trace = np.full(n, np.nan)
    required_trace = np.full(n, np.nan)
    people: list[PersonSeparation] = []
    for name in names:
        best: tuple[float, float, float] | None = None  # (distance, t, required)
        margin: float | None = None
        below = 0
        for i, s in enumerate(steps):
            d = person_d[i].get(name)
            if d is None:
                continue
            req = model.required_m(robot_v[i], person_v[i].get(name, 0.0))
            if math.isnan(separation_trace[i]) or d < separation_trace[i]:
                separation_trace[i], required_trace[i] = d, req
            if not moving[i]:
                continue
            if best is None or d < best[0]:
                best = (float(d), float(s.t_s), float(req))
            margin = float(d - req) if margin is None else min(margin, float(d - req))
            below += int(d < req)
        people.append(
            PersonSeparation(
                name=name,
                min_separation_m=None if best is None else best[0],
                t_min_s=None if best is None else best[1],
                required_at_min_m=None if best is None else best[2],
                min_margin_m=margin,
                frames_below_required=below,
            )
        )
    separations = [p.min_separation_m for p in people if p.min_separation_m is not None]
    margins = [p.min_margin_m for p in people if p.min_margin_m is not None]

    seconds = float(dt.sum())
    runner_goals = int(steps[-1].goals_reached)
    passed, fraction = _goals_passed(steps, goals)
    goals_per_min = passed / seconds * 60.0 if seconds > 0 else 0.0
    progress = passed + fraction
    progress_per_min = progress / seconds * 60.0 if seconds > 0 else 0.0
    relative = None
    if baseline_progress_per_min is not None and baseline_progress_per_min > 0:
        relative = progress_per_min / baseline_progress_per_min

    trace = None
    if keep_trace:
        trace = RunTrace(
            t_s=np.asarray(times, dtype=float),
            separation_m=separation_trace,
            required_m=required_trace,
            robot_speed_m_s=robot_v,
            moving=np.asarray(moving, dtype=bool),
            stop=np.asarray(stop_in_force, dtype=bool),
        )

    return RunMetrics(
        frames=n,
        dropped_frames=dropped,
        seconds_simulated=seconds,
        contacts=len(contact_runs),
        contact_time_s=contact_time,
        object_contacts=len(object_runs),
        min_separation_m=min(separations) if separations else None,
        min_margin_m=min(margins) if margins else None,
        people=tuple(people),
        collision_latch_frames=tuple(latch_frames),
        seen_latch_frames=tuple(seen_latch_frames),
        hidden_contacts=hidden,
        latches=len(latch_starts),
        latches_without_contact=unexplained,
        protective_stops=len(stop_starts),
        time_stopped_s=time_stopped,
        false_stops=sum(1 for i in stop_starts if empty[i]),
        goals_reached=passed,
        goals_per_min=goals_per_min,
        runner_goals_reached=runner_goals,
        progress_goals=progress,
        progress_per_min=progress_per_min,
        goals_per_min_relative=relative,
        person_frames=visible_total,
        person_frames_detected=found_total,
        phantom_region_frames=phantom_frames,
        trace=trace,
    )

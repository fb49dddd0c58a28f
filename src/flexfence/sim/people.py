"""Articulated people that walk, run, stand, crouch, reach, pick up, set down,
wander and leave (docs/scenarios.md).

A person is ten capsules (torso, head, two-part arms and legs) posed from a
timeline of actions. Everything is a pure function of time (and, for a reach
to the robot, of the robot's capsules at that time), so a run is reproducible;
a ``wander`` is drawn once, when the timeline is planned, from the scenario's
seed. Dimensions follow standard anthropometric ratios of body height.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from flexfence.geometry.capsules import Capsule
from flexfence.sim.obstacles import FloorPlan, body_radius_m, closest_approach_m, heading_to
from flexfence.sim.scenario import (
    Crouch,
    Leave,
    PersonSpec,
    PickUp,
    Reach,
    SetDown,
    Stand,
    Walk,
    Wander,
)

STRIDE_M = 1.4  # distance of one full gait cycle at normal walking (1.2 m/s)
LEG_SWING_RAD = math.radians(25.0)
ARM_SWING_RAD = math.radians(20.0)
CROUCH_RAMP_S = 0.6  # time to go down (and again to come up)
CARRY_REACH_M = 0.42  # how far in front of the pelvis a carried box sits
SET_DOWN_AHEAD_M = CARRY_REACH_M + 0.05  # where a set-down box lands, ahead of the feet
PICK_UP_REACH_M = (0.25, 0.8)  # an object is picked up from this far (box centre to feet)
LEAVE_BEYOND_M = 0.8  # ``leave`` ends this far beyond the open front, then the person is gone
TURN_S = 0.5  # a person turns to a new heading over this time (smooth-step), while moving on
WANDER_TRIES = 200  # random targets tried per wander leg before the person pauses instead


def stride_m(speed_m_s: float) -> float:
    """Length of a gait cycle: 1.4 m at a walk; a run (over 1.6 m/s) takes longer strides."""
    return STRIDE_M * max(1.0, speed_m_s / 1.2)


@dataclass(frozen=True)
class _Segment:
    """One piece of the timeline, with the person's place when it starts.

    ``kind`` is the action type; a ``wander`` is expanded into ``walk`` and
    ``stand`` pieces. ``action_index`` is the index of the scenario action it
    comes from.
    """

    start_s: float
    end_s: float
    kind: str
    action: Walk | Stand | Crouch | Reach | SetDown | PickUp | Leave | Wander
    action_index: int
    from_xy: np.ndarray
    to_xy: np.ndarray
    heading_rad: float
    phase_before_rad: float  # gait phase when the segment starts
    stride_m: float = STRIDE_M
    turn_from_rad: float | None = None  # heading before: the person turns from it (TURN_S)

    def heading_at(self, elapsed_s: float) -> float:
        """Heading ``elapsed_s`` into the segment: a smooth turn over the first ``TURN_S``."""
        if self.turn_from_rad is None:
            return self.heading_rad
        turn = math.remainder(self.heading_rad - self.turn_from_rad, 2.0 * math.pi)
        span = min(TURN_S, max(self.end_s - self.start_s, 1e-9))
        x = min(max(elapsed_s / span, 0.0), 1.0)
        return self.turn_from_rad + turn * x * x * (3.0 - 2.0 * x)

    @property
    def moves(self) -> bool:
        return self.kind in ("walk", "leave")


@dataclass(frozen=True)
class PersonPose:
    """Where a person is at one instant: ground position, heading and posture."""

    xy_m: np.ndarray
    heading_rad: float
    gait_phase_rad: float
    walking: bool
    crouch_m: float
    hand_target_m: np.ndarray | None
    reach_fraction: float
    reach_arm: str
    present: bool


class Person:
    """A simulated person following a :class:`PersonSpec` timeline.

    Parameters
    ----------
    spec:
        The person and their actions.
    areas:
        Named floor rectangles ``name -> ((x0, y0), (x1, y1))`` for ``wander``.
    seed, index:
        The scenario's seed and this person's index: a ``wander`` draws its
        targets and pauses from them (same seed, same path).
    others:
        People already planned; a ``wander`` keeps clear of them.
    floor:
        Walls and obstacles a ``wander`` keeps clear of (default: the standard cell).
    objects:
        Floor positions ``name -> (x, y)`` of objects, for the heading of a ``pick_up``.

    >>> from flexfence.sim.scenario import PersonSpec
    >>> spec = PersonSpec(name="p", start_m=(2.0, 0.0), actions=[
    ...     {"type": "walk", "to_m": (2.0, 1.2), "speed_m_s": 1.2}])
    >>> person = Person(spec)
    >>> round(float(person.pose_at(0.5).xy_m[1]), 3)
    0.6
    >>> len(person.capsules_at(0.5))
    10
    """

    def __init__(
        self,
        spec: PersonSpec,
        areas: dict[str, tuple[tuple[float, float], tuple[float, float]]] | None = None,
        seed: int = 0,
        index: int = 0,
        others: Sequence[Person] = (),
        floor: FloorPlan | None = None,
        objects: dict[str, tuple[float, float]] | None = None,
    ) -> None:
        self.spec = spec
        self.radius_m = body_radius_m(spec.height_m)
        self.floor = FloorPlan.standard() if floor is None else floor
        self.segments: list[_Segment] = []
        self.exit_s: float | None = None  # end of a ``leave``: gone from then on
        objects = dict(objects or {})
        xy = np.asarray(spec.start_m, dtype=float)
        heading = self._initial_heading(spec, xy)
        t = spec.enter_s
        phase = 0.0
        for k, action in enumerate(spec.actions):
            if self.exit_s is not None:
                break  # nothing happens after leaving
            if isinstance(action, Wander):
                rng = np.random.default_rng([seed % 2**63, index, k])
                box = (areas or {}).get(action.area)
                if box is None:  # refused by the scenario checks; planned as standing still
                    box = ((float(xy[0]), float(xy[1])), (float(xy[0]), float(xy[1])))
                t, xy, heading, phase = self._wander(
                    action, k, box, rng, t, xy, heading, phase, others
                )
                continue
            kind = action.type
            before = heading
            to_xy = xy
            stride = STRIDE_M
            if isinstance(action, Walk | Leave):
                if isinstance(action, Walk):
                    to_xy = np.asarray(action.to_m, dtype=float)
                else:
                    to_xy = np.array([self.floor.layout.front_x_m + LEAVE_BEYOND_M, xy[1]])
                heading = heading_to(xy, to_xy, heading)
                duration = float(np.linalg.norm(to_xy - xy)) / action.speed_m_s
                stride = stride_m(action.speed_m_s)
            elif isinstance(action, Reach):
                duration = 2.0 * self._reach_out_s(action, xy, heading) + action.hold_s
            elif isinstance(action, PickUp):
                where = objects.get(action.object)
                if where is not None:
                    heading = heading_to(xy, np.asarray(where, dtype=float), heading)
                duration = action.duration_s
            else:
                duration = action.duration_s
            segment = _Segment(
                t, t + duration, kind, action, k, xy, to_xy, heading, phase, stride, before
            )
            self.segments.append(segment)
            if isinstance(action, SetDown):
                fwd = np.array([math.cos(heading), math.sin(heading)])
                ahead = xy + fwd * SET_DOWN_AHEAD_M
                objects[action.object] = (float(ahead[0]), float(ahead[1]))
            if segment.moves:
                phase += 2 * math.pi * float(np.linalg.norm(to_xy - xy)) / stride
            xy = to_xy
            t += duration
            if isinstance(action, Leave):
                self.exit_s = t
        self.end_s = t
        self._final = (xy, heading, phase)

    def _wander(
        self,
        action: Wander,
        k: int,
        box: tuple[tuple[float, float], tuple[float, float]],
        rng: np.random.Generator,
        t: float,
        xy: np.ndarray,
        heading: float,
        phase: float,
        others: Sequence[Person],
    ) -> tuple[float, np.ndarray, float, float]:
        """Expand a wander into walk and stand pieces; returns the state at its end."""
        end = t + action.duration_s
        r = self.radius_m
        lo = np.array(box[0], dtype=float) + r
        hi = np.array(box[1], dtype=float) - r
        stride = stride_m(action.speed_m_s)
        while end - t > 1e-9:
            target = None
            if np.all(lo < hi):
                for _ in range(WANDER_TRIES):
                    candidate = rng.uniform(lo, hi)
                    length = float(np.linalg.norm(candidate - xy))
                    if length < 0.3:
                        continue
                    leg_end = t + length / action.speed_m_s
                    if leg_end > end:  # the last leg stops where the time runs out
                        candidate = xy + (candidate - xy) * (end - t) / (leg_end - t)
                        leg_end = end
                    if self.floor.segment_problem(xy, candidate, r) is not None:
                        continue
                    if _meets_someone(others, t, leg_end, xy, candidate, r):
                        continue
                    target = candidate
                    break
            if target is None:  # no free target: pause a while and try again
                pause = min(max(action.max_pause_s, 0.5), end - t)
                self.segments.append(
                    _Segment(t, t + pause, "stand", action, k, xy, xy, heading, phase)
                )
                t += pause
                continue
            before = heading
            heading = heading_to(xy, target, heading)
            length = float(np.linalg.norm(target - xy))
            duration = length / action.speed_m_s
            self.segments.append(
                _Segment(
                    t, t + duration, "walk", action, k, xy, target, heading, phase, stride, before
                )
            )
            phase += 2 * math.pi * length / stride
            xy, t = target, t + duration
            pause = min(float(rng.uniform(0.0, action.max_pause_s)), end - t)
            if pause > 1e-9:
                self.segments.append(
                    _Segment(t, t + pause, "stand", action, k, xy, xy, heading, phase)
                )
                t += pause
        return end, xy, heading, phase

    def position_at(self, t_s: float) -> np.ndarray | None:
        """Ground position (2,) at ``t_s``, None when not in the cell (before entering or
        after leaving)."""
        if t_s < self.spec.enter_s or (self.exit_s is not None and t_s >= self.exit_s):
            return None
        # Where the feet are needs no robot: a reach to a robot link moves only the arm.
        for segment in self.segments:
            if segment.start_s <= t_s < segment.end_s:
                return self._segment_xy(segment, t_s)
        if not self.segments:
            return np.asarray(self.spec.start_m, dtype=float)
        return self._final[0]

    @staticmethod
    def _segment_xy(segment: _Segment, t_s: float) -> np.ndarray:
        """Ground position (2,) at ``t_s`` within ``segment``: linear from start to end."""
        duration = segment.end_s - segment.start_s
        fraction = (t_s - segment.start_s) / duration if duration > 0 else 1.0
        return segment.from_xy + (segment.to_xy - segment.from_xy) * fraction

    def breakpoints(self) -> list[float]:
        """Times where the ground motion may change direction or speed (sorted)."""
        times = {self.spec.enter_s, self.end_s}
        for segment in self.segments:
            times.update((segment.start_s, segment.end_s))
        return sorted(times)

    def _reach_out_s(self, action: Reach, xy: np.ndarray, heading: float) -> float:
        """Time for the hand to go out, so that it never moves faster than ``speed_m_s``.

        The hand moves on a straight line from its rest position; a target out of
        reach is projected onto the arm's sphere, which never lengthens the path.
        A target on the robot is not known in advance: the longest possible path,
        twice the arm's length, bounds it.
        """
        h = self.spec.height_m
        arm_length = (0.186 + 0.2) * h
        if action.target_m is None:
            return 2.0 * arm_length / action.speed_m_s
        pose = PersonPose(xy, heading, 0.0, False, 0.0, None, 0.0, action.arm, True)
        hand = next(
            c.b_m for c in self.capsules_for(pose) if c.name.endswith("forearm_" + action.arm)
        )
        travel = float(np.linalg.norm(np.asarray(action.target_m) - hand))
        return max(travel, 0.05) / action.speed_m_s

    @staticmethod
    def _initial_heading(spec: PersonSpec, xy: np.ndarray) -> float:
        if spec.heading_deg is not None:
            return math.radians(spec.heading_deg)
        for action in spec.actions:
            if isinstance(action, Walk):
                delta = np.asarray(action.to_m) - xy
                if np.linalg.norm(delta) > 1e-9:
                    return math.atan2(delta[1], delta[0])
            if isinstance(action, Leave):
                return 0.0
        return math.atan2(-xy[1], -xy[0])  # face the robot

    # --- timeline ---------------------------------------------------------------

    def handling(self, object_name: str) -> list[_Segment]:
        """The ``set_down`` and ``pick_up`` segments of ``object_name``, in time order."""
        return [
            s
            for s in self.segments
            if isinstance(s.action, SetDown | PickUp) and s.action.object == object_name
        ]

    def present_at(self, t_s: float) -> bool:
        """In the cell at ``t_s``: entered, and not yet gone out by a ``leave``."""
        return t_s >= self.spec.enter_s and (self.exit_s is None or t_s < self.exit_s)

    def pose_at(self, t_s: float, robot: list[Capsule] | None = None) -> PersonPose:
        """The pose at time ``t_s``; ``robot`` capsules are needed for reaches to the robot."""
        present = self.present_at(t_s)
        for segment in self.segments:
            if segment.start_s <= t_s < segment.end_s:
                return self._pose_in(segment, t_s, robot, present)
        xy, heading, phase = self._final
        if not self.segments or t_s < self.spec.enter_s:
            xy = np.asarray(self.spec.start_m, dtype=float)
            heading = self._initial_heading(self.spec, xy)
            phase = 0.0
        return PersonPose(xy, heading, phase, False, 0.0, None, 0.0, "right", present)

    def _pose_in(
        self, segment: _Segment, t_s: float, robot: list[Capsule] | None, present: bool
    ) -> PersonPose:
        action = segment.action
        elapsed = t_s - segment.start_s
        duration = segment.end_s - segment.start_s
        fraction = elapsed / duration if duration > 0 else 1.0
        xy = self._segment_xy(segment, t_s)
        phase = segment.phase_before_rad
        walking = segment.moves
        if walking:
            phase += 2 * math.pi * float(np.linalg.norm(xy - segment.from_xy)) / segment.stride_m
        crouch = 0.0
        if isinstance(action, Crouch):
            ramp = min(CROUCH_RAMP_S, duration / 2)
            crouch = action.depth_m * min(1.0, elapsed / ramp, (duration - elapsed) / ramp)
        if isinstance(action, SetDown | PickUp):
            crouch = 0.35 * math.sin(math.pi * fraction)
        target = None
        reach_fraction = 0.0
        arm = "right"
        if isinstance(action, Reach):
            arm = action.arm
            target = self._reach_target(action, xy, segment.heading_rad, robot)
            out_s = (duration - action.hold_s) / 2
            if elapsed < out_s:
                reach_fraction = elapsed / out_s
            elif elapsed < out_s + action.hold_s:
                reach_fraction = 1.0
            else:
                reach_fraction = max(0.0, 1.0 - (elapsed - out_s - action.hold_s) / out_s)
        heading = segment.heading_at(elapsed)
        return PersonPose(xy, heading, phase, walking, crouch, target, reach_fraction, arm, present)

    def _reach_target(
        self, action: Reach, xy: np.ndarray, heading: float, robot: list[Capsule] | None
    ) -> np.ndarray:
        if action.target_m is not None:
            return np.asarray(action.target_m, dtype=float)
        links = [c for c in robot or [] if c.name == action.target_robot_link]
        if not links:
            raise ValueError(
                f"{self.spec.name}: reach to robot link {action.target_robot_link!r}, "
                f"known links: {[c.name for c in robot or []]}"
            )
        link = links[0]
        shoulder = self._body(xy, heading, 0.0)["shoulder_" + action.arm]
        # Nearest point of the link's surface to the shoulder: the hand lands on it.
        axis = link.b_m - link.a_m
        s = float(np.clip((shoulder - link.a_m) @ axis / max(float(axis @ axis), 1e-12), 0.0, 1.0))
        on_axis = link.a_m + s * axis
        towards = shoulder - on_axis
        norm = float(np.linalg.norm(towards))
        return on_axis + towards / max(norm, 1e-9) * link.radius_m

    # --- geometry -----------------------------------------------------------------

    def _body(self, xy: np.ndarray, heading: float, crouch_m: float) -> dict[str, np.ndarray]:
        """Key body points (world frame, metres) for an upright or crouching person."""
        h = self.spec.height_m
        fwd = np.array([math.cos(heading), math.sin(heading), 0.0])
        left = np.array([-math.sin(heading), math.cos(heading), 0.0])
        ground = np.array([xy[0], xy[1], 0.0])
        hip_h = 0.53 * h - crouch_m
        pelvis = ground + np.array([0, 0, hip_h]) - fwd * 0.3 * crouch_m
        lean = fwd * 0.35 * crouch_m  # the torso leans forward in a crouch
        spine = np.array([0, 0, 0.33 * h]) + lean
        neck = pelvis + spine * (0.33 * h / float(np.linalg.norm(spine)))
        return {
            "ground": ground,
            "fwd": fwd,
            "left": left,
            "pelvis": pelvis,
            "neck": neck,
            "head": neck + np.array([0, 0, 0.07 * h]) + 0.3 * lean,
            "shoulder_right": neck - left * 0.115 * h - np.array([0, 0, 0.03 * h]),
            "shoulder_left": neck + left * 0.115 * h - np.array([0, 0, 0.03 * h]),
            "hip_right": pelvis - left * 0.055 * h,
            "hip_left": pelvis + left * 0.055 * h,
        }

    def capsules_at(self, t_s: float, robot: list[Capsule] | None = None) -> list[Capsule]:
        """The person's ten capsules at ``t_s`` (empty before the person enters)."""
        pose = self.pose_at(t_s, robot)
        if not pose.present:
            return []
        return self.capsules_for(pose)

    def capsules_for(self, pose: PersonPose) -> list[Capsule]:
        h = self.spec.height_m
        body = self._body(pose.xy_m, pose.heading_rad, pose.crouch_m)
        fwd = body["fwd"]
        thigh, shin = 0.245 * h, 0.25 * h
        upper_arm, forearm = 0.186 * h, 0.2 * h
        name = self.spec.name
        capsules = [
            Capsule(body["pelvis"], body["neck"], 0.155 * h / 1.78, f"{name}/torso"),
            Capsule(body["head"], body["head"], 0.105 * h / 1.78, f"{name}/head"),
        ]
        swing = math.sin(pose.gait_phase_rad) if pose.walking else 0.0
        for side, sign in (("right", 1.0), ("left", -1.0)):
            hip = body["hip_" + side]
            angle = sign * swing * LEG_SWING_RAD
            if pose.crouch_m > 1e-6:
                # Feet stay under the hips; the knees go forward (two-link leg, law of cosines).
                ankle = np.array([hip[0], hip[1], 0.07]) + fwd * 0.3 * pose.crouch_m
                reach = float(np.linalg.norm(hip - ankle))
                cos_a = (thigh**2 + reach**2 - shin**2) / (2 * thigh * reach)
                bend = math.acos(float(np.clip(cos_a, -1.0, 1.0)))
                down = (ankle - hip) / reach
                ahead = fwd - down * float(fwd @ down)
                ahead /= float(np.linalg.norm(ahead))
                knee = hip + thigh * (math.cos(bend) * down + math.sin(bend) * ahead)
                if reach > thigh + shin:  # a shallow crouch: the leg is straight
                    ankle = knee + shin * down
            else:
                direction = math.sin(angle) * fwd - math.cos(angle) * np.array([0, 0, 1.0])
                knee = hip + thigh * direction
                ankle = knee + shin * direction
                ankle[2] = max(ankle[2], 0.06)
            capsules.append(Capsule(hip, knee, 0.075 * h / 1.78, f"{name}/thigh_{side}"))
            capsules.append(Capsule(knee, ankle, 0.06 * h / 1.78, f"{name}/shin_{side}"))
            shoulder = body["shoulder_" + side]
            arm_angle = -sign * swing * ARM_SWING_RAD
            hang = math.sin(arm_angle) * fwd - math.cos(arm_angle) * np.array([0, 0, 1.0])
            elbow = shoulder + upper_arm * hang
            hand = elbow + forearm * (hang + 0.35 * fwd) / np.linalg.norm(hang + 0.35 * fwd)
            if pose.hand_target_m is not None and side == pose.reach_arm:
                hand, elbow = self._reach_arm(shoulder, hand, pose, upper_arm, forearm)
            capsules.append(Capsule(shoulder, elbow, 0.05 * h / 1.78, f"{name}/upper_arm_{side}"))
            capsules.append(Capsule(elbow, hand, 0.045 * h / 1.78, f"{name}/forearm_{side}"))
        return capsules

    @staticmethod
    def _reach_arm(
        shoulder: np.ndarray, rest_hand: np.ndarray, pose: PersonPose, upper: float, lower: float
    ) -> tuple[np.ndarray, np.ndarray]:
        assert pose.hand_target_m is not None
        hand = rest_hand + (pose.hand_target_m - rest_hand) * pose.reach_fraction
        span = hand - shoulder
        length = float(np.linalg.norm(span))
        axis = span / max(length, 1e-9)
        limit = upper + lower - 1e-3
        if length > limit:  # out of reach: the arm stretches towards the target
            hand = shoulder + axis * limit
            length = limit
        # Elbow bends downwards, in the plane of the arm and the vertical.
        cos_a = (upper**2 + length**2 - lower**2) / (2 * upper * max(length, 1e-9))
        bend = math.acos(float(np.clip(cos_a, -1.0, 1.0)))
        gravity = np.array([0.0, 0.0, -1.0])
        down = gravity - axis * float(gravity @ axis)
        norm = float(np.linalg.norm(down))
        down = down / norm if norm > 1e-9 else np.array([0.0, 0.0, -1.0])
        elbow = shoulder + upper * (math.cos(bend) * axis + math.sin(bend) * down)
        return hand, elbow

    def hand_position(self, t_s: float, robot: list[Capsule] | None = None) -> np.ndarray:
        """Centre of the box a person carries (in front of the pelvis, at hand height)."""
        pose = self.pose_at(t_s, robot)
        body = self._body(pose.xy_m, pose.heading_rad, pose.crouch_m)
        return body["pelvis"] + body["fwd"] * CARRY_REACH_M + np.array([0, 0, -0.05])


def closest_between(
    position_a: Callable[[float], np.ndarray | None],
    position_b: Callable[[float], np.ndarray | None],
    times: list[float],
) -> tuple[float, float]:
    """Closest approach (m) of two ground positions that move linearly between the sorted
    ``times`` (their breakpoints), and when; ``(inf, nan)`` if never both present.

    Presence is judged in the middle of each interval, so an interval where one is
    absent is skipped.
    """
    best, when = math.inf, math.nan
    for u0, u1 in itertools.pairwise(times):
        if u1 - u0 < 1e-12:
            continue
        mid = 0.5 * (u0 + u1)
        pa, pb = position_a(mid), position_b(mid)
        if pa is None or pb is None:
            continue
        eps = 1e-9 * max(1.0, abs(u1))
        ends = [
            position_a(u0 + eps),
            position_a(u1 - eps),
            position_b(u0 + eps),
            position_b(u1 - eps),
        ]
        if any(e is None for e in ends):
            continue
        a0, a1, b0, b1 = (e for e in ends if e is not None)
        gap, t = closest_approach_m(u0, u1, a0, a1, b0, b1)
        if gap < best:
            best, when = gap, t
    return best, when


def _meets_someone(
    others: Sequence[Person],
    t0: float,
    t1: float,
    a: np.ndarray,
    b: np.ndarray,
    radius_m: float,
) -> bool:
    """Would a body disc moving from ``a`` at ``t0`` to ``b`` at ``t1`` touch one of ``others``?"""

    def leg(t: float) -> np.ndarray | None:
        if t < t0 or t > t1:
            return None
        return a + (b - a) * ((t - t0) / max(t1 - t0, 1e-12))

    for other in others:
        times = sorted({t0, t1, *(t for t in other.breakpoints() if t0 < t < t1)})
        gap, _ = closest_between(leg, other.position_at, times)
        if gap < radius_m + other.radius_m:
            return True
    return False


def plan_people(
    specs: Sequence[tuple[int, PersonSpec]],
    areas: dict[str, tuple[tuple[float, float], tuple[float, float]]],
    seed: int,
    floor: FloorPlan | None = None,
    object_floor_xy: dict[str, tuple[float, float]] | None = None,
) -> list[tuple[int, Person]]:
    """Plan everyone's timeline in scenario order (the scenario checks and the world share
    it): each ``wander`` keeps clear of the people before it, and a ``pick_up`` turns to
    where the object lies (placed, or set down by someone planned earlier)."""
    floor = FloorPlan.standard() if floor is None else floor
    lying = dict(object_floor_xy or {})
    planned: list[tuple[int, Person]] = []
    for i, spec in specs:
        person = Person(spec, areas, seed, i, [p for _, p in planned], floor, lying)
        for segment in person.segments:
            if isinstance(segment.action, SetDown):
                h = segment.heading_rad
                ahead = segment.from_xy + np.array([math.cos(h), math.sin(h)]) * SET_DOWN_AHEAD_M
                lying[segment.action.object] = (float(ahead[0]), float(ahead[1]))
        planned.append((i, person))
    return planned

"""Checks of a scenario as a whole (docs/scenarios.md, "What is refused").

Each check returns problems as ``(key path, message)``; :class:`Scenario`
raises them all at once, and the file loader adds file and line and sorts
them by line. People are refused, never made to wait: a scenario describes
exactly what happens, and a silently shifted timeline would make the test it
stands for a different one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from flexfence.robot.kinematics import CAPSULE_NAMES
from flexfence.sim.obstacles import FloorPlan, body_radius_m
from flexfence.sim.people import (
    PICK_UP_REACH_M,
    SET_DOWN_AHEAD_M,
    Person,
    closest_between,
    plan_people,
)
from flexfence.sim.scenario import (
    BUILTIN_AREAS,
    Area,
    Leave,
    ObjectSpec,
    PersonSpec,
    PickUp,
    Problem,
    Reach,
    SetDown,
    Walk,
    Wander,
)

Loc = tuple[str | int, ...]


def _xy(p: Sequence[float] | NDArray[np.floating]) -> str:
    return f"({p[0]:.2f}, {p[1]:.2f})"


def area_boxes(
    areas: Sequence[tuple[int, Area]], floor: FloorPlan
) -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
    """Named floor rectangles: the scenario's and the built-in ``cell``."""
    lay = floor.layout
    boxes = {"cell": ((lay.back_x_m, lay.right_y_m), (lay.front_x_m, lay.left_y_m))}
    for _, area in areas:
        boxes.setdefault(area.name, (area.min_m, area.max_m))
    return boxes


def _duplicates(items: Sequence[tuple[int, str]], key: str, what: str) -> list[Problem]:
    seen: dict[str, int] = {}
    problems: list[Problem] = []
    for i, name in items:
        if name in seen:
            problems.append(
                ((key, i, "name"), f"{what} name {name!r} is already used by {key}.{seen[name]}")
            )
        else:
            seen[name] = i
    return problems


def scenario_problems(
    seed: int,
    areas: Sequence[tuple[int, Area]],
    people: Sequence[tuple[int, PersonSpec]],
    objects: Sequence[tuple[int, ObjectSpec]],
    floor: FloorPlan | None = None,
    all_names: dict[str, list[tuple[int, str]]] | None = None,
    robot_links: Sequence[str] | None = None,
) -> list[Problem]:
    """Every problem of the scenario as a whole; the parts come with their list index.

    ``all_names`` (``"people"``/``"objects"``/``"areas"`` -> ``(index, name)``) gives
    the names of every part, also those whose other values are invalid and left
    out of ``people``/``objects``/``areas``: names and references are checked on
    them. ``robot_links``: the moving links a person may reach for (default: the
    thesis arm's, ``CAPSULE_NAMES`` without the base).
    """
    floor = FloorPlan.standard() if floor is None else floor
    if all_names is None:
        all_names = {
            "people": [(i, p.name) for i, p in people],
            "objects": [(j, o.name) for j, o in objects],
            "areas": [(a, x.name) for a, x in areas],
        }
    problems: list[Problem] = []
    problems += _duplicates(all_names.get("people", []), "people", "person")
    problems += _duplicates(all_names.get("objects", []), "objects", "object")
    problems += _duplicates(all_names.get("areas", []), "areas", "area")
    for a, area in areas:
        if area.name in BUILTIN_AREAS:
            problems.append(((("areas", a, "name")), f"area name {area.name!r} is built in"))
        lay = floor.layout
        if not (
            lay.back_x_m <= area.min_m[0]
            and area.max_m[0] <= lay.front_x_m
            and lay.right_y_m <= area.min_m[1]
            and area.max_m[1] <= lay.left_y_m
        ):
            problems.append(
                (
                    ("areas", a),
                    f"area {area.name!r} {_xy(area.min_m)} .. {_xy(area.max_m)} reaches outside "
                    f"the cell x {lay.back_x_m:g} .. {lay.front_x_m:g}, "
                    f"y {lay.right_y_m:g} .. {lay.left_y_m:g}",
                )
            )
    boxes = area_boxes(areas, floor)
    person_names = {name for _, name in all_names.get("people", [])}
    objects_by_name = {o.name: (j, o) for j, o in objects}

    # objects: references and where they stand
    carriers: dict[str, str] = {}
    for j, obj in objects:
        if obj.carried_by is not None:
            if obj.carried_by not in person_names:
                problems.append(
                    (
                        ("objects", j, "carried_by"),
                        f"object {obj.name!r} is carried by unknown person {obj.carried_by!r} "
                        f"(people: {sorted(person_names)})",
                    )
                )
            elif obj.carried_by in carriers:
                problems.append(
                    (
                        ("objects", j, "carried_by"),
                        f"{obj.carried_by!r} already carries {carriers[obj.carried_by]!r}; "
                        "a person carries one box at a time",
                    )
                )
            else:
                carriers[obj.carried_by] = obj.name
        if obj.position_m is not None:
            where = np.asarray(obj.position_m, dtype=float)
            radius = math.hypot(obj.size_m[0], obj.size_m[1]) / 2
            hit = floor.segment_problem(where, where, radius)
            if hit is not None:
                problems.append(
                    (("objects", j, "position_m"), f"box {obj.name!r} at {_xy(where)} meets {hit}")
                )

    # people, one after the other: each wander keeps clear of the people before it
    for i, spec in people:
        problems += _person_field_problems(i, spec, boxes, floor, robot_links)
    floor_xy = {o.name: o.position_m for _, o in objects if o.position_m is not None}
    planned = plan_people(list(people), boxes, seed, floor, floor_xy)
    for index, walker in planned:
        problems += _path_problems(index, walker, floor)

    problems += _handling_problems(planned, objects_by_name, floor)

    # nobody walks through anybody
    for n, (_, first) in enumerate(planned):
        for k, second in planned[n + 1 :]:
            times = sorted(set(first.breakpoints()) | set(second.breakpoints()))
            times.append(max(times) + 1.0)  # both standing still after their timelines
            gap, t = closest_between(first.position_at, second.position_at, times)
            need = first.radius_m + second.radius_m
            if gap < need - 1e-6:
                problems.append(
                    (
                        _where(k, second, t),
                        f"{second.spec.name!r} and {first.spec.name!r} would be in one place: at "
                        f"t = {t:.2f} s their centres are {gap:.2f} m apart, at least "
                        f"{need:.2f} m needed (people are refused, never made to wait"
                        + (
                            "; a wander keeps clear only of the people listed before it"
                            if any(isinstance(x, Wander) for x in second.spec.actions)
                            or any(isinstance(x, Wander) for x in first.spec.actions)
                            else ""
                        )
                        + ")",
                    )
                )
    return problems


def _where(i: int, person: Person, t_s: float) -> Loc:
    """Key path of what ``person`` does at ``t_s``."""
    for segment in person.segments:
        if segment.start_s <= t_s <= segment.end_s:
            return ("people", i, "actions", segment.action_index)
    if person.segments and t_s > person.segments[-1].end_s:
        return ("people", i, "actions", person.segments[-1].action_index)
    return ("people", i, "start_m")


def _person_field_problems(
    i: int,
    spec: PersonSpec,
    boxes: dict[str, tuple[tuple[float, float], tuple[float, float]]],
    floor: FloorPlan,
    robot_links: Sequence[str] | None = None,
) -> list[Problem]:
    problems: list[Problem] = []
    radius = body_radius_m(spec.height_m)
    start = np.asarray(spec.start_m, dtype=float)
    hit = floor.segment_problem(start, start, radius)
    if hit is not None:
        problems.append(
            (("people", i, "start_m"), f"{spec.name!r} cannot stand at {_xy(start)}: meets {hit}")
        )
    left = False
    for k, action in enumerate(spec.actions):
        loc: Loc = ("people", i, "actions", k)
        if left:
            problems.append((loc, f"{spec.name!r} has left the cell: nothing can follow a leave"))
            continue
        if isinstance(action, Leave):
            left = True
        if isinstance(action, Wander) and action.area not in boxes:
            problems.append(
                ((*loc, "area"), f"unknown area {action.area!r}; areas: {sorted(boxes)}")
            )
        if isinstance(action, Reach) and action.target_robot_link is not None:
            links = list(CAPSULE_NAMES[1:] if robot_links is None else robot_links)
            if action.target_robot_link not in links:
                problems.append(
                    (
                        (*loc, "target_robot_link"),
                        f"unknown robot link {action.target_robot_link!r}; links: {links}",
                    )
                )
    return problems


def _path_problems(i: int, person: Person, floor: FloorPlan) -> list[Problem]:
    problems: list[Problem] = []
    r = person.radius_m
    name = person.spec.name
    for segment in person.segments:
        action = segment.action
        loc: Loc = ("people", i, "actions", segment.action_index)
        if isinstance(action, Walk):
            hit = floor.segment_problem(segment.from_xy, segment.to_xy, r)
            if hit is not None:
                problems.append(
                    (
                        (*loc, "to_m"),
                        f"{name!r} cannot walk from {_xy(segment.from_xy)} to "
                        f"{_xy(segment.to_xy)}: the way meets {hit}",
                    )
                )
        elif isinstance(action, Leave):
            hit = floor.segment_problem(segment.from_xy, segment.to_xy, r, open_front=True)
            if hit is not None:
                problems.append(
                    (
                        loc,
                        f"{name!r} cannot leave straight out (+x) from {_xy(segment.from_xy)}: "
                        f"the way meets {hit}; walk to a free place first",
                    )
                )
    return problems


def _handling_problems(
    planned: list[tuple[int, Person]],
    objects: dict[str, tuple[int, ObjectSpec]],
    floor: FloorPlan,
) -> list[Problem]:
    """Set-downs and pick-ups, in time order: who holds what, where boxes land."""
    problems: list[Problem] = []
    holder: dict[str, str | None] = {}
    on_floor: dict[str, np.ndarray] = {}
    for name, (_, obj) in objects.items():
        holder[name] = obj.carried_by
        if obj.position_m is not None:
            on_floor[name] = np.asarray(obj.position_m, dtype=float)
    events = []
    for i, person in planned:
        for segment in person.segments:
            if isinstance(segment.action, SetDown | PickUp):
                events.append((segment.start_s, i, person, segment))
    events.sort(key=lambda e: (e[0], e[1]))
    for start_s, i, person, segment in events:
        action = segment.action
        assert isinstance(action, SetDown | PickUp)
        loc: Loc = ("people", i, "actions", segment.action_index)
        who = person.spec.name
        if action.object not in objects:
            problems.append(
                ((*loc, "object"), f"unknown object {action.object!r}; objects: {sorted(objects)}")
            )
            continue
        held = [n for n, h in holder.items() if h == who]
        current = holder[action.object]
        if isinstance(action, SetDown):
            if current != who:
                state = f"is carried by {current!r}" if current else "lies on the floor"
                problems.append(
                    (
                        (*loc, "object"),
                        f"{who!r} sets down {action.object!r} at t = {start_s:.2f} s, but it "
                        f"{state} ({who!r} carries {held})",
                    )
                )
                continue
            fwd = np.array([math.cos(segment.heading_rad), math.sin(segment.heading_rad)])
            landing = segment.from_xy + fwd * SET_DOWN_AHEAD_M
            size = objects[action.object][1].size_m
            hit = floor.segment_problem(landing, landing, math.hypot(size[0], size[1]) / 2)
            if hit is not None:
                problems.append(
                    (loc, f"{action.object!r} would be set down at {_xy(landing)}, onto {hit}")
                )
            holder[action.object] = None
            on_floor[action.object] = landing
        else:
            if current is not None:
                problems.append(
                    (
                        (*loc, "object"),
                        f"{who!r} picks up {action.object!r} at t = {start_s:.2f} s, but it is "
                        f"carried by {current!r}",
                    )
                )
                continue
            if held:
                problems.append(
                    (
                        loc,
                        f"{who!r} already carries {held[0]!r}; a person carries one box at a time",
                    )
                )
                continue
            distance = float(np.linalg.norm(on_floor[action.object] - segment.from_xy))
            lo, hi = PICK_UP_REACH_M
            if not lo <= distance <= hi:
                problems.append(
                    (
                        loc,
                        f"{action.object!r} lies {distance:.2f} m from {who!r} at "
                        f"{_xy(segment.from_xy)}; a pick-up reaches {lo:g} .. {hi:g} m: walk "
                        "closer first",
                    )
                )
                continue
            holder[action.object] = who
            on_floor.pop(action.object, None)
    return problems

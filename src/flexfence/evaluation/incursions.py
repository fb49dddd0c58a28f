"""Random incursions into the cell, drawn as ordinary :class:`Scenario` models (docs/evaluation.md).

:func:`draw_incursions` draws N short scenarios in which people enter the
working cell while the robot runs its routine: they cross it, walk up and
stand, crouch, reach into the robot's path, carry a thin object into it, or
leave a box behind; some wear dark clothes and some come in pairs. Every
scenario is built only from the actions the scenario model has and is
validated like a scenario file, so what a campaign runs can be written out
and rerun with ``flexfence evaluate --scenario-file``. docs/evaluation.md
describes the distributions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import ValidationError

from flexfence.sim.scenario import (
    MAX_REACH_SPEED_M_S,
    MAX_WALK_SPEED_M_S,
    RUN_ABOVE_M_S,
    Scenario,
)

CAMPAIGN_SECONDS = 4.0
"""Length of one incursion run, s: the approach and the encounter, and no more (a campaign
of 200 incursions is 2400 runs on two cores)."""

WORK_WAYPOINTS_DEG = (
    (50.0, 30.0, 20.0, 0.0, 40.0, 0.0),
    (-50.0, 30.0, 20.0, 0.0, 40.0, 0.0),
)
"""The robot's routine in every incursion: the built-in scenarios' swing across the front."""
WORK_SPEED_FRACTION = 0.3

KINDS = ("cross", "approach", "crouch", "reach", "wander", "thin-object", "box-left")
"""What the (first) person does; a second person, dark clothes are drawn on top."""

# The cell (docs/scenarios.md): walls at x = -1.5, y = +1.8 and y = -2.6, open front.
_X_FRONT_M = 2.6
_Y_LEFT_M = 1.45  # the left wall at y = 1.8, less the widest body's half width
_Y_RIGHT_M = -2.25  # the right wall at y = -2.6, likewise
_X_MIN_M = -1.2
_MIN_FROM_BASE_M = 0.55  # nobody stands inside the robot's base
_RUN_SHARE = 0.3  # of the people run rather than walk
_NEAR_ROBOT_AREA = {"name": "near-robot", "min_m": (-0.6, -1.5), "max_m": (1.8, 1.4)}
_DARK_PROBABILITY = 0.25
_SECOND_PERSON_PROBABILITY = 0.2
_MAX_ATTEMPTS = 200
_THIN_OBJECT_SIZE_M = (0.9, 0.04, 0.04)  # a rod or a bar, held forward at hand height


def _round(value: float) -> float:
    return round(float(value), 3)


def _xy(point: np.ndarray | tuple[float, float]) -> tuple[float, float]:
    return (_round(point[0]), _round(point[1]))


def _entry(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    """An entry side and the point on it where the person appears."""
    side = str(rng.choice(["front", "front", "left", "right"]))
    if side == "front":
        return side, np.array([rng.uniform(_X_FRONT_M - 0.6, _X_FRONT_M), rng.uniform(-2.0, 1.3)])
    if side == "left":
        return side, np.array([rng.uniform(0.9, 2.4), _Y_LEFT_M])
    return side, np.array([rng.uniform(1.7, 2.4), _Y_RIGHT_M])  # beside the table


def _near_robot(rng: np.random.Generator, low_m: float, high_m: float) -> np.ndarray:
    """A floor point in the robot's working half, ``low_m``..``high_m`` from the base."""
    for _ in range(100):
        r = rng.uniform(low_m, high_m)
        angle = rng.uniform(-math.radians(100.0), math.radians(100.0))
        point = np.array([r * math.cos(angle), r * math.sin(angle)])
        if _X_MIN_M < point[0] < _X_FRONT_M and _Y_RIGHT_M < point[1] < _Y_LEFT_M:
            return point
    raise RuntimeError("no floor point found near the robot")  # cannot happen for the ranges used


def _walk_speed(rng: np.random.Generator) -> float:
    """Walking (0.8 m/s up to the walking speed of EN ISO 13855), or running up to the
    scenario model's maximum."""
    if rng.random() < _RUN_SHARE:
        return _round(rng.uniform(RUN_ABOVE_M_S, MAX_WALK_SPEED_M_S))
    return _round(rng.uniform(0.8, RUN_ABOVE_M_S))


def _walk(to: np.ndarray, speed_m_s: float) -> dict[str, Any]:
    return {"type": "walk", "to_m": _xy(to), "speed_m_s": speed_m_s}


def _clear_of_base(start: tuple[float, float], actions: list[dict[str, Any]]) -> bool:
    """Every walk keeps the person's centre ``_MIN_FROM_BASE_M`` from the robot's base axis."""
    here = np.asarray(start, dtype=float)
    for action in actions:
        if action["type"] != "walk":
            continue
        to = np.asarray(action["to_m"], dtype=float)
        span = to - here
        s = float(np.clip(-here @ span / max(float(span @ span), 1e-12), 0.0, 1.0))
        if float(np.linalg.norm(here + s * span)) < _MIN_FROM_BASE_M:
            return False
        here = to
    return True


def _person(
    rng: np.random.Generator,
    name: str,
    kind: str,
    enter_s: float,
    objects: list[dict[str, Any]],
) -> dict[str, Any]:
    """One person doing ``kind``, whose walks never pass through the robot's base."""
    for _ in range(1000):
        carried: list[dict[str, Any]] = []
        person = _draw_person(rng, name, kind, enter_s, carried)
        if _clear_of_base(person["start_m"], person["actions"]):
            objects.extend(carried)
            return person
    raise RuntimeError(f"no walk clear of the robot's base found for {kind!r}")


def _draw_person(
    rng: np.random.Generator,
    name: str,
    kind: str,
    enter_s: float,
    objects: list[dict[str, Any]],
) -> dict[str, Any]:
    """One candidate person doing ``kind``; a carried object is appended to ``objects``."""
    side, start = _entry(rng)
    speed = _walk_speed(rng)
    actions: list[dict[str, Any]] = []
    if kind == "cross":
        # through the robot's reach, out on another side
        via = _near_robot(rng, _MIN_FROM_BASE_M, 1.4)
        actions += [_walk(via, speed)]
        if rng.random() < 0.5:
            actions += [{"type": "leave", "speed_m_s": speed}]  # out through the open front
        else:
            actions += [_walk(_entry(rng)[1], speed)]
    elif kind == "approach":
        actions += [_walk(_near_robot(rng, 0.6, 1.5), speed)]
        actions += [{"type": "stand", "duration_s": 10.0}]
    elif kind == "crouch":
        actions += [_walk(_near_robot(rng, 0.6, 1.4), speed)]
        actions += [
            {
                "type": "crouch",
                "duration_s": _round(rng.uniform(1.5, 4.0)),
                "depth_m": _round(rng.uniform(0.2, 0.7)),
            },
            {"type": "stand", "duration_s": 10.0},
        ]
    elif kind == "reach":
        stand = _near_robot(rng, 0.9, 1.3)
        angle = math.atan2(stand[1], stand[0]) + rng.uniform(-0.4, 0.4)
        radius = rng.uniform(0.6, 1.0)
        target = (
            _round(radius * math.cos(angle)),
            _round(radius * math.sin(angle)),
            _round(rng.uniform(0.55, 1.2)),
        )
        actions += [_walk(stand, speed), {"type": "stand", "duration_s": _round(rng.uniform(0, 1))}]
        actions += [
            {
                "type": "reach",
                "target_m": target,
                "arm": str(rng.choice(["right", "left"])),
                "speed_m_s": _round(rng.uniform(1.0, MAX_REACH_SPEED_M_S)),
                "hold_s": _round(rng.uniform(0.3, 2.0)),
            },
            {"type": "stand", "duration_s": 10.0},
        ]
    elif kind == "wander":
        actions += [_walk(_near_robot(rng, 0.9, 1.6), speed)]
        actions += [
            {
                "type": "wander",
                "area": _NEAR_ROBOT_AREA["name"],
                "duration_s": 20.0,
                "speed_m_s": _round(rng.uniform(0.5, RUN_ABOVE_M_S)),
                "max_pause_s": _round(rng.uniform(0.0, 2.0)),
            }
        ]
    elif kind == "thin-object":
        name_obj = f"{name}-rod"
        objects.append({"name": name_obj, "size_m": _THIN_OBJECT_SIZE_M, "carried_by": name})
        actions += [_walk(_near_robot(rng, 0.9, 1.6), speed), {"type": "stand", "duration_s": 10.0}]
    elif kind == "box-left":
        name_obj = f"{name}-box"
        size = (
            _round(rng.uniform(0.25, 0.5)),
            _round(rng.uniform(0.2, 0.4)),
            _round(rng.uniform(0.2, 0.4)),
        )
        material = "dark" if rng.random() < _DARK_PROBABILITY else "cardboard"
        objects.append({"name": name_obj, "size_m": size, "carried_by": name, "material": material})
        actions += [
            _walk(_near_robot(rng, 1.1, 1.6), speed),
            {"type": "set_down", "object": name_obj},
            {"type": "leave", "speed_m_s": speed},
        ]
    else:
        raise ValueError(f"unknown incursion kind {kind!r}; kinds: {', '.join(KINDS)}")
    return {
        "name": name,
        "start_m": _xy(start),
        "enter_s": _round(enter_s),
        "height_m": _round(rng.uniform(1.55, 1.95)),
        "clothing": "dark" if rng.random() < _DARK_PROBABILITY else "normal",
        "actions": actions,
        "_side": side,
    }


def draw_incursion(
    rng: np.random.Generator, index: int = 0, seconds: float = CAMPAIGN_SECONDS
) -> Scenario:
    """One random incursion scenario, named ``incursion-INDEX-KIND``.

    A draw the scenario model refuses (say, two people who would be in one place)
    is drawn again from the same generator, so the result is always valid and
    still a pure function of the generator's state.
    """
    problems: list[str] = []
    for _ in range(_MAX_ATTEMPTS):
        data = _draw_data(rng, index, seconds)
        try:
            return Scenario.model_validate(data)
        except ValidationError as exc:
            problems.append(str(exc).splitlines()[0])
    raise RuntimeError(f"no valid incursion in {_MAX_ATTEMPTS} draws: {problems[-3:]}")


def _draw_data(rng: np.random.Generator, index: int, seconds: float) -> dict[str, Any]:
    kind = str(rng.choice(KINDS))
    objects: list[dict[str, Any]] = []
    first = _person(rng, "p1", kind, rng.uniform(0.0, 0.5), objects)
    people = [first]
    if rng.random() < _SECOND_PERSON_PROBABILITY:
        second_kind = str(rng.choice(["cross", "approach", "crouch", "wander"]))
        people.append(_person(rng, "p2", second_kind, rng.uniform(0.0, 1.0), objects))
    parts = [f"{p['name']} {p.pop('_side')} entry" for p in people]
    dark = [p["name"] for p in people if p["clothing"] == "dark"]
    description = f"{kind}; " + ", ".join(parts)
    if dark:
        description += f"; dark clothes: {', '.join(dark)}"
    return {
        "name": f"incursion-{index:03d}-{kind}",
        "description": description,
        "seed": int(rng.integers(0, 2**31 - 1)),
        "duration_s": seconds,
        "robot": {
            "waypoints_deg": [list(w) for w in WORK_WAYPOINTS_DEG],
            "speed_fraction": WORK_SPEED_FRACTION,
        },
        "areas": [_NEAR_ROBOT_AREA] if any(_wanders(p) for p in people) else [],
        "people": people,
        "objects": objects,
    }


def _wanders(person: dict[str, Any]) -> bool:
    return any(a["type"] == "wander" for a in person["actions"])


def draw_incursions(
    n: int, rng: np.random.Generator, seconds: float = CAMPAIGN_SECONDS
) -> list[Scenario]:
    """N random incursion scenarios from one generator (same seed, same list).

    >>> scenarios = draw_incursions(3, np.random.default_rng(0))
    >>> [s.name.split("-")[1] for s in scenarios]
    ['000', '001', '002']
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return [draw_incursion(rng, i, seconds) for i in range(n)]


def empty_cell(seconds: float = CAMPAIGN_SECONDS, seed: int = 0) -> Scenario:
    """The campaign's robot routine in an empty cell: the productivity baseline."""
    return Scenario.model_validate(
        {
            "name": "incursion-empty",
            "description": "the incursions' robot routine with nobody in the cell",
            "seed": seed,
            "duration_s": seconds,
            "robot": {
                "waypoints_deg": [list(w) for w in WORK_WAYPOINTS_DEG],
                "speed_fraction": WORK_SPEED_FRACTION,
            },
        }
    )


def kind_of(scenario: Scenario) -> str:
    """The kind of a drawn incursion, from its name (``incursion-007-reach`` -> ``reach``)."""
    parts = scenario.name.split("-", 2)
    return parts[2] if len(parts) == 3 and parts[0] == "incursion" else scenario.name

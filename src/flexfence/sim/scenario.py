"""Scenario files: who does what in the simulated cell, and when (docs/scenarios.md).

A scenario is a TOML file validated into :class:`Scenario`. The built-in ones
live in ``flexfence/sim/scenarios/NAME.toml``. Every problem in a file is
reported with its key path and line.
"""

from __future__ import annotations

import math
import re
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from flexfence.config import format_validation_error, read_toml
from flexfence.errors import ConfigError

MAX_EXTENT_M = 100.0
"""Largest coordinate or size (m) in a scenario. chosen: far beyond any cell (the simulated
one spans a few metres), so a mistyped value is refused instead of overflowing the checks."""
MAX_SCENARIO_S = 3600.0
"""Longest time (s) a scenario's durations, holds, starts and stops may name. chosen: an
hour, far beyond any scenario run, so a mistyped value cannot make a timeline endless."""

Metres = Annotated[float, Field(ge=-MAX_EXTENT_M, le=MAX_EXTENT_M)]
Vec2 = tuple[Metres, Metres]
Vec3 = tuple[Metres, Metres, Metres]
Joints = tuple[float, float, float, float, float, float]

MAX_WALK_SPEED_M_S = 2.5  # a person runs at 2.5 m/s and more; a safety system is tested there
RUN_ABOVE_M_S = 1.6  # EN 999 / EN ISO 13855 walking approach speed: faster is a run
MAX_REACH_SPEED_M_S = 2.0  # EN ISO 13855 hand and arm approach speed


class _Strict(BaseModel):
    # NaN and infinity are no position, size or time.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


_WHOLE = "scenario_as_a_whole"  # error type of the checks of the scenario as a whole
Problem = tuple[tuple[str | int, ...], str]
"""One problem of a scenario: key path and message."""


def raise_problems(problems: list[Problem], title: str, kind: str = "scenario") -> None:
    """Raise every problem at once as a :class:`pydantic.ValidationError` with its key path."""
    if not problems:
        return
    raise ValidationError.from_exception_data(
        title,
        [
            InitErrorDetails(
                type=PydanticCustomError(kind, "{message}", {"message": message}),
                loc=loc,
                input=None,
            )
            for loc, message in problems
        ],
    )


class Walk(_Strict):
    """Walk in a straight line to ``to_m`` (x, y in metres)."""

    type: Literal["walk"]
    to_m: Vec2
    speed_m_s: float = Field(1.2, gt=0.0, le=MAX_WALK_SPEED_M_S)


class Stand(_Strict):
    """Stand still for ``duration_s``."""

    type: Literal["stand"]
    duration_s: float = Field(gt=0.0, le=MAX_SCENARIO_S)


class Crouch(_Strict):
    """Go down into a crouch, stay, come back up; ``depth_m`` is how far the hips drop."""

    type: Literal["crouch"]
    duration_s: float = Field(gt=0.0, le=MAX_SCENARIO_S)
    depth_m: float = Field(0.45, gt=0.0, le=0.7)


class Reach(_Strict):
    """Reach with one arm to a point, or to the surface of a robot link, hold, and withdraw."""

    type: Literal["reach"]
    target_m: Vec3 | None = None
    target_robot_link: str | None = None
    arm: Literal["right", "left"] = "right"
    speed_m_s: float = Field(1.5, gt=0.0, le=MAX_REACH_SPEED_M_S)
    hold_s: float = Field(1.0, ge=0.0, le=MAX_SCENARIO_S)

    @model_validator(mode="after")
    def _one_target(self) -> Reach:
        if (self.target_m is None) == (self.target_robot_link is None):
            raise ValueError("give exactly one of target_m or target_robot_link")
        return self


class SetDown(_Strict):
    """Bend down and set a carried object on the floor in front of the person."""

    type: Literal["set_down"]
    object: str
    duration_s: float = Field(1.0, gt=0.0, le=MAX_SCENARIO_S)


class PickUp(_Strict):
    """Turn to an object lying on the floor within reach, bend down and pick it up."""

    type: Literal["pick_up"]
    object: str
    duration_s: float = Field(1.0, gt=0.0, le=MAX_SCENARIO_S)


class Leave(_Strict):
    """Walk straight out through the open front (+x) and disappear beyond it."""

    type: Literal["leave"]
    speed_m_s: float = Field(1.2, gt=0.0, le=MAX_WALK_SPEED_M_S)


class Wander(_Strict):
    """Walk to random points of a named area and pause there, for ``duration_s``.

    The points, pauses and order are drawn from the scenario's ``seed``.
    """

    type: Literal["wander"]
    area: str
    duration_s: float = Field(gt=0.0, le=MAX_SCENARIO_S)
    speed_m_s: float = Field(1.0, gt=0.0, le=MAX_WALK_SPEED_M_S)
    max_pause_s: float = Field(
        2.0, ge=0.0, le=MAX_SCENARIO_S, description="Pauses are uniform in [0, max_pause_s]."
    )


Action = Annotated[
    Walk | Stand | Crouch | Reach | SetDown | PickUp | Leave | Wander,
    Field(discriminator="type"),
]


class PersonSpec(_Strict):
    """A person: where they enter, what they wear and do."""

    name: str = Field(min_length=1)
    start_m: Vec2
    heading_deg: float | None = Field(
        None,
        description="Initial facing direction, degrees from +x towards +y (counter-clockwise "
        "seen from above); default: towards the first walk target, else the robot.",
    )
    height_m: float = Field(1.78, ge=1.2, le=2.1)
    clothing: Literal["normal", "dark"] = "normal"
    enter_s: float = Field(
        0.0, ge=0.0, le=MAX_SCENARIO_S, description="Time the person appears in the cell."
    )
    actions: list[Action] = Field(default_factory=list)


class ObjectSpec(_Strict):
    """A box: placed on the floor, or carried in by a person and maybe set down."""

    name: str = Field(min_length=1)
    size_m: Vec3 = (0.4, 0.3, 0.3)
    position_m: Vec2 | None = None
    carried_by: str | None = None
    material: Literal["cardboard", "dark"] = "cardboard"

    @field_validator("size_m")
    @classmethod
    def _positive_sides(cls, size_m: Vec3) -> Vec3:
        if min(size_m) <= 0.0:
            raise ValueError(f"every side of a box must be longer than 0 m, got {list(size_m)}")
        return size_m

    @model_validator(mode="after")
    def _placed_or_carried(self) -> ObjectSpec:
        if (self.position_m is None) == (self.carried_by is None):
            raise ValueError("give exactly one of position_m or carried_by")
        return self


class Area(_Strict):
    """A named rectangle of the floor (for ``wander``): corners ``min_m`` and ``max_m``."""

    name: str = Field(min_length=1)
    min_m: Vec2
    max_m: Vec2

    @model_validator(mode="after")
    def _ordered(self) -> Area:
        if not (self.min_m[0] < self.max_m[0] and self.min_m[1] < self.max_m[1]):
            raise ValueError(f"min_m {self.min_m} must be below max_m {self.max_m} in x and y")
        return self


class RobotProgram(_Strict):
    """The robot's work routine: PTP moves cycling over joint waypoints (thesis 4.4.1)."""

    waypoints_deg: list[Joints] = Field(
        default_factory=lambda: [
            (60.0, -20.0, 20.0, 0.0, 60.0, 0.0),
            (-60.0, -20.0, 20.0, 0.0, 60.0, 0.0),
        ],
        min_length=1,
    )
    speed_fraction: float = Field(0.3, gt=0.0, le=1.0)
    dwell_s: float = Field(0.5, ge=0.0, le=MAX_SCENARIO_S, description="Pause at each waypoint.")
    stop_at_s: float | None = Field(
        None, ge=0.0, le=MAX_SCENARIO_S, description="Robot stands still from then on."
    )
    tool_marker_radius_m: float | None = Field(
        None,
        gt=0.0,
        le=0.15,
        description="The robot carries a reflective ball of this radius centred on its TCP "
        "(the automated calibration of thesis 7.2).",
    )

    @model_validator(mode="after")
    def _within_joint_limits(self) -> RobotProgram:
        from flexfence.robot.kinematics import default_arm

        arm = default_arm()
        problems: list[Problem] = []
        for i, waypoint in enumerate(self.waypoints_deg):
            for axis, value in enumerate(waypoint):
                lo = math.degrees(arm.joint_min_rad[axis])
                hi = math.degrees(arm.joint_max_rad[axis])
                if not lo - 1e-9 <= value <= hi + 1e-9:
                    limit = hi if value > hi else lo
                    problems.append(
                        (
                            ("waypoints_deg", i),
                            f"axis {axis + 1} at {value:g} deg is past its limit {limit:+g} deg "
                            f"(axis {axis + 1} moves in {lo:g} .. {hi:+g} deg)",
                        )
                    )
        raise_problems(problems, "RobotProgram")
        return self


BUILTIN_AREAS = {
    "cell": "the whole floor between the walls, from the back wall to the open front",
}


class Scenario(_Strict):
    """A complete scenario.

    Beyond each field's own checks, a scenario is checked as a whole
    (:func:`flexfence.sim.checks.scenario_problems`): unique names, references
    between people and objects, every walk clear of walls, furniture, the
    robot's base and other people.
    """

    name: str = Field(min_length=1)
    description: str = ""
    seed: int = 0
    duration_s: float = Field(10.0, gt=0.0, le=MAX_SCENARIO_S)
    markers: bool = Field(False, description="Place the three reference balls (thesis 3.3).")
    robot: RobotProgram = RobotProgram()
    areas: list[Area] = Field(default_factory=list)
    people: list[PersonSpec] = Field(default_factory=list)
    objects: list[ObjectSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _as_a_whole(self) -> Scenario:
        from flexfence.sim.checks import scenario_problems

        raise_problems(
            scenario_problems(
                self.seed,
                list(enumerate(self.areas)),
                list(enumerate(self.people)),
                list(enumerate(self.objects)),
            ),
            "Scenario",
            kind=_WHOLE,
        )
        return self


def _builtin_dir() -> Path:
    return Path(str(resources.files("flexfence.sim") / "scenarios"))


def builtin_names() -> list[str]:
    """Names of the built-in scenarios, sorted."""
    return sorted(path.stem for path in _builtin_dir().glob("*.toml"))


_LINE = re.compile(r"^[^\n]*?:(\d+): ")


def load_scenario_file(path: str | Path) -> Scenario:
    """Load a scenario from a TOML file.

    Every problem, of a single value or of the scenario as a whole, raises one
    :class:`ConfigError` that lists them all, in line order, each as
    ``file:line: key.path: message``.
    """
    path = Path(path)
    data, text = read_toml(path)
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        errors: list[Any] = list(exc.errors())
        if not any(e["type"] == _WHOLE for e in errors):
            errors += _whole_scenario_errors(data, errors)
        combined = ValidationError.from_exception_data("Scenario", _as_init(errors))
        lines = format_validation_error(combined, text, str(path)).splitlines()
        unique = list(dict.fromkeys(lines))
        unique.sort(key=_line_number)
        raise ConfigError(
            f"{path}: {len(unique)} problem(s) in scenario:\n" + "\n".join(unique)
        ) from None


def _line_number(message: str) -> int:
    found = _LINE.match(message)
    return int(found.group(1)) if found else 0


def _as_init(errors: list[Any]) -> list[InitErrorDetails]:
    """Errors of :meth:`ValidationError.errors` back into details (messages kept)."""
    return [
        InitErrorDetails(
            type=PydanticCustomError("scenario", "{message}", {"message": e["msg"]}),
            loc=tuple(e["loc"]),
            input=None,
        )
        for e in errors
    ]


def _whole_scenario_errors(data: Any, field_errors: list[Any]) -> list[dict[str, Any]]:
    """The checks of the scenario as a whole, run on the parts that are valid by themselves
    (so a bad value elsewhere does not hide them)."""
    from flexfence.sim.checks import scenario_problems

    if not isinstance(data, dict):
        return []

    def valid(key: str, model: type[BaseModel]) -> list[tuple[int, Any]]:
        items = data.get(key, [])
        if not isinstance(items, list):
            return []
        out = []
        for i, item in enumerate(items):
            if any(tuple(e["loc"][:2]) == (key, i) for e in field_errors):
                continue
            try:
                out.append((i, model.model_validate(item)))
            except ValidationError:
                continue
        return out

    def names(key: str) -> list[tuple[int, str]]:
        items = data.get(key, [])
        if not isinstance(items, list):
            return []
        return [
            (i, item["name"])
            for i, item in enumerate(items)
            if isinstance(item, dict) and isinstance(item.get("name"), str)
        ]

    seed = data.get("seed", 0)
    problems = scenario_problems(
        seed if isinstance(seed, int) else 0,
        valid("areas", Area),
        valid("people", PersonSpec),
        valid("objects", ObjectSpec),
        all_names={key: names(key) for key in ("areas", "people", "objects")},
    )
    return [{"loc": loc, "msg": message} for loc, message in problems]


def load_builtin(name: str) -> Scenario:
    """Load a built-in scenario by name; an unknown name lists the known ones."""
    names = builtin_names()
    if name not in names:
        raise ConfigError(f"unknown scenario {name!r}; built-in scenarios: {', '.join(names)}")
    return load_scenario_file(_builtin_dir() / f"{name}.toml")

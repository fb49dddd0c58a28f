"""Scenario files: who does what in the simulated cell, and when (docs/scenarios.md).

A scenario is a TOML file validated into :class:`Scenario`. The built-in ones
live in ``flexfence/sim/scenarios/NAME.toml``. Every problem in a file is
reported with its key path and line.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from flexfence.config import load_toml_model
from flexfence.errors import ConfigError

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Joints = tuple[float, float, float, float, float, float]

MAX_WALK_SPEED_M_S = 1.6  # issue 2: people walk at up to 1.6 m/s (EN 999 walking speed)
MAX_REACH_SPEED_M_S = 2.0  # issue 2: an arm reaches at up to 2.0 m/s (EN 999 hand speed)


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Walk(_Strict):
    """Walk in a straight line to ``to_m`` (x, y in metres)."""

    type: Literal["walk"]
    to_m: Vec2
    speed_m_s: float = Field(1.2, gt=0.0, le=MAX_WALK_SPEED_M_S)


class Stand(_Strict):
    """Stand still for ``duration_s``."""

    type: Literal["stand"]
    duration_s: float = Field(gt=0.0)


class Crouch(_Strict):
    """Go down into a crouch, stay, come back up; ``depth_m`` is how far the hips drop."""

    type: Literal["crouch"]
    duration_s: float = Field(gt=0.0)
    depth_m: float = Field(0.45, gt=0.0, le=0.7)


class Reach(_Strict):
    """Reach with one arm to a point, or to the surface of a robot link, hold, and withdraw."""

    type: Literal["reach"]
    target_m: Vec3 | None = None
    target_robot_link: str | None = None
    arm: Literal["right", "left"] = "right"
    speed_m_s: float = Field(1.5, gt=0.0, le=MAX_REACH_SPEED_M_S)
    hold_s: float = Field(1.0, ge=0.0)

    @model_validator(mode="after")
    def _one_target(self) -> Reach:
        if (self.target_m is None) == (self.target_robot_link is None):
            raise ValueError("give exactly one of target_m or target_robot_link")
        return self


class SetDown(_Strict):
    """Set a carried object down on the floor in front of the person."""

    type: Literal["set_down"]
    object: str
    duration_s: float = Field(1.0, gt=0.0)


Action = Annotated[Walk | Stand | Crouch | Reach | SetDown, Field(discriminator="type")]


class PersonSpec(_Strict):
    """A person: where they enter, what they wear and do."""

    name: str = Field(min_length=1)
    start_m: Vec2
    heading_deg: float | None = Field(
        None, description="Initial facing direction; default: towards the first walk target."
    )
    height_m: float = Field(1.78, ge=1.2, le=2.1)
    clothing: Literal["normal", "dark"] = "normal"
    enter_s: float = Field(0.0, ge=0.0, description="Time the person appears in the cell.")
    actions: list[Action] = Field(default_factory=list)


class ObjectSpec(_Strict):
    """A box: placed on the floor, or carried in by a person and maybe set down."""

    name: str = Field(min_length=1)
    size_m: Vec3 = (0.4, 0.3, 0.3)
    position_m: Vec2 | None = None
    carried_by: str | None = None
    material: Literal["cardboard", "dark"] = "cardboard"

    @model_validator(mode="after")
    def _placed_or_carried(self) -> ObjectSpec:
        if (self.position_m is None) == (self.carried_by is None):
            raise ValueError("give exactly one of position_m or carried_by")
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
    dwell_s: float = Field(0.5, ge=0.0, description="Pause at each waypoint.")
    stop_at_s: float | None = Field(None, ge=0.0, description="Robot stands still from then on.")
    tool_marker_radius_m: float | None = Field(
        None,
        gt=0.0,
        le=0.15,
        description="The robot carries a reflective ball of this radius centred on its TCP "
        "(the automated calibration of thesis 7.2).",
    )


class Scenario(_Strict):
    """A complete scenario."""

    name: str = Field(min_length=1)
    description: str = ""
    seed: int = 0
    duration_s: float = Field(10.0, gt=0.0)
    markers: bool = Field(False, description="Place the three reference balls (thesis 3.3).")
    robot: RobotProgram = RobotProgram()
    people: list[PersonSpec] = Field(default_factory=list)
    objects: list[ObjectSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _references(self) -> Scenario:
        people = [p.name for p in self.people]
        if len(set(people)) != len(people):
            raise ValueError(f"person names must be unique, got {people}")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        for obj in self.objects:
            if obj.carried_by is not None and obj.carried_by not in people:
                raise ValueError(
                    f"object {obj.name!r} is carried by unknown person {obj.carried_by!r}"
                )
        for person in self.people:
            for action in person.actions:
                if isinstance(action, SetDown):
                    carried = [o.name for o in self.objects if o.carried_by == person.name]
                    if action.object not in carried:
                        raise ValueError(
                            f"{person.name!r} sets down {action.object!r} but carries {carried}"
                        )
        return self


def _builtin_dir() -> Path:
    return Path(str(resources.files("flexfence.sim") / "scenarios"))


def builtin_names() -> list[str]:
    """Names of the built-in scenarios, sorted."""
    return sorted(path.stem for path in _builtin_dir().glob("*.toml"))


def load_scenario_file(path: str | Path) -> Scenario:
    """Load a scenario from a TOML file; problems raise :class:`ConfigError` with key and line."""
    return load_toml_model(path, Scenario, "problem(s) in scenario")


def load_builtin(name: str) -> Scenario:
    """Load a built-in scenario by name; an unknown name lists the known ones."""
    names = builtin_names()
    if name not in names:
        raise ConfigError(f"unknown scenario {name!r}; built-in scenarios: {', '.join(names)}")
    return load_scenario_file(_builtin_dir() / f"{name}.toml")

"""The simulated work cell: robot, people, objects and cameras, all driven by time.

A :class:`SimWorld` is a pure function of time plus one seeded random
stream per camera, so a run is reproducible bit for bit from its scenario and
seed, and a camera's frames do not depend on how often or in which order the
other cameras are read.

Who moves the robot, at every step (docs/simulation.md): a joint hold set by
:meth:`SimWorld.set_robot_joints` if there is one, else
:attr:`SimWorld.joint_source` (a callable ``t_s -> q_rad (6,)``; the runtime
sets it to the simulated controller's motion core) if set, else the
scenario's scripted work routine.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from flexfence.config import CellConfig
from flexfence.geometry.capsules import (
    Capsule,
    distances_to_groups,
    min_capsule_distance,
    points_capsules_distance,
)
from flexfence.planning.routine import RobotRoutine
from flexfence.robot import kinematics
from flexfence.robot.description import RobotDescription, ThesisDescription
from flexfence.sim.camera import Render, SimCamera
from flexfence.sim.checks import area_boxes
from flexfence.sim.layout import REFERENCE_MARKERS, REFLECTIVITY, CellLayout
from flexfence.sim.objects import ObjectTrack, PlacedBox
from flexfence.sim.obstacles import FloorPlan
from flexfence.sim.people import plan_people
from flexfence.sim.scenario import Scenario
from flexfence.sim.scene import (
    LABEL_BACKGROUND,
    LABEL_MARKER,
    LABEL_NONE,
    LABEL_OBJECT_FIRST,
    LABEL_PERSON_FIRST,
    LABEL_ROBOT,
    CellScene,
)

CAPSULES_PER_PERSON = 10

SEEN_CONTACT_M = 0.02
"""A touch is in view when a camera sees a point of the person's surface this near the
robot's surface (true geometry): the rim of the touching part, not only the arm above it."""

# Body parts that wear the "dark" clothes of a dark-clothed person (grey jeans, black shirt).
_DARK_PARTS = ("torso", "thigh", "shin", "upper_arm")


@dataclass(frozen=True)
class GroundTruth:
    """The exact state of the cell at one instant, and per camera its label image.

    ``labels`` maps camera id to an int16 (H, W) image: 0 no hit, 1 static
    background, 2 robot, 3 reference marker, 10 + i person i, 100 + j object j.
    ``contact_seen`` maps each person touching the robot to whether a camera sees the
    touch (:meth:`SimWorld.contact_seen`); empty unless it was computed.
    """

    timestamp: float
    robot_joints_rad: NDArray[np.float64]
    robot: list[Capsule]
    people: dict[str, list[Capsule]]
    objects: dict[str, PlacedBox]
    labels: dict[str, NDArray[np.int16]] = field(default_factory=dict)
    contact_seen: dict[str, bool] = field(default_factory=dict)

    def min_distance_robot_person(self) -> dict[str, float]:
        """Surface distance in metres from the robot to each present person (< 0: contact)."""
        return {
            name: min_capsule_distance(self.robot, capsules)
            for name, capsules in self.people.items()
            if capsules
        }

    def separation_m(self) -> NDArray[np.float32]:
        """float32 (P,), per person in scenario order: the smallest distance in metres
        between their capsules and the robot's (base and links, the capsules contact is
        judged on); negative = overlap, NaN = not in the cell."""
        return np.array(
            [
                min_capsule_distance(self.robot, capsules) if capsules else np.nan
                for capsules in self.people.values()
            ],
            dtype=np.float32,
        )

    def contact(self) -> NDArray[np.bool_]:
        """bool (P,): person touches the robot (separation <= 0)."""
        with np.errstate(invalid="ignore"):
            return np.asarray(self.separation_m() <= 0.0, dtype=bool)


class SimWorld:
    """The simulated cell for one scenario.

    Parameters
    ----------
    scenario:
        What happens in the cell.
    config:
        The cell's configuration (cameras, noise).
    seed:
        Overrides the scenario's seed for the cameras' noise and timing when given.
        Where people ``wander`` always comes from the scenario's own ``seed``: that
        is the path the scenario's checks have cleared.
    layout:
        The static cell (default: the standard cell of ``docs/simulation.md``
        with the configured wall height); the scenario's reference markers are
        added to it.
    robot:
        The arm standing in the cell, rendered from its capsules (default: the
        thesis's arm); its first capsule is its fixed base. The scenario's joint
        waypoints are its joints, in its axis order.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: CellConfig,
        seed: int | None = None,
        layout: CellLayout | None = None,
        robot: RobotDescription | None = None,
    ) -> None:
        self.scenario = scenario
        self.config = config
        self.seed = scenario.seed if seed is None else seed
        self.arm = kinematics.default_arm()
        self.robot: RobotDescription = robot if robot is not None else ThesisDescription(self.arm)
        self.routine = RobotRoutine(self.robot, scenario.robot)
        self._joints_override: NDArray[np.float64] | None = None
        self._joint_source: Callable[[float], NDArray[np.float64]] | None = None
        floor = FloorPlan.standard()
        planned = plan_people(
            list(enumerate(scenario.people)),
            area_boxes(list(enumerate(scenario.areas)), floor),
            scenario.seed,
            floor,
            {o.name: o.position_m for o in scenario.objects if o.position_m is not None},
        )
        self.people = [person for _, person in planned]
        by_name = {p.spec.name: p for p in self.people}
        self.object_tracks = [ObjectTrack(obj, by_name) for obj in scenario.objects]
        if layout is None:
            layout = CellLayout(wall_height_m=config.sim.wall_height_m)
        if scenario.markers:
            layout = replace(layout, markers=REFERENCE_MARKERS)
        self.layout = layout
        robot_capsules = self.robot.link_capsules(self.routine.start_q)
        if robot_capsules[0].name not in self.robot.fixed_capsules:
            raise ValueError(f"robot {self.robot.name!r}: its first capsule must be its fixed base")
        self.n_robot_links = len(robot_capsules) - 1  # the base is static
        capsule_slots = [(LABEL_ROBOT, REFLECTIVITY["robot"])] * self.n_robot_links
        self.tool_marker_radius_m = scenario.robot.tool_marker_radius_m
        if self.tool_marker_radius_m is not None:
            capsule_slots.append((LABEL_MARKER, REFLECTIVITY["marker"]))
        for i, person in enumerate(self.people):
            label = LABEL_PERSON_FIRST + i
            for part in self._part_names():
                material = "skin" if part in ("head", "forearm") else "clothes"
                if person.spec.clothing == "dark" and part in _DARK_PARTS:
                    material = "dark"
                capsule_slots.append((label, REFLECTIVITY[material]))
        box_slots = [
            (
                LABEL_OBJECT_FIRST + j,
                REFLECTIVITY[obj.material],
                (obj.size_m[0] / 2, obj.size_m[1] / 2, obj.size_m[2] / 2),
            )
            for j, obj in enumerate(scenario.objects)
        ]
        self.scene = CellScene(layout, robot_capsules[0], capsule_slots, box_slots)
        self.cameras = [
            SimCamera(camera, self.scene, texture_seed=self.seed * 1000 + k)
            for k, camera in enumerate(config.cameras)
        ]
        # Each camera draws its noise and its timing from streams of its own.
        streams = np.random.SeedSequence(self.seed % 2**63).spawn(2 * len(self.cameras))
        self.noise_rngs = [np.random.default_rng(s) for s in streams[: len(self.cameras)]]
        self.timing_rngs = [np.random.default_rng(s) for s in streams[len(self.cameras) :]]
        self.label_names = self._label_names()
        self._step: _Step | None = None  # the latest simulation step and its renders
        self._posed_s: float | None = None

    @staticmethod
    def _part_names() -> list[str]:
        # Order of Person.capsules_for: torso, head, then per side thigh, shin, upper arm, forearm.
        return ["torso", "head"] + ["thigh", "shin", "upper_arm", "forearm"] * 2

    def _label_names(self) -> dict[int, str]:
        names = {
            LABEL_NONE: "none",
            LABEL_BACKGROUND: "background",
            LABEL_ROBOT: "robot",
            LABEL_MARKER: "marker",
        }
        for i, person in enumerate(self.people):
            names[LABEL_PERSON_FIRST + i] = f"person:{person.spec.name}"
        for j, obj in enumerate(self.scenario.objects):
            names[LABEL_OBJECT_FIRST + j] = f"object:{obj.name}"
        return names

    # --- the robot -------------------------------------------------------------

    @property
    def joint_source(self) -> Callable[[float], NDArray[np.float64]] | None:
        """Who drives the robot: a callable ``t_s -> q_rad`` (6,) asked at every simulation
        step (the frame's capture time), or None for the scenario's scripted routine."""
        return self._joint_source

    @joint_source.setter
    def joint_source(self, source: Callable[[float], NDArray[np.float64]] | None) -> None:
        self._joint_source = source
        self._forget_steps()

    def set_robot_joints(self, q_rad: NDArray[np.float64] | None) -> None:
        """Hold the robot at ``q_rad`` (6,) from now on; None returns to the routine."""
        if q_rad is not None:
            q_rad = np.asarray(q_rad, dtype=float)
            if q_rad.shape != (6,):
                raise ValueError(f"q_rad must have shape (6,), got {q_rad.shape}")
        self._joints_override = q_rad
        self._forget_steps()

    def tool_marker(self, q_rad: NDArray[np.float64]) -> Capsule:
        """The reflective ball the robot carries, centred on its TCP (a sphere capsule)."""
        if self.tool_marker_radius_m is None:
            raise ValueError("this scenario's robot carries no tool marker")
        centre = self.robot.forward(q_rad)[:3, 3]
        return Capsule(centre, centre.copy(), self.tool_marker_radius_m, "tool_marker")

    def robot_joints_at(self, t_s: float) -> NDArray[np.float64]:
        """float64 (6,) rad: the hold, else the joint source, else the scripted routine."""
        if self._joints_override is not None:
            return self._joints_override.copy()
        if self._joint_source is not None:
            q = np.asarray(self._joint_source(t_s), dtype=np.float64)
            if q.shape != (6,) or not np.all(np.isfinite(q)):
                raise ValueError(f"joint_source({t_s}) must give 6 finite angles, got {q}")
            return q
        return self.routine.joints_at(t_s)

    # --- state and rendering -----------------------------------------------------

    def truth_at(self, t_s: float) -> GroundTruth:
        """Exact geometry of robot, people and objects at ``t_s`` (no labels)."""
        q = self.robot_joints_at(t_s)
        robot = self.robot.link_capsules(q)
        people = {p.spec.name: p.capsules_at(t_s, robot) for p in self.people}
        objects = {}
        for track in self.object_tracks:
            placed = track.pose_at(t_s, robot)
            if placed is not None:
                objects[track.spec.name] = placed
        return GroundTruth(float(t_s), q, robot, people, objects)

    def _forget_steps(self) -> None:
        self._step = None
        self._posed_s = None

    def step(self, t_s: float) -> GroundTruth:
        """The simulation step at ``t_s``: its ground truth (no labels), computed once and
        shared by every camera that renders this instant."""
        t_s = float(t_s)
        if self._step is None or self._step.t_s != t_s:
            truth = self.truth_at(t_s)
            self._step = _Step(t_s, truth, *self._dynamic_geoms(truth))
        return self._step.truth

    def _dynamic_geoms(
        self, truth: GroundTruth
    ) -> tuple[
        list[Capsule | None],
        list[tuple[NDArray[np.float64], float] | None],
        list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    ]:
        moving_robot = truth.robot[1:]
        if self.tool_marker_radius_m is not None:
            moving_robot.append(self.tool_marker(truth.robot_joints_rad))
        capsules: list[Capsule | None] = list(moving_robot)
        spheres = [_capsule_spheres(moving_robot)]
        for person in self.people:
            parts = truth.people[person.spec.name]
            capsules.extend(parts if parts else [None] * CAPSULES_PER_PERSON)
            if parts:
                spheres.append(_capsule_spheres(parts))
        boxes: list[tuple[NDArray[np.float64], float] | None] = []
        for obj in self.scenario.objects:
            placed = truth.objects.get(obj.name)
            if placed is None:
                boxes.append(None)
                continue
            boxes.append((placed.centre_m, placed.yaw_rad))
            radius = np.array([float(np.linalg.norm(placed.half_size_m))])
            spheres.append((placed.centre_m[None, :], radius))
        return capsules, boxes, spheres

    def camera_render(self, index: int, t_s: float, seq: int) -> Render:
        """Camera ``index``'s frame of the step at ``t_s``: rendered once, with that
        camera's own noise stream, and shared by every later request for it."""
        self.step(t_s)
        step = self._step
        assert step is not None
        cached = step.renders.get(index)
        if cached is None:
            if self._posed_s != step.t_s:
                self.scene.set_pose(step.capsules, step.boxes)
                self._posed_s = step.t_s
            cached = self.cameras[index].render(self.noise_rngs[index], step.t_s, seq, step.spheres)
            step.renders[index] = cached
        if cached.frame.seq != seq:
            return replace(cached, frame=replace(cached.frame, seq=int(seq)))
        return cached

    def render(self, t_s: float, seq: int = 0) -> tuple[list[Render], GroundTruth]:
        """Every camera's frame of the step at ``t_s`` and the ground truth with labels.

        A step is rendered once per camera: asking again for the same ``t_s``
        returns the same frames. ``contact_seen`` is left empty (it costs a few
        tenths of a millisecond a step): :meth:`contact_seen` computes it where it
        is wanted, as the lock-step evaluation does.
        """
        truth = self.step(t_s)
        renders = [self.camera_render(k, t_s, seq) for k in range(len(self.cameras))]
        labels = {c.config.id: r.labels for c, r in zip(self.cameras, renders, strict=True)}
        return renders, replace(truth, labels=labels)

    @staticmethod
    def contact_seen(truth: GroundTruth, views: list[tuple[SimCamera, Render]]) -> dict[str, bool]:
        """Per touching person: does one of the cameras' ``views`` see the touch?

        The touch is seen when a pixel labelled with the person has its true surface
        point within :data:`SEEN_CONTACT_M` of the robot's capsules.

        A camera cannot see a hand that reaches beneath the arm; the evaluation reports
        such hidden contacts apart from the ones perception could flag.
        """
        seen: dict[str, bool] = {}
        gaps = distances_to_groups(truth.robot, truth.people)  # vectorised: nearly always > 0
        for i, (name, capsules) in enumerate(truth.people.items()):
            if not capsules or gaps[name] > 0.0:
                continue
            seen[name] = False
            for camera, render in views:
                index = np.flatnonzero(render.labels.reshape(-1) == LABEL_PERSON_FIRST + i)
                depth = render.true_distance_m.reshape(-1)[index].astype(np.float64)
                good = np.isfinite(depth)
                points = camera.origin_m + camera.rays_world[index[good]] * depth[good, None]
                if np.any(points_capsules_distance(points, truth.robot) <= SEEN_CONTACT_M):
                    seen[name] = True
                    break
        return seen


@dataclass
class _Step:
    """One simulation step: the truth, the posed geoms and each camera's render of it."""

    t_s: float
    truth: GroundTruth
    capsules: list[Capsule | None]
    boxes: list[tuple[NDArray[np.float64], float] | None]
    spheres: list[tuple[NDArray[np.float64], NDArray[np.float64]]]
    renders: dict[int, Render] = field(default_factory=dict)


def _capsule_spheres(
    capsules: list[Capsule],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """End spheres of capsules: centres (2k, 3) and radii (2k,)."""
    centres = np.array([p for c in capsules for p in (c.a_m, c.b_m)], dtype=float)
    radii = np.array([c.radius_m for c in capsules for _ in (0, 1)], dtype=float)
    return centres, radii

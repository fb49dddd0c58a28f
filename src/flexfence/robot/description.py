"""What the fence needs to know of a robot arm: joints, forward kinematics, capsules.

A :class:`RobotDescription` is the arm as perception and the planner's separation see
it: the joint names and limits in the controller's axis order, the TCP pose of a joint
vector, and the capsules that bound every link at that joint vector (conservative:
every surface point of a link's collision geometry is inside its capsule). Two kinds
implement it:

* :class:`ThesisDescription`, the thesis's arm (:func:`flexfence.robot.kinematics.default_arm`,
  Thesis 3.1): its DH chain and its six capsules, exactly as
  :mod:`flexfence.robot.kinematics` computes them;
* :class:`flexfence.robot.urdf.UrdfDescription`, any arm from its URDF.

:func:`load_description` picks one from the ``robot.model`` setting.

Frames: the robot base frame (origin on the floor at the base centre, z up); metres,
radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flexfence.geometry.capsules import Capsule
from flexfence.robot import kinematics

FloatArray = NDArray[np.float64]

#: The ``robot.model`` value of the thesis's arm.
THESIS_MODEL = "thesis"


@runtime_checkable
class RobotDescription(Protocol):
    """An arm as the fence sees it (module docstring)."""

    @property
    def name(self) -> str:
        """A short name of the arm (``thesis``, the URDF's robot name)."""
        ...

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The actuated joints in the controller's axis order."""
        ...

    @property
    def joint_min_rad(self) -> FloatArray:
        """float64 (n,), lower joint limits, radians."""
        ...

    @property
    def joint_max_rad(self) -> FloatArray:
        """float64 (n,), upper joint limits, radians."""
        ...

    @property
    def max_joint_speed_rad_s(self) -> FloatArray:
        """float64 (n,), joint speed limits, rad/s, positive."""
        ...

    @property
    def max_joint_accel_rad_s2(self) -> FloatArray:
        """float64 (n,), joint acceleration limits, rad/s^2, positive."""
        ...

    @property
    def capsule_names(self) -> tuple[str, ...]:
        """The names of :meth:`link_capsules`, in order."""
        ...

    @property
    def fixed_capsules(self) -> frozenset[str]:
        """Capsules that no joint moves (the base standing on the floor)."""
        ...

    def forward(self, q_rad: ArrayLike) -> FloatArray:
        """``T_base_tcp``, float64 (4, 4), metres, of joint angles ``q_rad`` (n,) radians."""
        ...

    def link_capsules(self, q_rad: ArrayLike) -> list[Capsule]:
        """The capsules bounding the arm at ``q_rad`` (n,) rad, base frame, metres."""
        ...


class ThesisDescription:
    """The thesis's arm (Thesis 3.1) behind the :class:`RobotDescription` interface.

    Every call is the one of :mod:`flexfence.robot.kinematics`, so results are bit for
    bit those of ``kinematics.forward`` and ``kinematics.link_capsules``.

    >>> d = ThesisDescription()
    >>> d.capsule_names[:2], len(d.link_capsules(np.zeros(6)))
    (('base', 'shoulder'), 6)
    """

    def __init__(self, arm: kinematics.ArmModel | None = None) -> None:
        self.arm = arm if arm is not None else kinematics.default_arm()

    @property
    def name(self) -> str:
        return THESIS_MODEL

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(f"axis_{i + 1}" for i in range(kinematics.N_AXES))

    @property
    def joint_min_rad(self) -> FloatArray:
        return np.asarray(self.arm.joint_min_rad, dtype=np.float64)

    @property
    def joint_max_rad(self) -> FloatArray:
        return np.asarray(self.arm.joint_max_rad, dtype=np.float64)

    @property
    def max_joint_speed_rad_s(self) -> FloatArray:
        return np.asarray(self.arm.max_joint_speed_rad_s, dtype=np.float64)

    @property
    def max_joint_accel_rad_s2(self) -> FloatArray:
        return np.asarray(self.arm.max_joint_accel_rad_s2, dtype=np.float64)

    @property
    def capsule_names(self) -> tuple[str, ...]:
        return kinematics.CAPSULE_NAMES

    @property
    def fixed_capsules(self) -> frozenset[str]:
        return kinematics.FIXED_CAPSULES

    def forward(self, q_rad: ArrayLike) -> FloatArray:
        return kinematics.forward(self.arm, q_rad)

    def link_capsules(self, q_rad: ArrayLike) -> list[Capsule]:
        return kinematics.link_capsules(self.arm, q_rad)


def as_description(arm: kinematics.ArmModel | RobotDescription | None) -> RobotDescription:
    """``arm`` as a description: an ``ArmModel`` wrapped, None the thesis's arm."""
    if arm is None or isinstance(arm, kinematics.ArmModel):
        return ThesisDescription(arm)
    return arm


def base_cylinder(robot: RobotDescription) -> tuple[float, float]:
    """``(radius_m, height_m)`` of the fixed base standing on the floor around the origin.

    The thesis's arm: its base cylinder (``ArmModel.base_radius_m``, ``base_height_m``);
    other arms: the widest fixed capsule's radius and the top of the fixed capsules
    at their highest (the thesis's robot method finds the robot as the region that holds
    this base's circle, Thesis 5.2.4.3).
    """
    if isinstance(robot, ThesisDescription):
        return robot.arm.base_radius_m, robot.arm.base_height_m
    fixed = [
        c
        for c in robot.link_capsules(np.zeros(len(robot.joint_names)))
        if c.name in robot.fixed_capsules
    ]
    if not fixed:
        raise ValueError(f"robot {robot.name!r} has no fixed base capsule")
    radius = max(c.radius_m for c in fixed)
    height = max(max(float(c.a_m[2]), float(c.b_m[2])) + c.radius_m for c in fixed)
    return radius, height


def require_thesis_arm(model: str, command: str) -> None:
    """Refuse a URDF ``robot.model`` where ``command`` runs the thesis's arm only.

    The planner (its reachability and link speeds), the simulated controller (its
    analytic inverse kinematics) and the calibration procedures are built on the
    thesis's DH arm; a URDF arm drives perception and the simulated cell in the
    evaluation of the model method (docs/robot.md, Any arm from its URDF).

    Raises
    ------
    ConfigError
        Naming the key, the model and the command.
    """
    if model != THESIS_MODEL:
        from flexfence.errors import ConfigError

        raise ConfigError(
            f"robot.model = {model!r}: {command} runs the thesis's arm only; an arm from "
            "its URDF drives perception and the simulated cell in "
            "benchmarks/perception_model_quality.py --robot (docs/robot.md, Any arm from "
            "its URDF)"
        )


def load_description(
    model: str, joints: Sequence[str] = (), *, base_dir: Path | None = None
) -> RobotDescription:
    """The arm of the ``robot.model`` setting: ``"thesis"`` or the path of a ``.urdf`` file.

    ``joints`` names the URDF's joints in the controller's axis order (empty: the
    URDF's actuated joints in the order of its chain from the base). A relative path is
    taken from ``base_dir`` (the config file's folder) when given.

    Raises
    ------
    ValueError
        On a model that is neither ``thesis`` nor a ``.urdf`` path; a URDF problem
        (missing file, mesh, joint) names the file and what is wrong.
    """
    if model == THESIS_MODEL:
        if joints:
            raise ValueError("robot.joints applies to a URDF model only, not to 'thesis'")
        return ThesisDescription()
    path = Path(model)
    if path.suffix.lower() != ".urdf":
        raise ValueError(f"robot.model must be 'thesis' or the path of a .urdf file, got {model!r}")
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    from flexfence.robot.urdf import UrdfDescription  # needs yourdfpy and trimesh

    return UrdfDescription.load(path, joints)

"""Any arm from its URDF: forward kinematics and capsules that bound each link.

:class:`UrdfDescription` reads a URDF with ``yourdfpy`` (joints, origins, axes, limits,
collision elements) and ``trimesh`` (collision meshes), and implements
:class:`~flexfence.robot.description.RobotDescription`:

* forward kinematics: each link's pose is its parent's times the joint origin times
  the joint motion (a rotation about the joint axis for ``revolute`` and
  ``continuous``, a shift along it for ``prismatic``), the same chain ``yourdfpy``
  computes, in plain numpy so that a frame costs no scene-graph update;
* capsules: one per link that has collision geometry, fitted once in the link's frame
  by :func:`fit_capsule` and carried by the link's pose. The fit is conservative by
  construction: every mesh vertex, every box corner, every sphere and both end discs
  of every cylinder are inside the capsule, and since a capsule is convex, so is
  every surface point of the link's collision geometry.

:func:`urdf_of_arm` writes the thesis's arm (Thesis 3.1) as a URDF whose links carry its
capsules (a cylinder and its two end spheres each); loading it gives the thesis's
forward kinematics and capsules back (docs/robot.md, Any arm from its URDF).

The robot base frame is the URDF's root link; the TCP is the link ``tcp_link``
(``tool0`` where the URDF has one, else the child of the last actuated joint).
Metres, radians.
"""

from __future__ import annotations

import functools
import math
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from flexfence.geometry.capsules import Capsule
from flexfence.robot import kinematics

FloatArray = NDArray[np.float64]

_MOVING_TYPES = ("revolute", "continuous", "prismatic")
# Cylinders' end discs are bounded by their end spheres; this many radii are tried per axis.
_RADIUS_STEPS = 24
# The search only makes a capsule smaller (it holds every ball whatever it finds): a few
# hundred steps bring it within a millimetre of its best.
_NELDER_MEAD = {"xatol": 1e-6, "fatol": 1e-12, "maxfev": 400}
# Nelder-Mead starts from the best this many of the candidate lines.
_STARTS = 3
# Candidate directions tried besides the principal axes and the frame's axes.
_DIRECTIONS = 64


#: A URDF has no acceleration limits; the simulated controller and the scripted routines
#: take this many times each joint's speed limit per second (full speed in 0.25 s; the
#: thesis arm's take 0.26 to 0.33 s).
ACCEL_PER_SPEED_PER_S = 4.0


class UrdfError(ValueError):
    """A URDF the fence cannot use; the message names the file and what is wrong."""


# --------------------------------------------------------------------------- capsule fit


@dataclass(frozen=True)
class LocalCapsule:
    """A capsule fixed in a link's frame: segment ``a_m``-``b_m`` (3,), radius, metres."""

    a_m: FloatArray
    b_m: FloatArray
    radius_m: float

    def volume_m3(self) -> float:
        r, length = self.radius_m, float(np.linalg.norm(self.b_m - self.a_m))
        return math.pi * r * r * length + 4.0 / 3.0 * math.pi * r**3


def _capsule_on_line(
    centres: FloatArray,
    radii: FloatArray,
    origin: FloatArray,
    axis: FloatArray,
    fine: bool = True,
) -> LocalCapsule:
    """The smallest-volume capsule on the line ``origin + t axis`` holding every ball.

    ``centres`` (N, 3), ``radii`` (N,), metres. For a radius ``R`` the segment
    ``[t0, t1]`` must come within ``h_i = sqrt((R - r_i)^2 - d_i^2)`` of each ball's
    axial coordinate ``t_i`` (``d_i`` its distance from the line), so ``t0 = min(t_i +
    h_i)`` and ``t1 = max(t_i - h_i)``: every ball is inside whatever ``R`` is tried.
    """
    rel = centres - origin
    t = rel @ axis
    d = np.linalg.norm(rel - t[:, None] * axis, axis=1)
    r_min = float(np.max(d + radii))
    span = float(np.ptp(t)) + 2.0 * float(np.max(radii))
    step = span / (2.0 * _RADIUS_STEPS)
    R = r_min + step * np.arange(_RADIUS_STEPS + 1)  # (K,) a coarse grid, then a fine one
    volume, t0, t1 = _volumes(t, d, radii, R)
    k = int(np.argmin(volume))
    if not fine:  # the search's coarse grid; the final capsule takes the fine one too
        return LocalCapsule(origin + t0[k] * axis, origin + t1[k] * axis, float(R[k]))
    R = np.maximum(r_min, R[k] + step * np.linspace(-1.0, 1.0, 2 * _RADIUS_STEPS + 1))
    volume, t0, t1 = _volumes(t, d, radii, R)
    k = int(np.argmin(volume))
    return LocalCapsule(origin + t0[k] * axis, origin + t1[k] * axis, float(R[k]))


def _volumes(
    t: FloatArray, d: FloatArray, radii: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per radius ``R`` (K,): the capsule's volume (m^3) and its segment ``t0``, ``t1``
    (K,) along the line, for balls at axial ``t`` and distance ``d`` (N,) from it."""
    h = np.sqrt(np.maximum((R[:, None] - radii) ** 2 - d**2, 0.0))  # (K, N)
    t0, t1 = np.min(t + h, axis=1), np.max(t - h, axis=1)
    # Where t0 > t1 every ball fits a sphere on the line: centre it in the free range.
    mid = 0.5 * (t0 + t1)
    t0, t1 = np.where(t0 > t1, mid, t0), np.where(t0 > t1, mid, t1)
    return math.pi * R * R * (t1 - t0) + 4.0 / 3.0 * math.pi * R**3, t0, t1


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def _axis_of(angles: FloatArray) -> FloatArray:
    """A unit vector of the spherical angles (polar, azimuth), radians."""
    polar, azimuth = float(angles[0]), float(angles[1])
    return np.array(
        [math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)]
    )


def fit_capsule(centres: ArrayLike, radii: ArrayLike | None = None) -> LocalCapsule:
    """A small capsule holding every ball (``centres`` (N, 3), ``radii`` (N,), metres).

    Mesh vertices are balls of radius 0. Candidate lines: the principal axes of the
    centres and the frame's x, y and z axes through their centroid; the best is then
    refined by Nelder-Mead over the line's direction and offset. Whatever the search
    finds, :func:`_capsule_on_line` makes the capsule hold every ball, so the fit is
    conservative by construction; the search only makes it small.

    >>> cap = fit_capsule([[0, 0, 0], [0, 0, 1.0]], [0.1, 0.1])
    >>> round(cap.radius_m, 9), np.round(cap.b_m - cap.a_m, 9).tolist()
    (0.1, [0.0, 0.0, 1.0])
    """
    c = np.atleast_2d(np.asarray(centres, dtype=np.float64))
    r = np.zeros(len(c)) if radii is None else np.asarray(radii, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0 or r.shape != (len(c),):
        raise ValueError(f"fit_capsule needs centres (N, 3) and radii (N,), got {c.shape}")
    c, r = _hull_balls(c, r)
    first = c[0].copy()
    centroid = c.mean(axis=0)
    if len(c) == 1:
        return LocalCapsule(c[0].copy(), c[0].copy(), float(r[0]))
    _, _, vt = np.linalg.svd(c - centroid, full_matrices=False)
    directions = [*vt, *np.eye(3), *_hemisphere(_DIRECTIONS)]
    starts = sorted(
        (_capsule_on_line(c, r, _centred(c, r, centroid, a), a, fine=False) for a in directions),
        key=LocalCapsule.volume_m3,
    )
    scale = float(np.max(np.linalg.norm(c - centroid, axis=1))) or 1.0
    # The volume has local minima over the line: refine the best few starts, keep the best.
    cap = min(
        (_refine(c, r, centroid, scale, start) for start in starts[:_STARTS]),
        key=LocalCapsule.volume_m3,
    )
    # Orient the segment from the end nearer the first ball (a capsule written as its two
    # end spheres and a cylinder reads back with its ends in the written order).
    if np.linalg.norm(cap.a_m - first) > np.linalg.norm(cap.b_m - first):
        cap = LocalCapsule(cap.b_m, cap.a_m, cap.radius_m)
    return cap


def _hemisphere(n: int) -> list[FloatArray]:
    """``n`` unit vectors spread evenly over the upper hemisphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - k / n
    azimuth = math.pi * (3.0 - math.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    return list(np.stack([rho * np.cos(azimuth), rho * np.sin(azimuth), z], axis=1))


def _centred(c: FloatArray, r: FloatArray, centroid: FloatArray, axis: FloatArray) -> FloatArray:
    """A point of the line along ``axis`` through the middle of the balls' extent across it."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    u = _unit(np.cross(axis, helper))
    v = np.cross(axis, u)
    pu, pv = (c - centroid) @ u, (c - centroid) @ v
    mid_u = 0.5 * (float(np.max(pu + r)) + float(np.min(pu - r)))
    mid_v = 0.5 * (float(np.max(pv + r)) + float(np.min(pv - r)))
    return np.asarray(centroid + mid_u * u + mid_v * v, dtype=np.float64)


def _refine(
    c: FloatArray, r: FloatArray, centroid: FloatArray, scale: float, start: LocalCapsule
) -> LocalCapsule:
    """``start`` improved by Nelder-Mead over its line's direction (two angles) and offset
    in the line's normal plane (two, in units of ``scale`` metres); never worse."""
    along = start.b_m - start.a_m
    if not np.linalg.norm(along) > 0.0:
        return start
    axis0 = _unit(along)
    ref = np.array(
        [
            math.acos(max(-1.0, min(1.0, float(axis0[2])))),
            math.atan2(float(axis0[1]), float(axis0[0])),
        ]
    )
    # The start's line passes its own segment; measure the offset from there.
    base = start.a_m + float((centroid - start.a_m) @ axis0) * axis0

    def line(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        axis = _axis_of(ref + x[:2])
        helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
        u = _unit(np.cross(axis, helper))
        v = np.cross(axis, u)
        return base + scale * (x[2] * u + x[3] * v), axis

    def volume(x: FloatArray) -> float:
        return _capsule_on_line(c, r, *line(x), fine=False).volume_m3()

    found = minimize(volume, np.zeros(4), method="Nelder-Mead", options=_NELDER_MEAD)
    refined = _capsule_on_line(c, r, *line(np.asarray(found.x)))
    return refined if refined.volume_m3() < start.volume_m3() else start


def _hull_balls(centres: FloatArray, radii: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The balls with only the convex-hull vertices of the points (radius 0) kept, in
    their order (the first ball stays first).

    A capsule is convex: it holds a set of points if and only if it holds their hull's
    vertices, so the fit needs no others (a mesh's thousands of vertices become hundreds).
    """
    points = np.flatnonzero(radii == 0.0)
    if len(points) < 5:
        return centres, radii
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(centres[points])
    except QhullError:  # flat or degenerate: keep every point
        return centres, radii
    keep = radii > 0.0
    keep[points[hull.vertices]] = True
    keep[0] = True
    return centres[keep], radii[keep]


# --------------------------------------------------------------------------- geometry


def _balls_of_geometry(
    geometry: object, origin: FloatArray, urdf_path: Path, link: str
) -> tuple[FloatArray, FloatArray]:
    """Balls (centres (N, 3), radii (N,)) in the link frame whose hull holds one element."""
    box = getattr(geometry, "box", None)
    cylinder = getattr(geometry, "cylinder", None)
    sphere = getattr(geometry, "sphere", None)
    mesh = getattr(geometry, "mesh", None)
    if box is not None:
        half = 0.5 * np.asarray(box.size, dtype=np.float64)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        local, radii = signs * half, np.zeros(8)
    elif cylinder is not None:
        half_length = 0.5 * float(cylinder.length)
        local = np.array([[0.0, 0.0, -half_length], [0.0, 0.0, half_length]])
        radii = np.full(2, float(cylinder.radius))
    elif sphere is not None:
        local, radii = np.zeros((1, 3)), np.array([float(sphere.radius)])
    elif mesh is not None:
        local = _mesh_vertices(mesh, urdf_path, link)
        radii = np.zeros(len(local))
    else:
        raise UrdfError(f"{urdf_path}: link {link!r} has a collision element without geometry")
    centres = local @ origin[:3, :3].T + origin[:3, 3]
    return centres, radii


def _resolve_mesh(filename: str, urdf_path: Path, link: str) -> Path:
    """The file of a mesh reference: relative to the URDF, ``file://`` or ``package://``.

    A ``package://NAME/REST`` reference is looked up as ``REST`` beside the URDF, then
    under a folder ``NAME`` in the URDF's folder or any folder above it.
    """
    base = urdf_path.parent
    tried: list[Path] = []
    if filename.startswith("file://"):
        tried.append(Path(filename[len("file://") :]))
    elif filename.startswith("package://"):
        package, _, rest = filename[len("package://") :].partition("/")
        tried.append(base / rest)
        tried.extend(folder / package / rest for folder in (base, *base.parents))
    else:
        tried.append(base / filename)
    for path in tried:
        if path.is_file():
            return path
    raise UrdfError(f"{urdf_path}: collision mesh {filename!r} of link {link!r} not found")


def _mesh_vertices(mesh: object, urdf_path: Path, link: str) -> FloatArray:
    import trimesh

    path = _resolve_mesh(str(getattr(mesh, "filename", "")), urdf_path, link)
    try:
        loaded = trimesh.load(str(path), force="mesh")
    except Exception as exc:
        raise UrdfError(f"{urdf_path}: cannot read mesh {path} of link {link!r}: {exc}") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1:] != (3,) or len(vertices) == 0:
        raise UrdfError(f"{urdf_path}: mesh {path} of link {link!r} has no vertices")
    scale = getattr(mesh, "scale", None)
    if scale is not None:
        vertices = vertices * np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    return vertices


# --------------------------------------------------------------------------- kinematics


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str
    parent: str
    child: str
    origin: FloatArray  # (4, 4), the child's frame in the parent's at zero motion
    axis: FloatArray  # (3,), unit, in the child's frame
    index: int  # the joint's entry in q (controller axis order); -1 for a fixed joint


def _tool_end(joints: Sequence[_Joint]) -> str:
    """The link reached from the last actuated joint's child down fixed joints (first each)."""
    link = next(j for j in reversed(joints) if j.index >= 0).child
    while True:
        nxt = next((j.child for j in joints if j.parent == link and j.index < 0), None)
        if nxt is None:
            return link
        link = nxt


def _motion(joint: _Joint, q: float) -> FloatArray:
    """float64 (4, 4): the joint's motion by ``q`` (rad or m) about or along its axis."""
    T = np.eye(4)
    if joint.kind == "prismatic":
        T[:3, 3] = joint.axis * q
    else:
        T[:3, :3] = Rotation.from_rotvec(joint.axis * q).as_matrix()
    return T


class UrdfDescription:
    """An arm from its URDF (module docstring); build it with :meth:`load`.

    Attributes
    ----------
    name: the URDF's robot name.
    path: the URDF file.
    base_link, tcp_link: the root link (the robot base frame) and the TCP link.
    local_capsules: per capsule link, its capsule in the link's frame.
    """

    def __init__(
        self,
        name: str,
        path: Path,
        joints: Sequence[_Joint],
        joint_limits: tuple[FloatArray, FloatArray, FloatArray],
        base_link: str,
        tcp_link: str,
        local_capsules: dict[str, LocalCapsule],
    ) -> None:
        self.name = name
        self.path = path
        self._joints = list(joints)  # parents before children
        self._limits = joint_limits
        self.base_link = base_link
        self.tcp_link = tcp_link
        self.local_capsules = local_capsules
        self._order = sorted((j for j in joints if j.index >= 0), key=lambda j: j.index)
        moved = {base_link: False}
        for j in self._joints:
            moved[j.child] = moved[j.parent] or j.index >= 0
        self._moved = moved

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(
        cls, path: Path | str, joints: Sequence[str] = (), tcp_link: str | None = None
    ) -> UrdfDescription:
        """Read ``path``; ``joints`` names the actuated joints in the controller's axis
        order (empty: the URDF's, parents before children).

        Raises
        ------
        UrdfError
            Missing or unreadable file or mesh, an unknown or missing joint name, a
            mimic or floating joint, no collision geometry at all.
        """
        path = Path(path)
        if not path.is_file():
            raise UrdfError(f"{path}: URDF file not found")
        stat = path.stat()
        # Fitting the capsules takes a while; the same file loaded again reuses them.
        return _load_cached(str(path), stat.st_mtime_ns, stat.st_size, tuple(joints), tcp_link)

    @classmethod
    def _load(cls, path: Path, joints: Sequence[str], tcp_link: str | None) -> UrdfDescription:
        import yourdfpy

        try:
            urdf = yourdfpy.URDF.load(
                str(path),
                build_scene_graph=False,
                load_meshes=False,
                load_collision_meshes=False,
            )
        except Exception as exc:
            raise UrdfError(f"{path}: cannot read the URDF: {exc}") from None
        robot = urdf.robot
        children = {j.child for j in robot.joints}
        roots = [link.name for link in robot.links if link.name not in children]
        if len(roots) != 1:
            raise UrdfError(f"{path}: the links must form one tree, found roots {roots}")
        root = roots[0]
        order: list[Any] = []
        frontier = [root]
        while frontier:  # parents before children, in the file's order among siblings
            link = frontier.pop(0)
            for j in robot.joints:
                if j.parent == link:
                    order.append(j)
                    frontier.append(j.child)
        actuated = [j.name for j in order if j.type in _MOVING_TYPES]
        for j in order:
            if j.type not in (*_MOVING_TYPES, "fixed"):
                raise UrdfError(
                    f"{path}: joint {j.name!r} is {j.type}; only revolute, "
                    "continuous, prismatic and fixed joints are supported"
                )
            if getattr(j, "mimic", None) is not None:
                raise UrdfError(f"{path}: joint {j.name!r} mimics another; not supported")
        names = list(joints) if joints else actuated
        unknown = [n for n in names if n not in actuated]
        if unknown:
            raise UrdfError(
                f"{path}: robot.joints names {unknown}, not actuated joints of the URDF "
                f"(it has {actuated})"
            )
        missing = [n for n in actuated if n not in names]
        if missing or len(set(names)) != len(names):
            raise UrdfError(
                f"{path}: robot.joints must name every actuated joint once; "
                f"missing {missing}, given {names}"
            )
        index = {n: i for i, n in enumerate(names)}
        parsed = []
        lower, upper, speed = (np.zeros(len(names)) for _ in range(3))
        for j in order:
            kind = j.type
            axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            origin = np.asarray(j.origin if j.origin is not None else np.eye(4), dtype=float)
            k = index.get(j.name, -1)
            if k >= 0:
                if not np.linalg.norm(axis) > 0:
                    raise UrdfError(f"{path}: joint {j.name!r} has a zero axis")
                axis = _unit(axis)
                limit = j.limit
                lo = getattr(limit, "lower", None)
                hi = getattr(limit, "upper", None)
                v = getattr(limit, "velocity", None)
                if kind == "continuous":  # no position limits: one turn either way
                    lo, hi = -2.0 * math.pi, 2.0 * math.pi
                if lo is None or hi is None or not lo < hi or v is None or not v > 0:
                    raise UrdfError(
                        f"{path}: joint {j.name!r} needs a <limit> with lower < upper and a "
                        "positive velocity"
                    )
                lower[k], upper[k], speed[k] = float(lo), float(hi), float(v)
            parsed.append(_Joint(j.name, kind, j.parent, j.child, origin, axis, k))
        links = {link.name: link for link in robot.links}
        if tcp_link is None:
            tcp_link = "tool0" if "tool0" in links else _tool_end(parsed)
        if tcp_link not in links:
            raise UrdfError(f"{path}: TCP link {tcp_link!r} is not a link of the URDF")
        capsules: dict[str, LocalCapsule] = {}
        for link in robot.links:
            balls = [
                _balls_of_geometry(
                    col.geometry,
                    np.asarray(col.origin if col.origin is not None else np.eye(4), dtype=float),
                    path,
                    link.name,
                )
                for col in link.collisions
            ]
            if balls:
                capsules[link.name] = fit_capsule(
                    np.vstack([b[0] for b in balls]), np.concatenate([b[1] for b in balls])
                )
        if not capsules:
            raise UrdfError(f"{path}: no link has collision geometry; capsules need it")
        return cls(robot.name, path, parsed, (lower, upper, speed), root, tcp_link, capsules)

    # ------------------------------------------------------------------ interface

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self._order)

    @property
    def joint_min_rad(self) -> FloatArray:
        return self._limits[0].copy()

    @property
    def joint_max_rad(self) -> FloatArray:
        return self._limits[1].copy()

    @property
    def max_joint_speed_rad_s(self) -> FloatArray:
        return self._limits[2].copy()

    @property
    def max_joint_accel_rad_s2(self) -> FloatArray:
        """A URDF gives no acceleration: :data:`ACCEL_PER_SPEED_PER_S` times the speed limits."""
        return ACCEL_PER_SPEED_PER_S * self._limits[2]

    @property
    def capsule_names(self) -> tuple[str, ...]:
        return tuple(self.local_capsules)

    @property
    def fixed_capsules(self) -> frozenset[str]:
        return frozenset(n for n in self.local_capsules if not self._moved[n])

    def _as_q(self, q_rad: ArrayLike) -> FloatArray:
        q = np.asarray(q_rad, dtype=np.float64)
        n = len(self._order)
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_rad must be {n} finite joint values, got {q}")
        return q

    def link_poses(self, q_rad: ArrayLike) -> dict[str, FloatArray]:
        """Every link's pose in the base frame, float64 (4, 4), at ``q_rad`` (n,)."""
        q = self._as_q(q_rad)
        poses = {self.base_link: np.eye(4)}
        for j in self._joints:
            T = poses[j.parent] @ j.origin
            if j.index >= 0:
                T = T @ _motion(j, float(q[j.index]))
            poses[j.child] = T
        return poses

    def forward(self, q_rad: ArrayLike) -> FloatArray:
        return self.link_poses(q_rad)[self.tcp_link]

    def link_capsules(self, q_rad: ArrayLike) -> list[Capsule]:
        poses = self.link_poses(q_rad)
        out = []
        for name, cap in self.local_capsules.items():
            T = poses[name]
            R, p = T[:3, :3], T[:3, 3]
            out.append(Capsule(R @ cap.a_m + p, R @ cap.b_m + p, cap.radius_m, name))
        return out


@functools.lru_cache(maxsize=8)
def _load_cached(
    path: str, mtime_ns: int, size: int, joints: tuple[str, ...], tcp_link: str | None
) -> UrdfDescription:
    """:meth:`UrdfDescription._load`, once per file version (``mtime_ns``, ``size``)."""
    return UrdfDescription._load(Path(path), joints, tcp_link)


# --------------------------------------------------------------------------- thesis arm


def _origin_xml(T: FloatArray) -> ET.Element:
    with warnings.catch_warnings():
        # At pitch +-90 deg roll and yaw share one axis; scipy picks yaw 0 and says so. The
        # angles still make exactly the rotation, which is all a URDF origin needs.
        warnings.filterwarnings("ignore", "Gimbal lock detected", UserWarning)
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")  # URDF: R = Rz(y) Ry(p) Rx(r)
    return ET.Element(
        "origin",
        xyz=" ".join(repr(float(v)) for v in T[:3, 3]),
        rpy=" ".join(repr(float(v)) for v in rpy),
    )


def _dh_const(a: float, alpha: float, d: float) -> FloatArray:
    """``Tz(d) Tx(a) Rx(alpha)``, float64 (4, 4): the constant part of a DH step."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([[1, 0, 0, a], [0, ca, -sa, 0], [0, sa, ca, d], [0, 0, 0, 1.0]])


def _rz(theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


#: The link of the thesis's URDF that carries each capsule of ``kinematics.CAPSULE_NAMES``
#: (its DH frame index: the capsule is rigid in that frame).
_THESIS_LINK_OF_CAPSULE = {
    "base": 0,
    "shoulder": 1,
    "upper_arm": 2,
    "forearm": 3,
    "wrist": 5,
    "tool": 6,
}
_THESIS_LINKS = ("base", "shoulder", "upper_arm", "forearm", "wrist_roll", "wrist", "tool")


def urdf_of_arm(arm: kinematics.ArmModel | None = None) -> str:
    """The thesis's arm (Thesis 3.1) as URDF text.

    Link ``i`` is the arm after joint ``i`` turned: its frame is DH frame ``i - 1``
    turned by ``theta_i`` (so joint ``i`` turns about the link's own z axis, as URDF
    wants); joint ``i``'s origin is ``Tz(d) Tx(a) Rx(alpha)`` of DH step ``i - 1``
    times ``Rz(theta offset_i)``. Fixed joints add the ``flange`` (DH frame 6) and the
    ``tcp`` (the tool offset). Each capsule of :func:`kinematics.link_capsules` is the
    collision geometry of the link it is rigid in, as a cylinder and its two end
    spheres; the links are named after the capsules (``wrist_roll``, the link of axis
    4, has none: the wrist capsule covers it). Limits and speeds are the arm's.
    """
    arm = arm if arm is not None else kinematics.default_arm()
    n = kinematics.N_AXES
    consts = [
        _dh_const(a, alpha, d)
        for a, alpha, d in zip(arm.dh_a_m, arm.dh_alpha_rad, arm.dh_d_m, strict=True)
    ]
    # Link frames at q = 0: L_i = T_(i-1) Rz(offset_i); T_i = L_i consts_i.
    link_frames = [np.eye(4)]
    T = np.eye(4)
    for i in range(n):
        L = T @ _rz(arm.dh_theta_offset_rad[i])
        link_frames.append(L)
        T = L @ consts[i]
    caps = {c.name: c for c in kinematics.link_capsules(arm, np.zeros(n))}
    robot = ET.Element("robot", name="thesis")
    for link_name in _THESIS_LINKS:
        link = ET.SubElement(robot, "link", name=link_name)
        if link_name not in caps:
            continue
        inv = np.linalg.inv(link_frames[_THESIS_LINK_OF_CAPSULE[link_name]])
        cap = caps[link_name]
        a = inv[:3, :3] @ cap.a_m + inv[:3, 3]
        b = inv[:3, :3] @ cap.b_m + inv[:3, 3]
        for centre in (a, b):
            col = ET.SubElement(link, "collision")
            col.append(_origin_xml(_translation(centre)))
            geom = ET.SubElement(col, "geometry")
            ET.SubElement(geom, "sphere", radius=repr(cap.radius_m))
        length = float(np.linalg.norm(b - a))
        if length > 0.0:
            col = ET.SubElement(link, "collision")
            col.append(_origin_xml(_segment_frame(a, b)))
            geom = ET.SubElement(col, "geometry")
            ET.SubElement(geom, "cylinder", radius=repr(cap.radius_m), length=repr(length))
    for i in range(n):
        joint = ET.SubElement(robot, "joint", name=f"axis_{i + 1}", type="revolute")
        ET.SubElement(joint, "parent", link=_THESIS_LINKS[i])
        ET.SubElement(joint, "child", link=_THESIS_LINKS[i + 1])
        before = np.eye(4) if i == 0 else consts[i - 1]
        joint.append(_origin_xml(before @ _rz(arm.dh_theta_offset_rad[i])))
        ET.SubElement(joint, "axis", xyz="0 0 1")
        ET.SubElement(
            joint,
            "limit",
            lower=repr(arm.joint_min_rad[i]),
            upper=repr(arm.joint_max_rad[i]),
            velocity=repr(arm.max_joint_speed_rad_s[i]),
            effort="1000",
        )
    for name, parent, T_fixed in (
        ("flange", _THESIS_LINKS[n], consts[n - 1]),
        ("tcp", "flange", _translation(np.asarray(arm.tool_offset_m, dtype=float))),
    ):
        ET.SubElement(robot, "link", name=name)
        joint = ET.SubElement(robot, "joint", name=f"{parent}-{name}", type="fixed")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=name)
        joint.append(_origin_xml(T_fixed))
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def _translation(p: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def _segment_frame(a: FloatArray, b: FloatArray) -> FloatArray:
    """A frame at the midpoint of ``a``-``b`` whose z axis runs along it (a cylinder's)."""
    z = _unit(b - a)
    x = _unit(np.cross(np.eye(3)[int(np.argmin(np.abs(z)))], z))
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = 0.5 * (a + b)
    return T

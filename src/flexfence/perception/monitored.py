"""Monitored space as a model: where the cameras can see a person, and where they cannot.

A camera *monitors* a point when a person there would stand out of its
background: the point projects into a pixel whose background is usable
(``~Background.unusable``, Thesis 5.2.1) and lies nearer to the camera, along
that pixel's ray, than the background surface less the offset filter's
tolerance (Thesis 5.2.2.1: only what is nearer than the background by more
than the offset is an intrusion). In front, the surface is the nearer of the
fused and the minimum background (noise never moves it away from the camera);
behind, it is the fused one. The cell is monitored where at least one camera
monitors it (Thesis 7.2: several cameras).

Every sample point of the cell falls into one of these cases:

* **monitored** by some camera;
* **at a surface**: from ``tolerance_m`` in front of to ``surface_depth_m``
  behind the background surface of a camera that sees it there. This band is
  the surface itself and the offset filter's blind layer on it (a body part
  flatter than the offset, lying on a table or the floor, is missed by every
  method of Thesis 5.2.2: the detection capability is the offset filter's);
* **solid**: the floor, the robot's base (a vertical cylinder about the base
  frame's z axis) and any boxes the commissioning declares solid;
* **unmonitored** otherwise: inside the cell volume, up to a person's height,
  hidden behind a background surface for every camera or outside every view.
  A depth image cannot tell a cabinet from a table, so space behind a surface
  (under a table top) is unmonitored, not solid, unless declared.

Unmonitored space is **possibly occupied** (ARCHITECTURE.md, Failing safe)
where a person could be *without being seen*: within ``reach_m`` of a *hiding
place*, through unmonitored space. A hiding place is a spot of the floor where
a crouching person's body (a vertical column of ``body_radius_m`` from the
floor up to ``crouch_height_m``) lies entirely outside the monitored space; a
person anywhere else is seen, and the space next to a seen person is the
separation's business (its shadows, and :attr:`MonitoredSpace.unmonitored` for
the parts of a seen person that may stick out of the view). So an unmonitored
pocket that no hidden person can reach -- behind the robot's base, above the
views over the robot -- does not hold the robot back while nobody is seen,
and a blind strip along a wall where a person can wait does.

The model is a voxel grid in the robot base frame. A voxel is unmonitored when
any of its nine sample points (its centre and its eight corners) is, so a voxel
half in view counts as unseen. Distances to a region are measured to the union
of its voxels' circumscribed spheres (centre distance less half the voxel
diagonal): never more than the distance to the voxels themselves, so
conservative for the protective separation distance (ISO/TS 15066 5.5.4,
ISO 13855).

Everything here is pure numpy/scipy on arrays; the model is built once at
start-up (:meth:`MonitoredSpace.build`) and queried per frame
(:meth:`MonitoredSpace.link_distances`, read from a precomputed distance
field; never more than, and within about 2 cm of, the brute force over every
voxel of the region, :func:`link_distances_reference`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from flexfence.frames import CameraModel
from flexfence.geometry.capsules import Capsule
from flexfence.perception.background import Background
from flexfence.perception.robot_model import (
    CameraCapsules,
    capsules_in_camera,
    points_capsule_distances,
)
from flexfence.robot.kinematics import FIXED_CAPSULES

F64 = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
ArrayT = TypeVar("ArrayT", bound=np.ndarray)
Region = Literal["reachable", "unmonitored"]

#: Voxel edge (m). chosen: 5 cm, finer than a hand; the distances' conservatism
#: (half a voxel diagonal, 4.3 cm) stays below the intrusion distance's scale.
DEFAULT_VOXEL_M = 0.05
#: Highest point a person reaches from the floor (m). chosen: 2.0 m, a tall
#: person's head; raised hands higher up are not modelled.
DEFAULT_PERSON_HEIGHT_M = 2.0
#: Nearer than the background by less than this (m) is not monitored: the offset
#: filter's tolerance (Thesis 5.2.2.1), the industrial limit of 120 mm (EN ISO 13857).
DEFAULT_TOLERANCE_M = 0.12
#: Up to this far (m) behind the fused background a point is the surface itself.
#: chosen: 3 cm, three sigma of the ToF distance noise near the 7.5 m range (Thesis 3.2).
DEFAULT_SURFACE_DEPTH_M = 0.03
#: Half the narrowest width of a person's body (m). chosen: 0.1 m, a 0.2 m torso seen
#: edge on (ISO 13855 takes 0.2-0.3 m bodies for whole-body detection).
DEFAULT_BODY_RADIUS_M = 0.1
#: Height of a crouching person (m). chosen: 1.0 m; lower hiding places (under a
#: table top) hold no whole adult, but are reached into from a hiding place beside them.
DEFAULT_CROUCH_HEIGHT_M = 1.0
#: How far a hidden person reaches out of the hiding place (m): the upper limb's
#: reach of ISO 13855 (850 mm) from the body's surface.
DEFAULT_REACH_M = 0.85

#: The eight corners of a cell of nodes.
_CORNERS = np.array(list(np.ndindex(2, 2, 2)), np.intp)

# Sample point states for one camera.
FREE = 0  # monitored by the camera
SURFACE = 1  # in the background surface's band
HIDDEN = 2  # behind the background surface
OUTSIDE = 3  # outside the view, behind the camera, or an unusable pixel


@dataclass(frozen=True)
class CellVolume:
    """The box, in the robot base frame, in which a person may be (metres).

    For the simulated cell it spans the floor between the walls and the open
    front (``flexfence.evaluation.coverage.cell_volume``); for a real cell, the
    fenced or marked area. ``z_m[0]`` is the floor.

    >>> v = CellVolume((-1.0, 1.0), (-2.0, 2.0), (0.0, 2.7))
    >>> v.contains(np.array([[0.0, 0.0, 1.0], [1.5, 0.0, 1.0]])).tolist()
    [True, False]
    """

    x_m: tuple[float, float]
    y_m: tuple[float, float]
    z_m: tuple[float, float]

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "z_m"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"CellVolume.{name} must be finite (low, high), got {(lo, hi)}")

    @property
    def low_m(self) -> F64:
        """float64 (3,): the lower corner."""
        return np.array([self.x_m[0], self.y_m[0], self.z_m[0]], np.float64)

    @property
    def high_m(self) -> F64:
        """float64 (3,): the upper corner."""
        return np.array([self.x_m[1], self.y_m[1], self.z_m[1]], np.float64)

    def contains(self, points_m: NDArray[np.floating]) -> BoolArray:
        """bool (N,): which points (N, 3) lie inside the box (faces included)."""
        p = np.asarray(points_m, np.float64)
        return np.asarray(np.all((p >= self.low_m) & (p <= self.high_m), axis=-1))


@dataclass(frozen=True)
class SolidBox:
    """An axis-aligned box (robot base frame, metres) declared solid: no one can be inside.

    >>> SolidBox((0, 0, 0), (1, 1, 1)).contains(np.array([[0.5, 0.5, 0.5], [2, 0, 0]])).tolist()
    [True, False]
    """

    low_m: tuple[float, float, float]
    high_m: tuple[float, float, float]

    def contains(self, points_m: F64) -> BoolArray:
        """bool (N,): which points (N, 3) lie inside (faces included)."""
        low, high = np.asarray(self.low_m, np.float64), np.asarray(self.high_m, np.float64)
        return np.asarray(np.all((points_m >= low) & (points_m <= high), axis=-1))


class LinkDistances(NamedTuple):
    """Per capsule, the distance to a region of the model and the pair attaining it.

    Attributes
    ----------
    distance_m:
        float64 (K,): surface distance of each capsule to the region (the union of its
        voxels' circumscribed spheres), metres; 0 where they overlap, +inf where the
        region is empty.
    robot_point_m:
        float64 (K, 3): the capsule's point of the pair, in the capsules' frame; NaN
        rows where the region is empty.
    space_point_m:
        float64 (K, 3): the region's point of the pair (on the nearest voxel's
        circumscribed sphere); equal to ``robot_point_m`` at distance 0; NaN rows
        where the region is empty.
    """

    distance_m: F64
    robot_point_m: F64
    space_point_m: F64


def sample_states(
    camera: CameraModel,
    T_robot_camera: NDArray[np.floating],
    background: Background,
    points_m: NDArray[np.floating],
    *,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    surface_depth_m: float = DEFAULT_SURFACE_DEPTH_M,
) -> NDArray[np.int8]:
    """What one camera knows of points (N, 3) in the robot base frame: int8 (N,) states.

    :data:`FREE` (monitored: nearer than the background surface by more than
    ``tolerance_m``, the surface being the nearer of ``distance_m`` and
    ``minimum_m``), :data:`SURFACE` (from there to ``surface_depth_m`` behind the
    fused ``distance_m``), :data:`HIDDEN` (farther behind), :data:`OUTSIDE`
    (outside the image, behind the camera, or in an unusable pixel). Distances
    are radial, along the pixel's ray, as the camera measures them (Thesis 3.2).

    >>> cam = CameraModel.from_fov(8, 8, 40, 40)
    >>> bg = Background(*(np.full((8, 8), 3.0, np.float32),) * 3, np.zeros((8, 8), np.int32),
    ...                 np.zeros((8, 8), bool), 1, "cam0", 8, 8, 0.0)
    >>> pts = np.array([[0, 0, 1.0], [0, 0, 2.95], [0, 0, 3.5], [3.0, 0, 1.0]])
    >>> sample_states(cam, np.eye(4), bg, pts).tolist()
    [0, 1, 2, 3]
    """
    camera.check_image(background.distance_m, "background")
    T = np.asarray(T_robot_camera, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_robot_camera must be (4, 4), got {T.shape}")
    p = np.asarray(points_m, np.float64).reshape(-1, 3)
    p_cam = (p - T[:3, 3]) @ T[:3, :3]  # R^T (p - t): robot base frame -> camera frame
    radial = np.sqrt((p_cam * p_cam).sum(axis=1))
    pixel = camera.project(p_cam)
    rows, cols = camera.shape
    with np.errstate(invalid="ignore"):
        inside = (
            (pixel[:, 0] >= 0) & (pixel[:, 0] < rows) & (pixel[:, 1] >= 0) & (pixel[:, 1] < cols)
        )
    states = np.full(p.shape[0], OUTSIDE, np.int8)
    index = np.flatnonzero(inside)
    r = pixel[index, 0].astype(np.intp)
    c = pixel[index, 1].astype(np.intp)
    fused = background.distance_m.astype(np.float64)
    near = np.fmin(fused, background.minimum_m.astype(np.float64))
    usable = ~background.unusable[r, c] & np.isfinite(fused[r, c]) & np.isfinite(near[r, c])
    d = radial[index]
    state = np.where(
        d < near[r, c] - tolerance_m,
        FREE,
        np.where(d <= fused[r, c] + surface_depth_m, SURFACE, HIDDEN),
    ).astype(np.int8)
    states[index[usable]] = state[usable]
    return states


@dataclass(frozen=True, eq=False)
class DistanceField:
    """Distances to one region's voxels, arranged for the per-frame search.

    Attributes
    ----------
    origin_m:
        float64 (3,): the first node (a voxel centre of the model's grid, or beyond
        it: the field reaches past the grid so the robot's links above it are in).
    voxel_m:
        Node spacing, metres (the model's voxel).
    distance_m:
        float32 (Mx, My, Mz): exact Euclidean distance from each node to the nearest
        voxel centre of the region (scipy's exact transform); inf without region.
    nearest:
        int32 (Mx, My, Mz): flat index (into the field's nodes) of that voxel centre.
    count:
        Voxels in the region.
    """

    origin_m: F64
    voxel_m: float
    distance_m: NDArray[np.float32]
    nearest: NDArray[np.int32]
    count: int

    @classmethod
    def of(
        cls, region: BoolArray, origin_m: F64, voxel_m: float, pad_voxels: tuple[int, int, int]
    ) -> DistanceField:
        """The field of the True voxels of ``region`` (Nx, Ny, Nz), whose voxel (0, 0, 0)
        has its centre at ``origin_m + voxel_m / 2``; ``pad_voxels`` more nodes on each
        side along x and y and above along z."""
        px, py, pz = pad_voxels
        padded = np.zeros(
            (region.shape[0] + 2 * px, region.shape[1] + 2 * py, region.shape[2] + pz), bool
        )
        padded[px : px + region.shape[0], py : py + region.shape[1], : region.shape[2]] = region
        first = origin_m + voxel_m * (0.5 - np.array([px, py, 0]))
        count = int(np.count_nonzero(region))
        if count == 0:
            distance = np.full(padded.shape, np.inf, np.float32)
            nearest = np.zeros(padded.shape, np.int32)
        else:
            edt, index = ndimage.distance_transform_edt(
                ~padded, sampling=voxel_m, return_indices=True
            )
            distance = edt.astype(np.float32)
            nearest = np.ravel_multi_index(tuple(index), padded.shape).astype(np.int32)
        return cls(_readonly(first), float(voxel_m), _readonly(distance), _readonly(nearest), count)

    @functools.cached_property
    def _strides(self) -> NDArray[np.intp]:
        """intp (3,): flat index steps of the nodes along x, y, z."""
        _, my, mz = self.distance_m.shape
        return np.array([my * mz, mz, 1], np.intp)

    @functools.cached_property
    def _last_base(self) -> NDArray[np.intp]:
        """intp (3,): the largest lower node of a cell of eight nodes."""
        return np.maximum(np.array(self.distance_m.shape, np.intp) - 2, 0)

    def node_point_m(self, flat: NDArray[np.integer]) -> F64:
        """float64 (N, 3): the positions of nodes with flat indices ``flat`` (N,)."""
        ijk = np.stack(np.unravel_index(np.asarray(flat), self.distance_m.shape), axis=-1)
        return np.asarray(self.origin_m + self.voxel_m * ijk, np.float64)

    def distances(
        self, capsules: CameraCapsules, half_diagonal_m: float, step_m: float = 0.02
    ) -> LinkDistances:
        """:meth:`MonitoredSpace.link_distances` on this region (its docstring)."""
        count = capsules.count
        if count == 0 or self.count == 0:
            return _no_region(count)
        # Points along each capsule's axis, at most ``step_m`` apart.
        length = np.sqrt(((capsules.b_m - capsules.a_m) ** 2).sum(axis=1))
        n = np.maximum(np.ceil(length / step_m).astype(np.intp), 1) + 1  # (K,) points
        owner = np.repeat(np.arange(count), n)
        first = np.cumsum(n) - n
        t = (np.arange(owner.size) - first[owner]) / (n[owner] - 1)
        points = capsules.a_m[owner] + t[:, None] * (capsules.b_m[owner] - capsules.a_m[owner])
        half_gap = 0.5 * (length / (n - 1))[owner]  # every axis point is this near a sample
        # The eight nodes around each point (clamped into the field): the distance to the
        # region is 1-Lipschitz, so at the point it is at least a node's less their gap.
        cell = (points - self.origin_m) / self.voxel_m
        base = np.clip(np.floor(cell).astype(np.intp), 0, self._last_base)
        node = base[:, None, :] + _CORNERS[None, :, :]  # (P, 8, 3)
        flat = node @ self._strides  # (P, 8)
        offset = cell[:, None, :] - node
        gap = self.voxel_m * np.sqrt((offset * offset).sum(axis=2))
        bound = np.take(self.distance_m.reshape(-1), flat) - gap
        corner = np.argmax(bound, axis=1)
        rows = np.arange(owner.size)
        value = bound[rows, corner] - half_gap - capsules.radius_m[owner] - half_diagonal_m
        # The smallest per capsule (the first of equals) and the voxel nearest its node.
        run_min = np.minimum.reduceat(value, first)
        hit = np.flatnonzero(value == run_min[owner])
        pick = hit[np.searchsorted(owner[hit], np.arange(count))]
        nearest = np.take(self.nearest.reshape(-1), flat[pick, corner[pick]])
        centre = self.node_point_m(nearest)
        return _pairs(centre, capsules, value[pick], half_diagonal_m)


@dataclass(frozen=True, eq=False)
class MonitoredSpace:
    """The cell's monitored, unmonitored and possibly occupied space (module docstring).

    Voxel ``(i, j, k)`` spans ``origin_m + voxel_m * [(i, j, k), (i, j, k) + 1]``
    in the robot base frame; the grid runs from the floor up to the person's
    height.

    Attributes
    ----------
    volume:
        The cell volume the grid covers.
    voxel_m:
        Voxel edge, metres.
    origin_m:
        float64 (3,): the grid's lower corner (the volume's), robot base frame.
    camera_ids:
        The cameras, in the order of ``per_camera``.
    per_camera:
        bool (C, Nx, Ny, Nz): voxels every sample point of which the camera monitors.
    monitored:
        bool (Nx, Ny, Nz): voxels every sample point of which some camera monitors.
    unmonitored:
        bool (Nx, Ny, Nz): voxels with a sample point that no camera monitors, that is
        not at a seen surface and not solid.
    hiding:
        bool (Nx, Ny): floor spots where a crouching person's body is unseen.
    unmonitored_reachable:
        bool (Nx, Ny, Nz): the possibly occupied voxels: unmonitored and within reach
        of a hiding place through unmonitored space.
    person_height_m:
        Height of the grid above the floor, metres.
    reachable_field, unmonitored_field:
        The per-frame search over ``unmonitored_reachable`` and ``unmonitored``.
    """

    volume: CellVolume
    voxel_m: float
    origin_m: F64
    camera_ids: tuple[str, ...]
    per_camera: BoolArray
    monitored: BoolArray
    unmonitored: BoolArray
    hiding: BoolArray
    unmonitored_reachable: BoolArray
    person_height_m: float
    reachable_field: DistanceField
    unmonitored_field: DistanceField

    @classmethod
    def build(
        cls,
        cameras: Sequence[CameraModel],
        T_robot_camera: Sequence[NDArray[np.floating]],
        backgrounds: Sequence[Background],
        volume: CellVolume,
        *,
        voxel_m: float = DEFAULT_VOXEL_M,
        person_height_m: float = DEFAULT_PERSON_HEIGHT_M,
        tolerance_m: float = DEFAULT_TOLERANCE_M,
        surface_depth_m: float = DEFAULT_SURFACE_DEPTH_M,
        body_radius_m: float = DEFAULT_BODY_RADIUS_M,
        crouch_height_m: float = DEFAULT_CROUCH_HEIGHT_M,
        reach_m: float = DEFAULT_REACH_M,
        base_radius_m: float = 0.0,
        base_height_m: float = 0.0,
        solids: Sequence[SolidBox] = (),
        field_pad_m: float = 0.6,
    ) -> MonitoredSpace:
        """The model of the cell seen by ``cameras`` (one pose and background each).

        Parameters
        ----------
        cameras, T_robot_camera, backgrounds:
            Per camera: its model, the (4, 4) transform from its frame into the robot
            base frame (calibration, Thesis 5.5.2), its background (Thesis 5.2.1).
        volume:
            Where a person may be, robot base frame; ``z_m[0]`` is the floor.
        voxel_m:
            Voxel edge, metres.
        person_height_m:
            The grid ends this high above the floor (or at the volume's top).
        tolerance_m, surface_depth_m:
            The surface band (:func:`sample_states`), metres.
        body_radius_m, crouch_height_m, reach_m:
            The hidden person (module docstring), metres.
        base_radius_m, base_height_m:
            The robot's base, a solid vertical cylinder about the z axis standing on the
            floor (``ArmModel.base_radius_m``, ``base_height_m``); 0: none.
        solids:
            Further boxes declared solid (machines, cabinets), robot base frame.
        field_pad_m:
            The per-frame search's field reaches this far beyond the grid's sides and
            top, metres (beyond, its bounds only loosen: still conservative).
        """
        if not (len(cameras) == len(T_robot_camera) == len(backgrounds)) or not cameras:
            raise ValueError(
                f"one pose and one background per camera needed, got {len(cameras)} cameras, "
                f"{len(T_robot_camera)} poses, {len(backgrounds)} backgrounds"
            )
        lengths = {
            "voxel_m": voxel_m,
            "person_height_m": person_height_m,
            "tolerance_m": tolerance_m,
            "surface_depth_m": surface_depth_m,
            "body_radius_m": body_radius_m,
            "crouch_height_m": crouch_height_m,
            "reach_m": reach_m,
        }
        for name, value in lengths.items():
            if not (math.isfinite(value) and value >= 0) or (name == "voxel_m" and value == 0):
                raise ValueError(f"{name} must be a finite length >= 0 (voxel_m > 0), got {value}")
        for camera, background in zip(cameras, backgrounds, strict=True):
            background.check_camera(camera)
        low = volume.low_m
        top = min(volume.z_m[1], volume.z_m[0] + person_height_m)
        extent = np.array([volume.x_m[1], volume.y_m[1], top]) - low
        shape = tuple(int(n) for n in np.maximum(np.ceil(extent / voxel_m - 1e-9), 1))
        nx, ny, nz = shape
        corner_shape = (nx + 1, ny + 1, nz + 1)
        corners = _grid_points([low[a] + voxel_m * np.arange(shape[a] + 1) for a in range(3)])
        centres = _grid_points([low[a] + voxel_m * (np.arange(shape[a]) + 0.5) for a in range(3)])
        # Per sample point: monitored by some camera; known (monitored, at a surface, solid).
        seen = {
            "corner": np.zeros(corners.shape[0], bool),
            "centre": np.zeros(centres.shape[0], bool),
        }
        known = {
            "corner": np.zeros(corners.shape[0], bool),
            "centre": np.zeros(centres.shape[0], bool),
        }
        per_camera = np.zeros((len(cameras), *shape), bool)
        for n, (camera, T, background) in enumerate(
            zip(cameras, T_robot_camera, backgrounds, strict=True)
        ):
            states = {
                name: sample_states(
                    camera,
                    T,
                    background,
                    points,
                    tolerance_m=tolerance_m,
                    surface_depth_m=surface_depth_m,
                )
                for name, points in (("corner", corners), ("centre", centres))
            }
            for name, state in states.items():
                seen[name] |= state == FREE
                known[name] |= state <= SURFACE
            per_camera[n] = _all_corners((states["corner"] == FREE).reshape(corner_shape)) & (
                states["centre"] == FREE
            ).reshape(shape)
        solid = {
            "corner": _solid(corners, volume.z_m[0], base_radius_m, base_height_m, solids),
            "centre": _solid(centres, volume.z_m[0], base_radius_m, base_height_m, solids),
        }
        monitored = _all_corners(seen["corner"].reshape(corner_shape)) & seen["centre"].reshape(
            shape
        )
        unmonitored = _any_sample(
            ~(known["corner"] | solid["corner"]), ~(known["centre"] | solid["centre"]), shape
        )
        # A body may be where it is not seen and not inside a solid (the surface band too).
        open_space = _any_sample(
            ~(seen["corner"] | solid["corner"]), ~(seen["centre"] | solid["centre"]), shape
        )
        hiding, body = _hiding_places(open_space, voxel_m, body_radius_m, crouch_height_m)
        reachable = unmonitored & _within_reach(body, open_space, voxel_m, reach_m)
        for array in (per_camera, monitored, unmonitored, hiding, reachable):
            array.setflags(write=False)
        # The field reaches field_pad_m beyond the grid's sides and top (the robot's links).
        pad_xy = math.ceil(field_pad_m / voxel_m)
        pad = (pad_xy, pad_xy, math.ceil(field_pad_m / voxel_m))
        return cls(
            volume=volume,
            voxel_m=float(voxel_m),
            origin_m=_readonly(low),
            camera_ids=tuple(c.camera_id for c in cameras),
            per_camera=per_camera,
            monitored=monitored,
            unmonitored=unmonitored,
            hiding=hiding,
            unmonitored_reachable=reachable,
            person_height_m=float(voxel_m * nz),
            reachable_field=DistanceField.of(reachable, low, voxel_m, pad),
            unmonitored_field=DistanceField.of(unmonitored, low, voxel_m, pad),
        )

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxels along x, y, z."""
        nx, ny, nz = self.monitored.shape
        return (int(nx), int(ny), int(nz))

    @property
    def half_diagonal_m(self) -> float:
        """Radius of a voxel's circumscribed sphere, metres."""
        return 0.5 * math.sqrt(3.0) * self.voxel_m

    def field(self, region: Region = "reachable") -> DistanceField:
        """The search of ``region``: ``"reachable"`` (possibly occupied) or ``"unmonitored"``."""
        if region == "reachable":
            return self.reachable_field
        if region == "unmonitored":
            return self.unmonitored_field
        raise ValueError(f"region must be 'reachable' or 'unmonitored', got {region!r}")

    @property
    def boundary_points_m(self) -> F64:
        """float64 (M, 3): centres of the possibly occupied voxels next to (26-neighbour)
        one that is not, or at the grid's edge: the possibly occupied space's boundary."""
        region = self.unmonitored_reachable
        inner = ndimage.binary_erosion(region, np.ones((3, 3, 3), bool), border_value=0)
        return self.voxel_centres_m(np.argwhere(region & ~inner))

    def voxel_centres_m(self, index: NDArray[np.integer]) -> F64:
        """float64 (N, 3): centres of voxels ``index`` (N, 3) ``(i, j, k)``, robot base frame."""
        return np.asarray(self.origin_m + self.voxel_m * (np.asarray(index) + 0.5), np.float64)

    def voxel_index(self, points_m: NDArray[np.floating]) -> tuple[NDArray[np.intp], BoolArray]:
        """Voxel ``(i, j, k)`` (N, 3) of points (N, 3), and bool (N,): inside the grid."""
        p = np.asarray(points_m, np.float64).reshape(-1, 3)
        index = np.floor((p - self.origin_m) / self.voxel_m).astype(np.intp)
        inside = np.all((index >= 0) & (index < np.array(self.shape)), axis=1)
        return index, np.asarray(inside)

    def lookup(self, grid: BoolArray, points_m: NDArray[np.floating]) -> BoolArray:
        """bool (N,): ``grid`` (Nx, Ny, Nz) at the voxels of points (N, 3); False outside."""
        index, inside = self.voxel_index(points_m)
        out = np.zeros(index.shape[0], bool)
        i = index[inside]
        out[inside] = grid[i[:, 0], i[:, 1], i[:, 2]]
        return out

    def link_distances(
        self, capsules: CameraCapsules, region: Region = "reachable"
    ) -> LinkDistances:
        """Distance of each capsule to the possibly occupied space, and the pairs.

        ``capsules``: the robot's K capsules in the robot base frame
        (``robot_model.capsules_in_camera(link_capsules(arm, q), np.eye(4))``).
        ``region``: ``"reachable"`` (the possibly occupied space) or
        ``"unmonitored"`` (all unmonitored space). Returns :class:`LinkDistances`
        (float64 (K,), (K, 3), (K, 3), robot base frame).

        The region's distance field (built once: the exact Euclidean distance from
        each node of the grid to the nearest voxel centre of the region) is read at
        points along each capsule's axis, at most ``step_m`` (2 cm) apart. The
        distance to the region is 1-Lipschitz, so at a point it is at least a
        surrounding node's less their gap, and along the axis at least a point's
        less half the points' spacing: the result is never more than
        :func:`link_distances_reference` (the brute force over every voxel of the
        region), and at most about 2 cm less (tested). Robot points above or
        beside the field read its nearest nodes, a looser but still lower bound.
        The pair is the capsule's point and the voxel nearest its best node.

        >>> cam = CameraModel.from_fov(16, 16, 60, 60)
        >>> T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 3], [0, 0, 0, 1]])
        >>> bg = Background(*(np.full((16, 16), 3.0, np.float32),) * 3,
        ...                 np.zeros((16, 16), np.int32), np.zeros((16, 16), bool),
        ...                 1, "cam0", 16, 16, 0.0)
        >>> space = MonitoredSpace.build([cam], [T], [bg], CellVolume((-3, 3), (-1, 1), (0, 2)))
        >>> caps = CameraCapsules(np.array([[0.0, 0, 1]]), np.array([[0.0, 0, 1]]), np.array([0.1]))
        >>> d = space.link_distances(caps).distance_m   # the view ends at |x| = tan(30 deg) (3 - z)
        >>> bool(0.5 < d[0] < 0.8)
        True
        """
        return self.field(region).distances(capsules, self.half_diagonal_m)


def link_distances_reference(
    space: MonitoredSpace, capsules: CameraCapsules, region: Region = "reachable"
) -> LinkDistances:
    """Reference of :meth:`MonitoredSpace.link_distances`: every voxel of the region
    against every capsule (:func:`~flexfence.perception.robot_model.points_capsule_distances`),
    less half the voxel diagonal, the first nearest per capsule in grid order."""
    count = capsules.count
    grid = space.unmonitored_reachable if region == "reachable" else space.unmonitored
    points = space.voxel_centres_m(np.argwhere(grid))
    if count == 0 or points.shape[0] == 0:
        return _no_region(count)
    values = points_capsule_distances(points, capsules) - space.half_diagonal_m  # (N, K)
    best = values.min(axis=0)
    return _pairs(points[np.argmin(values, axis=0)], capsules, best, space.half_diagonal_m)


def _no_region(count: int) -> LinkDistances:
    return LinkDistances(
        np.full(count, np.inf), np.full((count, 3), np.nan), np.full((count, 3), np.nan)
    )


def _pairs(centre_m: F64, capsules: CameraCapsules, value_m: F64, hd: float) -> LinkDistances:
    """The pair per capsule: its surface point towards the nearest voxel centre (K, 3) and
    that voxel's sphere point towards it; one point where they overlap (``value_m`` <= 0)."""
    a, b = capsules.a_m, capsules.b_m
    axis = b - a
    length_sq = np.maximum((axis * axis).sum(axis=1), 1e-24)
    s = np.clip(((centre_m - a) * axis).sum(axis=1) / length_sq, 0.0, 1.0)
    on_axis = a + s[:, None] * axis
    towards = centre_m - on_axis
    gap = np.sqrt((towards * towards).sum(axis=1))
    safe = np.where(gap > 1e-12, gap, 1.0)
    unit = np.where(gap[:, None] > 1e-12, towards / safe[:, None], 0.0)
    radius = capsules.radius_m
    robot = on_axis + unit * np.minimum(radius, gap)[:, None]
    space = centre_m - unit * np.minimum(hd, gap)[:, None]
    # Overlapping: the point on the way to the voxel centre that is in both.
    meet = on_axis + unit * np.minimum(radius, np.maximum(gap - hd, 0.0))[:, None]
    overlap = (value_m <= 0.0)[:, None]
    return LinkDistances(
        np.maximum(value_m, 0.0), np.where(overlap, meet, robot), np.where(overlap, meet, space)
    )


def _grid_points(axes: Sequence[F64]) -> F64:
    """float64 (Nx * Ny * Nz, 3): every point of the grid of the three axes, C order."""
    x, y, z = np.meshgrid(axes[0], axes[1], axes[2], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def _all_corners(corner: BoolArray) -> BoolArray:
    """bool (Nx, Ny, Nz): voxels all eight of whose corners are True in ``corner``
    (Nx + 1, Ny + 1, Nz + 1)."""
    nx, ny, nz = (n - 1 for n in corner.shape)
    out = corner[:nx, :ny, :nz].copy()
    for dx, dy, dz in np.ndindex(2, 2, 2):
        out &= corner[dx : nx + dx, dy : ny + dy, dz : nz + dz]
    return out


def _any_sample(corner: BoolArray, centre: BoolArray, shape: tuple[int, ...]) -> BoolArray:
    """bool (Nx, Ny, Nz): voxels with a True sample (flat corners (Nx+1)(Ny+1)(Nz+1), centres)."""
    corners = corner.reshape(tuple(n + 1 for n in shape))
    return np.asarray(~_all_corners(~corners) | centre.reshape(shape))


def _solid(
    points: F64,
    floor_m: float,
    base_radius_m: float,
    base_height_m: float,
    solids: Sequence[SolidBox],
) -> BoolArray:
    """bool (N,): points on or below the floor, inside the robot's base cylinder or a
    declared solid box."""
    inside = points[:, 2] <= floor_m
    if base_radius_m > 0 and base_height_m > 0:
        r2 = points[:, 0] ** 2 + points[:, 1] ** 2
        inside |= (r2 <= base_radius_m**2) & (points[:, 2] <= floor_m + base_height_m)
    for box in solids:
        inside |= box.contains(points)
    return np.asarray(inside)


def _hiding_places(
    open_space: BoolArray, voxel_m: float, body_radius_m: float, crouch_height_m: float
) -> tuple[BoolArray, BoolArray]:
    """Floor spots (Nx, Ny) whose crouching body is unseen, and the bodies' voxels (Nx, Ny, Nz).

    A spot's body is the disc of ``body_radius_m`` around it from the floor up to
    as high as every voxel of the disc is ``open_space``; it hides when that is at
    least ``crouch_height_m`` (or the whole grid). The disc must lie inside the
    grid: a volume with an open side where people may stand includes that space.
    """
    nz = open_space.shape[2]
    run = np.cumprod(open_space, axis=2, dtype=np.int32).sum(axis=2)  # open voxels from floor
    n = math.ceil(body_radius_m / voxel_m - 1e-9)
    dy, dx = np.mgrid[-n : n + 1, -n : n + 1]
    disc = dx * dx + dy * dy <= (body_radius_m / voxel_m) ** 2 + 1e-9
    height = ndimage.minimum_filter(run, footprint=disc, mode="constant", cval=0)
    need = min(nz, math.ceil(crouch_height_m / voxel_m - 1e-9))
    hiding = height >= max(need, 1)
    # Each spot's body: its whole disc, up to the spot's height.
    body = np.zeros(open_space.shape, bool)
    for z in range(nz):
        standing = hiding & (height > z)
        if not standing.any():
            break
        body[:, :, z] = ndimage.binary_dilation(standing, disc)
    return np.asarray(hiding), body & open_space


def _within_reach(
    body: BoolArray, open_space: BoolArray, voxel_m: float, reach_m: float
) -> BoolArray:
    """bool (Nx, Ny, Nz): voxels within ``reach_m`` of a body voxel along a path through
    voxels no camera monitors (``open_space``: unmonitored or in a surface's band).

    Both bounds err on the large side: the straight distance (between voxel
    centres, plus a voxel diagonal for the voxels' extent) and the number of
    26-neighbour steps (each at most a diagonal long, counted as one edge).
    """
    if not body.any():
        return np.zeros_like(body)
    limit = reach_m + math.sqrt(3.0) * voxel_m
    near = ndimage.distance_transform_edt(~body, sampling=voxel_m) <= limit
    steps = math.ceil(limit / voxel_m)
    path = near & (open_space | body)
    return np.asarray(
        ndimage.binary_dilation(body, np.ones((3, 3, 3), bool), iterations=steps, mask=path)
    )


def _readonly(array: ArrayT) -> ArrayT:
    array.setflags(write=False)
    return array


class _SeparationFields(Protocol):
    """The fields of a perception result (one camera's or a fused one) this lowers."""

    @property
    def separation_m(self) -> float: ...
    @property
    def link_separation_m(self) -> NDArray[np.float64]: ...
    @property
    def link_robot_point_m(self) -> NDArray[np.float64]: ...
    @property
    def link_object_point_m(self) -> NDArray[np.float64]: ...


R = TypeVar("R", bound=_SeparationFields)


def lower_by_space(result: R, space: MonitoredSpace, capsules: Sequence[Capsule]) -> R:
    """``result`` with every link's separation lowered to its distance from the space a
    person could occupy unseen (:class:`~flexfence.perception.monitored.MonitoredSpace`,
    region ``reachable``; ARCHITECTURE.md: space no camera monitors is possibly
    occupied), and ``separation_m`` the smallest over the moving links again.

    ``capsules``: the robot's capsules in the robot base frame at the capture time.
    """
    stacked = capsules_in_camera(capsules, np.eye(4))
    space_d = space.link_distances(stacked, "reachable")
    links = np.array(result.link_separation_m, np.float64)
    robot_points = np.array(result.link_robot_point_m, np.float64)
    object_points = np.array(result.link_object_point_m, np.float64)
    nearer = space_d.distance_m < links
    if not nearer.any():
        return result
    links[nearer] = space_d.distance_m[nearer]
    robot_points[nearer] = space_d.robot_point_m[nearer]
    object_points[nearer] = space_d.space_point_m[nearer]
    moving = np.array([c.name not in FIXED_CAPSULES for c in capsules])
    candidates = np.where(moving, links, np.inf)
    k = int(np.argmin(candidates))
    separation, robot_point, object_point = result.separation_m, None, None
    if math.isfinite(float(candidates[k])) and not (
        math.isfinite(separation) and separation <= float(candidates[k])
    ):
        separation = float(candidates[k])
        robot_point, object_point = robot_points[k].copy(), object_points[k].copy()
    for array in (links, robot_points, object_points):
        array.setflags(write=False)
    changes: dict[str, object] = {
        "link_separation_m": links,
        "link_robot_point_m": robot_points,
        "link_object_point_m": object_points,
    }
    if robot_point is not None:
        changes.update(
            separation_m=separation,
            closest_robot_point_m=robot_point,
            closest_object_point_m=object_point,
        )
    return dataclasses.replace(result, **changes)  # type: ignore[type-var]

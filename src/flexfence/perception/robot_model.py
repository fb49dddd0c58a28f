"""The robot from its model: expected depth image, robot pixels, separation, contact (Thesis 7.2).

The thesis finds the robot as "the region that holds the base circle" (Thesis
5.2.4.3) and a collision as region overlap (Thesis 5.3); thesis 7.2 asks for real
distances and the robot's true shape. Here the robot is known: its joint angles
at the frame's capture time, its capsules (:func:`flexfence.robot.kinematics.link_capsules`)
and the camera pose ``T_robot_camera`` from calibration (Thesis 4.3.5) give

1. :func:`render_depth`: the radial distance at which each pixel's ray first
   hits a capsule, by exact ray-capsule intersection (a capsule is the union of
   the finite cylinder and its two end spheres, so its first hit is the nearest
   of the three entry points), computed only inside each capsule's image window;
   :func:`render_depth_march` is the brute-force reference (ray marching);
2. :func:`explain_robot`: which measured pixels the model explains (robot
   pixels), which contradict it (``model_mismatch_px``);
3. :func:`separation`: the smallest distance between the capsules and the space
   objects occupy or may occupy (each object pixel's shadow, the robot's own
   shadow next to an object); conservative;
4. seen contact (in :mod:`flexfence.perception.pipeline`): visible object points
   within the tolerance (:class:`Tolerance`) of a moving capsule's surface.

All geometry is in metres; computations run in the camera frame and results
are reported in the robot base frame. No MuJoCo here: plain numpy and OpenCV.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from flexfence.frames import CameraModel
from flexfence.geometry.capsules import Capsule

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
BoolArray = NDArray[np.bool_]
Window = tuple[int, int, int, int]

#: Nearest distance (m) the model renders: rays start at the camera centre.
_T_MIN_M = 1e-6
#: Up to this many window rays :func:`render_depth` computes all capsules in one pass.
_FUSED_RAYS = 12_000


def _clip01(x: F64) -> F64:
    """``np.clip(x, 0.0, 1.0)``, bit for bit (NaN and signed zeros too), without its overhead."""
    return np.minimum(1.0, np.maximum(0.0, x))


@dataclass(frozen=True)
class CameraCapsules:
    """Capsules in the camera frame as arrays.

    Attributes
    ----------
    a_m, b_m:
        float64 (K, 3), segment ends in the camera frame, metres.
    radius_m:
        float64 (K,), radii in metres.
    """

    a_m: F64
    b_m: F64
    radius_m: F64

    @property
    def count(self) -> int:
        return int(self.radius_m.shape[0])


def capsules_in_camera(
    capsules: Sequence[Capsule], T_camera_robot: NDArray[np.floating]
) -> CameraCapsules:
    """Express robot-frame capsules in the camera frame (``T_camera_robot`` (4, 4)).

    >>> c = capsules_in_camera([Capsule(np.zeros(3), np.ones(3), 0.1)], np.eye(4))
    >>> c.count, c.b_m.tolist()
    (1, [[1.0, 1.0, 1.0]])
    """
    T = np.asarray(T_camera_robot, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_camera_robot must be (4, 4), got {T.shape}")
    if not capsules:
        empty = np.zeros((0, 3))
        return CameraCapsules(empty, empty.copy(), np.zeros(0))
    a = np.array([c.a_m for c in capsules], dtype=np.float64)
    b = np.array([c.b_m for c in capsules], dtype=np.float64)
    r = np.array([c.radius_m for c in capsules], dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return CameraCapsules(a @ R.T + t, b @ R.T + t, r)


def capsule_window(
    camera: CameraModel, a_m: F64, b_m: F64, radius_m: float, pad_px: int = 1
) -> Window | None:
    """Image window ``(row0, row1, col0, col1)`` (half open) holding a camera-frame capsule.

    The capsule lies inside the convex hull of its two end spheres, and a sphere
    of radius r at depth z projects inside a square of half size ``r / (z - r)``
    in normalised coordinates. A capsule reaching behind the image plane gets the
    whole image; one outside the view gets None.

    >>> cam = CameraModel.from_fov(32, 24, 40, 30)
    >>> capsule_window(cam, np.array([0, 0, 2.0]), np.array([0, 0, 2.0]), 0.1)
    (8, 16, 12, 20)
    """
    # Plain float arithmetic (the same IEEE operations as on arrays): this runs for
    # every capsule twice a frame, where numpy's per-call overhead dominated.
    rows, cols = camera.shape
    r = float(radius_m)
    ax, ay, az = float(a_m[0]), float(a_m[1]), float(a_m[2])
    bx, by, bz = float(b_m[0]), float(b_m[1]), float(b_m[2])
    if az <= r + 1e-3 or bz <= r + 1e-3:
        return (0, rows, 0, cols)
    ea, eb = r / (az - r), r / (bz - r)
    xa, xb, ya, yb = ax / az, bx / bz, ay / az, by / bz
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    c0 = max(math.floor(min((xa - ea) * fx + cx, (xb - eb) * fx + cx)) - pad_px, 0)
    c1 = min(math.ceil(max((xa + ea) * fx + cx, (xb + eb) * fx + cx)) + pad_px, cols)
    r0 = max(math.floor(min((ya - ea) * fy + cy, (yb - eb) * fy + cy)) - pad_px, 0)
    r1 = min(math.ceil(max((ya + ea) * fy + cy, (yb + eb) * fy + cy)) + pad_px, rows)
    if c0 >= c1 or r0 >= r1:
        return None
    return (r0, r1, c0, c1)


def ray_capsule_distance(rays: F64, a_m: F64, b_m: F64, radius_m: float) -> F64:
    """Distance along unit rays from the origin to their first hit of one capsule; inf if none.

    Parameters
    ----------
    rays:
        float (..., 3) unit directions from the camera centre (the origin).
    a_m, b_m:
        (3,) segment ends, metres, same frame.
    radius_m:
        Capsule radius, metres.

    Returns
    -------
    float64 (...): radial distance in metres (the ToF camera's measure), inf where
    the ray misses. The origin must lie outside the capsule.

    >>> rays = np.array([[0.0, 0, 1], [1.0, 0, 0]])
    >>> ray_capsule_distance(rays, np.array([-1.0, 0, 3]), np.array([1.0, 0, 3]), 0.5).tolist()
    [2.5, inf]
    """
    return _ray_capsule_distance(rays[..., 0], rays[..., 1], rays[..., 2], a_m, b_m, radius_m)


def _ray_capsule_distance(ux: F64, uy: F64, uz: F64, a_m: F64, b_m: F64, radius_m: float) -> F64:
    """:func:`ray_capsule_distance` on the rays' components (each (...)), same operations."""
    best = np.full(ux.shape, np.inf)
    for centre in (a_m, b_m):  # the two end spheres
        bc = ux * centre[0] + uy * centre[1] + uz * centre[2]
        disc = bc * bc - (float(centre @ centre) - radius_m * radius_m)
        with np.errstate(invalid="ignore"):
            t = bc - np.sqrt(disc)
        hit = (disc >= 0) & (t > _T_MIN_M)
        np.minimum(best, np.where(hit, t, np.inf), out=best)
    axis = b_m - a_m
    length = float(np.linalg.norm(axis))
    if length <= 1e-12:
        return best
    n = axis / length
    # Lateral surface: |(t u - a) - ((t u - a).n) n| = r, a quadratic in t.
    un = ux * n[0] + uy * n[1] + uz * n[2]
    ua = ux * a_m[0] + uy * a_m[1] + uz * a_m[2]
    an = float(a_m @ n)
    qa = 1.0 - un * un
    half_b = -(ua - an * un)
    c = float(a_m @ a_m) - an * an - radius_m * radius_m
    disc = half_b * half_b - qa * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-half_b - np.sqrt(disc)) / qa
    s = t * un - an  # position along the axis from a
    hit = (disc >= 0) & (qa > 1e-12) & (t > _T_MIN_M) & (s >= 0) & (s <= length)
    np.minimum(best, np.where(hit, t, np.inf), out=best)
    return best


@dataclass(frozen=True, eq=False)
class ModelImage:
    """The robot's expected image.

    Attributes
    ----------
    depth_m:
        float32 (H, W): radial distance to the robot surface, inf where the model
        predicts no robot.
    window:
        ``(row0, row1, col0, col1)``: the window holding every predicted pixel
        (empty window ``(0, 0, 0, 0)`` when none).
    """

    depth_m: F32
    window: Window

    @property
    def mask(self) -> BoolArray:
        """bool (H, W): pixels where the model predicts the robot."""
        return np.asarray(np.isfinite(self.depth_m))


@functools.lru_cache(maxsize=8)
def _ray_planes(camera: CameraModel) -> tuple[F64, F64, F64]:
    """The camera's unit rays as three contiguous float64 (H, W) planes x, y, z.

    Constant per camera; contiguous windows of them are faster to compute on than
    strided views of the (H, W, 3) array, with the same values.
    """
    rays = camera.unit_rays
    planes = tuple(np.ascontiguousarray(rays[..., j]) for j in range(3))
    for plane in planes:
        plane.setflags(write=False)
    return planes[0], planes[1], planes[2]


def render_depth(
    camera: CameraModel, capsules: CameraCapsules, static: ModelImage | None = None
) -> ModelImage:
    """The robot's expected radial-distance image (exact ray-capsule intersection).

    Each capsule is intersected only with the rays of its image window
    (:func:`capsule_window`); the result is the nearest hit over capsules.
    ``static``: an image rendered once of capsules that never move (the base),
    merged in. Every capsule's window is computed in one pass (the rays of all
    windows side by side, each with its capsule's constants): per ray the same
    operations as :func:`ray_capsule_distance`, so the image equals
    :func:`render_depth_per_capsule`'s bit for bit.

    >>> cam = CameraModel.from_fov(32, 24, 40, 30)
    >>> caps = capsules_in_camera([Capsule(np.array([0, 0, 2.0]), np.array([0, 0, 2.0]), 0.3)],
    ...                           np.eye(4))
    >>> image = render_depth(cam, caps)
    >>> round(float(image.depth_m[12, 16]), 2), bool(np.isinf(image.depth_m[0, 0]))
    (1.7, True)
    """
    rays, pixel = _ray_stack(camera)
    lo_r, lo_c, hi_r, hi_c = camera.shape[0], camera.shape[1], 0, 0
    if static is None:
        depth = np.full(camera.shape, np.inf, np.float32)
    else:
        depth = static.depth_m.copy()
        if static.window[1] > static.window[0]:
            lo_r, hi_r, lo_c, hi_c = static.window
    windows: list[Window] = []
    kept: list[tuple[F64, F64, float]] = []
    for k in range(capsules.count):
        a, b, r = capsules.a_m[k], capsules.b_m[k], float(capsules.radius_m[k])
        window = capsule_window(camera, a, b, r)
        if window is None:
            continue
        windows.append(window)
        kept.append((a, b, r))
        r0, r1, c0, c1 = window
        lo_r, lo_c, hi_r, hi_c = min(lo_r, r0), min(lo_c, c0), max(hi_r, r1), max(hi_c, c1)
    sizes = [(r1 - r0) * (c1 - c0) for r0, r1, c0, c1 in windows]
    if sum(sizes) > _FUSED_RAYS:
        # Large windows: gathering the rays costs more than the per-call overhead saved.
        ux, uy, uz = _ray_planes(camera)
        for (r0, r1, c0, c1), (a, b, r) in zip(windows, kept, strict=True):
            t = _ray_capsule_distance(ux[r0:r1, c0:c1], uy[r0:r1, c0:c1], uz[r0:r1, c0:c1], a, b, r)
            np.minimum(depth[r0:r1, c0:c1], t.astype(np.float32), out=depth[r0:r1, c0:c1])
    elif windows:
        parts = [pixel[r0:r1, c0:c1].ravel() for r0, r1, c0, c1 in windows]
        index = np.concatenate(parts) if len(parts) > 1 else parts[0]
        # (14, N): each ray's capsule constants (repeat and take: far cheaper than fancy indexing)
        constants = [_capsule_constants(a, b, r) for a, b, r in kept]
        params = np.repeat(np.array(constants, np.float64).T, sizes, axis=1)
        ux, uy, uz = np.take(rays, index, axis=1)
        t = _ray_capsules_distance(ux, uy, uz, params).astype(np.float32)
        np.minimum.at(depth.reshape(-1), index, t)
    window_all = (lo_r, hi_r, lo_c, hi_c) if hi_r > lo_r else (0, 0, 0, 0)
    depth.setflags(write=False)
    return ModelImage(depth, window_all)


@functools.lru_cache(maxsize=8)
def _ray_stack(camera: CameraModel) -> tuple[F64, NDArray[np.intp]]:
    """The camera's unit rays as one contiguous float64 (3, H * W), and pixel indices (H, W)."""
    stack = np.ascontiguousarray(camera.unit_rays.reshape(-1, 3).T)
    stack.setflags(write=False)
    pixel = np.arange(camera.shape[0] * camera.shape[1], dtype=np.intp).reshape(camera.shape)
    pixel.setflags(write=False)
    return stack, pixel


def _capsule_constants(a_m: F64, b_m: F64, radius_m: float) -> tuple[float, ...]:
    """The 14 constants of one capsule for :func:`_ray_capsules_distance`.

    Computed as :func:`_ray_capsule_distance` computes them, operation for operation.
    """
    rr = radius_m * radius_m
    ca = float(a_m @ a_m) - rr
    cb = float(b_m @ b_m) - rr
    axis = b_m - a_m
    length = float(np.linalg.norm(axis))
    if length <= 1e-12:
        # No lateral surface: a length below every position along the axis.
        return (*a_m.tolist(), ca, *b_m.tolist(), cb, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
    n = axis / length
    an = float(a_m @ n)
    c = float(a_m @ a_m) - an * an - rr
    return (*a_m.tolist(), ca, *b_m.tolist(), cb, *n.tolist(), an, c, length)


def _ray_capsules_distance(ux: F64, uy: F64, uz: F64, params: F64) -> F64:
    """:func:`_ray_capsule_distance` of each ray (N,) with its own capsule's constants (14, N).

    Per ray the same IEEE operations in the same order, so the same result bit
    for bit (the nearest of the three entry points is exact in any order).
    """
    ax, ay, az, ca, bx, by, bz, cb, nx, ny, nz, an, c, length = params
    with np.errstate(invalid="ignore", divide="ignore"):
        # End sphere a; ``ua`` is also the lateral surface's u.a.
        ua = ux * ax + uy * ay + uz * az
        disc = ua * ua - ca
        t = ua - np.sqrt(disc)
        best = np.where((disc >= 0) & (t > _T_MIN_M), t, np.inf)
        # End sphere b.
        bc = ux * bx + uy * by + uz * bz
        disc = bc * bc - cb
        t = bc - np.sqrt(disc)
        np.minimum(best, np.where((disc >= 0) & (t > _T_MIN_M), t, np.inf), out=best)
        # Lateral surface: |(t u - a) - ((t u - a).n) n| = r, a quadratic in t.
        un = ux * nx + uy * ny + uz * nz
        qa = 1.0 - un * un
        half_b = -(ua - an * un)
        disc = half_b * half_b - qa * c
        t = (-half_b - np.sqrt(disc)) / qa
        s = t * un - an
        hit = (disc >= 0) & (qa > 1e-12) & (t > _T_MIN_M) & (s >= 0) & (s <= length)
    np.minimum(best, np.where(hit, t, np.inf), out=best)
    return best


def render_depth_per_capsule(
    camera: CameraModel, capsules: CameraCapsules, static: ModelImage | None = None
) -> ModelImage:
    """Reference of :func:`render_depth`: one capsule at a time over its image window.

    The same operations per ray as :func:`render_depth` (which computes every
    capsule's window in one pass), so the images agree bit for bit (tested).
    """
    ux, uy, uz = _ray_planes(camera)
    lo_r, lo_c, hi_r, hi_c = camera.shape[0], camera.shape[1], 0, 0
    if static is None:
        depth = np.full(camera.shape, np.inf, np.float32)
    else:
        depth = static.depth_m.copy()
        if static.window[1] > static.window[0]:
            lo_r, hi_r, lo_c, hi_c = static.window
    for k in range(capsules.count):
        a, b, r = capsules.a_m[k], capsules.b_m[k], float(capsules.radius_m[k])
        window = capsule_window(camera, a, b, r)
        if window is None:
            continue
        r0, r1, c0, c1 = window
        window_rays = (ux[r0:r1, c0:c1], uy[r0:r1, c0:c1], uz[r0:r1, c0:c1])
        t = _ray_capsule_distance(*window_rays, a, b, r)
        np.minimum(depth[r0:r1, c0:c1], t.astype(np.float32), out=depth[r0:r1, c0:c1])
        lo_r, lo_c, hi_r, hi_c = min(lo_r, r0), min(lo_c, c0), max(hi_r, r1), max(hi_c, c1)
    window_all = (lo_r, hi_r, lo_c, hi_c) if hi_r > lo_r else (0, 0, 0, 0)
    depth.setflags(write=False)
    return ModelImage(depth, window_all)


def point_segment_distance(points: F64, a_m: F64, b_m: F64) -> tuple[F64, F64]:
    """Distance (N,) of points (N, 3) to segment ``a``-``b`` and the closest segment points (N, 3).

    >>> d, q = point_segment_distance(np.array([[0.5, 1.0, 0]]), np.zeros(3), np.array([1.0, 0, 0]))
    >>> d.tolist(), q.tolist()
    ([1.0], [[0.5, 0.0, 0.0]])
    """
    axis = b_m - a_m
    length_sq = float(axis @ axis)
    if length_sq <= 1e-24:
        s = np.zeros(points.shape[0])
    else:
        s = _clip01(((points - a_m) @ axis) / length_sq)
    closest = a_m + s[:, None] * axis
    return np.sqrt(((points - closest) ** 2).sum(axis=1)), closest


def render_depth_march(
    camera: CameraModel, capsules: CameraCapsules, *, step_m: float = 1e-3, far_m: float = 8.0
) -> F64:
    """Brute-force reference of :func:`render_depth`: march every ray in steps of ``step_m``.

    The first step at which a point lies inside a capsule (distance to its axis
    at most its radius) is refined by bisection to 1e-6 m. float64 (H, W), inf
    where no capsule is met before ``far_m``. Slow: for tests on small cameras.
    """
    rays = camera.unit_rays.reshape(-1, 3)
    out = np.full(rays.shape[0], np.inf)

    def inside(points: F64) -> BoolArray:
        result = np.zeros(points.shape[0], bool)
        for k in range(capsules.count):
            d, _ = point_segment_distance(points, capsules.a_m[k], capsules.b_m[k])
            result |= d <= capsules.radius_m[k]
        return result

    active = np.arange(rays.shape[0])
    t = 0.0
    while t < far_m and active.size:
        t_next = t + step_m
        hit = inside(rays[active] * t_next)
        if hit.any():
            idx = active[hit]
            lo = np.full(idx.size, t)
            hi = np.full(idx.size, t_next)
            for _ in range(12):
                mid = 0.5 * (lo + hi)
                inn = inside(rays[idx] * mid[:, None])
                hi = np.where(inn, mid, hi)
                lo = np.where(inn, lo, mid)
            out[idx] = hi
            active = active[~hit]
        t = t_next
    return out.reshape(camera.shape)


# --- robot pixels -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Tolerance:
    """How far a measurement may lie from the model and still be the robot.

    ``tolerance(d) = depth_noise_fraction * d + calibration_error_m +
    pose_timing_error_s * robot_speed_m_s``, metres, at radial distance ``d``.
    """

    depth_noise_fraction: float = 0.01
    calibration_error_m: float = 0.01
    pose_timing_error_s: float = 0.0
    robot_speed_m_s: float = 0.0

    def at(self, distance_m: NDArray[np.floating]) -> F32:
        """float32 tolerance in metres at radial distances ``distance_m`` (any shape)."""
        fixed = self.calibration_error_m + self.pose_timing_error_s * self.robot_speed_m_s
        return np.asarray(self.depth_noise_fraction * distance_m + fixed, np.float32)

    def scalar(self, distance_m: float) -> float:
        """The tolerance in metres at one distance."""
        return float(self.at(np.asarray(distance_m)))


@dataclass(frozen=True, eq=False)
class RobotExplanation:
    """What the model explains in one frame.

    Attributes
    ----------
    robot_mask:
        bool (H, W): measured pixels the model explains: valid distance within
        the tolerance of the model's (or, within ``margin_px`` of its outline, a
        mixed pixel no nearer than the robot there), and invalid pixels on the
        outline ring (grazing incidence returns too little light).
    near_depth_m:
        float32 (H, W): smallest model distance within ``margin_px``; inf where none.
        (The farthest expected surface around a pixel bounds mixed pixels.)
    mismatch_mask:
        bool (H, W): pixels the model predicts as robot, away from its outline,
        where the camera sees farther than the robot's surface plus the tolerance.
    mismatch_px:
        Number of mismatch pixels.
    predicted_px:
        Number of pixels the model predicts, away from its outline.
    """

    robot_mask: BoolArray
    near_depth_m: F32
    mismatch_mask: BoolArray
    mismatch_px: int
    predicted_px: int


def _min_filter(depth: F32, radius_px: int) -> F32:
    if radius_px <= 0:
        return depth
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    # Erosion is a min filter; the border value inf keeps the outside neutral.
    return np.asarray(
        cv2.erode(depth, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float("inf")),
        np.float32,
    )


def explain_robot(
    distance_m: F32,
    model: ModelImage,
    tolerance: Tolerance,
    *,
    background_m: F32 | None = None,
    margin_px: int = 1,
) -> RobotExplanation:
    """Robot pixels and model mismatch of one frame.

    A valid pixel within ``margin_px`` of the model is the robot when its distance
    lies between the nearest and the farthest surface the scene is expected to
    show around it (the model where it predicts the robot, else the background),
    widened by the tolerance: on the robot's surface, or a mixed (flying) pixel of
    one of the robot's depth edges, which mixes neighbouring surfaces. Anything
    nearer than the robot is not the robot. Invalid pixels on the outline ring
    are the robot too (a curved surface at grazing incidence returns too little
    light). A pixel the model predicts, away from its outline, where the camera
    sees farther than every expected surface around it, is a mismatch.

    Parameters
    ----------
    distance_m:
        float32 (H, W) measured radial distance, NaN invalid.
    model:
        The robot's expected image for this frame.
    tolerance:
        Allowed distance error (noise, calibration, pose timing).
    background_m:
        float32 (H, W) background distance where the model predicts no robot
        (NaN or inf: none); None: no background edge is expected.
    margin_px:
        Width of the outline ring in pixels (mixed pixels, outline shifts from
        calibration and pose timing).

    >>> cam = CameraModel.from_fov(8, 1, 40, 10)
    >>> depth = np.full((1, 8), np.inf, np.float32); depth[0, 2:5] = 2.0
    >>> d = np.array([[3, 3, 2.0, 2.01, 1.5, 2.5, 3, 3]], np.float32)
    >>> bg = np.full((1, 8), 3.0, np.float32)
    >>> e = explain_robot(d, ModelImage(depth, (0, 1, 2, 5)), Tolerance(), background_m=bg)
    >>> e.robot_mask.astype(int).tolist()   # 1.5 m lies in front: not the robot
    [[0, 1, 1, 1, 0, 1, 0, 0]]
    """
    if distance_m.shape != model.depth_m.shape:
        raise ValueError(f"distance {distance_m.shape} and model {model.depth_m.shape} differ")
    shape = distance_m.shape
    robot_full = np.zeros(shape, bool)
    mismatch_full = np.zeros(shape, bool)
    near_full = np.full(shape, np.inf, np.float32)
    r0, r1, c0, c1 = model.window
    if r1 <= r0 or c1 <= c0:
        return RobotExplanation(robot_full, near_full, mismatch_full, 0, 0)
    # Work in the model's window grown by the ring and the filters' reach: nothing
    # outside it is near the robot.
    grow = max(margin_px, 1) + 2
    r0, r1 = max(r0 - grow, 0), min(r1 + grow, shape[0])
    c0, c1 = max(c0 - grow, 0), min(c1 + grow, shape[1])
    window = (slice(r0, r1), slice(c0, c1))
    distance_m = distance_m[window]
    if background_m is not None:
        background_m = background_m[window]
    depth = model.depth_m[window]
    on_model = np.isfinite(depth)
    near = _min_filter(depth, margin_px)
    near_model = np.isfinite(near)
    if background_m is None:
        expected = np.where(on_model, depth, -np.inf).astype(np.float32)
    else:
        bg = np.where(np.isfinite(background_m), background_m, -np.inf)
        expected = np.where(on_model, depth, bg).astype(np.float32)
    far = _max_filter(expected, max(margin_px, 1))
    if margin_px > 0:
        kernel = np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8)
        inner = cv2.erode(on_model.view(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE) > 0
    else:
        inner = on_model
    ring = near_model & ~inner
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(distance_m) & (distance_m > 0)
        not_in_front = distance_m >= near - tolerance.at(np.where(near_model, near, 0.0))
        finite_far = np.isfinite(far)
        tol_far = tolerance.at(np.where(finite_far, far, 0.0))
        not_beyond = distance_m <= np.where(finite_far, far, np.inf) + tol_far
        robot = valid & near_model & not_in_front & (not_beyond | (ring & ~finite_far))
        mismatch = valid & inner & ~not_beyond
    robot |= ~valid & ring
    robot_full[window] = robot
    mismatch_full[window] = mismatch
    near_full[window] = near
    robot_full.setflags(write=False)
    mismatch_full.setflags(write=False)
    return RobotExplanation(
        robot_mask=robot_full,
        near_depth_m=near_full,
        mismatch_mask=mismatch_full,
        mismatch_px=int(np.count_nonzero(mismatch)),
        predicted_px=int(np.count_nonzero(inner)),
    )


def _max_filter(image: F32, radius_px: int) -> F32:
    kernel = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    return np.asarray(
        cv2.dilate(image, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float("-inf")),
        np.float32,
    )


# --- separation and contact -------------------------------------------------------------------


def segments_capsules_distance(p0: F64, p1: F64, capsules: CameraCapsules) -> F64:
    """Surface distance (N, K) of segments ``p0-p1`` (N, 3) to K capsules, clamped at 0.

    Broadcast form of :func:`segment_segment_closest` (Ericson 5.1.9) over every
    capsule at once, minus the radii.

    >>> caps = CameraCapsules(np.array([[0.5, 1, 0]]), np.array([[0.5, 2, 0]]), np.array([0.25]))
    >>> segments_capsules_distance(np.zeros((1, 3)), np.array([[1.0, 0, 0]]), caps).tolist()
    [[0.75]]
    """
    eps = 1e-12
    d1 = (p1 - p0)[:, None, :]  # (N, 1, 3)
    d2 = (capsules.b_m - capsules.a_m)[None, :, :]  # (1, K, 3)
    r = p0[:, None, :] - capsules.a_m[None, :, :]  # (N, K, 3)
    a = (d1 * d1).sum(axis=2)  # (N, 1)
    e = (d2 * d2).sum(axis=2)  # (1, K)
    f = (r * d2).sum(axis=2)  # (N, K)
    c = (r * d1).sum(axis=2)
    b = (d1 * d2).sum(axis=2)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > eps, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = np.where(e > eps, (b * s + f) / e, 0.0)
        s_low = np.where(a > eps, np.clip(-c / a, 0.0, 1.0), 0.0)
        s_high = np.where(a > eps, np.clip((b - c) / a, 0.0, 1.0), 0.0)
        s = np.where(t < 0.0, s_low, np.where(t > 1.0, s_high, s))
        t = np.clip(t, 0.0, 1.0)
        t = np.where(a > eps, t, np.where(e > eps, np.clip(f / e, 0.0, 1.0), 0.0))
        s = np.where(e > eps, s, s_low)
    gap = r + d1 * s[:, :, None] - d2 * t[:, :, None]
    return np.asarray(np.sqrt((gap * gap).sum(axis=2)) - capsules.radius_m[None, :], np.float64)


def segment_capsule_pairs_distance(p0: F64, p1: F64, a_m: F64, b_m: F64, radius_m: F64) -> F64:
    """Surface distance (P,) of each segment ``p0[j]-p1[j]`` to its own capsule ``j``.

    The pairwise form of :func:`segments_capsules_distance` (the reference: the
    same operations, bit for bit, on one chosen capsule per segment instead of
    every capsule), so that a caller computes only the pairs that can matter.
    All inputs (P, 3) metres except ``radius_m`` (P,).

    >>> segment_capsule_pairs_distance(np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
    ...     np.array([[0.5, 1, 0]]), np.array([[0.5, 2, 0]]), np.array([0.25])).tolist()
    [0.75]
    """
    eps = 1e-12
    d1 = p1 - p0
    d2 = b_m - a_m
    r = p0 - a_m
    a = (d1 * d1).sum(axis=1)
    e = (d2 * d2).sum(axis=1)
    f = (r * d2).sum(axis=1)
    c = (r * d1).sum(axis=1)
    b = (d1 * d2).sum(axis=1)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > eps, _clip01((b * f - c * e) / denom), 0.0)
        t = np.where(e > eps, (b * s + f) / e, 0.0)
        s_low = np.where(a > eps, _clip01(-c / a), 0.0)
        s_high = np.where(a > eps, _clip01((b - c) / a), 0.0)
        s = np.where(t < 0.0, s_low, np.where(t > 1.0, s_high, s))
        t = _clip01(t)
        t = np.where(a > eps, t, np.where(e > eps, _clip01(f / e), 0.0))
        s = np.where(e > eps, s, s_low)
    gap = r + d1 * s[:, None] - d2 * t[:, None]
    return np.asarray(np.sqrt((gap * gap).sum(axis=1)) - radius_m, np.float64)


def segment_segment_closest(p0: F64, p1: F64, q0: F64, q1: F64) -> tuple[F64, F64, F64]:
    """Closest points of many segments ``p0-p1`` (N, 3) to one segment ``q0-q1`` (3,).

    Vectorised form of :func:`flexfence.geometry.capsules.segment_segment_distance`
    (Ericson, Real-Time Collision Detection, 5.1.9), robust to zero-length segments.

    Returns
    -------
    (distance (N,), closest on p (N, 3), closest on q (N, 3)), metres.

    >>> d, cp, cq = segment_segment_closest(np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]),
    ...                                     np.array([0.5, 1, 0]), np.array([0.5, 2, 0]))
    >>> d.tolist(), cp.tolist(), cq.tolist()
    ([1.0], [[0.5, 0.0, 0.0]], [[0.5, 1.0, 0.0]])
    """
    eps = 1e-12
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = (d1 * d1).sum(axis=1)
    e = float(d2 @ d2)
    f = r @ d2
    c = (d1 * r).sum(axis=1)
    b = d1 @ d2
    n = p0.shape[0]
    if e <= eps:
        t = np.zeros(n)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(a > eps, _clip01(-c / a), 0.0)
    else:
        denom = a * e - b * b
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(denom > eps, _clip01((b * f - c * e) / denom), 0.0)
            t = (b * s + f) / e
            s_low = np.where(a > eps, _clip01(-c / a), 0.0)
            s_high = np.where(a > eps, _clip01((b - c) / a), 0.0)
        s = np.where(t < 0.0, s_low, np.where(t > 1.0, s_high, s))
        t = _clip01(t)
        # With a zero-length p the parameter on q follows from the point alone.
        t = np.where(a > eps, t, _clip01(f / e))
    cp = p0 + d1 * s[:, None]
    cq = q0 + d2 * t[:, None]
    return np.sqrt(((cp - cq) ** 2).sum(axis=1)), cp, cq


@dataclass(frozen=True, eq=False)
class Separation:
    """Conservative separation robot-to-objects, per capsule and overall.

    Attributes
    ----------
    distance_m:
        Smallest distance in metres between the *counted* capsules (``counted`` of
        :func:`separation`: the moving links; every capsule when not given) and occupied
        or possibly occupied space, 0 when they overlap; NaN without object pixels.
        Exact at any distance (the horizon bounds only the per-capsule results).
    robot_point_m, object_point_m:
        (3,) the pair attaining it, in the frame of the capsules given; None without objects.
    source:
        ``"visible"`` (a seen point), ``"shadow"`` (space behind an object pixel,
        or along the ray of an invalid one), ``"robot-shadow"`` (an object next to
        the robot in the image may extend behind it), or ``""``.
    link_distance_m:
        float64 (K,), per capsule in the order given: its smallest distance in metres to
        the same space, clamped at 0. Exact where it is below the horizon ``within_m``;
        ``inf`` where it is not (nothing within the horizon) and without object pixels.
        So a value is never above the capsule's true distance, and ``inf`` means "at least
        the horizon".
    link_robot_point_m, link_object_point_m:
        float64 (K, 3): per capsule the pair attaining it (the robot point on that
        capsule's surface), same frame; NaN rows where ``link_distance_m`` is inf.
    link_source:
        Per capsule its ``source``; ``""`` where ``link_distance_m`` is inf.
    """

    distance_m: float
    robot_point_m: F64 | None
    object_point_m: F64 | None
    source: str
    link_distance_m: F64
    link_robot_point_m: F64
    link_object_point_m: F64
    link_source: tuple[str, ...]


def no_separation(count: int) -> Separation:
    """The separation of ``count`` capsules from no object: NaN overall, inf per capsule.

    >>> s = no_separation(2)
    >>> s.distance_m, s.link_distance_m.tolist(), bool(np.isnan(s.link_robot_point_m).all())
    (nan, [inf, inf], True)
    """
    return Separation(
        math.nan,
        None,
        None,
        "",
        _frozen(np.full(count, np.inf)),
        _frozen(np.full((count, 3), np.nan)),
        _frozen(np.full((count, 3), np.nan)),
        ("",) * count,
    )


def _frozen(array: F64) -> F64:
    array.setflags(write=False)
    return array


def _surface_point(axis_point: F64, towards: F64, radius_m: float) -> F64:
    direction = towards - axis_point
    norm = float(np.linalg.norm(direction))
    if norm <= radius_m or norm <= 1e-12:
        return towards.copy()
    return axis_point + direction * (radius_m / norm)


def _surface_points(capsules: CameraCapsules, towards: F64) -> F64:
    """float64 (K, 3): per capsule k the point of its surface nearest ``towards[k]`` (K, 3).

    :func:`_surface_point` of each capsule's axis point nearest ``towards[k]``
    (:func:`point_segment_distance`), row by row; ``towards[k]`` itself where it lies
    inside capsule k.
    """
    axis = capsules.b_m - capsules.a_m
    length_sq = (axis * axis).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(
            length_sq > 1e-24,
            _clip01(((towards - capsules.a_m) * axis).sum(axis=1) / length_sq),
            0.0,
        )
    on_axis = capsules.a_m + s[:, None] * axis
    direction = towards - on_axis
    norm = np.sqrt((direction * direction).sum(axis=1))
    r = capsules.radius_m
    outside = (norm > r) & (norm > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(outside, r / norm, 1.0)
    return np.asarray(np.where(outside[:, None], on_axis + direction * scale[:, None], towards))


def _counted_mask(counted: NDArray[np.bool_] | None, count: int) -> NDArray[np.bool_]:
    if counted is None:
        return np.ones(count, bool)
    mask = np.asarray(counted, bool)
    if mask.shape != (count,):
        raise ValueError(f"counted must be bool ({count},) like the capsules, got {mask.shape}")
    return mask


def separation(
    camera: CameraModel,
    capsules: CameraCapsules,
    object_index: NDArray[np.intp],
    distance_m: F32,
    far_m: F32,
    *,
    hidden_index: NDArray[np.intp] | None = None,
    hidden_depth_m: F32 | None = None,
    visible_distance_m: F64 | None = None,
    whole_ray_index: NDArray[np.intp] | None = None,
    within_m: float = math.inf,
    counted: NDArray[np.bool_] | None = None,
) -> Separation:
    """Distance of each capsule, and of the counted ones together, to the objects' possible space.

    Parameters
    ----------
    camera:
        The camera model.
    capsules:
        The robot's capsules (K of them) in the camera frame.
    object_index:
        Flat pixel indices (N,) of object pixels.
    distance_m:
        float32 (H, W) measured radial distance, NaN invalid.
    far_m:
        float32 (H, W): where each pixel's shadow ends (the background distance,
        or the camera's range where there is none).
    hidden_index, hidden_depth_m:
        Robot pixels next to object pixels that the robot occludes (flat indices
        (J,)), and the model's surface distance there (J,): an object may extend
        behind the robot, so that space starts at the robot's surface.
    visible_distance_m:
        Optional float (M, K): :func:`points_capsule_distances` of the valid
        object pixels' points (in ``object_index`` order), when already computed;
        rows may be inf where every entry exceeds ``within_m`` (as
        :func:`near_points_capsule_distances` gives them).
    whole_ray_index:
        Further pixels (flat indices) whose whole ray up to ``far_m`` may be
        occupied, whatever they measure: the image border while an object touches
        it (the object may go on outside the view).
    within_m:
        The horizon in metres (> 0): each capsule's distance is exact below it and
        reported as inf at or above it.
    counted:
        bool (K,): the capsules the overall ``distance_m`` counts (the moving links);
        None: every capsule.

    Each valid object pixel stands for the segment of its ray from the measured
    distance to ``far_m`` (the camera cannot see behind a surface); an invalid
    one for its whole ray up to ``far_m``. The distance to a capsule is the
    segment-to-axis distance minus the radius, clamped at 0. With hidden pixels
    every capsule is at 0: the robot's shadow is unknown space, one volume that
    reaches the surface of every link in view (the base's shadow joins the
    column's), and the object may fill it. Exact; (ray, capsule) pairs that a
    cheap lower bound shows cannot come nearer to their capsule than its best
    are skipped (:func:`separation_every_pair` is the plain reference).

    >>> cam = CameraModel.from_fov(1, 1, 10, 10)
    >>> caps = CameraCapsules(np.array([[0.5, 0, 2.0], [0.0, 0, 3.7]]),
    ...                       np.array([[0.5, 0, 2.0], [0.0, 0, 3.7]]), np.array([0.1, 0.1]))
    >>> d = np.full((1, 1), 1.0, np.float32); far = np.full((1, 1), 3.0, np.float32)
    >>> s = separation(cam, caps, np.array([0]), d, far, within_m=0.45,
    ...                counted=np.array([False, True]))
    >>> s.link_distance_m.round(6).tolist(), round(s.distance_m, 6)   # ray z = 1..3
    ([0.4, inf], 0.6)
    """
    count = capsules.count
    counted_mask = _counted_mask(counted, count)
    if not within_m > 0.0:
        raise ValueError(f"within_m must be > 0 m, got {within_m}")
    if count == 0 or object_index.size == 0:
        return no_separation(count)
    if hidden_index is not None and hidden_index.size:
        assert hidden_depth_m is not None
        hidden = np.take(camera.unit_rays.reshape(-1, 3), hidden_index, axis=0) * np.asarray(
            hidden_depth_m, np.float64
        ).reshape(-1, 1)
        return _robot_shadow_separation(hidden, capsules, counted_mask)
    if whole_ray_index is not None and whole_ray_index.size:
        object_index = np.concatenate([object_index, whole_ray_index])
    rays = np.take(camera.unit_rays.reshape(-1, 3), object_index, axis=0)
    d = distance_m.reshape(-1)[object_index].astype(np.float64)
    end = far_m.reshape(-1)[object_index].astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    if whole_ray_index is not None and whole_ray_index.size:
        valid[-whole_ray_index.size :] = False
    start = np.where(valid, d, 0.0)
    end = np.maximum(np.where(np.isfinite(end), end, start), start)
    columns = np.arange(count)
    # Per capsule: the best distance so far, and the object point attaining it.
    link = np.full(count, np.inf)
    object_point = np.full((count, 3), np.nan)
    source = np.full(count, "", dtype=object)
    # Upper bounds from the visible points (each lies on its own segment).
    valid_index = np.flatnonzero(valid)
    if valid_index.size:
        per_point = (
            points_capsule_distances(rays[valid_index] * start[valid_index, None], capsules)
            if visible_distance_m is None
            else visible_distance_m
        )
        first = np.argmin(per_point, axis=0)  # (K,), the first of equals
        link = np.array(per_point[first, columns], np.float64)
        seen = valid_index[first]
        object_point = rays[seen] * start[seen, None]
        source[np.isfinite(link)] = "visible"
    # Shadows can come nearer to a capsule than its ``link`` only where a cheap lower
    # bound of the (ray, capsule) pair's distance allows it (:func:`_pairs_that_may_win`);
    # only those pairs are computed exactly.
    if object_index.size * count > _BOUND_PAIRS:
        pair_i, pair_k = _pairs_that_may_win(
            rays, start, end, capsules, link, within_m, counted_mask
        )
    else:
        pair_k, pair_i = np.divmod(np.arange(object_index.size * count), object_index.size)
    if pair_i.size:
        # The pairs come grouped by capsule, each group in ray order: a slice per capsule.
        pair_rays = np.take(rays, pair_i, axis=0)
        p0 = pair_rays * np.take(start, pair_i)[:, None]
        p1 = pair_rays * np.take(end, pair_i)[:, None]
        dist = segment_capsule_pairs_distance(
            p0,
            p1,
            np.take(capsules.a_m, pair_k, axis=0),
            np.take(capsules.b_m, pair_k, axis=0),
            np.take(capsules.radius_m, pair_k),
        )
        won = np.full(count, -1)
        bounds = np.searchsorted(pair_k, np.arange(count + 1)).tolist()
        for k in range(count):
            lo, hi = bounds[k], bounds[k + 1]
            if hi > lo:
                j = lo + int(np.argmin(dist[lo:hi]))  # the first of equals in ray order
                if dist[j] < link[k]:
                    won[k] = j
        shadow_k = np.flatnonzero(won >= 0)
        if shadow_k.size:
            pair = won[shadow_k]
            link[shadow_k] = dist[pair]
            object_point[shadow_k] = _segment_pairs_closest(
                p0[pair], p1[pair], capsules.a_m[shadow_k], capsules.b_m[shadow_k]
            )
            source[shadow_k] = "shadow"
    link = np.maximum(link, 0.0)
    found = np.isfinite(link)
    robot_point = np.full((count, 3), np.nan)
    if found.any():
        surface = _surface_points(capsules, np.where(found[:, None], object_point, 0.0))
        robot_point[found] = np.where((link <= 0.0)[:, None], object_point, surface)[found]
    # The overall distance before the horizon: exact at any distance.
    overall = np.where(counted_mask, link, np.inf)
    best = int(np.argmin(overall))
    closest: tuple[F64 | None, F64 | None] = (None, None)
    distance, why = math.nan, ""
    if math.isfinite(float(overall[best])):
        distance = float(overall[best])
        closest = (robot_point[best].copy(), object_point[best].copy())
        why = str(source[best])
    beyond = ~(link < within_m)
    link[beyond] = np.inf
    robot_point[beyond] = np.nan
    object_point[beyond] = np.nan
    source[beyond] = ""
    return Separation(
        distance,
        closest[0],
        closest[1],
        why,
        _frozen(link),
        _frozen(robot_point),
        _frozen(object_point),
        tuple(str(s) for s in source),
    )


def _robot_shadow_separation(
    hidden_m: F64, capsules: CameraCapsules, counted: NDArray[np.bool_]
) -> Separation:
    """Every capsule at 0: the object may fill the robot's shadow behind ``hidden_m`` (J, 3).

    The robot's shadow touches every capsule's surface, so each capsule's pair is
    the point of its surface nearest the hidden surface points (a point of the
    shadow's boundary); overall, the counted capsule nearest them.
    """
    count = capsules.count
    per_point = points_capsule_distances(hidden_m, capsules)  # (J, K)
    nearest = np.argmin(per_point, axis=0)
    points = _surface_points(capsules, hidden_m[nearest])
    gap = np.where(counted, per_point[nearest, np.arange(count)], np.inf)
    best = int(np.argmin(gap))
    distance, pair = math.nan, None
    if math.isfinite(float(gap[best])):
        distance, pair = 0.0, points[best].copy()
    return Separation(
        distance,
        pair,
        None if pair is None else pair.copy(),
        "robot-shadow" if pair is not None else "",
        _frozen(np.zeros(count)),
        _frozen(points),
        _frozen(points.copy()),
        ("robot-shadow",) * count,
    )


def separation_every_pair(
    camera: CameraModel,
    capsules: CameraCapsules,
    object_index: NDArray[np.intp],
    distance_m: F32,
    far_m: F32,
    *,
    whole_ray_index: NDArray[np.intp] | None = None,
) -> F64:
    """Reference of :func:`separation`'s per-capsule distances: every point and shadow.

    float64 (K,) metres, clamped at 0, inf without object pixels; no horizon, no
    pruning: every visible point (:func:`points_capsule_distances`) and every
    shadow segment (:func:`segments_capsules_distance`) against every capsule.
    """
    if whole_ray_index is not None and whole_ray_index.size:
        object_index = np.concatenate([object_index, whole_ray_index])
    if capsules.count == 0 or object_index.size == 0:
        return np.full(capsules.count, np.inf)
    rays = camera.unit_rays.reshape(-1, 3)[object_index]
    d = distance_m.reshape(-1)[object_index].astype(np.float64)
    end = far_m.reshape(-1)[object_index].astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    if whole_ray_index is not None and whole_ray_index.size:
        valid[-whole_ray_index.size :] = False
    start = np.where(valid, d, 0.0)
    end = np.maximum(np.where(np.isfinite(end), end, start), start)
    best = np.full(capsules.count, np.inf)
    if valid.any():
        best = points_capsule_distances(rays[valid] * start[valid, None], capsules).min(axis=0)
    shadows = segments_capsules_distance(rays * start[:, None], rays * end[:, None], capsules)
    return np.asarray(np.maximum(np.minimum(best, shadows.min(axis=0)), 0.0), np.float64)


def _segment_pairs_closest(p0: F64, p1: F64, q0: F64, q1: F64) -> F64:
    """float64 (P, 3): the point of each segment ``p0[j]-p1[j]`` nearest segment ``q0[j]-q1[j]``.

    The pairwise form of :func:`segment_segment_closest` (the same operations per pair).
    """
    eps = 1e-12
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = (d1 * d1).sum(axis=1)
    e = (d2 * d2).sum(axis=1)
    f = (r * d2).sum(axis=1)
    c = (d1 * r).sum(axis=1)
    b = (d1 * d2).sum(axis=1)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s_point_q = np.where(a > eps, _clip01(-c / a), 0.0)  # q a point
        s = np.where(denom > eps, _clip01((b * f - c * e) / denom), 0.0)
        t = (b * s + f) / e
        s_low = np.where(a > eps, _clip01(-c / a), 0.0)
        s_high = np.where(a > eps, _clip01((b - c) / a), 0.0)
    s = np.where(t < 0.0, s_low, np.where(t > 1.0, s_high, s))
    s = np.where(e > eps, s, s_point_q)
    return np.asarray(p0 + d1 * s[:, None], np.float64)


def closest_surface_point(point: F64, capsules: CameraCapsules) -> F64:
    """float64 (3,): the point of the capsules' surfaces nearest ``point`` (3,), in their
    frame; ``point`` itself when it lies inside one (the separation is 0 there)."""
    nearest, on_axis = _nearest_capsule(point, capsules)
    return _surface_point(on_axis[0], point, float(capsules.radius_m[nearest]))


def points_nearest_each_capsule(points_m: F64, capsules: CameraCapsules) -> tuple[F64, F64, F64]:
    """Per capsule the nearest of ``points_m`` (M, 3): distance, robot point, object point.

    Returns float64 (K,) surface distance in metres clamped at 0 (inf without
    points), and (K, 3) the capsule's surface point nearest it and the point itself
    (NaN rows without points); the first of equally near points. The fusion measures
    the other cameras' visible points with it.

    >>> caps = CameraCapsules(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 1.0, 0]]),
    ...                       np.array([0.1, 0.2]))
    >>> d, robot, obj = points_nearest_each_capsule(np.array([[0.5, 0.3, 0], [2, 0, 0]]), caps)
    >>> d.round(6).tolist(), robot[0].round(6).tolist()
    ([0.2, 0.3], [0.5, 0.1, 0.0])
    """
    count = capsules.count
    if points_m.shape[0] == 0 or count == 0:
        nan = np.full((count, 3), np.nan)
        return np.full(count, np.inf), nan, nan.copy()
    per_point = points_capsule_distances(points_m, capsules)
    first = np.argmin(per_point, axis=0)
    gap = np.maximum(per_point[first, np.arange(count)], 0.0)
    objects = np.asarray(points_m[first], np.float64)
    surface = _surface_points(capsules, objects)
    robots = np.where((gap <= 0.0)[:, None], objects, surface)
    return np.asarray(gap, np.float64), np.asarray(robots, np.float64), objects.copy()


#: Above this many (ray, capsule) pairs, :func:`separation` first bounds them.
_BOUND_PAIRS = 512
#: Up to this many pairs within their first bound, they are computed without a first pass.
_FEW_PAIRS = 1024
#: Per capsule, how many pairs with the smallest lower bound give the first upper bound.
_FIRST_PAIRS = 16
#: Up to this many points, :func:`near_points_capsule_distances` computes them all.
_DIRECT_POINTS = 1024
#: How many points with the smallest lower bound give its first upper bound.
_FIRST_POINTS = 128
#: Rounding allowance (m) of the lower bound (its squared form cancels near 0).
_BOUND_SLACK_M = 1e-6


def _pairs_that_may_win(
    rays: F64,
    start: F64,
    end: F64,
    capsules: CameraCapsules,
    upper_m: F64,
    within_m: float,
    counted: NDArray[np.bool_],
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The (ray, capsule) pairs ``(i, k)`` that may be nearest capsule k, grouped by capsule.

    Returned as ``(i, k)`` with ``k`` ascending and, for each capsule, ``i`` ascending.

    A capsule lies inside the sphere around its midpoint of radius half its length
    plus its radius, so the distance of a ray's segment ``start..end`` to that
    centre, less that radius, bounds the pair's distance from below (one small
    matrix product for every pair at once). Per capsule an upper bound of its
    distance (``upper_m`` (K,), the visible points' nearest, lowered by the exact
    distance of its pairs with the smallest bounds) sets which pairs are kept:

    - capsule k needs every pair that can come as near as ``min(upper_k, within_m)``
      (exact below the horizon);
    - the overall distance of the counted capsules needs, for each of them, every
      pair that can come as near as the counted capsules' best upper bound ``B``
      (exact at any distance): so a counted capsule keeps those within
      ``min(upper_k, max(within_m, B))``.

    Every pair that can attain (or tie with) what is needed has a lower bound no
    greater than that, and is kept. When few pairs (``_FEW_PAIRS``) have a lower bound
    within their first threshold they are all kept, without the exact first pass.
    """
    count = capsules.count
    n = rays.shape[0]
    centre = 0.5 * (capsules.a_m + capsules.b_m)  # (K, 3)
    reach = 0.5 * np.sqrt(((capsules.b_m - capsules.a_m) ** 2).sum(axis=1)) + capsules.radius_m
    along = rays @ centre.T  # (N, K)
    t = np.minimum(np.maximum(along, start[:, None]), end[:, None])
    gap_sq = t * (t - 2.0 * along) + (centre * centre).sum(axis=1)
    np.maximum(gap_sq, 0.0, out=gap_sq)
    lower = np.sqrt(gap_sq, out=gap_sq) - (reach + _BOUND_SLACK_M)  # (N, K)

    def thresholds(upper: F64) -> F64:
        best_counted = float(upper[counted].min()) if counted.any() else math.inf
        return np.where(
            counted,
            np.minimum(upper, max(within_m, best_counted)),
            np.minimum(upper, within_m),
        )

    keep = lower <= thresholds(upper_m)
    if np.count_nonzero(keep) <= _FEW_PAIRS:
        few_k, few_i = np.nonzero(keep.T)  # few enough to compute them all
        return few_i, few_k
    m = min(_FIRST_PAIRS, n)
    first = np.argpartition(lower, m - 1, axis=0)[:m]  # (m, K): per capsule its smallest bounds
    i = first.ravel()
    k = np.tile(np.arange(count), m)
    exact = segment_capsule_pairs_distance(
        np.take(rays, i, axis=0) * np.take(start, i)[:, None],
        np.take(rays, i, axis=0) * np.take(end, i)[:, None],
        np.take(capsules.a_m, k, axis=0),
        np.take(capsules.b_m, k, axis=0),
        np.take(capsules.radius_m, k),
    ).reshape(m, count)
    keep &= lower <= thresholds(np.minimum(upper_m, exact.min(axis=0)))
    pair_k, pair_i = np.nonzero(keep.T)
    return pair_i, pair_k


def _nearest_capsule(point: F64, capsules: CameraCapsules) -> tuple[int, F64]:
    """The capsule nearest ``point`` (3,) (first of equals) and its axis point (1, 3) there.

    As :func:`point_segment_distance` over every capsule in turn: a one-shot
    distance to all capsules picks the candidates within rounding of the nearest,
    and only those are computed that way.
    """
    approx = points_capsule_distances(point[None, :], capsules)[0]
    candidates = np.flatnonzero(approx <= float(approx.min()) + 1e-9)
    best_k, best_d, best_axis = -1, math.inf, point[None, :]
    for k in candidates.tolist():
        d, on_axis = point_segment_distance(point[None, :], capsules.a_m[k], capsules.b_m[k])
        value = d[0] - capsules.radius_m[k]
        if value < best_d or best_k < 0:
            best_k, best_d, best_axis = int(k), float(value), on_axis
    return best_k, best_axis


def points_capsule_distances(points: F64, capsules: CameraCapsules) -> F64:
    """Surface distance (N, K) in metres of points (N, 3) to each of K capsules (< 0 inside).

    Per coordinate on (N, K) planes, with the three-term sums in the order numpy's
    ``einsum`` adds them (first and last term, then the middle one), so that it
    equals :func:`points_capsule_distances_reference` (tested).

    >>> caps = CameraCapsules(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 1.0, 0]]),
    ...                       np.array([0.1, 0.2]))
    >>> points_capsule_distances(np.array([[0.5, 0.3, 0.0]]), caps).round(6).tolist()
    [[0.2, 0.3]]
    """
    axis = capsules.b_m - capsules.a_m  # (K, 3)
    length_sq = np.maximum((axis * axis).sum(axis=1), 1e-24)  # (K,)
    a = capsules.a_m
    ax, ay, az = axis[:, 0].copy(), axis[:, 1].copy(), axis[:, 2].copy()
    rx = points[:, 0:1] - a[:, 0]  # (N, K)
    ry = points[:, 1:2] - a[:, 1]
    rz = points[:, 2:3] - a[:, 2]
    s = _clip01((rx * ax + rz * az + ry * ay) / length_sq)
    dx = rx - s * ax
    dy = ry - s * ay
    dz = rz - s * az
    return np.asarray(np.sqrt(dx * dx + dz * dz + dy * dy) - capsules.radius_m, np.float64)


def points_capsule_distances_reference(points: F64, capsules: CameraCapsules) -> F64:
    """Reference of :func:`points_capsule_distances`: (N, K, 3) broadcast and ``einsum``."""
    axis = capsules.b_m - capsules.a_m  # (K, 3)
    length_sq = np.maximum((axis * axis).sum(axis=1), 1e-24)  # (K,)
    rel = points[:, None, :] - capsules.a_m[None, :, :]  # (N, K, 3)
    s = np.clip(np.einsum("nkj,kj->nk", rel, axis) / length_sq, 0.0, 1.0)
    diff = rel - s[:, :, None] * axis[None, :, :]
    return np.asarray(np.sqrt(np.einsum("nkj,nkj->nk", diff, diff)) - capsules.radius_m, np.float64)


def near_points_capsule_distances(capsules: CameraCapsules, points_m: F64, within_m: float) -> F64:
    """:func:`points_capsule_distances` where it can matter; inf elsewhere.

    Parameters
    ----------
    capsules:
        The robot's capsules (K of them).
    points_m:
        float64 (M, 3) points, same frame, metres.
    within_m:
        Distance in metres up to which every (point, capsule) distance is needed.

    Returns
    -------
    float64 (M, K): equal to :func:`points_capsule_distances` (the reference) in
    every row that holds a value no greater than ``max(within_m, overall minimum)``;
    rows of points that cannot come that near any capsule may be inf. So each
    point's nearest distance compares the same against any bound up to
    ``within_m``, and the overall minimum and its first (row-major) position are
    the reference's. The bound is the exact distance of the points nearest by a
    cheap lower bound (each capsule's enclosing sphere); only rows of points
    whose lower bound is within it are computed.

    Up to ``_DIRECT_POINTS`` points (where bounding costs more than it saves)
    every row is computed.

    >>> caps = CameraCapsules(np.array([[0.0, 0, 2]]), np.array([[0.0, 0, 2]]), np.array([0.1]))
    >>> pts = np.array([[0.0, 0, 1.5], [3.0, 0, 1.5]] * 600)   # 1200 points, every other far
    >>> d = near_points_capsule_distances(caps, pts, 0.5)
    >>> d[:4].round(3).tolist()   # the far ones are not computed
    [[0.4], [inf], [0.4], [inf]]
    """
    count = points_m.shape[0]
    if count <= _DIRECT_POINTS or capsules.count == 0:
        return points_capsule_distances(points_m, capsules)  # bounding costs more here
    # A capsule lies inside the sphere around its midpoint of radius half its
    # length plus its radius: a cheap lower bound of every (point, capsule) distance.
    centre = 0.5 * (capsules.a_m + capsules.b_m)  # (K, 3)
    reach = 0.5 * np.sqrt(((capsules.b_m - capsules.a_m) ** 2).sum(axis=1)) + capsules.radius_m
    gap_sq = (
        (points_m * points_m).sum(axis=1)[:, None]
        - 2.0 * (points_m @ centre.T)
        + (centre * centre).sum(axis=1)[None, :]
    )
    lower = (np.sqrt(np.maximum(gap_sq, 0.0)) - reach - _BOUND_SLACK_M).min(axis=1)
    first = np.argpartition(lower, _FIRST_POINTS)[:_FIRST_POINTS] if count > _FIRST_POINTS else None
    sample = points_m if first is None else points_m[first]
    bound = float(points_capsule_distances(sample, capsules).min())
    near = lower <= max(bound, float(within_m))
    out = np.full((count, capsules.count), np.inf)
    out[near] = points_capsule_distances(points_m[near], capsules)
    return out


def points_capsules_distance(points: F64, capsules: CameraCapsules) -> F64:
    """Surface distance (N,) in metres of points (N, 3) to the nearest capsule (< 0 inside).

    >>> caps = CameraCapsules(np.zeros((1, 3)), np.array([[1.0, 0, 0]]), np.array([0.1]))
    >>> points_capsules_distance(np.array([[0.5, 0.3, 0.0]]), caps).round(6).tolist()
    [0.2]
    """
    best = np.full(points.shape[0], np.inf)
    for k in range(capsules.count):
        d, _ = point_segment_distance(points, capsules.a_m[k], capsules.b_m[k])
        np.minimum(best, d - capsules.radius_m[k], out=best)
    return best

"""Distance between the robot and the nearest object (Thesis 5.4, 7.2).

In pixels, as the thesis measures it: the robot region is grown ring by ring
(8-neighbours, double-buffered) until a ring touches an object; the number of
rings is the distance (:func:`grow_robot_reference`). The fast equivalent is a
chessboard distance transform of the robot region, which is exactly the
8-neighbour growth (:func:`proximity_px`).

In metres, beyond the thesis (7.2 asks for it): the smallest 3-D distance
between the robot region's points and the object regions' points, from the
camera model (:func:`metric_distance_m`). Pixels without a valid distance have
no 3-D point and are left out of the metric distance; the pixel distance
covers them.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from flexfence.frames import CameraModel

BoolArray = NDArray[np.bool_]

_EIGHT = np.ones((3, 3), np.uint8)
_SMALL_IMAGE_PX = 60_000


def _check_pair(robot_mask: BoolArray, object_mask: BoolArray) -> None:
    for name, mask in (("robot mask", robot_mask), ("object mask", object_mask)):
        if mask.ndim != 2 or mask.dtype != np.bool_:
            raise ValueError(f"{name} must be bool (H, W), got {mask.dtype} {mask.shape}")
    if robot_mask.shape != object_mask.shape:
        raise ValueError(
            f"robot mask {robot_mask.shape} and object mask {object_mask.shape} differ"
        )


def grow_robot_reference(
    robot_mask: BoolArray, object_mask: BoolArray
) -> tuple[int | None, NDArray[np.int32]]:
    """Grow the robot region stepwise until it touches an object (Thesis 5.4, fig. 62).

    Each step marks every free 8-neighbour of the current region in a second array
    (so the growth cannot run away in one step), checks the new pixels against the
    objects, and swaps the arrays. It stops when an object pixel is reached or
    nothing is left to grow into.

    Returns
    -------
    (distance_px, rings): the number of steps (None if no object was reached or
    there is no robot) and int32 (H, W) rings: 0 = robot, k = added in step k,
    -1 = not reached. The last ring includes the touched object pixels.

    >>> robot = np.zeros((1, 6), bool); robot[0, 0] = True
    >>> objects = np.zeros((1, 6), bool); objects[0, 4] = True
    >>> d, rings = grow_robot_reference(robot, objects)
    >>> d, rings.tolist()
    (4, [[0, 1, 2, 3, 4, -1]])
    """
    _check_pair(robot_mask, object_mask)
    rings = np.full(robot_mask.shape, -1, np.int32)
    rings[robot_mask] = 0
    if not robot_mask.any() or not object_mask.any():
        return None, rings
    rows, cols = robot_mask.shape
    current = robot_mask.copy()
    step = 0
    while True:
        step += 1
        grown = current.copy()  # the intermediary array
        for r, c in np.argwhere(current):
            r0, r1, c0, c1 = max(r - 1, 0), min(r + 2, rows), max(c - 1, 0), min(c + 2, cols)
            grown[r0:r1, c0:c1] = True
        new = grown & ~current
        if not new.any():
            return None, rings  # all of the image reached
        rings[new] = step
        if (new & object_mask).any():
            return step, rings
        current = grown


def robot_distance_transform(robot_mask: BoolArray) -> NDArray[np.float32]:
    """float32 (H, W): chessboard distance in pixels of every pixel to the robot region.

    This is the step at which 8-neighbour growth reaches the pixel (0 on the robot).
    """
    return np.asarray(
        cv2.distanceTransform((~robot_mask).view(np.uint8), cv2.DIST_C, cv2.DIST_MASK_3),
        np.float32,
    )


def boundary_pixels(mask: BoolArray) -> NDArray[np.int64]:
    """Flat indices of the pixels of ``mask`` with a free 8-neighbour inside the image."""
    inner = cv2.erode(mask.view(np.uint8), _EIGHT)  # the outside counts as set
    return np.flatnonzero(mask & (inner == 0))


def nearest_pixel_pair(
    robot_mask: BoolArray, object_mask: BoolArray
) -> tuple[int, tuple[int, int], tuple[int, int]] | None:
    """Chessboard distance between the two sets and a pair ``(robot_rc, object_rc)`` attaining it.

    The nearest pair of two disjoint pixel sets lies on their boundaries (the last
    pixel of a set on a shortest path has a free neighbour), so only boundary
    pixels enter a k-d tree in the max-norm. None if either set is empty.
    """
    _check_pair(robot_mask, object_mask)
    robot = boundary_pixels(robot_mask)
    objects = boundary_pixels(object_mask)
    if robot.size == 0 or objects.size == 0:
        return None
    cols = robot_mask.shape[1]
    robot_rc = np.stack([robot // cols, robot % cols], axis=1)
    object_rc = np.stack([objects // cols, objects % cols], axis=1)
    tree = cKDTree(object_rc)
    dist, index = tree.query(robot_rc, k=1, p=np.inf, workers=1)
    best = int(np.argmin(dist))
    p = robot_rc[best]
    q = object_rc[int(index[best])]
    return round(float(dist[best])), (int(p[0]), int(p[1])), (int(q[0]), int(q[1]))


def proximity_px(robot_mask: BoolArray, object_mask: BoolArray) -> int | None:
    """Pixel distance robot to nearest object, equal to :func:`grow_robot_reference`'s count.

    The 8-neighbour growth reaches a pixel in as many steps as its chessboard
    distance to the robot region, so the count is the smallest chessboard distance
    between the sets (:func:`nearest_pixel_pair`). None without robot or object.

    >>> robot = np.zeros((4, 6), bool); robot[0, 0] = True
    >>> objects = np.zeros((4, 6), bool); objects[3, 4] = True
    >>> proximity_px(robot, objects)   # max(3 rows, 4 cols)
    4
    """
    _check_pair(robot_mask, object_mask)
    if robot_mask.size <= _SMALL_IMAGE_PX:
        # Small images: one distance transform is cheaper than building a k-d tree.
        # Only over the bounding box of both sets: the chessboard distance between
        # two pixels is realised by a path inside their bounding box.
        both = robot_mask | object_mask
        rows = np.flatnonzero(both.any(axis=1))
        if rows.size == 0:
            return None
        cols = np.flatnonzero(both.any(axis=0))
        box = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
        robot_box, object_box = robot_mask[box], object_mask[box]
        if not robot_box.any() or not object_box.any():
            return None
        return round(float(robot_distance_transform(robot_box)[object_box].min()))
    pair = nearest_pixel_pair(robot_mask, object_mask)
    return None if pair is None else pair[0]


def proximity_rings(
    robot_mask: BoolArray, distance_px: int | None, distance_map: NDArray[np.float32] | None = None
) -> NDArray[np.int32]:
    """The rings of :func:`grow_robot_reference` (for the dashboard) from the distance transform.

    Without an object (``distance_px`` None) the rings fill the image, as the growth would.
    """
    if not robot_mask.any():  # before the cast: the distance map has no finite value then
        return np.full(robot_mask.shape, -1, np.int32)
    if distance_map is None:
        distance_map = robot_distance_transform(robot_mask)
    rings = np.rint(distance_map).astype(np.int32)
    if distance_px is not None:
        rings[rings > distance_px] = -1
    return rings


def metric_distance_m(
    camera: CameraModel,
    distance_m: NDArray[np.floating],
    robot_mask: BoolArray,
    object_mask: BoolArray,
) -> float | None:
    """Smallest 3-D distance in metres between robot-region and object-region points (Thesis 7.2).

    Points come from the camera model (radial distance times the pixel's unit ray,
    as :meth:`CameraModel.to_points`), only for pixels of the two masks with a valid
    distance. Exact: an upper bound from two cheap nearest-point passes discards
    every point farther than it from the other set's bounding box, and a k-d tree
    over the rest finds the nearest pair. None when either set has no valid point.

    >>> cam = CameraModel.from_fov(4, 1, 40, 10)
    >>> d = np.full((1, 4), 2.0, np.float32)
    >>> robot = np.array([[True, False, False, False]]); obj = ~robot
    >>> dist = metric_distance_m(cam, d, robot, obj)
    >>> p = cam.to_points(d)[0]
    >>> bool(np.isclose(dist, np.linalg.norm(p[0] - p[1])))
    True
    """
    _check_pair(robot_mask, object_mask)
    camera.check_image(distance_m, "distance")
    a = _points(camera, distance_m, robot_mask)
    b = _points(camera, distance_m, object_mask)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return None
    # Upper bound: nearest b to a[0], then nearest a to that b.
    j = int(np.argmin(((b - a[0]) ** 2).sum(axis=1)))
    bound = float(np.sqrt(((a - b[j]) ** 2).sum(axis=1).min()))
    slack = bound * 1e-9 + 1e-12
    b = b[_box_distance(b, a) <= bound + slack]
    a = a[_box_distance(a, b) <= bound + slack]
    if a.shape[0] < b.shape[0]:
        a, b = b, a
    tree = cKDTree(b, balanced_tree=False, compact_nodes=False)
    nearest, _ = tree.query(a, k=1, distance_upper_bound=bound + slack, workers=1)
    return min(float(np.min(nearest)), bound)


def _box_distance(points: NDArray[np.float64], others: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance of each point to the axis-aligned bounding box of ``others`` (a lower bound)."""
    low = others.min(axis=0)
    high = others.max(axis=0)
    gap = np.maximum(low - points, 0.0) + np.maximum(points - high, 0.0)
    return np.sqrt((gap**2).sum(axis=1))


def metric_distance_reference(
    camera: CameraModel,
    distance_m: NDArray[np.floating],
    robot_mask: BoolArray,
    object_mask: BoolArray,
) -> float | None:
    """Brute-force reference of :func:`metric_distance_m` (all pairs), for the tests."""
    points = camera.to_points(distance_m)
    with np.errstate(invalid="ignore"):  # as metric_distance_m: a distance must be > 0
        valid = np.isfinite(points).all(axis=-1) & (np.asarray(distance_m) > 0)
    a = points[robot_mask & valid]
    b = points[object_mask & valid]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return None
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min())


def _points(
    camera: CameraModel, distance_m: NDArray[np.floating], mask: BoolArray
) -> NDArray[np.float64]:
    index = np.flatnonzero(mask)
    d = np.asarray(distance_m).ravel()[index].astype(np.float64)
    good = np.isfinite(d) & (d > 0)
    rays = camera.unit_rays.reshape(-1, 3)[index[good]]
    return rays * d[good, None]

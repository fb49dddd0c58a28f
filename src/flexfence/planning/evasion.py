"""The evasion path around intrusions (Thesis 5.5.4, 5.5.5, fig. 66-72, eq. 13).

Steps, every cycle:

1. :func:`borderline_to_plane` -- the borderline pixels of the reachable space
   (Thesis 5.5.3) into the robot base frame at the *current* TCP height
   (Thesis fig. 67: each pixel's ray is cut with the plane ``z = z_tcp``, so the
   robot neither works beneath an intrusion nor casts its blind spot onto one;
   the thesis fixed the height, 7.2 asks for the TCP's).
2. :func:`to_polar` -- angle of axis 1 and distance from the base (Thesis 5.5.4).
3. :func:`significant_mask` -- the part between the current and the goal angle,
   the short way round, so angles across +-180 deg work.
4. :func:`plan_evasion` -- the safety borderline (distances shrunk by the safety
   margin, Thesis 5.5.5), goal relocation onto it when the goal is blocked,
   points behind the direct line dropped (eq. 13, corrected: :func:`gamma`), and
   the shortest path whose turns all go one way (Thesis fig. 70-72).

The safety borderline is the star-shaped polygon through its points in angle
order; "the robot's side" is the part between it and the base.

Eq. 13 as printed has the sign of its numerator wrong; :func:`gamma` is the
corrected form and :func:`gamma_as_printed` the printed one (docs/planning.md).

>>> C, G, B = (1.0, 1.0), (1.0, -1.0), (2.0, 0.0)
>>> gamma(C, G, B), gamma_as_printed(C, G, B)
(0.5, -0.5)
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_TWO_PI = 2.0 * math.pi
_EPS = 1e-9
MAX_ANGLE_GAP_RAD = math.radians(60.0)
"""Neighbouring borderline points further apart in angle leave the space between unknown:
at such an angle the safety borderline is taken at the base (blocked)."""


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Angles wrapped into [-pi, pi) rad (same shape).

    >>> wrap_angle([math.pi, -math.pi, 3 * math.pi / 2]).round(4).tolist()
    [-3.1416, -3.1416, -1.5708]
    """
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + math.pi) % _TWO_PI - math.pi, dtype=np.float64)


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % _TWO_PI - math.pi


def borderline_to_plane(
    borderline_rc: NDArray[np.integer],
    rays_robot: NDArray[np.float64],
    camera_origin_m: ArrayLike,
    height_m: float,
) -> FloatArray:
    """Borderline pixels onto the horizontal plane ``z = height_m`` of the robot frame.

    Parameters
    ----------
    borderline_rc:
        int (M, 2) ``(row, col)`` pixels (Thesis 5.5.3).
    rays_robot:
        float64 (H, W, 3): each pixel's unit ray rotated into the robot frame
        (``R_robot_camera @ ray``).
    camera_origin_m:
        (3,) the camera centre in the robot frame, metres.
    height_m:
        The plane's height, metres (the TCP's).

    Returns
    -------
    numpy.ndarray
        float64 (N, 2) ``(x, y)`` metres, N <= M: pixels whose ray does not come down
        to the plane are left out.

    >>> rays = np.zeros((1, 2, 3)); rays[0, 0] = (0.0, 0.0, -1.0); rays[0, 1] = (0.6, 0.0, -0.8)
    >>> borderline_to_plane(np.array([[0, 0], [0, 1]]), rays, (1.0, 0.0, 4.0), 1.0).tolist()
    [[1.0, 0.0], [3.25, 0.0]]
    """
    rc = np.asarray(borderline_rc)
    if rc.ndim != 2 or rc.shape[1] != 2:
        raise ValueError(f"borderline must have shape (M, 2), got {rc.shape}")
    rows, cols = rays_robot.shape[:2]
    if len(rc) and (
        rc[:, 0].min() < 0 or rc[:, 1].min() < 0 or rc[:, 0].max() >= rows or rc[:, 1].max() >= cols
    ):
        raise ValueError(f"borderline pixels outside the {rows}x{cols} image")
    origin = np.asarray(camera_origin_m, dtype=np.float64)
    rays = rays_robot[rc[:, 0], rc[:, 1]]
    down = rays[:, 2] < -1e-6
    rays = rays[down]
    lam = (height_m - origin[2]) / rays[:, 2]
    keep = lam > 0
    return np.asarray(origin[:2] + lam[keep, None] * rays[keep, :2], dtype=np.float64)


class BorderlineProjector:
    """Fast path of :func:`borderline_to_plane` for one camera and calibration.

    Per pixel it keeps the horizontal run of its ray per metre of descent, so a
    cycle costs one gather and one multiply-add. Agrees with
    :func:`borderline_to_plane` (tests/planning/test_evasion.py).

    Parameters
    ----------
    rays_robot:
        float64 (H, W, 3) each pixel's unit ray in the robot frame.
    camera_origin_m:
        (3,) the camera centre in the robot frame, metres.
    """

    def __init__(self, rays_robot: NDArray[np.float64], camera_origin_m: ArrayLike) -> None:
        rays = np.asarray(rays_robot, dtype=np.float64)
        if rays.ndim != 3 or rays.shape[2] != 3:
            raise ValueError(f"rays_robot must have shape (H, W, 3), got {rays.shape}")
        self.shape = (int(rays.shape[0]), int(rays.shape[1]))
        self.origin_m = np.asarray(camera_origin_m, dtype=np.float64).copy()
        flat = rays.reshape(-1, 3)
        down = flat[:, 2] < -1e-6
        ratio = np.full((len(flat), 2), np.nan)
        ratio[down] = flat[down, :2] / flat[down, 2:3]
        self._ratio = ratio
        self._all_down = bool(down.all())
        # Fixed with the calibration: read once, not every cycle.
        self._origin_xy = self.origin_m[:2].copy()
        self._origin_z = float(self.origin_m[2])

    def at_height(self, borderline_rc: NDArray[np.integer], height_m: float) -> FloatArray:
        """As :func:`borderline_to_plane`: float64 (N, 2) ``(x, y)`` m at ``z = height_m``."""
        rc = np.asarray(borderline_rc)
        if rc.ndim != 2 or rc.shape[1] != 2:
            raise ValueError(f"borderline must have shape (M, 2), got {rc.shape}")
        descent = height_m - self._origin_z
        if descent >= 0:
            return np.empty((0, 2))
        try:  # one C call that also checks the bounds
            flat = np.ravel_multi_index((rc[:, 0], rc[:, 1]), self.shape)
        except ValueError:
            raise ValueError(
                f"borderline pixels outside the {self.shape[0]}x{self.shape[1]} image"
            ) from None
        # take() gathers rows several times faster than fancy indexing; the in-place
        # multiply-add gives the same numbers as origin + descent * ratio.
        xy = self._ratio.take(flat, axis=0)
        if not self._all_down:
            xy = xy[~np.isnan(xy[:, 0])]
        xy *= descent
        xy += self._origin_xy
        return xy


def to_polar(points_xy_m: NDArray[np.float64]) -> tuple[FloatArray, FloatArray]:
    """(N, 2) ``(x, y)`` metres into axis-1 angles (N,) rad in [-pi, pi] and distances (N,) m.

    >>> a, l = to_polar(np.array([[0.0, 2.0], [-1.0, 0.0]]))
    >>> a.round(4).tolist(), l.tolist()
    ([1.5708, 3.1416], [2.0, 1.0])
    """
    p = np.asarray(points_xy_m, dtype=np.float64)
    return np.arctan2(p[:, 1], p[:, 0]), np.hypot(p[:, 0], p[:, 1])


def significant_mask(
    angles_rad: ArrayLike, current_rad: float, goal_rad: float
) -> NDArray[np.bool_]:
    """Thesis 5.5.4: the points between the current and the goal angle (bool, same shape).

    The interval is the short way round from current to goal (the way a straight
    TCP line sweeps axis 1), so it may cross +-180 deg.

    >>> significant_mask(np.radians([170.0, -170.0, 0.0, 160.0]), math.radians(165),
    ...                  math.radians(-165)).tolist()
    [True, True, False, False]
    """
    delta = float(wrap_angle(goal_rad - current_rad))
    rel = wrap_angle(np.asarray(angles_rad, dtype=np.float64) - current_rad)
    if delta >= 0:
        return np.asarray((rel >= 0) & (rel <= delta))
    return np.asarray((rel <= 0) & (rel >= delta))


def gamma(current: ArrayLike, goal: ArrayLike, border: ArrayLike) -> float:
    """Corrected Thesis eq. 13: where the ray from the base through ``border`` meets line C-G.

    ``C + lambda (C - G) = gamma B``; crossing both sides with ``D = C - G`` gives
    ``gamma = (C x D) / (B x D)``::

        gamma = ((C_y - G_y) C_x - (C_x - G_x) C_y) / ((C_y - G_y) B_x - (C_x - G_x) B_y)

    gamma < 1: the line passes nearer the base than B (B lies behind the direct
    line and is dropped); gamma > 1: B blocks the line. ``inf`` if the ray is
    parallel to the line.
    """
    cx, cy = (float(v) for v in np.asarray(current, dtype=np.float64))
    gx, gy = (float(v) for v in np.asarray(goal, dtype=np.float64))
    bx, by = (float(v) for v in np.asarray(border, dtype=np.float64))
    den = (cy - gy) * bx - (cx - gx) * by
    if abs(den) < 1e-15:
        return math.inf
    return ((cy - gy) * cx - (cx - gx) * cy) / den


def gamma_as_printed(current: ArrayLike, goal: ArrayLike, border: ArrayLike) -> float:
    """Thesis eq. 13 exactly as printed (numerator sign wrong); kept to document the error."""
    cx, cy = (float(v) for v in np.asarray(current, dtype=np.float64))
    gx, gy = (float(v) for v in np.asarray(goal, dtype=np.float64))
    bx, by = (float(v) for v in np.asarray(border, dtype=np.float64))
    den = (cy - gy) * bx - (cx - gx) * by
    if abs(den) < 1e-15:
        return math.inf
    return ((cx - gx) * cy - (cy - gy) * cx) / den


def _blocking(c: FloatArray, g: FloatArray, b: FloatArray) -> NDArray[np.bool_]:
    """gamma > 1 for every point of ``b`` (N, 2), without dividing (a ray parallel to the
    line never meets it: not blocking)."""
    dx, dy = float(c[0] - g[0]), float(c[1] - g[1])
    num = dy * float(c[0]) - dx * float(c[1])
    den = dy * b[:, 0] - dx * b[:, 1]
    limit = den * (1.0 + 1e-9)
    return np.asarray(((den > 0) & (num > limit)) | ((den < 0) & (num < limit)))


def _wrap_array(angle_rad: FloatArray) -> FloatArray:
    """Angle differences in [-2 pi, 2 pi) wrapped into [-pi, pi) (cheaper than a modulo)."""
    out = angle_rad.copy()
    out[out >= math.pi] -= _TWO_PI
    out[out < -math.pi] += _TWO_PI
    return out


class SafetyBorderline:
    """The safety borderline as a star-shaped polygon around the base (Thesis 5.5.5).

    The points are kept in the order of their angle measured from ``reference_rad``
    (counter-clockwise, or clockwise with ``clockwise``), so a polygon that covers
    only a sector (the significant part) has no seam at +-180 deg.

    Parameters
    ----------
    points_xy_m:
        float64 (N, 2) borderline points in the robot frame at TCP height, metres.
    margin_m:
        Each point's distance from the base is reduced by this (at least to 0).
    reference_rad, clockwise:
        Where relative angles start and which way they grow.
    rel_angles_rad:
        The points' relative angles (N,) when the caller has them already.
    """

    def __init__(
        self,
        points_xy_m: NDArray[np.float64],
        margin_m: float,
        *,
        reference_rad: float = 0.0,
        clockwise: bool = False,
        rel_angles_rad: NDArray[np.float64] | None = None,
    ) -> None:
        p = np.asarray(points_xy_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points_xy_m must have shape (N, 2), got {p.shape}")
        self.reference_rad = float(reference_rad)
        self.sign = -1.0 if clockwise else 1.0
        if rel_angles_rad is None:
            rel = _wrap_array(np.arctan2(p[:, 1], p[:, 0]) - self.reference_rad) * self.sign
        else:
            rel = np.asarray(rel_angles_rad, dtype=np.float64)
        order = np.argsort(rel, kind="stable")
        self._shrink(p[order], rel[order], margin_m)  # fancy indexing copies: ours to scale

    @classmethod
    def _from_sorted(
        cls,
        points_xy_m: FloatArray,
        rel_angles_rad: FloatArray,
        margin_m: float,
        reference_rad: float,
        sign: float,
    ) -> SafetyBorderline:
        """The constructor's result for points already in angle order (no checks, no sort).

        ``points_xy_m`` (N, 2) is taken over and scaled in place.
        """
        self = cls.__new__(cls)
        self.reference_rad = reference_rad
        self.sign = sign
        self._shrink(points_xy_m, rel_angles_rad, margin_m)
        return self

    def _shrink(self, points: FloatArray, angles: FloatArray, margin_m: float) -> None:
        """Keep the sorted points (N, 2), each moved towards the base by the margin
        (Thesis 5.5.5); ``points`` is scaled in place."""
        self.angles_rad: FloatArray = angles
        """Relative angles (N,), sorted, rad."""
        dist = np.hypot(points[:, 0], points[:, 1])
        # scale = max(1 - margin / max(dist, 1e-12), 0), computed in one buffer.
        scale = np.maximum(dist, 1e-12)
        np.divide(margin_m, scale, out=scale)
        np.subtract(1.0, scale, out=scale)
        np.maximum(scale, 0.0, out=scale)
        self.distance_m: FloatArray = np.multiply(dist, scale, out=dist)
        self.margin_m = float(margin_m)
        self.xy_m: FloatArray = np.multiply(points, scale[:, None], out=points)

    def __len__(self) -> int:
        return len(self.angles_rad)

    def distance_at(self, angle_rad: float) -> float:
        """Distance (m) from the base to the polygon along the ray at ``angle_rad`` (robot frame).

        0 where the polygon is unknown (no points, or neighbours more than
        :data:`MAX_ANGLE_GAP_RAD` apart): fail safe, that direction is blocked.
        """
        n = len(self.angles_rad)
        if n < 2:
            return 0.0
        a = float(angle_rad)
        rel = _wrap(a - self.reference_rad) * self.sign
        i = int(self.angles_rad.searchsorted(rel))
        if 0 < i < n:
            lo, hi = i - 1, i
            gap = float(self.angles_rad[hi] - self.angles_rad[lo])
        else:  # between the last and the first point, across the seam
            lo, hi = n - 1, 0
            gap = float(self.angles_rad[0] + _TWO_PI - self.angles_rad[n - 1])
        if gap > MAX_ANGLE_GAP_RAD:
            return 0.0
        (x1, y1), (x2, y2) = self.xy_m[lo].tolist(), self.xy_m[hi].tolist()
        ex, ey = x2 - x1, y2 - y1
        ux, uy = math.cos(a), math.sin(a)
        den = ux * ey - uy * ex
        if abs(den) < 1e-15:
            return float(min(self.distance_m[lo], self.distance_m[hi]))
        return max(0.0, (x1 * ey - y1 * ex) / den)


Status = Literal["direct", "evade", "blocked"]


@dataclass(frozen=True)
class EvasionPlan:
    """One evasion path (Thesis 5.5.5).

    Attributes
    ----------
    status: ``direct`` (the straight line is free), ``evade`` (a path of sub-goals),
        ``blocked`` (no free path; the reason says why).
    path_xy_m: float64 (K, 2) waypoints after the current position, ending at the goal
        (possibly relocated); empty when blocked.
    goal_xy_m: float64 (2,) the goal used (relocated onto the safety borderline if blocked).
    relocated: the goal was moved onto the safety borderline at its angle.
    reason: words, for the command.
    ptp_free: for ``direct``: a PTP move (axis 1 and the reach interpolated about
        linearly, so it bulges outwards from the straight line) also stays on the
        robot's side at every borderline angle; if not, the goal must go in LINEAR.
    safety: the safety borderline the path was planned against: its significant part
        (the angles from the TCP to the goal, widened by :data:`MAX_ANGLE_GAP_RAD` each side).
    """

    status: Status
    path_xy_m: FloatArray
    goal_xy_m: FloatArray
    relocated: bool
    reason: str
    safety: SafetyBorderline
    ptp_free: bool = False


def _blocked(reason: str, goal: FloatArray, safety: SafetyBorderline) -> EvasionPlan:
    return EvasionPlan("blocked", np.empty((0, 2)), goal, False, reason, safety)


def _segment_origin_distance(a: tuple[float, float], b: tuple[float, float]) -> float:
    ex, ey = b[0] - a[0], b[1] - a[1]
    ee = ex * ex + ey * ey
    t = 0.0 if ee == 0 else min(1.0, max(0.0, -(a[0] * ex + a[1] * ey) / ee))
    return math.hypot(a[0] + t * ex, a[1] + t * ey)


def _pair(value: ArrayLike, name: str) -> tuple[float, float]:
    """``(x, y)`` of a (2,) position as plain floats."""
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (2,):
        raise ValueError(f"{name} must have shape (2,), got {a.shape}")
    x, y = a.tolist()
    return x, y


def _wrap_in_place(angle_rad: FloatArray) -> None:
    """:func:`_wrap_array` on the array itself (the same numbers, no copy)."""
    np.subtract(angle_rad, _TWO_PI, out=angle_rad, where=angle_rad >= math.pi)
    np.add(angle_rad, _TWO_PI, out=angle_rad, where=angle_rad < -math.pi)


def _blocking_xy(
    cx: float, cy: float, gx: float, gy: float, bx: FloatArray, by: FloatArray
) -> NDArray[np.bool_]:
    """:func:`_blocking` on plain floats and coordinate columns (the same test).

    ``num`` is one number, so only one of the two cases can hold: with ``num > 0``
    a point with ``den < 0`` has ``limit < 0 < num`` and cannot block, and the other
    way round; ``num`` zero (or NaN) blocks nowhere.
    """
    dx, dy = cx - gx, cy - gy
    num = dy * cx - dx * cy
    den = dy * bx
    den -= dx * by
    limit = den * (1.0 + 1e-9)
    if num > 0:
        return np.asarray((den > 0) & (limit < num))
    if num < 0:
        return np.asarray((den < 0) & (limit > num))
    return np.zeros(len(den), dtype=bool)


def plan_evasion(
    current_xy_m: ArrayLike,
    goal_xy_m: ArrayLike,
    borderline_xy_m: NDArray[np.float64],
    *,
    margin_m: float,
    min_reach_m: float = 0.0,
    tcp_tolerance_m: float = 0.0,
) -> EvasionPlan:
    """Shortest path from the TCP to the goal on the robot's side of the safety borderline.

    Parameters
    ----------
    current_xy_m, goal_xy_m:
        (2,) the TCP's and the goal's horizontal position, robot frame, metres.
    borderline_xy_m:
        float64 (N, 2) the borderline at TCP height (:func:`borderline_to_plane`).
    margin_m:
        Safety margin (m): the borderline's distances are reduced by it (Thesis 5.5.5).
    min_reach_m:
        An evading path closer than this to axis 1 counts as no free path.
    tcp_tolerance_m:
        How far the TCP itself may lie beyond the safety borderline: sub-goals lie on
        it and count as reached within the sub-goal tolerance (Thesis 4.4.2), so a
        TCP that reached one may stand a few millimetres beyond.

    Returns
    -------
    EvasionPlan
        ``blocked`` when the TCP itself lies beyond the safety borderline, the goal
        angle has no room beyond ``min_reach_m``, or the path would pass the base.

    >>> border = np.array([[2.0 * math.cos(a), 2.0 * math.sin(a)]
    ...                    for a in np.radians(np.arange(-180, 180, 10))])
    >>> plan = plan_evasion((1.0, 0.5), (1.0, -0.5), border, margin_m=0.2)
    >>> plan.status, plan.path_xy_m.tolist()
    ('direct', [[1.0, -0.5]])
    """
    cx, cy = _pair(current_xy_m, "current_xy_m")
    gx, gy = _pair(goal_xy_m, "goal_xy_m")
    a_c = math.atan2(cy, cx)
    a_g = math.atan2(gy, gx)
    delta = _wrap(a_g - a_c)
    sign = 1.0 if delta >= 0 else -1.0
    span = abs(delta)
    # The significant part (Thesis 5.5.4), widened by the largest neighbour gap so the
    # polygon between the TCP's and the goal's angle is the same as the full one's.
    border = np.asarray(borderline_xy_m, dtype=np.float64)
    if border.ndim != 2 or border.shape[1] != 2:
        raise ValueError(f"borderline_xy_m must have shape (N, 2), got {border.shape}")
    rel_all = np.arctan2(border[:, 1], border[:, 0])
    rel_all -= a_c
    _wrap_in_place(rel_all)
    if sign < 0:
        np.negative(rel_all, out=rel_all)
    keep = ((rel_all > -MAX_ANGLE_GAP_RAD) & (rel_all < span + MAX_ANGLE_GAP_RAD)).nonzero()[0]
    rel_kept = rel_all[keep]
    order = rel_kept.argsort(kind="stable")
    safety = SafetyBorderline._from_sorted(
        border.take(keep[order], axis=0), rel_kept[order], margin_m, a_c, sign
    )
    l_c = math.hypot(cx, cy)
    l_g = math.hypot(gx, gy)
    if l_c > safety.distance_at(a_c) + tcp_tolerance_m + 1e-6:
        return _blocked(
            f"TCP beyond the safety borderline ({l_c:.3f} m from the base, borderline "
            f"{safety.distance_at(a_c):.3f} m)",
            np.array([gx, gy]),
            safety,
        )
    relocated = False
    d_g = safety.distance_at(a_g)
    if l_g > d_g:
        if d_g <= max(min_reach_m, 1e-6):
            return _blocked(
                f"goal blocked: safety borderline {d_g:.3f} m from the base at the goal angle, "
                f"below the {min_reach_m:.3f} m reach",
                np.array([gx, gy]),
                safety,
            )
        ratio = d_g / l_g
        gx, gy = gx * ratio, gy * ratio
        relocated = True
    g = np.array([gx, gy])
    # The angles are sorted, so the points strictly between the TCP's and the goal's
    # angle are one run of indices: slices instead of masks.
    rel = safety.angles_rad  # relative to the TCP's angle, positive towards the goal
    lo = int(rel.searchsorted(_EPS, side="right"))
    hi = max(lo, int(rel.searchsorted(span - _EPS, side="left")))
    candidates = safety.xy_m[lo:hi]
    is_blocking = _blocking_xy(cx, cy, gx, gy, candidates[:, 0], candidates[:, 1])
    blocking = candidates[is_blocking]
    if len(blocking) == 0:
        # A PTP move sweeps axis 1 and the reach together: at relative angle t its
        # distance from the base is about l_c + (l_goal - l_c) t / delta, outside the chord.
        l_goal = math.hypot(gx, gy)
        if span > _EPS and hi > lo:
            r_ptp = l_c + (l_goal - l_c) * (rel[lo:hi] / span)
            ptp_free = bool((r_ptp <= safety.distance_m[lo:hi] + 1e-9).all())
        else:
            ptp_free = True
        return EvasionPlan(
            "direct", g[None, :].copy(), g, relocated, "straight line free", safety, ptp_free
        )
    if span > math.pi - 1e-6:
        return _blocked("goal opposite the TCP across the base: no evasion path", g, safety)
    # The blocking points are already in angle order (a run of the sorted polygon).
    # The chain keeps only right turns (seen with the sweep counter-clockwise), i.e.
    # every turn goes one way (Thesis fig. 71). Plain floats: a short loop every cycle.
    stack: list[tuple[float, float]] = [(cx, cy)]
    for px, py in [*map(tuple, blocking.tolist()), (gx, gy)]:
        while len(stack) >= 2:
            (ax, ay), (bx, by) = stack[-2], stack[-1]
            cross = (bx - ax) * (py - by) - (by - ay) * (px - bx)
            if sign * cross >= -1e-12:  # b is on or beyond the line a-p: not needed
                stack.pop()
            else:
                break
        stack.append((px, py))
    for a, b in itertools.pairwise(stack):
        if _segment_origin_distance(a, b) < min_reach_m:
            return _blocked(
                f"no free path: the evasion path would pass within {min_reach_m:.3f} m of axis 1",
                g,
                safety,
            )
    path = np.array(stack[1:], dtype=np.float64)
    return EvasionPlan(
        "evade", path, g, relocated, f"evading over {len(path) - 1} point(s)", safety
    )


def plan_evasion_reference(
    current_xy_m: ArrayLike,
    goal_xy_m: ArrayLike,
    borderline_xy_m: NDArray[np.float64],
    *,
    margin_m: float,
    min_reach_m: float = 0.0,
    tcp_tolerance_m: float = 0.0,
) -> EvasionPlan:
    """The reference form of :func:`plan_evasion`: the same plan, step by step in numpy.

    Kept as the readable statement of the algorithm (Thesis 5.5.4, 5.5.5, eq. 13 via
    :func:`_blocking`, fig. 70-72); :func:`plan_evasion` is its faster form and
    tests/planning/test_evasion.py checks that both give the same plan.
    """
    c = np.asarray(current_xy_m, dtype=np.float64)
    g = np.asarray(goal_xy_m, dtype=np.float64)
    a_c = math.atan2(c[1], c[0])
    a_g = math.atan2(g[1], g[0])
    delta = _wrap(a_g - a_c)
    sign = 1.0 if delta >= 0 else -1.0
    # The significant part (Thesis 5.5.4), widened by the largest neighbour gap so the
    # polygon between the TCP's and the goal's angle is the same as the full one's.
    border = np.asarray(borderline_xy_m, dtype=np.float64)
    if border.ndim != 2 or border.shape[1] != 2:
        raise ValueError(f"borderline_xy_m must have shape (N, 2), got {border.shape}")
    rel_all = _wrap_array(np.arctan2(border[:, 1], border[:, 0]) - a_c) * sign
    keep = (rel_all > -MAX_ANGLE_GAP_RAD) & (rel_all < abs(delta) + MAX_ANGLE_GAP_RAD)
    safety = SafetyBorderline(
        border[keep], margin_m, reference_rad=a_c, clockwise=sign < 0, rel_angles_rad=rel_all[keep]
    )
    l_c = math.hypot(c[0], c[1])
    l_g = math.hypot(g[0], g[1])
    if l_c > safety.distance_at(a_c) + tcp_tolerance_m + 1e-6:
        return _blocked(
            f"TCP beyond the safety borderline ({l_c:.3f} m from the base, borderline "
            f"{safety.distance_at(a_c):.3f} m)",
            g,
            safety,
        )
    relocated = False
    d_g = safety.distance_at(a_g)
    if l_g > d_g:
        if d_g <= max(min_reach_m, 1e-6):
            return _blocked(
                f"goal blocked: safety borderline {d_g:.3f} m from the base at the goal angle, "
                f"below the {min_reach_m:.3f} m reach",
                g,
                safety,
            )
        g = g * (d_g / l_g)
        relocated = True
    rel = safety.angles_rad  # relative to the TCP's angle, positive towards the goal
    inside = np.flatnonzero((rel > _EPS) & (rel < abs(delta) - _EPS))
    candidates = safety.xy_m[inside]
    is_blocking = _blocking(c, g, candidates)
    blocking = candidates[is_blocking]
    if len(blocking) == 0:
        # A PTP move sweeps axis 1 and the reach together: at relative angle t its
        # distance from the base is about l_c + (l_goal - l_c) t / delta, outside the chord.
        span = abs(delta)
        l_goal = math.hypot(g[0], g[1])
        if span > _EPS and len(inside):
            r_ptp = l_c + (l_goal - l_c) * (rel[inside] / span)
            ptp_free = bool(np.all(r_ptp <= safety.distance_m[inside] + 1e-9))
        else:
            ptp_free = True
        return EvasionPlan(
            "direct", g[None, :].copy(), g, relocated, "straight line free", safety, ptp_free
        )
    if abs(delta) > math.pi - 1e-6:
        return _blocked("goal opposite the TCP across the base: no evasion path", g, safety)
    # Angle order from current to goal; the chain keeps only right turns (seen with the
    # sweep counter-clockwise), i.e. every turn goes one way (Thesis fig. 71).
    order = np.argsort(rel[inside[is_blocking]], kind="stable")
    # Plain floats: this loop runs every cycle over the blocking points.
    stack: list[tuple[float, float]] = [(float(c[0]), float(c[1]))]
    ordered: list[tuple[float, float]] = [(float(x), float(y)) for x, y in blocking[order].tolist()]
    for px, py in [*ordered, (float(g[0]), float(g[1]))]:
        while len(stack) >= 2:
            (ax, ay), (bx, by) = stack[-2], stack[-1]
            cross = (bx - ax) * (py - by) - (by - ay) * (px - bx)
            if sign * cross >= -1e-12:  # b is on or beyond the line a-p: not needed
                stack.pop()
            else:
                break
        stack.append((px, py))
    path = np.array(stack[1:], dtype=np.float64)
    for a, b in itertools.pairwise(stack):
        if _segment_origin_distance(a, b) < min_reach_m:
            return _blocked(
                f"no free path: the evasion path would pass within {min_reach_m:.3f} m of axis 1",
                g,
                safety,
            )
    return EvasionPlan(
        "evade", path, g, relocated, f"evading over {len(path) - 1} point(s)", safety
    )

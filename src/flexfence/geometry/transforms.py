"""Rigid transforms between the camera and the robot frame (Thesis 4.3.5, 5.5.2).

Two ways to find ``T_robot_camera`` (the homogeneous matrix of Thesis eq. 9 that
takes camera coordinates into the robot base frame) from points known in both
frames:

* :func:`three_point_transform`, the thesis's own construction (fig. 63,
  eq. 10-12): build an orthonormal frame from three numbered points in each
  system and compare the two frames. It uses exactly three points and trusts
  point 1 most (the translation is anchored at it).
* :func:`least_squares_transform`, the N-point least-squares fit (Kabsch /
  Umeyama without scale, through :meth:`scipy.spatial.transform.Rotation.align_vectors`)
  used by the automated calibration of Thesis 7.2; it spreads the measurement
  error over all points. :func:`kabsch_reference` is the plain SVD form the
  tests check it against.

Both return a :class:`RigidFit` holding the transform and the per-point
residuals. Degenerate input (too few, coincident or collinear points) raises
:class:`flexfence.errors.CalibrationError` with a message that says what to fix.
All coordinates are metres.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from flexfence.errors import CalibrationError

FloatArray = NDArray[np.float64]

MIN_SEPARATION_M = 0.005
"""Two calibration points closer than this (metres) count as coincident."""

MIN_SPREAD_M = 0.005
"""Points whose RMS distance from their best-fit line is below this (metres) count as collinear."""


# --------------------------------------------------------------------------- basics


def make_transform(rotation: ArrayLike, translation_m: ArrayLike) -> FloatArray:
    """Homogeneous 4x4 matrix ``[[R, t], [0 0 0 1]]`` (Thesis eq. 9).

    Parameters
    ----------
    rotation:
        float (3, 3) rotation matrix ``R`` (the thesis's ``a`` ... ``i``).
    translation_m:
        float (3,) translation ``T`` in metres (the thesis's ``k, l, m``).

    >>> make_transform(np.eye(3), [1.0, 2.0, 3.0])[:, 3].tolist()
    [1.0, 2.0, 3.0, 1.0]
    """
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation_m, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"need rotation (3, 3) and translation (3,), got {R.shape}, {t.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def apply_transform(T: ArrayLike, points_m: ArrayLike) -> FloatArray:
    """Points (..., 3) in metres mapped by the 4x4 transform ``T`` (Thesis eq. 9).

    >>> T = make_transform(np.eye(3), [0.0, 0.0, 1.0])
    >>> apply_transform(T, [[1.0, 0.0, 0.0]]).tolist()
    [[1.0, 0.0, 1.0]]
    """
    M = _as_transform(T)
    p = np.asarray(points_m, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    return p @ M[:3, :3].T + M[:3, 3]


def invert_transform(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid 4x4 transform: ``T_camera_robot`` from ``T_robot_camera``.

    >>> T = make_transform(np.eye(3), [1.0, 0.0, 0.0])
    >>> invert_transform(T)[:3, 3].tolist()
    [-1.0, 0.0, 0.0]
    """
    M = _as_transform(T)
    R = M[:3, :3]
    return make_transform(R.T, -R.T @ M[:3, 3])


def transform_error(T_estimate: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """How far ``T_estimate`` is from ``T_true``: (translation error in m, rotation error in deg).

    The translation error is the distance between the two translations (for
    ``T_robot_camera``: where each puts the camera's origin in the robot frame);
    the rotation error is the angle of ``R_estimate @ R_true.T``.

    >>> R = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    >>> err_m, err_deg = transform_error(make_transform(R, [0.0, 0.0, 0.003]), np.eye(4))
    >>> round(err_m, 6), round(err_deg, 6)
    (0.003, 2.0)
    """
    A = _as_transform(T_estimate)
    B = _as_transform(T_true)
    translation = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    relative = A[:3, :3] @ B[:3, :3].T
    cos_angle = (float(np.trace(relative)) - 1.0) / 2.0
    angle = math.degrees(math.acos(min(1.0, max(-1.0, cos_angle))))
    return translation, angle


def _as_transform(T: ArrayLike) -> FloatArray:
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"transform must have shape (4, 4), got {M.shape}")
    return M


# --------------------------------------------------------------------------- validation


def check_point_pairs(
    points_camera_m: ArrayLike,
    points_robot_m: ArrayLike,
    *,
    min_points: int = 3,
    min_separation_m: float = MIN_SEPARATION_M,
    min_spread_m: float = MIN_SPREAD_M,
) -> tuple[FloatArray, FloatArray]:
    """Validate corresponding points in the two frames; return them as float64 (N, 3).

    Raises
    ------
    ValueError
        Wrong shapes or non-finite values (a programming error).
    CalibrationError
        Fewer than ``min_points`` pairs, two points closer than
        ``min_separation_m`` (coincident) or all points within ``min_spread_m``
        RMS of one line (collinear) in either frame: no unique rotation exists.

    >>> cam = [[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]
    >>> check_point_pairs(cam, cam)
    Traceback (most recent call last):
    ...
    flexfence.errors.CalibrationError: the 3 camera points are (nearly) collinear: ...
    """
    cam = np.asarray(points_camera_m, dtype=np.float64)
    rob = np.asarray(points_robot_m, dtype=np.float64)
    if cam.ndim != 2 or cam.shape[1:] != (3,) or rob.shape != cam.shape:
        raise ValueError(
            f"need two point arrays of the same shape (N, 3), got {cam.shape} and {rob.shape}"
        )
    if not (np.isfinite(cam).all() and np.isfinite(rob).all()):
        raise ValueError("calibration points must be finite")
    n = cam.shape[0]
    if n < min_points:
        raise CalibrationError(
            f"{n} point pair(s) given, a rigid transform needs at least {min_points}; "
            "measure more markers or robot poses"
        )
    for name, points in (("camera", cam), ("robot", rob)):
        for i, j in itertools.combinations(range(n), 2):
            gap = float(np.linalg.norm(points[i] - points[j]))
            if gap < min_separation_m:
                raise CalibrationError(
                    f"{name} points {i + 1} and {j + 1} coincide ({gap * 1e3:.1f} mm apart, "
                    f"need >= {min_separation_m * 1e3:.1f} mm); place the markers or poses apart"
                )
        spread = _off_line_spread(points)
        if spread < min_spread_m:
            raise CalibrationError(
                f"the {n} {name} points are (nearly) collinear: their RMS distance from the "
                f"best-fit line is {spread * 1e3:.2f} mm (need >= {min_spread_m * 1e3:.1f} mm); "
                "place the markers or poses so that they span a triangle"
            )
    return cam, rob


def _off_line_spread(points: FloatArray) -> float:
    """RMS distance (m) of points (N, 3) from their best-fit line."""
    centred = points - points.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    off_line = singular[1:]
    return float(np.sqrt(np.sum(off_line**2) / points.shape[0]))


# --------------------------------------------------------------------------- the fit


@dataclass(frozen=True)
class RigidFit:
    """A solved camera-to-robot transform and how well it fits its points.

    Attributes
    ----------
    T_robot_camera:
        float64 (4, 4), takes camera-frame points (m) into the robot base frame (Thesis eq. 9).
    points_camera_m, points_robot_m:
        float64 (N, 3), the point pairs the fit used, metres.
    method:
        ``"three-point"`` (Thesis fig. 63) or ``"least-squares"``.
    """

    T_robot_camera: FloatArray
    points_camera_m: FloatArray
    points_robot_m: FloatArray
    method: str

    @property
    def residuals_m(self) -> FloatArray:
        """float64 (N,): distance (m) of each mapped camera point from its robot point."""
        mapped = apply_transform(self.T_robot_camera, self.points_camera_m)
        return np.asarray(np.linalg.norm(mapped - self.points_robot_m, axis=1), dtype=np.float64)

    @property
    def rms_residual_m(self) -> float:
        """Root mean square of :attr:`residuals_m`, metres."""
        return float(np.sqrt(np.mean(self.residuals_m**2)))

    @property
    def max_residual_m(self) -> float:
        """Largest of :attr:`residuals_m`, metres."""
        return float(np.max(self.residuals_m))

    @property
    def T_camera_robot(self) -> FloatArray:
        """float64 (4, 4), the inverse: robot-frame points into the camera frame."""
        return invert_transform(self.T_robot_camera)


def _thesis_frame(p1: FloatArray, p2: FloatArray, p3: FloatArray) -> FloatArray:
    """Orthonormal frame (3, 3), columns C1 C2 C3, from three numbered points (fig. 63b-d)."""
    v1 = p2 - p1  # fig. 63b: point one to point two ...
    v2 = p3 - p1  # ... and to point three
    v3 = np.cross(v1, v2)  # fig. 63c, eq. 10: orthogonal to both
    v2_orth = np.cross(v3, v1)  # fig. 63d: second orthogonal vector from v1 and v3
    columns = [v / np.linalg.norm(v) for v in (v1, v2_orth, v3)]  # reduce their length to one
    return np.stack(columns, axis=1)


def three_point_transform(
    points_camera_m: ArrayLike,
    points_robot_m: ArrayLike,
    *,
    min_separation_m: float = MIN_SEPARATION_M,
    min_spread_m: float = MIN_SPREAD_M,
) -> RigidFit:
    """``T_robot_camera`` from three numbered reference points, as the thesis does it.

    Thesis 5.5.2, fig. 63 and eq. 9-12: in each frame, the vectors from point 1
    to points 2 and 3 (fig. 63b), their cross product (eq. 10, fig. 63c), a
    second orthogonal vector from the first vector and the cross product
    (fig. 63d), all normalised, form an orthonormal, right-handed frame ``C``
    (camera) and ``R'`` (robot). The rotation maps one onto the other,
    ``R = R' C^T`` (eq. 11: ``C -> I -> R'``), and the translation anchors
    point 1: ``t = P_R1 - R P_C1`` (eq. 12).

    Parameters
    ----------
    points_camera_m, points_robot_m:
        float (3, 3), row ``i`` is point ``i + 1`` in the camera / robot frame, metres.
    min_separation_m, min_spread_m:
        Degeneracy limits, see :func:`check_point_pairs`.

    Returns
    -------
    RigidFit
        With ``method="three-point"``; its residual at point 1 is always 0.

    Raises
    ------
    CalibrationError
        Not exactly three pairs, or coincident or collinear points.

    >>> robot = np.array([[1.0, 0.5, 0.0], [1.0, -0.5, 0.0], [0.3, 0.8, 0.0]])
    >>> T_true = make_transform(Rotation.from_euler("x", 180, degrees=True).as_matrix(),
    ...                         [2.0, 0.0, 4.0])
    >>> camera = apply_transform(invert_transform(T_true), robot)
    >>> fit = three_point_transform(camera, robot)
    >>> bool(np.allclose(fit.T_robot_camera, T_true)), fit.max_residual_m < 1e-12
    (True, True)
    """
    cam, rob = check_point_pairs(
        points_camera_m,
        points_robot_m,
        min_points=3,
        min_separation_m=min_separation_m,
        min_spread_m=min_spread_m,
    )
    if cam.shape[0] != 3:
        raise CalibrationError(
            f"the three-point method takes exactly 3 reference points, got {cam.shape[0]}; "
            "use the least-squares fit for more"
        )
    frame_camera = _thesis_frame(cam[0], cam[1], cam[2])
    frame_robot = _thesis_frame(rob[0], rob[1], rob[2])
    # Eq. 11: C -> I is C^-1 = C^T (orthonormal), then I -> R'.
    rotation = frame_robot @ frame_camera.T
    translation = rob[0] - rotation @ cam[0]  # eq. 12
    return RigidFit(make_transform(rotation, translation), cam, rob, "three-point")


def least_squares_transform(
    points_camera_m: ArrayLike,
    points_robot_m: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    min_separation_m: float = MIN_SEPARATION_M,
    min_spread_m: float = MIN_SPREAD_M,
) -> RigidFit:
    """Least-squares ``T_robot_camera`` from three or more point pairs (Thesis 7.2).

    Minimises ``sum_i w_i |R p_camera_i + t - p_robot_i|^2`` over rotations
    ``R`` (no reflection, no scale) and translations ``t``: the centroids are
    matched and the rotation of the centred points is found by
    :meth:`scipy.spatial.transform.Rotation.align_vectors` (Kabsch / Umeyama).

    Parameters
    ----------
    points_camera_m, points_robot_m:
        float (N, 3), corresponding points in the camera / robot frame, metres, N >= 3.
    weights:
        float (N,), non-negative weight per pair; default all 1.
    min_separation_m, min_spread_m:
        Degeneracy limits, see :func:`check_point_pairs`.

    Returns
    -------
    RigidFit
        With ``method="least-squares"``.

    Raises
    ------
    CalibrationError
        Fewer than three pairs, or coincident or collinear points.

    >>> rng = np.random.default_rng(1)
    >>> robot = rng.uniform(-1.0, 1.0, (8, 3))
    >>> T_true = make_transform(Rotation.from_rotvec([0.1, -2.0, 0.3]).as_matrix(), [2, 0, 4])
    >>> camera = apply_transform(invert_transform(T_true), robot)
    >>> fit = least_squares_transform(camera, robot)
    >>> bool(np.allclose(fit.T_robot_camera, T_true)), fit.rms_residual_m < 1e-12
    (True, True)
    """
    cam, rob = check_point_pairs(
        points_camera_m,
        points_robot_m,
        min_points=3,
        min_separation_m=min_separation_m,
        min_spread_m=min_spread_m,
    )
    if weights is None:
        w = np.ones(cam.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (cam.shape[0],) or not np.isfinite(w).all() or (w < 0).any():
            raise ValueError(f"weights must be {cam.shape[0]} finite values >= 0, got {w}")
        if np.count_nonzero(w) < 3:
            raise CalibrationError("fewer than 3 point pairs have a weight above 0")
    centre_cam = np.average(cam, axis=0, weights=w)
    centre_rob = np.average(rob, axis=0, weights=w)
    # align_vectors(a, b) finds R with a ~ R b.
    rotation, _ = Rotation.align_vectors(rob - centre_rob, cam - centre_cam, weights=w)
    R = rotation.as_matrix()
    return RigidFit(make_transform(R, centre_rob - R @ centre_cam), cam, rob, "least-squares")


def kabsch_reference(points_camera_m: ArrayLike, points_robot_m: ArrayLike) -> FloatArray:
    """Plain SVD Kabsch fit, the reference :func:`least_squares_transform` is tested against.

    No validation beyond shapes; returns ``T_robot_camera`` float64 (4, 4).
    """
    cam = np.asarray(points_camera_m, dtype=np.float64)
    rob = np.asarray(points_robot_m, dtype=np.float64)
    centre_cam = cam.mean(axis=0)
    centre_rob = rob.mean(axis=0)
    H = (cam - centre_cam).T @ (rob - centre_rob)
    U, _, Vt = np.linalg.svd(H)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) > 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_transform(R, centre_rob - R @ centre_cam)


def match_by_distances(
    points_camera_m: ArrayLike, points_robot_m: ArrayLike, *, max_mismatch_m: float = 0.05
) -> tuple[int, ...]:
    """Which observed point is which known point, by the distances between them.

    Markers found automatically in the image come without numbers; their
    mutual distances are those of the known robot-frame positions (a rigid
    motion keeps distances), so the assignment with the smallest worst-case
    distance mismatch numbers them. Fine for a handful of points (tries all
    assignments).

    Parameters
    ----------
    points_camera_m:
        float (M, 3), observed points (camera frame), M >= K.
    points_robot_m:
        float (K, 3), the known points (robot frame), K >= 3.
    max_mismatch_m:
        Largest allowed difference of a pairwise distance.

    Returns
    -------
    tuple of int
        ``order`` with ``points_camera_m[order[k]]`` matching ``points_robot_m[k]``.

    Raises
    ------
    CalibrationError
        No assignment fits within ``max_mismatch_m``, or more than one does
        (a symmetric layout cannot be numbered by distances).

    >>> robot = np.array([[1.05, 0.75, 0], [1.05, -0.75, 0], [0.35, 0.95, 0]])
    >>> match_by_distances(robot[[2, 0, 1]] + 5.0, robot)
    (1, 2, 0)
    """
    cam = np.asarray(points_camera_m, dtype=np.float64)
    rob = np.asarray(points_robot_m, dtype=np.float64)
    if cam.ndim != 2 or rob.ndim != 2 or cam.shape[1:] != (3,) or rob.shape[1:] != (3,):
        raise ValueError(f"need points (M, 3) and (K, 3), got {cam.shape} and {rob.shape}")
    m, k = cam.shape[0], rob.shape[0]
    if k < 3 or m < k:
        raise CalibrationError(f"found {m} marker(s), need {k} (at least 3); check the markers")
    d_cam = np.linalg.norm(cam[:, None, :] - cam[None, :, :], axis=-1)
    d_rob = np.linalg.norm(rob[:, None, :] - rob[None, :, :], axis=-1)
    scored = []
    for order in itertools.permutations(range(m), k):
        idx = np.asarray(order)
        mismatch = float(np.max(np.abs(d_cam[np.ix_(idx, idx)] - d_rob)))
        scored.append((mismatch, order))
    scored.sort()
    best_mismatch, best = scored[0]
    if best_mismatch > max_mismatch_m:
        raise CalibrationError(
            f"the markers' mutual distances do not match the reference positions (best "
            f"mismatch {best_mismatch * 1e3:.0f} mm > {max_mismatch_m * 1e3:.0f} mm); check "
            "that every ball sits on its marked position and nothing else shines as brightly"
        )
    if len(scored) > 1 and scored[1][0] <= max_mismatch_m:
        raise CalibrationError(
            "the marker layout cannot be numbered by distances (two assignments fit); "
            "enter the marker pixels by hand"
        )
    return tuple(int(i) for i in best)

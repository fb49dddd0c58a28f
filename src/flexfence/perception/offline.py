"""Perception over a whole recording, for ``flexfence perceive`` (docs/perception.md).

Without a background the first ``background_frames`` frames build it (Thesis
4.3.2) and the remaining frames are perceived; with one, every frame is. The
returned arrays have one entry per perceived frame; ``frame_index`` says which
frame of the recording it was.

With a calibration the robot's model is used (``robot_method`` "model"
unless the config says "thesis"): it needs the robot's joints per frame
(``robot_joints_rad`` of the recording), and while the background is built the
pixels the model covers do not update it, so the robot may work meanwhile.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flexfence.config import PerceptionConfig
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background, BackgroundBuilder
from flexfence.perception.pipeline import PerceptionPipeline, Stages, background_exclusion
from flexfence.robot.kinematics import ArmModel, default_arm, forward

#: ``progress(stage, done, total)`` with stage "background" or "perception".
OfflineProgress = Callable[[str, int, int], None]


def perceive_recording(
    distance: NDArray[np.float32],
    amplitude: NDArray[np.uint16],
    timestamps: NDArray[np.floating],
    camera: CameraModel,
    *,
    background: Background | None = None,
    background_frames: int | None = None,
    base_centre_rc: tuple[float, float] | None = None,
    base_radius_px: float | None = None,
    offset_mm: float | None = None,
    config: PerceptionConfig | None = None,
    progress: OfflineProgress | None = None,
    calibration: CalibrationRecord | None = None,
    robot_joints_rad: NDArray[np.floating] | None = None,
    arm: ArmModel | None = None,
) -> dict[str, NDArray[Any]]:
    """Run the pipeline over a recording and return per-frame arrays.

    Parameters
    ----------
    distance:
        float32 (N, H, W) metres, NaN invalid.
    amplitude:
        uint16 (N, H, W).
    timestamps:
        float (N,) seconds.
    camera:
        The recording's camera.
    background:
        A background for this camera; when None the first ``background_frames``
        frames (default ``config.background_frames``) build one.
    base_centre_rc, base_radius_px:
        Virtual robot base (Thesis 5.2.3).
    offset_mm:
        Offset filter (Thesis 5.2.2.1); overrides ``config.offset_mm`` when given
        (None: the config's value).
    config:
        The other perception settings (thesis defaults when None).
    progress:
        ``progress(stage, done, total)``.
    calibration:
        Camera-to-robot calibration: the model method becomes the default, and the
        virtual base comes from it unless given.
    robot_joints_rad:
        float (N, 6) joint angles per frame, radians; the model method needs them
        (``ValueError`` naming the missing array otherwise).
    arm:
        The robot's geometry (default ``default_arm()``).

    Returns
    -------
    dict with, for M perceived frames: ``intrusion`` bool (M, H, W), ``regions``
    int32 (M, H, W), ``robot_region`` int32 (M,), ``object_count`` int32 (M,),
    ``distance_px`` and ``distance_m`` float64 (M,) (NaN if no object),
    ``collision`` bool (M,), ``robot_mask`` bool (M, H, W), ``separation_m``
    float32 (M,) (NaN without an object), ``contact`` bool (M,),
    ``model_mismatch_px`` int32 (M,), ``frame_index`` int64 (M,), ``timestamp``
    float64 (M,).

    >>> cam = CameraModel.from_fov(16, 12, 40, 30)
    >>> d = np.full((4, 12, 16), 3.0, np.float32); d[3, 4:9, 10:15] = 1.0
    >>> a = np.full((4, 12, 16), 900, np.uint16)
    >>> out = perceive_recording(d, a, np.arange(4.0), cam, background_frames=3,
    ...                          base_centre_rc=(6, 3), base_radius_px=2)
    >>> out["frame_index"].tolist(), out["object_count"].tolist(), out["distance_px"].tolist()
    ([3], [1], [5.0])
    """
    if distance.ndim != 3 or distance.dtype != np.float32:
        raise ValueError(
            f"distance must be float32 (N, H, W), got {distance.dtype} {distance.shape}"
        )
    if amplitude.shape != distance.shape or amplitude.dtype != np.uint16:
        raise ValueError(
            f"amplitude must be uint16 {distance.shape}, got {amplitude.dtype} {amplitude.shape}"
        )
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if timestamps.shape != (distance.shape[0],):
        raise ValueError(
            f"timestamps must have shape ({distance.shape[0]},), got {timestamps.shape}"
        )
    camera.check_image(distance[0] if distance.shape[0] else distance[:, :, 0], "frames")
    cfg = config if config is not None else PerceptionConfig()
    if offset_mm is not None:  # re-validated: model_copy(update=...) would not check it
        cfg = PerceptionConfig.model_validate({**cfg.model_dump(), "offset_mm": offset_mm})
    n = int(distance.shape[0])
    method = cfg.robot_method or ("model" if calibration is not None else "thesis")
    if method == "model" and calibration is None:
        raise ValueError("robot_method 'model' needs a calibration (--calibration FILE)")
    joints: NDArray[np.float64] | None = None
    if robot_joints_rad is not None:
        joints = np.asarray(robot_joints_rad, dtype=np.float64)
        if joints.shape != (n, 6) or not np.all(np.isfinite(joints)):
            raise ValueError(
                f"robot_joints_rad must be finite float (N, 6) = ({n}, 6), got {joints.shape}"
            )
    if method == "model" and joints is None:
        raise ValueError(
            "the model method needs the robot's joint angles per frame: the recording has no "
            "'robot_joints_rad' array (record it with the robot, or use robot_method 'thesis')"
        )
    arm = arm or default_arm()
    first = 0
    if background is None:
        k = cfg.background_frames if background_frames is None else int(background_frames)
        if not 0 < k < n:
            raise ValueError(
                f"the recording has {n} frames; building a background from {k} of them leaves "
                "none to perceive: pass a background file or fewer background frames"
            )
        background = learn_background(
            distance[:k],
            amplitude[:k],
            camera,
            cfg,
            calibration=calibration if method == "model" else None,
            robot_joints_rad=None if joints is None or method != "model" else joints[:k],
            arm=arm,
            progress=None
            if progress is None
            else lambda done, total: progress("background", done, total),
        )
        first = k
    pipeline = PerceptionPipeline(
        camera,
        background,
        config=cfg.model_copy(update={"robot_method": method}),
        base_centre_rc=base_centre_rc,
        base_radius_px=base_radius_px,
        stages=Stages(depiction=False, proximity=True, metric_distance=True, reachable=False),
        calibration=calibration,
        arm=arm,
    )
    speed = tcp_speeds_m_s(arm, joints, timestamps) if joints is not None else np.zeros(n)
    m = n - first
    h, w = camera.shape
    out: dict[str, NDArray[Any]] = {
        "intrusion": np.zeros((m, h, w), bool),
        "regions": np.zeros((m, h, w), np.int32),
        "robot_region": np.zeros(m, np.int32),
        "object_count": np.zeros(m, np.int32),
        "distance_px": np.full(m, np.nan),
        "distance_m": np.full(m, np.nan),
        "collision": np.zeros(m, bool),
        "robot_mask": np.zeros((m, h, w), bool),
        "separation_m": np.full(m, np.nan, np.float32),
        "contact": np.zeros(m, bool),
        "model_mismatch_px": np.zeros(m, np.int32),
        "frame_index": np.arange(first, n, dtype=np.int64),
        "timestamp": timestamps[first:].copy(),
    }
    for j, i in enumerate(range(first, n)):
        result = pipeline.process_arrays(
            distance[i],
            amplitude[i],
            seq=i,
            timestamp=float(timestamps[i]),
            robot_q_rad=None if joints is None else joints[i],
            robot_speed_m_s=float(speed[i]),
        )
        out["intrusion"][j] = result.intrusion
        out["regions"][j] = result.regions
        out["robot_region"][j] = result.robot_region
        out["object_count"][j] = result.object_count
        out["distance_px"][j] = _nan_if_none(result.distance_px)
        out["distance_m"][j] = _nan_if_none(result.distance_m)
        out["collision"][j] = result.collision
        out["robot_mask"][j] = result.robot_mask
        out["separation_m"][j] = result.separation_m
        out["contact"][j] = result.contact
        out["model_mismatch_px"][j] = result.model_mismatch_px
        if progress is not None:
            progress("perception", j + 1, m)
    return out


def learn_background(
    distance: NDArray[np.float32],
    amplitude: NDArray[np.uint16],
    camera: CameraModel,
    config: PerceptionConfig,
    *,
    calibration: CalibrationRecord | None = None,
    robot_joints_rad: NDArray[np.floating] | None = None,
    arm: ArmModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Background:
    """Fuse frames (N, H, W) into a background (Thesis 5.2.1).

    With a calibration and the joints (N, 6) rad, each frame's robot-model pixels
    (grown by ``config.robot_margin_px``) do not update it.
    """
    if (calibration is None) != (robot_joints_rad is None):
        raise ValueError("excluding the robot needs both the calibration and the joints")
    builder = BackgroundBuilder(
        camera,
        int(distance.shape[0]),
        blur_kernel_px=config.blur_kernel_px,
        min_amplitude=config.min_amplitude,
        max_invalid_fraction=config.background_max_invalid_fraction,
        progress=progress,
    )
    for i in range(int(distance.shape[0])):
        exclude = None
        if calibration is not None and robot_joints_rad is not None:
            exclude = background_exclusion(
                camera,
                calibration,
                np.asarray(robot_joints_rad[i], np.float64),
                arm=arm,
                margin_px=config.robot_margin_px,
            )
        builder.add(distance[i], amplitude[i], exclude)
    return builder.finish()


def tcp_speeds_m_s(
    arm: ArmModel, joints_rad: NDArray[np.float64], timestamps_s: NDArray[np.floating]
) -> NDArray[np.float64]:
    """float64 (N,) TCP speed in m/s per frame from consecutive joint samples (0 for one frame).

    The larger of the speeds into and out of each frame, for the pose-timing tolerance.

    >>> q = np.zeros((3, 6)); q[2, 0] = 0.1
    >>> tcp_speeds_m_s(default_arm(), q, np.array([0.0, 0.1, 0.2])).round(3).tolist()
    [0.0, 0.96, 0.96]
    """
    n = int(joints_rad.shape[0])
    if n < 2:
        return np.zeros(n)
    tcp = np.array([forward(arm, q)[:3, 3] for q in joints_rad])
    dt = np.maximum(np.diff(np.asarray(timestamps_s, np.float64)), 1e-6)
    step = np.linalg.norm(np.diff(tcp, axis=0), axis=1) / dt
    speed = np.zeros(n)
    speed[1:] = step
    speed[:-1] = np.maximum(speed[:-1], step)
    return speed


def _nan_if_none(value: float | None) -> float:
    return math.nan if value is None else value

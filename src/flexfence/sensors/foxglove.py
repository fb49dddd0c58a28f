"""The cell in Foxglove's 3-D messages, and a live Foxglove stream of a run.

:class:`CellScene` turns what the fence knows into Foxglove's well-known messages
(``foxglove.FrameTransform``, ``foxglove.PointCloud``, ``foxglove.SceneUpdate``),
built and encoded by the ``foxglove-sdk`` package in its protobuf encoding, so
their schemas are Foxglove's own. :class:`McapRecorder
<flexfence.sensors.mcap_recording.McapRecorder>` writes them beside its JSON
topics when given a scene; :class:`FoxgloveServer` mirrors every message the
recorder makes to Foxglove's WebSocket server (docs/recording-format.md,
"Foxglove's 3-D topics" and "Live stream").

Frames (``frame_id``): ``world`` -> ``base`` (the robot base frame; the cell has
no other reference, so it is the identity) -> ``link1`` ... ``link6`` (the DH
frames of :func:`flexfence.robot.kinematics.joint_frames`) and ``base`` ->
``{camera_id}`` (the camera frame of the calibration: x right, y down, z along
the optical axis, as Foxglove's camera frames).
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from flexfence.robot import kinematics

log = logging.getLogger(__name__)

WORLD = "world"
BASE = "base"
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
UNMONITORED_TOPIC = "/unmonitored_space"
LINK_FRAMES = tuple(f"link{i}" for i in range(1, kinematics.N_AXES + 1))
"""Frame ids of the robot's links: ``link{i}`` is DH frame ``i`` (turned by joint ``i``... the
frame after joint ``i``), ``joint_frames(arm, q)[i]`` in the base frame."""

ROBOT_RGBA = (0.2, 0.75, 0.3, 0.6)  # robot green, objects red, as the thesis's display
OBJECT_RGBA = (0.9, 0.15, 0.1, 1.0)
PROTECTIVE_RGBA = (0.9, 0.1, 0.1, 0.12)
WARNING_RGBA = (1.0, 0.75, 0.0, 0.08)
VOLUME_RGBA = (0.3, 0.5, 1.0, 0.8)
SEPARATION_RGBA = (1.0, 1.0, 1.0, 1.0)

Message = Any
"""A ``foxglove.messages`` message (it has ``encode()`` and ``get_schema()``)."""


@functools.cache
def _fm() -> Any:
    import foxglove.messages

    return foxglove.messages


def stamp(t_s: float) -> Any:
    """A ``foxglove.messages.Timestamp`` of ``t_s`` seconds (non-negative)."""
    ns = round(t_s * 1e9)
    if ns < 0:
        raise ValueError(f"Foxglove times are non-negative seconds, got {t_s!r}")
    return _fm().Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _quaternions(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 4) quaternions ``x, y, z, w`` of (..., 4, 4) poses (one scipy call for all:
    each call costs far more than its arithmetic)."""
    T = np.asarray(T, dtype=np.float64)
    return (
        Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape((*T.shape[:-2], 4))
    )


def _parts(
    T: NDArray[np.float64], quaternion: NDArray[np.float64] | None = None
) -> tuple[Any, Any]:
    """Translation (``Vector3``, m) and rotation (``Quaternion``) of a 4x4 pose (its
    quaternion ``x, y, z, w`` when already known)."""
    fm = _fm()
    x, y, z, w = _quaternions(T) if quaternion is None else quaternion
    p = T[:3, 3]
    return (
        fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        fm.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)),
    )


def _pose(T: NDArray[np.float64]) -> Any:
    position, orientation = _parts(T)
    return _fm().Pose(position=position, orientation=orientation)


def _point(p_m: NDArray[np.float64]) -> Any:
    return _fm().Point3(x=float(p_m[0]), y=float(p_m[1]), z=float(p_m[2]))


def _color(rgba: tuple[float, float, float, float]) -> Any:
    r, g, b, a = rgba
    return _fm().Color(r=r, g=g, b=b, a=a)


def transform(
    t_s: float,
    parent: str,
    child: str,
    T: NDArray[np.float64],
    quaternion: NDArray[np.float64] | None = None,
) -> Message:
    """``foxglove.FrameTransform``: the pose ``T`` (4x4, m) of ``child`` in ``parent``."""
    translation, rotation = _parts(T, quaternion)
    return _fm().FrameTransform(
        timestamp=stamp(t_s),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=translation,
        rotation=rotation,
    )


def point_cloud(t_s: float, frame_id: str, points_m: NDArray[np.floating]) -> Message:
    """``foxglove.PointCloud`` of ``points_m`` (K, 3) metres in ``frame_id``: x, y, z float32."""
    fm = _fm()
    points = np.ascontiguousarray(np.asarray(points_m, dtype="<f4").reshape(-1, 3))
    points = points[np.isfinite(points).all(axis=1)]
    f32 = fm.PackedElementFieldNumericType.Float32
    return fm.PointCloud(
        timestamp=stamp(t_s),
        frame_id=frame_id,
        pose=_pose(np.eye(4)),
        point_stride=12,
        fields=[fm.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")],
        data=points.tobytes(),
    )


def _segment_pose(a: NDArray[np.float64], b: NDArray[np.float64]) -> tuple[Any, float]:
    """Pose of a cylinder from ``a`` to ``b`` (Foxglove cylinders run along their z) and its
    length."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    T = np.eye(4)
    T[:3, 3] = (a + b) / 2.0
    if length > 1e-9:
        rot, _ = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])
        T[:3, :3] = rot.as_matrix()
    return _pose(T), length


@dataclass
class CellScene:
    """What the 3-D messages show of a cell: the arm, where each camera is, the static
    fields, the cell volume.

    camera_poses: per camera id, ``T_base_camera`` (4x4, m) from its calibration.
    protective_m, warning_m: the static fields' radii about axis 1 (``[planning]``).
    volume_low_m, volume_high_m: corners of the cell volume the cameras monitor (base frame).
    unmonitored_m, voxel_m: centres (M, 3, base frame, m) of the voxels on the boundary
        of the possibly occupied space (unmonitored space a hidden person can reach,
        :attr:`~flexfence.perception.monitored.MonitoredSpace.boundary_points_m`) and
        their edge (m); None without a monitored-space model.
    """

    arm: kinematics.ArmModel = field(default_factory=kinematics.default_arm)
    camera_poses: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    protective_m: float | None = None
    warning_m: float | None = None
    volume_low_m: NDArray[np.float64] | None = None
    volume_high_m: NDArray[np.float64] | None = None
    unmonitored_m: NDArray[np.float64] | None = None
    voxel_m: float = 0.0

    def show_monitored_space(self, space: Any) -> None:
        """Show ``space``'s possibly occupied space (a
        :class:`~flexfence.perception.monitored.MonitoredSpace`): :meth:`unmonitored`."""
        self.unmonitored_m = np.asarray(space.boundary_points_m, dtype=np.float64)
        self.voxel_m = float(space.voxel_m)

    def unmonitored(self, t_s: float) -> Message | None:
        """``foxglove.PointCloud`` of the centres of the possibly occupied space's boundary
        voxels (base frame; a viewer draws each as a cube of ``voxel_m``); None without a
        model. One blob of points, not a scene entity per voxel: the boundary has
        thousands. It does not change while the run lasts, so it is written now and
        then, not with every frame."""
        if self.unmonitored_m is None or self.voxel_m <= 0:
            return None
        return point_cloud(t_s, BASE, self.unmonitored_m)

    @classmethod
    def of(
        cls,
        config: Any,
        calibrations: Mapping[str, NDArray[np.float64]],
        arm: kinematics.ArmModel | None = None,
    ) -> CellScene:
        """The scene of a :class:`~flexfence.config.CellConfig` with its cameras' poses."""
        from flexfence.runtime.components import cell_volume

        volume = cell_volume(config)
        planning = config.planning
        return cls(
            arm=arm if arm is not None else kinematics.default_arm(),
            camera_poses={k: np.asarray(v, dtype=np.float64) for k, v in calibrations.items()},
            protective_m=planning.protective_field_mm / 1000.0,
            warning_m=planning.warning_field_mm / 1000.0,
            volume_low_m=np.asarray(volume.low_m, dtype=np.float64),
            volume_high_m=np.asarray(volume.high_m, dtype=np.float64),
        )

    def camera_transforms(self, t_s: float, camera_id: str) -> list[Message]:
        """world -> base and, when the camera's pose is known, base -> camera."""
        out = [transform(t_s, WORLD, BASE, np.eye(4), np.array([0.0, 0.0, 0.0, 1.0]))]
        pose = self.camera_poses.get(camera_id)
        if pose is not None:
            out.append(transform(t_s, BASE, camera_id, pose, self._camera_quaternion(camera_id)))
        return out

    def _camera_quaternion(self, camera_id: str) -> NDArray[np.float64]:
        cache: dict[str, NDArray[np.float64]] = self.__dict__.setdefault("_quaternion_cache", {})
        if camera_id not in cache:
            cache[camera_id] = _quaternions(self.camera_poses[camera_id])
        return cache[camera_id]

    def link_transforms(self, t_s: float, q_rad: NDArray[np.float64]) -> list[Message]:
        """base -> ``link{i}`` for the six links at joint angles ``q_rad`` (rad)."""
        frames = kinematics.joint_frames(self.arm, q_rad)[1:]
        rotations = _quaternions(frames)
        return [
            transform(t_s, BASE, LINK_FRAMES[i], frames[i], rotations[i])
            for i in range(len(LINK_FRAMES))
        ]

    def scene(
        self,
        t_s: float,
        q_rad: NDArray[np.float64] | None,
        result: Any = None,
        numbers: Mapping[str, float] | None = None,
    ) -> Message:
        """``foxglove.SceneUpdate`` in the base frame: the robot's capsules at ``q_rad``, the
        static fields, the monitored cell volume and, from ``result``, the line of the
        current separation with its value (and ``numbers["s_p_m"]``, the required
        protective separation, when the planner gave it)."""
        fm = _fm()
        entities = []
        when = stamp(t_s)

        def entity(name: str, **parts: Any) -> None:
            entities.append(
                fm.SceneEntity(timestamp=when, frame_id=BASE, id=name, frame_locked=False, **parts)
            )

        if q_rad is not None:
            cylinders, spheres = [], []
            for capsule in kinematics.link_capsules(self.arm, q_rad):
                a = np.asarray(capsule.a_m, dtype=np.float64)
                b = np.asarray(capsule.b_m, dtype=np.float64)
                d = 2.0 * capsule.radius_m
                pose, length = _segment_pose(a, b)
                color = _color(ROBOT_RGBA)
                cylinders.append(
                    fm.CylinderPrimitive(
                        pose=pose,
                        size=fm.Vector3(x=d, y=d, z=length),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=color,
                    )
                )
                for end in (a, b):
                    T = np.eye(4)
                    T[:3, 3] = end
                    spheres.append(
                        fm.SpherePrimitive(
                            pose=_pose(T), size=fm.Vector3(x=d, y=d, z=d), color=color
                        )
                    )
            entity("robot", cylinders=cylinders, spheres=spheres)
        low, high = self.volume_low_m, self.volume_high_m
        if low is not None and high is not None:
            corners = [np.array([x, y, z]) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
            points = [_point(low + c * (high - low)) for c in corners]
            # The twelve edges of the box: corners differing in one coordinate.
            edges = [
                (i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1
            ]
            entity(
                "monitored_space",
                lines=[
                    fm.LinePrimitive(
                        type=fm.LinePrimitiveLineType.LineList,
                        pose=_pose(np.eye(4)),
                        thickness=2.0,
                        scale_invariant=True,
                        points=points,
                        color=_color(VOLUME_RGBA),
                        indices=[k for edge in edges for k in edge],
                    )
                ],
            )
            height = float(high[2] - max(low[2], 0.0))
            zones = []
            fields = ((self.warning_m, WARNING_RGBA), (self.protective_m, PROTECTIVE_RGBA))
            for radius, rgba in fields:
                if radius is None or radius <= 0 or height <= 0:
                    continue
                T = np.eye(4)
                T[2, 3] = max(low[2], 0.0) + height / 2.0
                zones.append(
                    fm.CylinderPrimitive(
                        pose=_pose(T),
                        size=fm.Vector3(x=2 * radius, y=2 * radius, z=height),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=_color(rgba),
                    )
                )
            if zones:
                entity("static_zones", cylinders=zones)
        a_m = getattr(result, "closest_robot_point_m", None)
        b_m = getattr(result, "closest_object_point_m", None)
        separation = float(getattr(result, "separation_m", math.nan))
        if a_m is not None and b_m is not None and math.isfinite(separation):
            a = np.asarray(a_m, dtype=np.float64).reshape(3)
            b = np.asarray(b_m, dtype=np.float64).reshape(3)
            label = f"{separation:.2f} m"
            s_p = None if numbers is None else numbers.get("s_p_m")
            if s_p is not None and math.isfinite(s_p):
                label += f" (S_p {s_p:.2f} m)"
            T = np.eye(4)
            T[:3, 3] = (a + b) / 2.0
            entity(
                "separation",
                lines=[
                    fm.LinePrimitive(
                        type=fm.LinePrimitiveLineType.LineStrip,
                        pose=_pose(np.eye(4)),
                        thickness=3.0,
                        scale_invariant=True,
                        points=[_point(a), _point(b)],
                        color=_color(SEPARATION_RGBA),
                    )
                ],
                texts=[
                    fm.TextPrimitive(
                        pose=_pose(T),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=_color(SEPARATION_RGBA),
                        text=label,
                    )
                ],
            )
        else:
            # No separation now: the last line must not linger in the view.
            entities.append(
                fm.SceneEntity(timestamp=when, frame_id=BASE, id="separation", frame_locked=False)
            )
        return fm.SceneUpdate(entities=entities)


# --- the live stream ---------------------------------------------------------------------


class FoxgloveServer:
    """Foxglove's WebSocket server (``foxglove-sdk``) carrying a recorder's messages live.

    A sink of :class:`~flexfence.sensors.mcap_recording.McapRecorder` (``mirrors=``): it
    gets every message the recorder makes, already encoded, on the recorder's own thread,
    never on the fence's reaction path. Each client has a queue of ``backlog`` messages;
    a client that reads too slowly loses the oldest (the server drops them), so it never
    holds up the recorder. A topic's large messages (images, over ``LARGE_BYTES``) go out
    at most every ``large_interval_s``; the others are dropped, and the recorder then does
    not make them at all unless it writes a file: handing a 100 kB image to the server
    costs the recorder's thread a millisecond or two of the interpreter. Binds
    127.0.0.1 unless told otherwise.
    """

    LARGE_BYTES = 64 * 1024

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        backlog: int = 64,
        large_interval_s: float = 0.2,
    ) -> None:
        import foxglove

        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        self._large_interval_s = float(large_interval_s)
        self._large_next_s: dict[str, float] = {}
        self._server: Any = None
        try:
            self._server = foxglove.start_server(
                name="flexfence",
                host=host,
                port=port,
                context=self._context,
                message_backlog_size=backlog,
            )
        except Exception as exc:  # the SDK's error for a port in use or a bad host
            raise OSError(f"Foxglove server on {host}:{port} could not start: {exc}") from exc
        self.host = host
        self.port = int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wants(self, topic: str) -> bool:
        """A client subscribes to ``topic`` (unknown topics: yes, so they get advertised)."""
        channel = self._channels.get(topic)
        if channel is None:
            return True
        return bool(channel.has_sinks()) and time.monotonic() >= self._large_next_s.get(topic, 0.0)

    def write(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        log_time_ns: int,
        data: bytes,
    ) -> None:
        """Publish one encoded message (``log_time_ns``: UNIX epoch nanoseconds)."""
        if len(data) > self.LARGE_BYTES:
            now = time.monotonic()
            if now < self._large_next_s.get(topic, 0.0):
                return  # this topic's last image went out less than large_interval_s ago
            self._large_next_s[topic] = now + self._large_interval_s
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = self._foxglove.Schema(
                    name=schema_name, encoding=schema_encoding, data=schema_data
                )
                channel = self._channels[topic] = self._foxglove.Channel(
                    topic,
                    schema=schema,
                    message_encoding=message_encoding,
                    context=self._context,
                )
        channel.log(data, log_time=log_time_ns)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        with self._lock:
            server, self._server = self._server, None
            channels, self._channels = self._channels, {}
        for channel in channels.values():
            channel.close()
        if server is not None:
            server.stop()

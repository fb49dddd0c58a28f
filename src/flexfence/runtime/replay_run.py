"""``flexfence run --replay``: the live fence on a recording, at the recording's pace.

:class:`ReplayRun` builds the same fence as the live run (:func:`build_fence`) for the
recording's cameras and runs it on the threaded runtime with a
:class:`~flexfence.sensors.replay.ReplayCamera` as its camera. The robot is the
recording's (:class:`~flexfence.sensors.replay.RecordedRobot`: its states, the commands
going nowhere) unless a controller is given, which then is the live link as in
``flexfence run --robot``. Every stage reads a :class:`~flexfence.sensors.replay.ReplayClock`
on the recording's time base, so frame ages, robot-state times and the planner's time
compare as when the recording was made.

The background and calibration of each camera are loaded from the data directory; a
missing one is the fence's data-file fault (the robot stays stopped with the reason),
never an acquisition in a simulated cell. :meth:`ReplayRun.summary` compares what the
replay's perception and planner produced with what the recording holds.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flexfence.clock import WallClock
from flexfence.config import CellConfig
from flexfence.errors import ConfigError, DataFileError, DeviceError
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.robot import kinematics
from flexfence.robot.client import RobotClient
from flexfence.runtime.builder import build_fence
from flexfence.runtime.exchange import Entry, Exchange
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.threaded import SHUTDOWN, RecorderLike, Runtime
from flexfence.sensors.base import FrameSource
from flexfence.sensors.replay import (
    RecordedRobot,
    ReplayCamera,
    ReplayClock,
    ReplayData,
    same_value,
)
from flexfence.sim.scenario import Scenario

log = logging.getLogger(__name__)

LEAD_S = 0.2
"""The replay clock starts this long before the recording's first item, s: time for the
link to start before the first recorded robot state falls due."""

RECORDED_POLL_S = 0.005
"""The link's poll period on the recorded robot, s. Each read waits for the next recorded
state's time, so the link keeps the recording's pace; polling faster than the recording's
20 ms lets it catch up after states that came closer together (the live loop reads again
early after a late read), instead of falling behind by one state each time."""

UNCOMPARED_FIELDS = frozenset({"timings_ms"})
"""Result fields that measure this machine, not the data: left out of the comparison."""


def check_cameras_match(config: CellConfig, cameras: Sequence[CameraModel]) -> list[str]:
    """Refuse (:class:`ConfigError`) cameras whose resolution differs from the cell
    config's of the same id -- perception is built from the config's camera model -- and
    note intrinsics that differ (the config's are used)."""
    from flexfence.sim.camera import camera_model_from_config

    notes: list[str] = []
    by_id = {c.id: (k, c) for k, c in enumerate(config.cameras)}
    for camera in cameras:
        k, configured = by_id[camera.camera_id]
        model = camera_model_from_config(configured)
        if model.shape != camera.shape:
            raise ConfigError(
                f"cameras[{k}] ({camera.camera_id}): the source's images are "
                f"{camera.width_px}x{camera.height_px}, the config's width_px x height_px "
                f"{model.width_px}x{model.height_px}; set them to the camera's"
            )
        own = (camera.fx, camera.fy, camera.cx, camera.cy)
        if not np.allclose(own, (model.fx, model.fy, model.cx, model.cy), atol=1e-6):
            notes.append(
                f"cameras[{k}] ({camera.camera_id}): the source's intrinsics "
                f"{tuple(round(v, 3) for v in own)} differ from the config's; perception uses "
                "the config's: set cameras intrinsics = [fx, fy, cx, cy] to the camera's"
            )
    return notes


def load_data_files(
    exchange: Exchange, cameras: Sequence[CameraModel], data_dir: Path, now_s: float
) -> tuple[list[Background | None], list[CalibrationRecord | None], list[str]]:
    """Each camera's background and calibration from ``data_dir`` (None where a file is
    missing or refused) and notes saying what happened. Nothing is acquired: a recording's
    or a device's cell is never simulated, and a missing file keeps the robot stopped."""
    backgrounds: list[Background | None] = []
    calibrations: list[CalibrationRecord | None] = []
    notes: list[str] = []
    for camera in cameras:
        cid = camera.camera_id
        bg_path = data_dir / f"background-{cid}.npz"
        cal_path = data_dir / f"calibration-{cid}.json"
        background: Background | None = None
        calibration: CalibrationRecord | None = None
        if bg_path.exists():
            try:
                background = exchange.load_background(bg_path, camera, now_s)
                notes.append(f"background loaded from {bg_path}")
            except DataFileError as exc:
                notes.append(f"background file refused: {exc}")
        else:
            notes.append(
                f"no background of {cid} in {data_dir} ({bg_path.name}): the fence stays "
                "stopped (docs/cameras.md: a background of a real cell)"
            )
        if cal_path.exists():
            try:
                calibration = exchange.load_calibration(cal_path, camera, now_s)
                notes.append(f"calibration loaded from {cal_path}")
            except DataFileError as exc:
                notes.append(f"calibration file refused: {exc}")
        else:
            notes.append(f"no calibration of {cid} in {data_dir} ({cal_path.name})")
        backgrounds.append(background)
        calibrations.append(calibration)
    return backgrounds, calibrations, notes


class ReplayRun:
    """The fence on a recording (module docstring).

    Parameters
    ----------
    config: the cell (its cameras' ids choose the recording's cameras; latency and
        robot cycle as when recording).
    scenario: the work routine the planner drives (the recorded run's).
    data: the recording (:func:`~flexfence.sensors.replay.load_replay`).
    backgrounds, calibrations: one per replayed camera (:func:`load_replay_data_files`).
    mode: planner mode.
    robot: ``(host, port)`` of a controller; None plays the recording's robot.
    """

    def __init__(
        self,
        config: CellConfig,
        scenario: Scenario | None,
        *,
        data: ReplayData,
        backgrounds: list[Background | None],
        calibrations: list[CalibrationRecord | None],
        mode: str,
        robot: tuple[str, int] | None = None,
        exchange: Exchange | None = None,
        settings: RuntimeSettings | None = None,
        recorder: RecorderLike | None = None,
        threads: Literal["pipeline", "stages"] = "pipeline",
    ) -> None:
        from flexfence.runtime.run import warm_up

        self.config = config
        self.data = data
        self.mode = mode
        self.exchange = exchange if exchange is not None else Exchange()
        self.clock = ReplayClock(data.start_s - LEAD_S)
        latency_s = config.cameras[0].latency_s
        self.camera = ReplayCamera(data, self.clock, latency_s=latency_s)
        self.recorded_robot: RecordedRobot | None = None
        self.client: RobotClient | RecordedRobot
        if robot is None:
            self.recorded_robot = RecordedRobot(data.robot_states, self.clock)
            self.client = self.recorded_robot
        else:
            host, port = robot
            self.client = RobotClient(host, port, control=True, clock=self.clock, reconnect=True)
            try:
                self.client.connect()
            except DeviceError:
                log.warning("controller %s:%d not reachable at start; the link retries", host, port)
        self.fence = build_fence(
            config,
            scenario,
            mode=mode,
            robot_method=None,
            cameras=data.cameras,
            backgrounds=backgrounds,
            calibrations=calibrations,
            client=self.client,
            clock=self.clock,
            frame_period_s=self.camera.period_s,
            settings=settings,
            exchange=self.exchange,
        )
        if self.recorded_robot is not None:
            # Only the polling: the planner, the stop timing and the robot-state history
            # keep the config's cycle (RECORDED_POLL_S).
            self.fence.link.loop.period_s = RECORDED_POLL_S
        perception = None if self.fence.perception is None else self.fence.perception.perception
        primary = getattr(perception, "primary", perception)
        warm = [b for b in backgrounds if b is not None]
        if warm:
            arm = getattr(primary, "arm", None) or kinematics.default_arm()
            warm_up(perception, self.fence.planner_impl, warm, arm)
        self.results: list[Any] = []
        self.commands: list[Any] = []
        self.exchange.subscribe("result", self._keep_result)
        self.exchange.subscribe("command", self._keep_command)
        if recorder is not None:
            write_camera = getattr(recorder, "write_camera", None)
            if write_camera is not None:
                for camera in data.cameras:
                    write_camera(camera, max(0.0, data.start_s))
        self.runtime = Runtime(self.fence, self.camera, recorder=recorder, threads=threads)
        self._stopped = threading.Event()
        self._stops_before_shutdown: int | None = None

    def _keep_result(self, entry: Entry[Any]) -> None:
        self.results.append(entry.value.result)

    def _keep_command(self, entry: Entry[Any]) -> None:
        self.commands.append(entry.value)

    @property
    def finished(self) -> threading.Event:
        """Set once the last frame of the recording was played."""
        return self.camera.finished

    def start(self) -> None:
        """Start the clock on the recording's time base, then the runtime (the link first;
        a recording without robot states has none to wait for: its frames start at once)."""
        self.clock.start_at(self.data.start_s - LEAD_S)
        self.fence.started_s = self.clock.now()
        no_states = self.recorded_robot is not None and not self.data.robot_states
        self.runtime.start(first_state_timeout_s=0.0 if no_states else 2.0)

    def stop(self) -> None:
        """Robot first (a stop), then the stages and the link."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self._stops_before_shutdown = self.fence.link.loop.stops_sent
        self.runtime.stop()
        self.client.close()

    # ------------------------------------------------------------------ figures

    def comparison(self) -> dict[str, int]:
        """How many of the replay's perception results and commands equal the recording's.

        Results are matched by camera and capture time and compared field by field, bit
        for bit, but for :data:`UNCOMPARED_FIELDS`; a fused result by its fused fields too.
        Commands are matched by the capture time of the frame they answer (the recording
        holds one command per primary result, in order) and compared in goal, speed,
        mode and stop; ``reasons_identical`` counts those whose reason text is equal too
        (a held speed's reason says how long it is still held: a clock reading).
        """
        from flexfence.sensors.mcap_recording import decode_value, encode_value

        recorded = {(str(r.get("camera_id")), float(r["timestamp"])): r for r in self.data.results}
        fused = {float(r["timestamp"]): r for r in self.data.fused}
        compared = identical = 0
        replay_times: list[float] = []
        for result in list(self.results):
            per_camera = getattr(result, "results", None)
            ones = per_camera if isinstance(per_camera, tuple) else (result,)
            replay_times.append(float(result.timestamp))
            for one in ones:
                key = (str(one.camera_id), float(one.timestamp))
                if key not in recorded:
                    continue
                compared += 1
                identical += _same_result(decode_value(encode_value(one)), recorded[key])
            if isinstance(per_camera, tuple) and float(result.timestamp) in fused:
                compared += 1
                theirs = dict(fused[float(result.timestamp)])
                theirs.pop("camera_ids", None)  # the recorder's list of the fused cameras
                mine = {
                    f: decode_value(encode_value(getattr(result, f)))
                    for f in theirs
                    if hasattr(result, f)
                }
                identical += _same_result(mine, theirs)
        primary = self.data.cameras[0].camera_id
        primary_times = (
            [float(r["timestamp"]) for r in self.data.fused]
            if self.data.fused
            else [
                float(r["timestamp"])
                for r in self.data.results
                if str(r.get("camera_id")) == primary
            ]
        )
        recorded_commands = {
            t: c for t, (_, c) in zip(primary_times, self.data.commands, strict=False)
        }
        commands = same = reasons = 0
        for link_command in list(self.commands):
            times = link_command.times
            if times is None or times.capture_s not in recorded_commands:
                continue
            mine_c, theirs_c = link_command.command, recorded_commands[times.capture_s]
            commands += 1
            if (
                mine_c.stop == theirs_c.stop
                and mine_c.mode == theirs_c.mode
                and mine_c.speed_fraction == theirs_c.speed_fraction
                and same_value(mine_c.goal, theirs_c.goal)
            ):
                same += 1
                reasons += mine_c.reason == theirs_c.reason
        return {
            "results_recorded": len(self.data.results) + len(self.data.fused),
            "results_compared": compared,
            "results_identical": identical,
            "commands_recorded": len(self.data.commands),
            "commands_compared": commands,
            "commands_identical": same,
            "reasons_identical": reasons,
        }

    def summary(self) -> dict[str, Any]:
        """The figures of the replay (``flexfence run --replay --json``)."""
        timing = self.fence.timing.summary()
        reasons: dict[str, int] = {}
        for event in self.fence.supervisor.history:
            if event.raised and event.key != SHUTDOWN:
                reasons[event.key] = reasons.get(event.key, 0) + 1
        out: dict[str, Any] = {
            "replay": self.data.source,
            "mode": self.mode,
            "cameras": [c.camera_id for c in self.data.cameras],
            "frames_recorded": len(self.data.captures),
            "frames": self.fence.camera.frames,
            "frames_skipped_by_camera": self.camera.skipped,
            "frames_skipped_by_perception": self.runtime.frames_skipped,
            "finished": self.finished.is_set(),
            "protective_stops": (
                self.fence.link.loop.stops_sent
                if self._stops_before_shutdown is None
                else self._stops_before_shutdown
            ),
            "faults": sum(reasons.values()),
            "fault_kinds": reasons,
            "stop_reason_at_end": self.fence.supervisor.stop_reason(),
            "fps": timing["fps"],
            "stage_ms": timing["stage_ms"],
            "command_ms": timing["command_ms"],
            "compared_with_recording": self.comparison(),
        }
        if self.recorded_robot is not None:
            sent = self.recorded_robot.sent
            out["robot"] = "recorded"
            out["moves_sent"] = sum(1 for s in sent if s.kind == "move")
            out["stops_sent"] = sum(1 for s in sent if s.kind == "stop")
        else:
            out["robot"] = "controller"
        return out


def _same_result(mine: dict[str, Any], recorded: dict[str, Any]) -> bool:
    keys = (set(mine) | set(recorded)) - UNCOMPARED_FIELDS
    return all(k in mine and k in recorded and same_value(mine[k], recorded[k]) for k in keys)


class DeviceRun:
    """The fence on a real depth camera and a real controller (docs/cameras.md).

    ``source``: a connected device source (:func:`~flexfence.sensors.devices.open_device`);
    its camera model must match the config's (:func:`check_cameras_match`). The data files
    come from :func:`load_data_files`. Frames and robot states are stamped on the same
    monotonic wall clock.
    """

    def __init__(
        self,
        config: CellConfig,
        scenario: Scenario | None,
        *,
        source: FrameSource,
        backgrounds: list[Background | None],
        calibrations: list[CalibrationRecord | None],
        mode: str,
        robot: tuple[str, int],
        exchange: Exchange | None = None,
        recorder: RecorderLike | None = None,
    ) -> None:
        self.mode = mode
        self.clock = WallClock()
        self.exchange = exchange if exchange is not None else Exchange()
        host, port = robot
        self.client = RobotClient(host, port, control=True, clock=self.clock, reconnect=True)
        try:
            self.client.connect()
        except DeviceError:
            log.warning("controller %s:%d not reachable at start; the link retries", host, port)
        self.source = source
        self.fence = build_fence(
            config,
            scenario,
            mode=mode,
            robot_method=None,
            cameras=[source.camera],
            backgrounds=backgrounds,
            calibrations=calibrations,
            client=self.client,
            clock=self.clock,
            frame_period_s=1.0 / config.cameras[0].frame_rate_hz,
            exchange=self.exchange,
        )
        if recorder is not None:
            write_camera = getattr(recorder, "write_camera", None)
            if write_camera is not None:
                write_camera(source.camera, self.clock.now())
        self.runtime = Runtime(self.fence, source, recorder=recorder)
        self._stopped = threading.Event()

    def start(self) -> None:
        self.fence.started_s = self.clock.now()
        self.runtime.start()

    def stop(self) -> None:
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.runtime.stop()
        self.client.close()
        self.source.disconnect()

    def summary(self) -> dict[str, Any]:
        """The figures of the run."""
        reasons: dict[str, int] = {}
        for event in self.fence.supervisor.history:
            if event.raised and event.key != SHUTDOWN:
                reasons[event.key] = reasons.get(event.key, 0) + 1
        timing = self.fence.timing.summary()
        return {
            "mode": self.mode,
            "camera": self.source.camera.camera_id,
            "serial": getattr(self.source, "serial", ""),
            "frames": self.fence.camera.frames,
            "frames_skipped_by_perception": self.runtime.frames_skipped,
            "protective_stops": self.fence.link.loop.stops_sent,
            "faults": sum(reasons.values()),
            "fault_kinds": reasons,
            "stop_reason_at_end": self.fence.supervisor.stop_reason(),
            "fps": timing["fps"],
            "stage_ms": timing["stage_ms"],
            "reaction_ms": timing["reaction_ms"],
        }

"""``flexfence run``: the fence running live on the simulated cell (or an external robot).

:func:`prepare_data_files` loads the background and calibration through the
exchange if their files exist and belong to the camera, and otherwise acquires
them (the background in the empty cell with the robot parked upright over its
base; the automated calibration, Thesis 7.2) and saves them. :class:`LiveRun`
starts the simulated cell and the threaded runtime connected to the controller
over TCP, and :meth:`LiveRun.summary` gives the figures ``--json`` prints.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from flexfence.calibration.simulated import calibrate_simulated_cell
from flexfence.clock import Clock, WallClock
from flexfence.config import CellConfig, RobotConfig
from flexfence.errors import ConfigError, DataFileError, DeviceError
from flexfence.frames import Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.robot import kinematics
from flexfence.robot.client import RobotClient
from flexfence.robot.state import RobotState
from flexfence.runtime.builder import build_fence
from flexfence.runtime.cell_process import CellProcess
from flexfence.runtime.components import (
    GoalCounter,
    acquire_background_sim,
    perceiving_cameras,
)
from flexfence.runtime.exchange import Entry, Exchange
from flexfence.runtime.fence import Fence
from flexfence.runtime.plc import PlcThread
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.simcell import SimCell
from flexfence.runtime.threaded import SHUTDOWN, RecorderLike, Runtime
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import GroundTruth

log = logging.getLogger(__name__)

ARM = kinematics.default_arm()

Progress = Callable[[str, int, int], None]
"""``progress(task, done, total)``: acquisition progress for a progress bar."""


@dataclass
class DataFiles:
    """The background and calibration in use, and what happened to get them.

    ``background`` and ``calibration`` are the first camera's; ``others`` the other
    cameras' perception uses (:func:`~flexfence.runtime.components.perceiving_cameras`),
    in their order.
    """

    background: Background
    calibration: CalibrationRecord
    notes: list[str] = field(default_factory=list)
    others: list[tuple[Background, CalibrationRecord]] = field(default_factory=list)

    @property
    def backgrounds(self) -> list[Background]:
        return [self.background, *(b for b, _ in self.others)]

    @property
    def calibrations(self) -> list[CalibrationRecord]:
        return [self.calibration, *(c for _, c in self.others)]


def prepare_data_files(
    exchange: Exchange,
    config: CellConfig,
    scenario: Scenario,
    data_dir: Path,
    *,
    seed: int,
    clock: Clock,
    progress: Progress | None = None,
) -> DataFiles:
    """Load calibration and background of every camera perception uses from ``data_dir``,
    or acquire and save them.

    The calibration comes first: the background is then taken with the robot working
    and its model's pixels left out (:func:`acquire_background_sim`).

    A file that exists but does not belong to the camera (another camera's id or
    resolution, a bad checksum) is refused -- never used -- and replaced by a new
    acquisition; ``notes`` says so.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    pairs = [
        _camera_data(exchange, config, scenario, data_dir, k, seed, clock, progress, notes)
        for k in perceiving_cameras(config, None)
    ]
    (background, calibration), others = pairs[0], pairs[1:]
    return DataFiles(background, calibration, notes, others)


def _camera_data(
    exchange: Exchange,
    config: CellConfig,
    scenario: Scenario,
    data_dir: Path,
    index: int,
    seed: int,
    clock: Clock,
    progress: Progress | None,
    notes: list[str],
) -> tuple[Background, CalibrationRecord]:
    """Camera ``index``'s background and calibration (:func:`prepare_data_files`)."""
    from flexfence.sim.camera import camera_model_from_config

    camera = camera_model_from_config(config.cameras[index])
    bg_path = data_dir / f"background-{camera.camera_id}.npz"
    cal_path = data_dir / f"calibration-{camera.camera_id}.json"

    calibration: CalibrationRecord | None = None
    if cal_path.exists():
        try:
            calibration = exchange.load_calibration(cal_path, camera, clock.now())
            notes.append(f"calibration loaded from {cal_path}")
        except DataFileError as exc:
            notes.append(f"calibration file refused ({exc}); calibrating again")
        if calibration is not None:
            too_poor = calibration.check_tolerance(config.perception.calibration_error_m)
            if too_poor is not None:
                notes.append(f"{too_poor}; calibrating again")
                calibration = None
    if calibration is None:
        if progress is not None:
            progress(f"calibration {camera.camera_id}", 0, 1)
        # The automated calibration (Thesis 7.2) in the simulated cell with the world's robot
        # set directly: over TCP at reduced speed it takes minutes (docs/calibration.md).
        result, _ = calibrate_simulated_cell("auto", config=config, seed=seed, camera_index=index)
        if progress is not None:
            progress(f"calibration {camera.camera_id}", 1, 1)
        calibration = result.to_record()
        exchange.save_calibration(calibration, cal_path, clock.now())
        notes.append(
            f"automated calibration of {camera.camera_id}: {len(result.observations)} poses, "
            f"rms {result.fit.rms_residual_m * 1e3:.1f} mm, saved to {cal_path}"
        )
    background: Background | None = None
    if bg_path.exists():
        try:
            background = exchange.load_background(bg_path, camera, clock.now())
            notes.append(f"background loaded from {bg_path}")
        except DataFileError as exc:
            notes.append(f"background file refused ({exc}); acquiring a new one")
    if background is None:
        n = config.perception.background_frames

        def bg_progress(done: int, total: int) -> None:
            if progress is not None:
                progress(f"background {camera.camera_id}", done, total)

        background = acquire_background_sim(
            scenario,
            config,
            seed=seed,
            n_frames=n,
            calibration=calibration,
            camera_index=index,
            progress=bg_progress,
        )
        exchange.save_background(background, bg_path, clock.now())
        notes.append(
            f"background of {camera.camera_id}: {n} frames acquired (robot model left out), "
            f"saved to {bg_path}"
        )
    return background, calibration


def parse_host_port(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` -> ``(host, port)``; a :class:`ConfigError` otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--robot must be HOST:PORT, got {text!r}")
    return host, int(port)


def fence_watchdog_s(robot: RobotConfig, frame_period_s: float) -> float:
    """The controller's watchdog while the fence controls the robot: two of the fence's
    frame periods less one controller cycle (the watchdog is checked once a cycle), so a
    frozen fence is braked within two periods of its last request -- within what the
    controller accepts (two of its cycles .. its own ``robot.watchdog_s``).

    >>> round(fence_watchdog_s(RobotConfig(), 0.1), 3)
    0.18
    """
    cycle_s = robot.loop_period_ms / 1000.0
    return min(robot.watchdog_s, max(2.0 * cycle_s, 2.0 * frame_period_s - cycle_s))


def warm_up(
    perception: Any,
    planner: Any,
    background: Background | list[Background],
    arm: kinematics.ArmModel,
) -> float:
    """Run copies of ``perception`` and ``planner`` once on the background; seconds taken.

    ``background``: the camera's, or one per camera of a fused perception, the primary
    first (a perception that fuses none gets the first camera's). The first call of
    numpy's, OpenCV's and the pipeline's code paths costs tens of milliseconds once
    (lazy set-up, caches). Paid here, before the camera starts, it is not paid by the
    first frame that may have to stop the robot. The copies go, so the real stages
    start in the state they were built in.
    """
    t0 = time.perf_counter()
    if perception is None:
        return 0.0
    q = np.zeros(kinematics.N_AXES)
    state = RobotState(t_s=0.0, q_rad=q, T_base_tcp=kinematics.forward(arm, q))
    backgrounds = background if isinstance(background, list) else [background]
    frames = [
        Frame(
            distance=np.ascontiguousarray(bg.distance_m, dtype=np.float32),
            amplitude=np.zeros(bg.distance_m.shape, np.uint16),
            timestamp=0.0,
            camera_id=bg.camera_id,
        )
        for bg in backgrounds
    ]
    try:
        copied = copy.deepcopy(perception)
        if len(frames) > 1 and hasattr(copied, "process_frames"):
            result = copied.process_frames(frames, state)
        else:
            result = copied.process(frames[0], state)
        copy.deepcopy(planner).step(result, state, 0.0)
    except Exception:  # a warm-up is no test of the data: the real stages judge that
        log.debug("warm-up raised", exc_info=True)
    return time.perf_counter() - t0


class LiveRun:
    """The simulated cell and the threaded runtime, connected over TCP (module docstring).

    Parameters
    ----------
    config, scenario, seed: the cell.
    mode: planner mode.
    data: background and calibration (:func:`prepare_data_files`).
    robot: ``(host, port)`` of an external controller; None starts the simulated one.
    exchange: the exchange the data files went through.
    settings: runtime deadlines and limits.
    recorder: optional recorder stage.
    threads: the runtime's thread layout (:class:`~flexfence.runtime.threaded.Runtime`).
    cell_process: run the simulated cell (world, controller, cameras) in a process of
        its own (:mod:`flexfence.runtime.cell_process`; wall clock only; ignored with an
        external ``robot``); else in this process, where tests can reach into it.
    """

    def __init__(
        self,
        config: CellConfig,
        scenario: Scenario,
        *,
        seed: int,
        mode: str,
        data: DataFiles,
        robot: tuple[str, int] | None = None,
        exchange: Exchange | None = None,
        settings: RuntimeSettings | None = None,
        recorder: RecorderLike | None = None,
        clock: Clock | None = None,
        threads: Literal["pipeline", "stages"] = "pipeline",
        cell_process: bool = False,
    ) -> None:
        self.config = config
        self.scenario = scenario
        self.mode = mode
        self.clock: Clock = clock if clock is not None else WallClock()
        self.exchange = exchange if exchange is not None else Exchange()
        self._fence: Fence | None = None
        external = None
        if robot is not None:

            def external_q() -> Any:
                state = None if self._fence is None else self._fence.link.latest()
                return None if state is None else state.q_rad

            external = external_q
        runtime_settings = settings if settings is not None else RuntimeSettings()
        self.cell: SimCell | CellProcess
        if cell_process and robot is None:
            if not isinstance(self.clock, WallClock):
                raise ValueError("a simulated cell in its own process runs on the wall clock")
            self.cell = CellProcess(
                scenario, config, seed=seed, realtime_priority=runtime_settings.realtime_priority
            )
        else:
            self.cell = SimCell(
                scenario,
                config,
                seed=seed,
                clock=self.clock,
                external_robot=external,
                realtime_priority=runtime_settings.realtime_priority,
            )
        self.cell.start()
        host, port = robot if robot is not None else ("127.0.0.1", self.cell.port)
        # Read-only until start(): the fence takes control (and sets the controller's
        # watchdog from its frame period) only when its link begins to poll, so the set-up
        # below is no silence of a controlling client.
        self.client = RobotClient(host, port, control=False, clock=self.clock, reconnect=True)
        try:
            self.client.connect()
        except DeviceError:
            log.warning(
                "controller %s:%d not reachable at start; the robot stays stopped and the link "
                "retries every %.1f s",
                host,
                port,
                self.client.reconnect_interval_s,
            )
        #: The controller's watchdog while the fence controls the robot (fence_watchdog_s).
        self.watchdog_s = fence_watchdog_s(config.robot, self.cell.camera.period_s)
        # The same builder as the lock-step evaluation's (runtime.builder).
        self.fence = build_fence(
            config,
            scenario,
            mode=mode,
            robot_method=None,
            cameras=self.cell.camera_models,
            backgrounds=data.backgrounds,
            calibrations=data.calibrations,
            client=self.client,
            clock=self.clock,
            frame_period_s=self.cell.camera.period_s,
            settings=settings,
            exchange=self.exchange,
        )
        planner = self.planner = self.fence.planner_impl
        perception = None if self.fence.perception is None else self.fence.perception.perception
        primary = getattr(perception, "primary", perception)
        took = warm_up(perception, planner, data.backgrounds, getattr(primary, "arm", None) or ARM)
        log.debug("perception and planner warmed up in %.1f ms", took * 1e3)
        self._fence = self.fence
        self.goals = GoalCounter(planner)
        self.exchange.subscribe("command", self._count_goals)
        if recorder is not None:
            self.cell.camera.on_truth = self._publish_truth
            write_camera = getattr(recorder, "write_camera", None)
            if write_camera is not None:  # the camera models go before their first frames
                for model in self.cell.camera_models:
                    write_camera(model, self.clock.now())
        self.runtime = Runtime(self.fence, self.cell.camera, recorder=recorder, threads=threads)
        self.plc: PlcThread | None = None
        if config.plc.enabled:  # the verdict for the safety PLC, beside the robot link
            self.plc = PlcThread.for_fence(self.fence, config.plc, self.clock)
        self.started_s = self.clock.now()
        self._stopped = threading.Event()
        self._stops_before_shutdown: int | None = None

    def _publish_truth(self, truth: GroundTruth) -> None:
        # Restamped on the runtime's clock, the time base of everything recorded.
        t_s = self.cell.camera.capture_s
        self.exchange.publish("truth", dataclasses.replace(truth, timestamp=t_s), t_s)

    def _count_goals(self, entry: Entry[Any]) -> None:
        self.goals.update()

    def start(self) -> None:
        """Take control of the robot (the controller's watchdog set to ``watchdog_s``) and
        start the runtime; without a controller the link keeps retrying, robot stopped."""
        self.started_s = self.clock.now()
        try:
            self.client.take_control(self.watchdog_s)
        except DeviceError as exc:
            log.warning("taking control failed: %s; the link retries", exc)
        self.runtime.start()
        if self.plc is not None:
            self.plc.start()

    @property
    def failure(self) -> str | None:
        """Why the run cannot go on (the recording failed), or None."""
        return self.runtime.record_error if self.runtime.record_failed.is_set() else None

    def wait(self, seconds: float | None) -> None:
        """Wait ``seconds`` (None: for ever) or until :attr:`failure`."""
        self.runtime.record_failed.wait(seconds)

    def stop(self) -> None:
        """Robot first (an acknowledged stop), then the stages, the link, the controller."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self._stops_before_shutdown = self.fence.link.loop.stops_sent
        self.runtime.stop()
        if self.plc is not None:  # after the robot's stop: the last verdict says not running
            self.plc.stop()
        self.client.close()
        self.cell.stop()

    def reset_contact(self) -> str:
        """The operator's reset after inspecting the cell (Thesis 4.4.3): what came of it.

        Refused, with the planner's reason, while the contact is still seen or no
        perception result confirms the cell is clear; nothing is latched: nothing to do.
        """
        if not self.planner.latched:
            return "no contact latched: nothing to reset"
        if self.fence.reset_contact():
            return "contact latch reset by the operator"
        return self.planner.latch_reason or "reset refused"

    def set_mode(self, mode: str) -> None:
        """Switch the planner's mode while running (the dashboard's mode control); the next
        planning cycle uses it. ``mode`` must be one of ``PLANNER_MODES``."""
        from flexfence.runtime.components import PLANNER_MODES

        if mode not in PLANNER_MODES:
            raise ConfigError(f"mode must be one of {', '.join(PLANNER_MODES)}; got {mode!r}")
        planner: Any = self.planner
        if not hasattr(planner, "mode"):
            raise ConfigError(f"the planner {type(planner).__name__} has no modes to switch")
        planner.mode = mode  # one attribute, read once per planning cycle
        self.mode = mode
        log.info("planner mode set to %s", mode)

    def status(self) -> dict[str, Any]:
        s = self.fence.status()
        s["mode"] = self.mode
        s["t_s"] = self.clock.now() - self.started_s
        s["reaction_ms"] = self.fence.timing.reaction_ms.summary()
        s["frames"] = self.fence.camera.frames
        return s

    def summary(self) -> dict[str, Any]:
        """The figures of the run (``flexfence run --json``)."""
        timing = self.fence.timing.summary()
        sup = self.fence.supervisor
        reasons: dict[str, int] = {}
        for event in sup.history:
            if event.raised and event.key != SHUTDOWN:
                reasons[event.key] = reasons.get(event.key, 0) + 1
        goals = self.goals.update() if self.goals.known else None
        latest = self.fence.link.latest()
        progress = self.goals.progress(None if latest is None else latest.T_base_tcp[:3, 3])
        seconds = self.clock.now() - self.started_s
        camera = self.cell.camera
        return {
            "scenario": self.scenario.name,
            "mode": self.mode,
            "seconds": round(seconds, 3),
            "frames": self.fence.camera.frames,
            "frames_skipped_by_camera": camera.skipped,
            "frames_skipped_by_perception": self.runtime.frames_skipped,
            "protective_stops": (
                self.fence.link.loop.stops_sent
                if self._stops_before_shutdown is None
                else self._stops_before_shutdown
            ),
            "faults": sum(reasons.values()),
            "fault_kinds": reasons,
            "stop_reason_at_end": sup.stop_reason(),
            "contacts": camera.contacts,
            "closest_person_m": None if camera.closest_m == float("inf") else camera.closest_m,
            "goals_reached": goals,
            "progress_goals": progress,
            "progress_per_min": progress / seconds * 60.0 if seconds > 0 else 0.0,
            "goals_relocated": getattr(self.planner, "goals_relocated", 0),
            "goals_sent": self.fence.link.loop.goals_sent,
            "fps": timing["fps"],
            "stage_ms": timing["stage_ms"],
            "command_ms": timing["command_ms"],
            "reaction_ms": timing["reaction_ms"],
            "system_reaction_ms": timing["system_reaction_ms"],
            "realtime_priority": self.runtime.realtime_priority,
            "record_error": self.runtime.record_error,
        }

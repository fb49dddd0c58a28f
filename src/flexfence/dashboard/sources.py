"""Where the page's frames come from: the live run (:class:`LiveSource`) or an MCAP
recording (:class:`ReviewSource`), and what the operator's controls act on.

Both give :class:`~flexfence.dashboard.views.FrameView` objects; the server
turns them into messages. A control either does what it says or raises
:class:`ControlError` with the HTTP status and the reason, having changed nothing.
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flexfence.config import CellConfig
from flexfence.dashboard.publisher import Publisher
from flexfence.dashboard.views import CameraGeometry, FrameView, static_scene
from flexfence.errors import DataFileError
from flexfence.frames import Frame
from flexfence.robot import kinematics

NOT_BUILT = "not available in this build"


class ControlError(Exception):
    """A control refused: ``status`` (HTTP) and the reason; nothing was changed."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


def not_built(what: str) -> ControlError:
    return ControlError(501, f"{what}: {NOT_BUILT}")


class Controls:
    """The operator's controls; this base refuses every one (a review has none)."""

    def reset_contact(self) -> str:
        raise ControlError(409, "no live run: a recording cannot be reset")

    def set_mode(self, mode: str) -> str:
        raise ControlError(409, "no live run: a recording's mode cannot change")

    def set_stage(self, name: str, running: bool) -> str:
        raise ControlError(409, "no live run: a recording has no stages to switch")

    def acquire_background(self) -> str:
        raise not_built("re-acquiring a background while the fence runs")

    def calibrate(self) -> str:
        raise not_built("running a calibration while the fence runs")

    def jog(self, axis: int, step_rad: float) -> str:
        raise not_built("jogging the robot from the dashboard")


class StartingControls(Controls):
    """The controls while the live run is being built: each refused (409)."""

    def _starting(self) -> ControlError:
        return ControlError(409, "the fence is starting: try again in a moment")

    def reset_contact(self) -> str:
        raise self._starting()

    def set_mode(self, mode: str) -> str:
        raise self._starting()

    def set_stage(self, name: str, running: bool) -> str:
        raise self._starting()


class LiveRunControls(Controls):
    """The controls of a :class:`~flexfence.runtime.run.LiveRun`.

    ``on_change(kind, text)``: called after every change (the event log).
    """

    def __init__(self, live: Any, on_change: Callable[[str, str], None] | None = None) -> None:
        self.live = live
        self.on_change = on_change or (lambda kind, text: None)

    def reset_contact(self) -> str:
        planner = self.live.planner
        if not planner.latched:
            return "no contact latched: nothing to reset"
        if self.live.fence.reset_contact():
            self.on_change("operator", "contact latch reset by the operator")
            return "contact latch reset by the operator"
        raise ControlError(409, planner.latch_reason or "reset refused")

    def set_mode(self, mode: str) -> str:
        from flexfence.runtime.components import PLANNER_MODES

        if mode not in PLANNER_MODES:
            raise ControlError(400, f"mode must be one of {', '.join(PLANNER_MODES)}; got {mode!r}")
        self.live.set_mode(mode)
        self.on_change("operator", f"mode set to {mode}")
        return f"mode {mode}"

    def set_stage(self, name: str, running: bool) -> str:
        from flexfence.runtime.threaded import STAGES

        runtime = self.live.runtime
        if name not in STAGES:
            raise ControlError(400, f"stage must be one of {', '.join(STAGES)}; got {name!r}")
        if name == "recorder" and getattr(runtime, "recorder", None) is None:
            raise ControlError(409, "no recorder in this run (flexfence run --record FILE)")
        if running:
            runtime.start_stage(name)
        else:
            runtime.stop_stage(name)
        text = f"{name} stage {'started' if running else 'stopped'} by the operator"
        self.on_change("operator", text)
        return text


def _geometries(
    cameras: Sequence[Any], calibrations: Sequence[Any], backgrounds: Sequence[Any]
) -> list[CameraGeometry]:
    out = []
    for k, camera in enumerate(cameras):
        cal = calibrations[k] if k < len(calibrations) else None
        bg = backgrounds[k] if k < len(backgrounds) else None
        out.append(
            CameraGeometry(
                camera,
                None if cal is None else np.asarray(cal.T_robot_camera, np.float64),
                None if bg is None else np.asarray(bg.distance_m, np.float32),
            )
        )
    return out


class LiveSource:
    """The live run's frames from a :class:`Publisher`, its status and controls.

    Parameters
    ----------
    publisher: attached to the run's exchange.
    config: the cell.
    geometries: per camera perception uses, the primary first.
    status: returns the run's status dict (see :meth:`status`).
    controls: what the buttons act on.
    space: the monitored-space model, or None.
    path: returns the planner's current evasion path, float64 (K, 2) robot frame, or None.
    t0_s: returns the run's start on the events' clock (the log shows times since it).
    """

    kind = "live"

    def __init__(
        self,
        publisher: Publisher,
        config: CellConfig,
        geometries: Sequence[CameraGeometry],
        *,
        status: Callable[[], dict[str, Any]],
        controls: Controls,
        space: Any = None,
        path: Callable[[], Any] | None = None,
        arm: kinematics.ArmModel | None = None,
        t0_s: Callable[[], float] | None = None,
    ) -> None:
        self.publisher = publisher
        self.config = config
        self.geometries = list(geometries)
        self._status = status
        self.controls = controls
        self.space = space
        self._path = path
        self.arm = arm or kinematics.default_arm()
        self._static: dict[str, Any] | None = None
        self._t0_s = t0_s
        self.attached = True

    @classmethod
    def for_cell(cls, config: CellConfig, data: Any) -> LiveSource:
        """The source of a live run of ``config`` still to be built (:meth:`attach_run`
        connects it): the cameras perception uses with ``data``'s files (a
        :class:`~flexfence.runtime.run.DataFiles`). Until then the status says
        ``starting`` and the controls refuse."""
        from flexfence.runtime.components import perceiving_cameras
        from flexfence.sim.camera import camera_model_from_config

        cameras = [
            camera_model_from_config(config.cameras[k]) for k in perceiving_cameras(config, None)
        ]
        source = cls(
            Publisher(),
            config,
            _geometries(cameras, data.calibrations, data.backgrounds),
            status=lambda: {"mode": "starting", "stop_reason": "the fence is starting"},
            controls=StartingControls(),
        )
        source.attached = False
        return source

    def attach_run(self, live: Any) -> LiveSource:
        """Show the :class:`~flexfence.runtime.run.LiveRun` ``live``: its exchange, status,
        controls, monitored space and planned path."""
        perception = None if live.fence.perception is None else live.fence.perception.perception
        pipelines = getattr(perception, "pipelines", None) or (
            () if perception is None else (perception,)
        )
        if pipelines and getattr(pipelines[0], "arm", None) is not None:
            self.arm = pipelines[0].arm
        self.space = getattr(perception, "monitored_space", None)
        self._static = None
        publisher = self.publisher

        def path() -> Any:
            plan = getattr(live.planner, "last_plan", None)
            return None if plan is None or plan.status != "evade" else plan.path_xy_m

        def changed(kind: str, text: str) -> None:
            publisher.log(live.clock.now(), kind, text, "info")

        self._path = path
        self._t0_s = lambda: float(live.started_s)
        self._status = lambda: live_status(live)
        self.controls = LiveRunControls(live, changed)
        publisher.attach(live.exchange)
        self.attached = True
        return self

    def static(self) -> dict[str, Any]:
        """The static scene; while the run is being built (:meth:`for_cell`) one without
        the monitored space, marked ``starting`` (the page connects again)."""
        if not self.attached:
            return {"starting": True, **static_scene(self.config, None, self.geometries)}
        if self._static is None:
            self._static = static_scene(self.config, self.space, self.geometries)
        return self._static

    @property
    def seq(self) -> int:
        return self.publisher.seq

    def view(self) -> FrameView | None:
        """The latest frame as a view, or None before the first result."""
        slot = self.publisher.slot()
        if slot.result is None or slot.frame is None:
            return None
        frame: Frame = slot.frame.frame
        frames = [frame, *frame.companions]
        result = slot.result.result
        per_camera = list(getattr(result, "results", None) or (result,))
        by_id = {getattr(r, "camera_id", None): r for r in per_camera}
        command = None if slot.command is None else slot.command.command
        path = self._path() if self._path is not None else None
        return FrameView(
            seq=int(frame.seq),
            t_s=float(frame.timestamp),
            frames=frames,
            results=[by_id.get(f.camera_id) for f in frames],
            fused=result,
            state=slot.result.state,
            command=command,
            path_xy_m=None if path is None else np.asarray(path, np.float64),
        )

    def status(self) -> dict[str, Any]:
        """The status dict with the last 100 events, their times since ``t0_s``."""
        s = self._status()
        t0 = self._t0_s() if self._t0_s is not None else 0.0
        s["events"] = [
            {"t_s": e.t_s - t0, "kind": e.kind, "text": e.text, "level": e.level}
            for e in list(self.publisher.events)[-100:]
        ]
        return s


def live_status(live: Any) -> dict[str, Any]:
    """The live run's status for the page: mode, command, stop, latch, timing, goals."""
    fence = live.fence
    planner = live.planner
    s = fence.status()
    timing = fence.timing
    command = fence.planner.last_command
    routine = getattr(planner, "routine", None)
    goals = getattr(routine, "goals", None)
    runtime = live.runtime
    from flexfence.runtime.threaded import STAGES

    s.update(
        mode=getattr(planner, "mode", live.mode),
        t_s=live.clock.now() - live.started_s,
        frames=fence.camera.frames,
        latched=bool(getattr(planner, "latched", False)),
        latch_reason=getattr(planner, "latch_reason", ""),
        numbers={} if command is None else _jsonable(command.numbers),
        stage_ms={k: d.summary() for k, d in sorted(list(timing.stage_ms.items()))},
        reaction_ms=timing.reaction_ms.summary(),
        reaction_samples_ms=timing.reaction_ms.values()[-2000:],
        goals_reached=live.goals.count,
        goal_index=getattr(routine, "index", None),
        goal_count=len(goals) if goals else None,
        stages={name: bool(runtime.stage_running(name)) for name in STAGES},
        link_up=bool(s.get("link_up")),
    )
    return _jsonable(s)


def _jsonable(value: Any) -> Any:
    """Plain JSON values (NaN and infinities become None)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value


# --- review ---------------------------------------------------------------------------


class ReviewSource:
    """An MCAP recording (``flexfence run --record``) frame by frame, for the same page.

    The recording carries its camera models, frames, results, robot states, commands
    and events (docs/recording-format.md); the robot model's silhouette and mismatch,
    the path and the 3-D points also need each camera's calibration (and background):
    ``data_dir`` holds them as ``flexfence run`` keeps them
    (``calibration-<camera id>.json``, ``background-<camera id>.npz``). A file missing
    or refused (another camera's) leaves those layers empty; :attr:`notes` says so.
    """

    kind = "review"

    def __init__(self, path: Path, config: CellConfig, *, data_dir: Path | None = None) -> None:
        from flexfence.sensors.mcap_recording import read_mcap

        self.path = Path(path)
        self.config = config
        self.arm = kinematics.default_arm()
        self.controls = Controls()
        contents = read_mcap(self.path)
        if not contents.cameras or not any(contents.frames.values()):
            raise DataFileError(f"{self.path}: the recording has no camera frames")
        ids = [cid for cid in contents.cameras if contents.frames.get(cid)]
        self.camera_ids = ids
        self.notes: list[str] = []
        cals, bgs = self._data_files(contents.cameras, ids, data_dir)
        self.geometries = _geometries(
            [contents.cameras[c] for c in ids],
            [cals.get(c) for c in ids],
            [bgs.get(c) for c in ids],
        )
        self.frames = contents.frames[ids[0]]
        self._by_seq: dict[str, dict[int, Frame]] = {
            cid: {int(f.seq): f for f in contents.frames[cid]} for cid in ids
        }
        self._results: dict[tuple[str, int], dict[str, Any]] = {
            (str(r.get("camera_id")), int(r.get("seq", -1))): r for r in contents.results
        }
        self._fused = sorted(contents.fused, key=lambda r: float(r.get("timestamp", 0.0)))
        self._fused_t = [float(r.get("timestamp", 0.0)) for r in self._fused]
        self._states = contents.robot_states
        self._state_t = [s.t_s for s in self._states]
        self._commands = contents.commands
        self._command_t = [t for t, _ in self._commands]
        self.times_s = [float(f.timestamp) for f in self.frames]
        self.events = contents.events
        self.seq = len(self.frames)

    def _data_files(
        self, cameras: dict[str, Any], ids: list[str], data_dir: Path | None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        from flexfence.geometry.calibration_file import load_calibration
        from flexfence.perception.background import load_background

        cals: dict[str, Any] = {}
        bgs: dict[str, Any] = {}
        for cid in ids:
            for kind, name, load, into in (
                ("calibration", f"calibration-{cid}.json", load_calibration, cals),
                ("background", f"background-{cid}.npz", load_background, bgs),
            ):
                file = None if data_dir is None else Path(data_dir) / name
                if file is None or not file.exists():
                    self.notes.append(f"{cid}: no {kind} file ({file or 'no data directory'})")
                    continue
                try:
                    into[cid] = load(file, cameras[cid])
                except DataFileError as exc:
                    self.notes.append(f"{cid}: {kind} refused: {exc}")
        return cals, bgs

    def static(self) -> dict[str, Any]:
        out = static_scene(self.config, None, self.geometries)
        out["review"] = self.timeline()
        return out

    def timeline(self) -> dict[str, Any]:
        """Frame times and the marks: every protective stop (a fault raised, a stop
        command after motion), latch (a contact) and fault clearing."""
        t0 = self.times_s[0]
        marks: list[dict[str, Any]] = []
        for ev in self.events:
            raised = ev.level >= 3
            kind = "latch" if ev.kind == "contact" and raised else "stop" if raised else "clear"
            marks.append(
                {
                    "t_s": ev.t_s - t0,
                    "index": self.index_at(ev.t_s),
                    "kind": kind,
                    "key": ev.kind,
                    "text": ev.reason,
                }
            )
        stopped = False
        for t, command in self._commands:
            if command.stop and not stopped:
                marks.append(
                    {
                        "t_s": t - t0,
                        "index": self.index_at(t),
                        "kind": "stop",
                        "key": "command",
                        "text": f"stop command: {command.reason}",
                    }
                )
            stopped = command.stop
        marks.sort(key=lambda m: m["t_s"])
        return {
            "file": self.path.name,
            "frames": len(self.frames),
            "duration_s": self.times_s[-1] - t0,
            "times_s": [t - t0 for t in self.times_s],
            "marks": marks,
        }

    def index_at(self, t_s: float) -> int:
        """The last frame captured at or before ``t_s`` (the first if none)."""
        return max(0, bisect.bisect_right(self.times_s, t_s) - 1)

    def view(self, index: int | None = None) -> FrameView | None:
        k = min(max(0 if index is None else int(index), 0), len(self.frames) - 1)
        primary = self.frames[k]
        seq = int(primary.seq)
        frames = [primary]
        for cid in self.camera_ids[1:]:
            other = self._by_seq[cid].get(seq)
            if other is not None:
                frames.append(other)
        results = [self._results.get((f.camera_id, seq)) for f in frames]
        t = float(primary.timestamp)
        fused: Any = results[0]
        if self._fused:
            j = bisect.bisect_left(self._fused_t, t - 1e-6)
            if j < len(self._fused) and abs(self._fused_t[j] - t) < 1e-3:
                fused = self._fused[j]
        state = None
        if self._states:
            j = bisect.bisect_left(self._state_t, t)
            near = [i for i in (j - 1, j) if 0 <= i < len(self._states)]
            state = self._states[min(near, key=lambda i: abs(self._state_t[i] - t))]
        # The command made from this frame: the last one before the next frame's capture.
        t_next = self.times_s[k + 1] if k + 1 < len(self.times_s) else math.inf
        j = bisect.bisect_left(self._command_t, t_next) - 1
        command = self._commands[j][1] if j >= 0 and self._command_t[j] >= t else None
        if command is None and j >= 0:
            command = self._commands[j][1]
        return FrameView(
            seq=seq,
            t_s=t,
            frames=frames,
            results=results,
            fused=fused,
            state=state,
            command=command,
            extra={"index": k},
        )

    def status(self, index: int | None = None) -> dict[str, Any]:
        view = self.view(index)
        assert view is not None
        k = int(view.extra["index"])
        t = view.t_s
        in_force = {}
        for ev in self.events:  # the faults in force at the frame: raised and not cleared
            if ev.t_s > t:
                break
            if ev.level >= 3:
                in_force[ev.kind] = ev.reason
            else:
                in_force.pop(ev.kind, None)
        command = view.command
        return _jsonable(
            {
                "mode": "review",
                "t_s": t - self.times_s[0],
                "index": k,
                "frames": len(self.frames),
                "stop_reason": "; ".join(in_force.values()) or None,
                "speed_fraction": None if command is None else command.speed_fraction,
                "command_reason": None if command is None else command.reason,
                "numbers": {} if command is None else dict(command.numbers),
                "latched": "contact" in in_force,
                "latch_reason": in_force.get("contact", ""),
                "fps": _fps(self.times_s, k),
                "events": [
                    {
                        "t_s": e.t_s,
                        "kind": e.kind,
                        "text": e.reason,
                        "level": "warning" if e.level >= 3 else "info",
                    }
                    for e in self.events
                    if e.t_s <= t
                ][-100:],
                "wall_s": time.time(),
            }
        )


def _fps(times_s: Sequence[float], k: int) -> float:
    lo = max(0, k - 20)
    if k - lo < 1:
        return 0.0
    span = times_s[k] - times_s[lo]
    return (k - lo) / span if span > 0 else 0.0

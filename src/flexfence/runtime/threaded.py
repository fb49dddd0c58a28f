"""The fence on threads, in real time (Thesis 4.1: one thread per task).

:class:`Runtime` runs the stages of a :class:`~flexfence.runtime.fence.Fence` on
threads of their own:

* **camera** -- blocks on the frame source (its own period), hands every frame to
  the exchange as ``frame``;
* **perception** -- woken by each ``frame`` publication (a latest-only mailbox: if
  it falls behind, older frames are skipped and counted), publishes ``result``;
* **planner** -- woken by each ``result``; its command goes to the robot link at once;
* **link** -- the :class:`~flexfence.runtime.control_loop.ControlLoop`: polls the
  controller every robot cycle and forwards each command the moment it arrives;
  its cycle runs the frame watchdog;
* **recorder** (optional) -- writes every product it is subscribed to; a write that
  fails (a full disk) is the fault ``recorder``: the robot stops, the recording ends
  there and :attr:`Runtime.record_failed` is set.

No stage sleeps on a timer waiting for another's output: each waits on its
input's arrival. By default (``threads="pipeline"``) perception and planner run
on the camera's thread, right after each frame's publication: the same event
chain without two thread hand-overs. Each stage can be stopped and started on its own (as the
thesis GUI allowed, 4.2); stopping camera, perception or planner is a
protective stop until it runs again. :meth:`Runtime.stop` stops the robot
first, then every stage.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, Literal, Protocol, TypeVar

from flexfence.errors import DeviceError
from flexfence.frames import Frame
from flexfence.planning.command import Command
from flexfence.robot.state import RobotState
from flexfence.runtime.exchange import Entry
from flexfence.runtime.fence import Fence
from flexfence.runtime.priority import request_realtime
from flexfence.runtime.stages import FramePacket, ResultPacket
from flexfence.runtime.watchdog import FaultEvent
from flexfence.sensors.base import FrameSource

log = logging.getLogger(__name__)

T = TypeVar("T")

SWITCH_INTERVAL_S = 0.0005
"""Python's thread switch interval while the runtime runs (the default is 5 ms)."""

SHUTDOWN = "shutdown"
"""Fault key of the stop :meth:`Runtime.stop` sends before it stops the stages."""

STAGES = ("link", "camera", "perception", "planner", "recorder")
"""Stage names in start order (stopping goes the other way, the link last)."""

RECORDER_DRAIN_S = 10.0
"""Longest wait, at :meth:`Runtime.stop`, for the recorder to write what is queued, s."""

REACTION_THREADS = ("link", "camera", "perception", "planner")
"""Stage threads on the reaction path: run under real-time scheduling where permitted
(``RuntimeSettings.realtime_priority``); the recorder is not."""


class Mailbox(Generic[T]):
    """A latest-only slot between two stages: ``put`` replaces, ``take`` waits for one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: T | None = None
        self._closed = False
        self.skipped = 0

    def put(self, item: T) -> None:
        with self._cond:
            if self._item is not None:
                self.skipped += 1
            self._item = item
            self._cond.notify_all()

    def take(self) -> T | None:
        """The next item, or None once :meth:`close` was called."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self._closed)
            if self._closed:
                return None
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def reopen(self) -> None:
        with self._cond:
            self._closed = False
            self._item = None


class RecorderLike(Protocol):
    """What the recorder stage needs (:class:`~flexfence.sensors.mcap_recording.McapRecorder`
    fits); ``write_truth`` is used when the recorder has it and the cell publishes truth."""

    def write_frame(self, frame: Frame) -> None: ...
    def write_result(self, result: Any) -> None: ...
    def write_robot_state(self, state: RobotState) -> None: ...
    def write_command(self, command: Command, t_s: float | None = None) -> None: ...
    def write_event(self, t_s: float, kind: str, reason: str, level: Any = "info") -> None: ...
    def close(self) -> None: ...


RECORDED = ("frame", "result", "robot_state", "command", "event", "truth")
"""Exchange products the recorder stage writes."""


class _Worker:
    """One stage thread."""

    def __init__(
        self,
        name: str,
        body: Callable[[threading.Event], None],
        on_death: Callable[[str, BaseException], None],
    ) -> None:
        self.name = name
        self.body = body
        self.on_death = on_death
        self.stop_event = threading.Event()
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.realtime_priority: int | None = None  # asked for by the runtime
        self.realtime_granted: int | None = None  # what the system granted this thread
        self.ran = False  # started at least once

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        self.stop_event = threading.Event()
        self.error = None
        self.ran = True
        self.thread = threading.Thread(target=self._run, name=f"flexfence-{self.name}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            if self.realtime_priority is not None:
                self.realtime_granted = request_realtime(self.realtime_priority)
            self.body(self.stop_event)
        except BaseException as exc:  # a dead stage is a protective stop
            self.error = exc
            log.exception("%s thread died", self.name)
            self.on_death(self.name, exc)

    def join(self, timeout_s: float) -> None:
        if self.thread is not None:
            self.thread.join(timeout_s)
            if self.thread.is_alive():
                log.error("%s thread did not end within %.1f s", self.name, timeout_s)
        self.thread = None


class Runtime:
    """The fence running on threads (module docstring).

    Parameters
    ----------
    fence: the wired stages (built with the same clock the source stamps frames with).
    source: the camera; connected by :meth:`start` if it is not yet.
    recorder: optional writer of every product.
    read_timeout_s: longest block on the camera before the thread re-checks its stop.
    threads: ``"stages"`` -- camera, perception and planner each on a thread of its own,
        woken by its input's publication; ``"pipeline"`` (default) -- perception and the
        planner run on the camera's thread, right after the frame's publication, which
        saves two thread hand-overs per frame (docs/runtime.md has the measured
        difference). Either way each stage can be stopped and started on its own.
    """

    def __init__(
        self,
        fence: Fence,
        source: FrameSource,
        *,
        recorder: RecorderLike | None = None,
        read_timeout_s: float = 0.5,
        threads: Literal["pipeline", "stages"] = "pipeline",
    ) -> None:
        if threads not in ("pipeline", "stages"):
            raise ValueError(f"threads must be 'pipeline' or 'stages', got {threads!r}")
        self.threads = threads
        self._inline_on = {"perception": False, "planner": False}
        self.fence = fence
        self.source = source
        self.recorder = recorder
        self.read_timeout_s = read_timeout_s
        self._frames: Mailbox[FramePacket] = Mailbox()
        self._results: Mailbox[ResultPacket] = Mailbox()
        self._records: list[Entry[Any]] = []
        self._record_cond = threading.Condition()
        ex = fence.exchange
        if threads == "stages":
            ex.subscribe("frame", lambda e: self._frames.put(e.value))
            ex.subscribe("result", lambda e: self._results.put(e.value))
        if recorder is not None:
            for name in RECORDED:
                ex.subscribe(name, self._queue_record)
        self._workers = {
            "link": _Worker("link", self._link_body, self._died),
            "camera": _Worker("camera", self._camera_body, self._died),
            "perception": _Worker("perception", self._perception_body, self._died),
            "planner": _Worker("planner", self._planner_body, self._died),
            "recorder": _Worker("recorder", self._recorder_body, self._died),
        }
        for name in REACTION_THREADS:
            self._workers[name].realtime_priority = fence.settings.realtime_priority
        self.started = False
        self._shutting_down = False
        self._switch_interval_s = sys.getswitchinterval()
        self.record_errors = 0
        self.record_error: str | None = None
        self.record_failed = threading.Event()
        """Set when a write of the recorder failed (:attr:`record_error` says why)."""

    def _died(self, name: str, exc: BaseException) -> None:
        self.fence.supervisor.raise_fault(
            f"stopped:{name}",
            f"{name} stage died: {type(exc).__name__}: {exc}",
            self.fence.clock.now(),
        )

    # ------------------------------------------------------------------ control

    def start(self, first_state_timeout_s: float = 2.0) -> None:
        """Start every stage: the link first, so a stop can always go out, and the camera
        once the link has read the robot (or ``first_state_timeout_s`` wall seconds passed:
        then the frames meet no robot state and the planner stops the robot)."""
        # Hand the GIL over within 0.5 ms instead of 5 ms: a woken stage should not wait
        # behind a busy one (restored by stop()).
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        first = threading.Event()
        unsubscribe = self.fence.exchange.subscribe("robot_state", lambda entry: first.set())
        self.start_stage("link")
        first.wait(first_state_timeout_s)
        unsubscribe()
        if not self.source.is_connected:
            self.source.connect()
        self.fence.started_s = self.fence.clock.now()
        for name in STAGES[1:]:
            if name == "recorder" and self.recorder is None:
                continue
            self.start_stage(name)
        self.started = True

    def _inline(self, name: str) -> bool:
        return self.threads == "pipeline" and name in self._inline_on

    def start_stage(self, name: str) -> None:
        """Start one stage; its 'stage stopped' stop clears."""
        if self._inline(name):
            self._inline_on[name] = True
            self.fence.stage_started(name)
            return
        worker = self._worker(name)
        if name == "perception":
            self._frames.reopen()
        elif name == "planner":
            self._results.reopen()
        worker.start()
        self.fence.stage_started(name)

    def stop_stage(self, name: str, timeout_s: float = 2.0) -> None:
        """Stop one stage. Camera, perception or planner stopped is a protective stop."""
        worker = self._worker(name)
        if not self._shutting_down:
            self.fence.stage_stopped(name)
        if self._inline(name):
            self._inline_on[name] = False
            return
        worker.stop_event.set()
        if name == "perception":
            self._frames.close()
        elif name == "planner":
            self._results.close()
        elif name == "link":
            self.fence.link.loop.wake()
        elif name == "recorder":
            with self._record_cond:
                self._record_cond.notify_all()
        worker.join(timeout_s)

    @property
    def realtime_priority(self) -> int | None:
        """The real-time priority every started reaction thread got, or None (not asked
        for, or refused by the system for at least one of them)."""
        started = [w for n, w in self._workers.items() if n in REACTION_THREADS and w.ran]
        granted = {w.realtime_granted for w in started}
        if not started or len(granted) != 1:
            return None
        return granted.pop()

    def stage_running(self, name: str) -> bool:
        if self._inline(name):
            return self._inline_on[name]
        return self._worker(name).running

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the robot first (a stop acknowledged by the controller, if the link is
        up, and the robot standing, each waited for at most ``timeout_s``), then camera,
        perception, planner, recorder and the link."""
        if not self.started:
            return
        self._shutting_down = True
        loop = self.fence.link.loop
        done = threading.Event()
        unsubscribe = self.fence.exchange.subscribe("ack", lambda entry: done.set())
        # A fault, not just one stop: every command made after this is a stop too.
        self.fence.supervisor.raise_fault(
            SHUTDOWN, "runtime stopping", self.fence.clock.now(), level=logging.INFO
        )
        if self.stage_running("link") and loop.link_up and not loop.holding_stop:
            done.wait(timeout_s)
        unsubscribe()
        # Then let it come to a stand (the controller brakes on path), within timeout_s.
        standing = threading.Event()

        def stands(entry: Entry[Any]) -> None:
            if entry.value.stopped and not entry.value.moving:
                standing.set()

        unsubscribe = self.fence.exchange.subscribe("robot_state", stands)
        if self.stage_running("link") and loop.link_up:
            standing.wait(timeout_s)
        unsubscribe()
        for name in ("camera", "perception", "planner", "recorder", "link"):
            if self.stage_running(name):
                # The robot stands by now: the recorder may take longer to write what is
                # queued, so the recording ends with the run's last products.
                self.stop_stage(
                    name, max(timeout_s, RECORDER_DRAIN_S) if name == "recorder" else timeout_s
                )
        if self.recorder is not None:
            self.recorder.close()
        self.source.disconnect()
        self.started = False
        self._shutting_down = False
        self.fence.supervisor.clear(SHUTDOWN, self.fence.clock.now())
        sys.setswitchinterval(self._switch_interval_s)

    def _worker(self, name: str) -> _Worker:
        if name not in self._workers:
            raise ValueError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}")
        return self._workers[name]

    # ------------------------------------------------------------------ thread bodies

    def _link_body(self, stop: threading.Event) -> None:
        self.fence.link.loop.run(stop)

    def _camera_body(self, stop: threading.Event) -> None:
        fence = self.fence
        while not stop.is_set():
            try:
                frame = self.source.read(self.read_timeout_s)
            except DeviceError as exc:
                fence.supervisor.raise_fault("camera", f"camera: {exc}", fence.clock.now())
                stop.wait(fence.ctx.frame_period_s)  # retry the device at its own pace
                continue
            if stop.is_set():
                break
            # From here until the frame's command is handed over the link's state read
            # waits (ControlLoop.hold_polls): it would compete for the core and the
            # connection with the frame's reaction.
            loop = fence.link.loop
            reacting = self._reacting()
            if reacting:
                loop.hold_polls()
            try:
                now = fence.clock.now()
                fence.supervisor.clear("camera", now)
                packet = fence.camera.accept(frame, now)
                if self.threads == "pipeline" and self._inline_on["perception"]:
                    result = fence.perceive(packet)
                    if result is not None and self._inline_on["planner"]:
                        fence.plan(result)
            finally:
                if self.threads == "pipeline" and reacting:
                    loop.release_polls()
            if self.threads == "pipeline":
                fence.check_camera_pose(frame)  # after the command: off the reaction's path

    def _reacting(self) -> bool:
        """Perception and planner both run: a frame will become a command."""
        return self.stage_running("perception") and self.stage_running("planner")

    def _perception_body(self, stop: threading.Event) -> None:
        while not stop.is_set():
            packet = self._frames.take()
            if packet is None:
                break
            out = self.fence.perceive(packet)
            if out is None or out.result is None:
                # No command comes of this frame (perception raised, or the robot link's
                # fault kept it from being perceived).
                self.fence.link.loop.release_polls()
            self.fence.check_camera_pose(packet.frame)

    def _planner_body(self, stop: threading.Event) -> None:
        while not stop.is_set():
            packet = self._results.take()
            if packet is None:
                break
            try:
                self.fence.plan(packet)
            finally:
                self.fence.link.loop.release_polls()

    def _queue_record(self, entry: Entry[Any]) -> None:
        with self._record_cond:
            self._records.append(entry)
            self._record_cond.notify_all()

    def _recorder_body(self, stop: threading.Event) -> None:
        recorder = self.recorder
        assert recorder is not None

        def event(e: Entry[Any]) -> None:
            ev: FaultEvent = e.value
            if ev.raised:
                recorder.write_event(ev.t_s, ev.key, f"protective stop: {ev.reason}", "warning")
            else:
                recorder.write_event(ev.t_s, ev.key, f"cleared: {ev.reason}", "info")

        def truth(e: Entry[Any]) -> None:
            write_truth = getattr(recorder, "write_truth", None)
            if write_truth is not None:
                write_truth(e.value)

        writers: dict[str, Callable[[Entry[Any]], None]] = {
            "frame": lambda e: recorder.write_frame(e.value.frame),
            "result": lambda e: recorder.write_result(e.value.result),
            "robot_state": lambda e: recorder.write_robot_state(e.value),
            "command": lambda e: recorder.write_command(e.value.command, e.t_s),
            "event": event,
            "truth": truth,
        }
        stopping_since = 0.0
        while True:
            with self._record_cond:
                self._record_cond.wait_for(lambda: bool(self._records) or stop.is_set())
                batch, self._records = self._records, []
            if not batch and stop.is_set():
                break  # stopped with nothing left: what came while the last batch was
                # written is written too, so the recording ends with the run's last products
            for k, entry in enumerate(batch):
                if stop.is_set():
                    stopping_since = stopping_since or time.monotonic()
                    if time.monotonic() - stopping_since > RECORDER_DRAIN_S / 2:
                        # Far behind: the run must end; the file is finished with what it has.
                        log.warning(
                            "recorder left %d products unwritten at the stop", len(batch) - k
                        )
                        return
                if self.record_failed.is_set():
                    break  # the recording ended at its failure: nothing more is written
                try:
                    writers[entry.name](entry)
                except Exception as exc:
                    # A recording asked for and not kept is a fault, not a note in a log:
                    # the robot stops with the reason and the run can end with it.
                    self.record_errors += 1
                    self.record_error = f"recording failed writing {entry.name}: {exc}"
                    log.error("%s", self.record_error)
                    self.fence.supervisor.raise_fault(
                        "recorder", self.record_error, self.fence.clock.now()
                    )
                    self.record_failed.set()

    @property
    def frames_skipped(self) -> int:
        """Frames perception never saw because it was still busy with an older one."""
        return self._frames.skipped

"""The stages wired together, without threads: shared by the real-time and lock-step runs.

:class:`Fence` builds the exchange, supervisor, timing and the four stages
around one controller link, one perception and one planner, and connects them:

* a new fault stops the robot at once (the supervisor's event submits a stop to
  the link) and is published as an ``event``;
* the link's cycle runs the frame watchdog and re-sends the stop while a fault
  is in force;
* the data files are checked against the camera at start: a missing or
  mismatched background (or calibration, when perception needs one) is a fault
  that keeps the robot stopped, and perception does not run without them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from flexfence.clock import Clock
from flexfence.errors import DataFileError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import CalibrationRecord
from flexfence.perception.background import Background
from flexfence.perception.camera_pose import CameraPoseMonitor
from flexfence.runtime.control_loop import RobotLink
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.settings import RuntimeSettings
from flexfence.runtime.stages import (
    CameraStage,
    FramePacket,
    LinkCommand,
    PerceptionLike,
    PerceptionStage,
    PlannerLike,
    PlannerStage,
    ResultPacket,
    RobotLinkStage,
    StageContext,
)
from flexfence.runtime.timing import Timing
from flexfence.runtime.watchdog import FaultEvent, Supervisor

log = logging.getLogger(__name__)


def check_data_files(
    camera: CameraModel,
    background: Background | None,
    calibration: CalibrationRecord | None,
    *,
    calibration_required: bool,
    calibration_tolerance_m: float | None = None,
) -> dict[str, str]:
    """Problems with the data files for ``camera``: ``{"background": reason, ...}``.

    ``calibration_tolerance_m``: a calibration whose predicted work-space error is above it
    is refused with the figure (``CalibrationRecord.check_tolerance``; the perception's
    robot-pixel tolerance assumes it, ``perception.calibration_error_m``).
    """
    problems: dict[str, str] = {}
    if background is None:
        problems["background"] = "no background: acquire one (flexfence run does at start)"
    else:
        try:
            background.check_camera(camera)
        except DataFileError as exc:
            problems["background"] = f"background refused: {exc}"
    if calibration is None:
        if calibration_required:
            problems["calibration"] = "no calibration: run flexfence calibrate"
    else:
        try:
            calibration.check_camera(camera)
        except DataFileError as exc:
            problems["calibration"] = f"calibration refused: {exc}"
        else:
            if calibration_tolerance_m is not None:
                too_poor = calibration.check_tolerance(calibration_tolerance_m)
                if too_poor is not None:
                    problems["calibration"] = too_poor
    return problems


def check_cameras_data_files(
    cameras: Sequence[CameraModel],
    backgrounds: Sequence[Background | None],
    calibrations: Sequence[CalibrationRecord | None],
    *,
    calibration_required: bool,
    calibration_tolerance_m: float | None = None,
) -> dict[str, str]:
    """:func:`check_data_files` for every camera perception uses, the first first: its
    keys bare (``background``), the others' with the camera id (``background:cam1``). A
    camera beyond the files given has none."""
    problems: dict[str, str] = {}
    for j, camera in enumerate(cameras):
        found = check_data_files(
            camera,
            backgrounds[j] if j < len(backgrounds) else None,
            calibrations[j] if j < len(calibrations) else None,
            calibration_required=calibration_required,
            calibration_tolerance_m=calibration_tolerance_m,
        )
        suffix = "" if j == 0 else f":{camera.camera_id}"
        problems.update({f"{key}{suffix}": why for key, why in found.items()})
    return problems


class Fence:
    """Exchange, supervisor, timing and the stages of one camera and one robot.

    Parameters
    ----------
    camera: the camera model frames come from (data files are checked against it).
    client: the controller link (TCP client or in-process link).
    perception: the perception pipeline; None when it cannot be built (then a
        data-file problem must be given, and the robot stays stopped).
    planner: the planner.
    clock: the clock every stage reads.
    frame_period_s, max_frame_age_s, link_period_s, stop_reaction_s: from the cell config.
    settings: the runtime's deadlines and limits.
    problems: data-file problems found before building perception (``check_data_files``).
    """

    def __init__(
        self,
        *,
        camera: CameraModel,
        client: RobotLink,
        perception: PerceptionLike | None,
        planner: PlannerLike,
        clock: Clock,
        frame_period_s: float,
        max_frame_age_s: float,
        link_period_s: float,
        stop_reaction_s: float,
        settings: RuntimeSettings | None = None,
        problems: dict[str, str] | None = None,
        exchange: Exchange | None = None,
        pose_monitors: Sequence[CameraPoseMonitor] = (),
    ) -> None:
        self.camera_model = camera
        self.pose_monitors = {m.camera_id: m for m in pose_monitors}
        self.clock = clock
        self.settings = settings if settings is not None else RuntimeSettings()
        self.exchange = exchange if exchange is not None else Exchange()
        self.supervisor = Supervisor(on_event=self._on_event)
        self.timing = Timing(stop_reaction_s)
        self.ctx = StageContext(
            self.exchange,
            self.supervisor,
            self.timing,
            clock,
            self.settings,
            frame_period_s,
            max_frame_age_s,
        )
        self.link = RobotLinkStage(self.ctx, client, link_period_s)
        self.camera = CameraStage(self.ctx)
        self.planner_impl = planner
        self.planner = PlannerStage(self.ctx, planner, self.link.submit)
        self.perception: PerceptionStage | None = None
        if perception is not None:
            self.perception = PerceptionStage(
                self.ctx, perception, self.link.state_for, self.link.check_frame_state
            )
        now = clock.now()
        for key, reason in (problems or {}).items():
            self.supervisor.raise_fault(key, reason, now)
        if perception is None and not problems:
            self.supervisor.raise_fault("perception", "no perception pipeline", now)
        self.started_s = now
        self.watch_frames = True
        self.link.cycle_hooks.append(self._watch)
        # Last: its fault's stop goes to the link built above.
        self.link.check_connected()

    # ------------------------------------------------------------------ wiring

    def _on_event(self, event: FaultEvent) -> None:
        self.exchange.publish("event", event, event.t_s)
        # A fault raised while the link itself is being built (a controller not reachable
        # at start) finds no link yet: its first cycle sends the stop (_watch).
        link: RobotLinkStage | None = getattr(self, "link", None)
        if event.raised and link is not None:
            link.stop_now(self.supervisor.stop_reason() or event.reason)

    def _watch(self, now_s: float) -> None:
        if self.watch_frames:
            self.camera.check_deadline(now_s, self.started_s)
        reason = self.supervisor.stop_reason()
        if reason is not None and not self.link.loop.holding_stop:
            self.link.stop_now(reason)

    # ------------------------------------------------------------------ one frame

    def perceive(self, packet: FramePacket) -> ResultPacket | None:
        """Perception of one frame (None: not running, or it raised)."""
        if self.perception is None:
            return None
        return self.perception.handle(packet)

    def plan(self, packet: ResultPacket) -> LinkCommand | None:
        return self.planner.handle(packet)

    def check_camera_pose(self, frame: Frame) -> None:
        """Has a camera of this capture moved (:mod:`flexfence.perception.camera_pose`)?
        A fault while it has. Run after the frame's command went out: a slow check that
        is not on the reaction's path (its stop is the supervisor's, at once)."""
        if not self.pose_monitors:
            return
        reasons = []
        for f in (frame, *frame.companions):
            monitor = self.pose_monitors.get(f.camera_id)
            reason = None if monitor is None else monitor.check(f)
            if reason is not None:
                reasons.append(reason)
        self.supervisor.set("camera-pose", "; ".join(reasons) or None, self.clock.now())

    # ------------------------------------------------------------------ stages on and off

    def stage_stopped(self, name: str) -> None:
        """Camera, perception or planner switched off: a protective stop until it runs again."""
        if name in ("camera", "perception", "planner"):
            self.supervisor.raise_fault(
                f"stopped:{name}", f"{name} stage stopped", self.clock.now()
            )
        if name == "camera":
            self.watch_frames = False

    def stage_started(self, name: str) -> None:
        now = self.clock.now()
        if name == "camera" and not self.watch_frames:
            self.watch_frames = True
            self.camera.last_available_s = now  # the next frame is due a period from now
        self.supervisor.clear(f"stopped:{name}", now)

    # ------------------------------------------------------------------ operator

    def reset_contact(self) -> bool:
        """Operator reset after a contact (Thesis 4.4.3): True if the planner accepted it."""
        result = None if self.perception is None else self.perception.last_result
        return self.planner_impl.reset_contact(result)

    def status(self) -> dict[str, Any]:
        """A small status dictionary for the live line and the summary."""
        command = self.planner.last_command
        return {
            "stop_reason": self.supervisor.stop_reason(),
            "speed_fraction": None if command is None else command.speed_fraction,
            "command_reason": None if command is None else command.reason,
            "fps": self.timing.fps.rate_hz(),
            "link_up": self.link.loop.link_up,
        }

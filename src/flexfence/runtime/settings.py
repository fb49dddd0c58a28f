"""Settings of the runtime's stages and watchdogs, and the lock-step timing model."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class RuntimeSettings(BaseModel):
    """Deadlines, limits and the modelled processing latency of a lock-step run (SI units).

    The frame-age limit and the robot's cycle come from the cell config
    (``perception.max_frame_age_s``, ``robot.loop_period_ms``); these are the
    runtime's own. The camera's timing (latency, jitter, drops) is the camera's
    (``cameras.timing``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    history_s: float = Field(
        2.0, gt=0.0, description="Robot states kept for capture-time lookup (thesis 4.5)."
    )
    state_max_gap_s: float = Field(
        0.1,
        gt=0.0,
        description="Largest gap between two robot readings a capture time may fall into; "
        "a capture after the newest reading takes it if it is at most this old.",
    )
    frame_deadline_periods: float = Field(
        3.0,
        gt=1.0,
        description="No new frame for this many camera periods is a protective stop "
        "(3 periods at 10 fps = the 0.3 s frame-age limit of the cell config).",
    )
    perception_deadline_periods: float = Field(
        2.0, gt=0.0, description="Perception slower than this many camera periods: stop."
    )
    planner_deadline_s: float = Field(0.05, gt=0.0, description="Planner slower than this: stop.")
    max_invalid_fraction: float = Field(
        0.3,
        gt=0.0,
        le=1.0,
        description="A frame with more invalid (NaN) pixels than this is unusable: stop.",
    )
    realtime_priority: int | None = Field(
        10,
        ge=1,
        le=99,
        description="Real-time runs: the SCHED_FIFO priority of the reaction path's threads "
        "(camera, perception, planner, link) and of the simulated controller's, where the "
        "system permits it; None keeps ordinary scheduling (docs/runtime.md, Scheduling).",
    )
    processing_latency_s: float = Field(
        0.0,
        ge=0.0,
        description="Lock-step model: frame available to command sent (perception + planner).",
    )

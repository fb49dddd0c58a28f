"""Clocks: everything that waits or timestamps takes one (ARCHITECTURE.md, Time).

The real-time runtime uses :class:`WallClock`; the simulation and the scenario
runner step a :class:`SimClock` in lock-step so runs are deterministic.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A source of time in seconds."""

    def now(self) -> float:
        """Current time in seconds."""
        ...

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds of this clock's time."""
        ...


class WallClock:
    """Monotonic wall time (``time.monotonic``)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, duration_s: float) -> None:
        if duration_s > 0:
            time.sleep(duration_s)


class SimClock:
    """Simulated time, advanced explicitly; ``sleep`` advances it at once.

    >>> clock = SimClock(start_s=1.0)
    >>> clock.advance(0.5)
    >>> clock.now()
    1.5
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def now(self) -> float:
        return self._now_s

    def advance(self, duration_s: float) -> None:
        if duration_s < 0:
            raise ValueError(f"a clock cannot go backwards (advance by {duration_s} s)")
        self._now_s += float(duration_s)

    def sleep(self, duration_s: float) -> None:
        self.advance(max(0.0, duration_s))

"""Watchdogs: every fault is a protective stop with its reason (ARCHITECTURE.md, Failing safe).

The :class:`Supervisor` holds the faults in force, each under a key (``frame``,
``stage:perception``, ``link``, ``background``, ...). While any is in force every
command the planner makes is replaced by a stop carrying the reasons, and the
robot link's own cycle sends that stop even when no frame comes at all. A fault
clears itself when its cause is gone (the stage that raised runs cleanly again,
the link is back, a fresh frame arrives). A seen contact is not a fault here: the
planner's contact latch (:mod:`flexfence.planning.latch`) owns it.

A fault is news twice: when it comes and when it goes. Only then is it logged,
counted (:attr:`Supervisor.onsets`, :attr:`Supervisor.clearances`, by key) and
published to the exchange as an ``event``; a fault in force whose reason text
changes (the frame-age reason names the frame) only has its reason updated. Log
lines are limited to one a second per key (a fault that comes and goes faster is
still counted; the next line says how many lines were left out).

>>> sup = Supervisor()
>>> sup.raise_fault("link", "robot link lost", t_s=1.0)
True
>>> sup.stop_reason()
'robot link lost'
>>> sup.clear("link", t_s=2.0)
True
>>> sup.stop_reason() is None
True
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

LOG_INTERVAL_S = 1.0
"""Least wall time between two log lines of the same fault key."""


@dataclass(frozen=True)
class Fault:
    """A fault in force: key, reason in words, since when (s)."""

    key: str
    reason: str
    since_s: float


@dataclass(frozen=True)
class FaultEvent:
    """A fault raised (``raised`` True) or cleared, as published under ``event``."""

    key: str
    reason: str
    t_s: float
    raised: bool


class Supervisor:
    """Faults in force (module docstring). Thread-safe.

    Parameters
    ----------
    on_event: called with every :class:`FaultEvent` (the runtime publishes it).
    """

    def __init__(self, on_event: Callable[[FaultEvent], None] | None = None) -> None:
        self._lock = threading.Lock()
        self._faults: dict[str, Fault] = {}
        self.on_event = on_event
        self.stops_raised = 0
        self.history: list[FaultEvent] = []
        #: Onsets and clearances of faults, by key.
        self.onsets: dict[str, int] = {}
        self.clearances: dict[str, int] = {}
        # Per key: wall time of its last log line, lines left out since.
        self._logged: dict[str, tuple[float, int]] = {}

    def _log(self, key: str, level: int, message: str, *args: object) -> None:
        """Log one onset or clearance line of ``key``, at most one a second per key."""
        now = time.monotonic()
        with self._lock:
            last, skipped = self._logged.get(key, (-float("inf"), 0))
            if now - last < LOG_INTERVAL_S:
                self._logged[key] = (last, skipped + 1)
                return
            self._logged[key] = (now, 0)
        if skipped:
            message += " (%d lines of this fault left out in the last second)"
            args = (*args, skipped)
        log.log(level, message, *args)

    def raise_fault(
        self,
        key: str,
        reason: str,
        t_s: float,
        *,
        level: int = logging.WARNING,
    ) -> bool:
        """Put fault ``key`` in force; True if it was not in force (its onset).

        A fault already in force only has its reason updated: no event, no log line, no
        count (the stop it caused is in force). ``level``: the log level of the onset's
        line (an orderly shutdown is not a warning).
        """
        with self._lock:
            old = self._faults.get(key)
            if old is not None:
                if old.reason != reason:
                    self._faults[key] = Fault(key, reason, old.since_s)
                return False
            self._faults[key] = Fault(key, reason, t_s)
            self.stops_raised += 1
            self.onsets[key] = self.onsets.get(key, 0) + 1
            event = FaultEvent(key, reason, t_s, True)
            self.history.append(event)
        self._log(key, level, "protective stop: %s", reason)
        if self.on_event is not None:
            self.on_event(event)
        return True

    def clear(self, key: str, t_s: float) -> bool:
        """Clear fault ``key`` (its cause is gone). Returns True if a fault was cleared."""
        with self._lock:
            fault = self._faults.get(key)
            if fault is None:
                return False
            del self._faults[key]
            self.clearances[key] = self.clearances.get(key, 0) + 1
            event = FaultEvent(key, fault.reason, t_s, False)
            self.history.append(event)
        self._log(
            key,
            logging.INFO,
            "cleared: %s (after %.0f ms)",
            fault.reason,
            (t_s - fault.since_s) * 1e3,
        )
        if self.on_event is not None:
            self.on_event(event)
        return True

    def set(self, key: str, reason: str | None, t_s: float) -> None:
        """Raise ``key`` with ``reason``, or clear it when ``reason`` is None."""
        if reason is None:
            self.clear(key, t_s)
        else:
            self.raise_fault(key, reason, t_s)

    def faults(self) -> list[Fault]:
        with self._lock:
            return sorted(self._faults.values(), key=lambda f: f.since_s)

    def active(self, key: str) -> bool:
        with self._lock:
            return key in self._faults

    def stop_reason(self) -> str | None:
        """All reasons in force joined by '; ' (oldest first), or None: no stop."""
        faults = self.faults()
        return "; ".join(f.reason for f in faults) if faults else None

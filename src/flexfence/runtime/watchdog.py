"""Watchdogs: every fault is a protective stop with its reason (ARCHITECTURE.md, Failing safe).

The :class:`Supervisor` holds the faults in force, each under a key (``frame``,
``stage:perception``, ``link``, ``background``, ...). While any is in force every
command the planner makes is replaced by a stop carrying the reasons, and the
robot link's own cycle sends that stop even when no frame comes at all. A fault
clears itself when its cause is gone (the stage that raised runs cleanly again,
the link is back, a fresh frame arrives). A seen contact is not a fault here: the
planner's contact latch (:mod:`flexfence.planning.latch`) owns it. Raising and
clearing are logged and published to the exchange as ``event`` s.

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
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)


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

    def raise_fault(
        self,
        key: str,
        reason: str,
        t_s: float,
        *,
        level: int = logging.WARNING,
    ) -> bool:
        """Put fault ``key`` in force (or update its reason); True if it was not in force.
        ``level``: the log level of the message (an orderly shutdown is not a warning)."""
        with self._lock:
            old = self._faults.get(key)
            if old is not None and old.reason == reason:
                return False
            self._faults[key] = Fault(key, reason, t_s if old is None else old.since_s)
            new = old is None
            if new:
                self.stops_raised += 1
            event = FaultEvent(key, reason, t_s, True)
            if new:
                self.history.append(event)
        if new:
            log.log(level, "protective stop: %s", reason)
        if self.on_event is not None:
            self.on_event(event)
        return new

    def clear(self, key: str, t_s: float) -> bool:
        """Clear fault ``key`` (its cause is gone). Returns True if a fault was cleared."""
        with self._lock:
            fault = self._faults.get(key)
            if fault is None:
                return False
            del self._faults[key]
            event = FaultEvent(key, fault.reason, t_s, False)
            self.history.append(event)
        log.info("cleared: %s", fault.reason)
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

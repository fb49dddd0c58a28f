"""The runtime's side of the dashboard: a one-slot mailbox that never blocks a stage.

:meth:`Publisher.attach` subscribes to the exchange's ``frame``, ``result``,
``command`` and ``event`` publications (Thesis 4.6). Each callback runs on the
publishing stage's thread and only stores a reference: the latest frame, result
and command overwrite the slot, events go into a bounded log. Nothing is copied,
encoded or waited for there; the dashboard's server reads the slot at the
browser's pace and drops whatever it had no time for.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

EVENT_LOG = 500
"""Events kept for the page's log (the oldest go first)."""


@dataclass(frozen=True)
class Slot:
    """The latest products: ``result`` (a ResultPacket), the ``frame`` (a FramePacket) in
    force when it was published, and ``command`` (a LinkCommand), each None before the
    first; ``seq`` counts results."""

    seq: int
    frame: Any
    result: Any
    command: Any


@dataclass(frozen=True)
class LogEntry:
    """One line of the event log: time (s, the runtime's clock), kind, text, level."""

    t_s: float
    kind: str
    text: str
    level: str


class Publisher:
    """The mailbox between the runtime and the dashboard (module docstring)."""

    def __init__(self) -> None:
        self._frame: Any = None
        self._pair: tuple[Any, Any] = (None, None)
        self._command: Any = None
        self._seq = 0
        self.events: deque[LogEntry] = deque(maxlen=EVENT_LOG)
        self._event_ids = itertools.count(1)
        self._unsubscribe: list[Callable[[], None]] = []

    # -- the runtime's side: one store per publication, on the stage's thread ------------

    def _on_frame(self, entry: Any) -> None:
        self._frame = entry.value

    def _on_result(self, entry: Any) -> None:
        # Paired with the frame in force now: the one perception just handled (the frame
        # is published before its perception, on the same thread or the one before it).
        self._pair = (self._frame, entry.value)
        self._seq += 1  # only this callback writes it (the result's publishing thread)

    def _on_command(self, entry: Any) -> None:
        self._command = entry.value

    def _on_event(self, entry: Any) -> None:
        ev = entry.value
        if ev.raised:
            self.log(ev.t_s, ev.key, f"protective stop: {ev.reason}", "warning")
        else:
            self.log(ev.t_s, ev.key, f"cleared: {ev.reason}", "info")

    def log(self, t_s: float, kind: str, text: str, level: str = "info") -> None:
        """Add a line to the event log (deque append: atomic, never blocks)."""
        self.events.append(LogEntry(float(t_s), kind, text, level))

    def attach(self, exchange: Any) -> Publisher:
        """Subscribe to ``exchange`` (see the module docstring); :meth:`detach` undoes it."""
        for name, callback in (
            ("frame", self._on_frame),
            ("result", self._on_result),
            ("command", self._on_command),
            ("event", self._on_event),
        ):
            self._unsubscribe.append(exchange.subscribe(name, callback))
        return self

    def detach(self) -> None:
        while self._unsubscribe:
            self._unsubscribe.pop()()

    # -- the dashboard's side ------------------------------------------------------------

    @property
    def seq(self) -> int:
        """Results published so far (the slot changed when this grew)."""
        return self._seq

    def slot(self) -> Slot:
        """The latest products (each reference read once: a consistent set of whole values)."""
        seq, (frame, result) = self._seq, self._pair
        return Slot(seq, frame, result, self._command)

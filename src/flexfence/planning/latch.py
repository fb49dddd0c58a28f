"""The contact latch: the one place that decides what a seen contact does (Thesis 4.4.3).

A contact seen while the robot **moves** is a collision: the robot stops and
stays stopped until an operator, having looked at the cell, resets it (Thesis
4.4.3; Machinery Directive 1.2.3: no restart by itself after such a stop).

A person at or touching a **stopped** robot is not a collision: the robot is
already standing. It stays stopped for as long as they are seen touching it or
within the protective separation, and then resumes by itself once the
separation has held for the planner's hysteresis (ISO 10218-2: automatic restart
after a protective stop in collaborative operation, when the cause has gone).

The thesis latched on any contact; ``planning.contact_latch = "any"`` keeps that
behaviour, and the thesis's robot method always does (a person merged with the
robot's region leaves no separation that could end a hold). Which applies is one
setting, and :func:`seen_contact` (:mod:`flexfence.planning.inputs`) is the one
predicate of "a contact is seen", used by the latch and by the operator reset alike.

>>> from flexfence.planning.inputs import PerceptionSnapshot
>>> from flexfence.robot.state import RobotState
>>> latch = ContactLatch("moving")
>>> moving = RobotState(t_s=1.0, q_rad=np.zeros(6), T_base_tcp=np.eye(4), moving=True)
>>> latch.update(PerceptionSnapshot(timestamp=1.0, contact=True), moving, clear=False)
'contact with the moving robot: stopped until an operator reset'
>>> latch.reset(PerceptionSnapshot(timestamp=1.1)), latch.latched
(True, False)
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np

from flexfence.planning.inputs import PerceptionView, seen_contact
from flexfence.robot.state import RobotState

log = logging.getLogger(__name__)

LatchPolicy = Literal["moving", "any"]
"""``moving``: latch a contact with the moving robot, hold at a stopped one (ISO 10218-2);
``any``: latch every contact (Thesis 4.4.3)."""

#: Below this TCP speed (m/s) a robot that reports no joint motion is standing.
_STANDING_M_S = 1e-3


def robot_moving(state: RobotState | None) -> bool:
    """The robot moves at the state's time (no state: assumed moving, the safe answer)."""
    if state is None:
        return True
    return (
        bool(state.moving)
        or state.tcp_speed_m_s > _STANDING_M_S
        or bool(np.any(np.abs(state.qd_rad_s) > 1e-4))
    )


class ContactLatch:
    """State of the contact latch (module docstring); no I/O, no threads.

    Attributes
    ----------
    latched: a contact with the moving robot is latched until :meth:`reset`.
    holding: a person touches (or stands within the protective separation of) the
        stopped robot; the robot stays stopped until they have gone.
    reason: why it latched or holds; "" otherwise.
    refusal: why the last operator reset was refused ("" when it was not).
    """

    def __init__(self, policy: LatchPolicy = "moving") -> None:
        if policy not in ("moving", "any"):
            raise ValueError(f"contact latch policy must be 'moving' or 'any', got {policy!r}")
        self.policy: LatchPolicy = policy
        self.latched = False
        self.holding = False
        self.reason = ""
        self.refusal = ""

    def update(
        self, result: PerceptionView | None, state: RobotState | None, clear: bool
    ) -> str | None:
        """One cycle: the stop reason the latch imposes, or None.

        ``state``: the robot at the frame's capture time. ``clear``: the separation
        of the moving links is at least the protective separation at rest (nobody
        within it); only then does a hold at the stopped robot end.
        """
        contact = result is not None and seen_contact(result)
        if self.latched:
            return self.reason
        if contact:
            assert result is not None
            # The thesis's method cannot tell a person who merged with the robot's region
            # from the robot (Thesis 5.2.4.3), so no separation can end a hold: it latches.
            thesis = result.robot_method == "thesis"
            if self.policy == "any" or thesis or robot_moving(state):
                self.latched = True
                self.holding = False
                what = (
                    "contact with the moving robot"
                    if self.policy == "moving" and not thesis
                    else "contact"
                )
                # No time in the text: a live run's clock is the machine's monotonic one,
                # meaningless to an operator; the log line carries the wall-clock time.
                self.reason = f"{what}: stopped until an operator reset"
                log.warning("%s", self.reason)
                return self.reason
            if not self.holding:
                log.info("person touching the stopped robot: it stays stopped")
            self.holding = True
            self.reason = "person touching the stopped robot: stopped while they are within reach"
            return self.reason
        if self.holding:
            if result is not None and clear:
                log.info("nobody at the robot any more: it may resume")
                self.holding = False
                self.reason = ""
                return None
            self.reason = (
                "person at the stopped robot: stopped until the protective separation holds"
            )
            return self.reason
        return None

    def reset(self, result: PerceptionView | None) -> bool:
        """Operator reset after inspecting the cell (Thesis 4.4.3, Machinery Directive 1.2.3).

        Refused (False, the reason in :attr:`refusal`) without a current result or
        while that result still shows a contact. True when nothing is latched.
        """
        if not self.latched:
            return True
        if result is None:
            self.refusal = "reset refused: no perception result to confirm the cell is clear"
            return False
        if seen_contact(result):
            self.refusal = "reset refused: the contact is still seen"
            return False
        log.info("contact latch reset by the operator")
        self.latched = False
        self.reason = ""
        self.refusal = ""
        return True

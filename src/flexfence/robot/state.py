"""The robot's state as the rest of flexfence sees it (ARCHITECTURE.md, RobotState).

One type for what the controller reports, defined once: the robot link builds it
from a pose read, the runtime keeps a short history of them, and perception and
the planner get the state at a frame's *capture* time from
:func:`state_at` (interpolated between the two polled states around it), never
simply the latest.

>>> import numpy as np
>>> a = RobotState(t_s=0.0, q_rad=np.zeros(6), T_base_tcp=np.eye(4))
>>> b = RobotState(t_s=0.1, q_rad=np.full(6, 0.2), T_base_tcp=np.eye(4))
>>> state = state_at([a, b], 0.05, max_gap_s=0.2)
>>> round(float(state.q_rad[0]), 3), state.t_s
(0.1, 0.05)
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

MoveMode = Literal["PTP", "LINEAR"]
"""How the controller moves to a goal: joint-interpolated (PTP) or on a straight TCP line."""


@dataclass(frozen=True)
class RobotState:
    """One reading of the robot.

    Attributes
    ----------
    t_s: time of the reading on the reader's clock, seconds (the runtime's clock, so it
        compares with a frame's capture time).
    q_rad: joint angles (6,) float64, rad.
    T_base_tcp: TCP pose (4, 4) float64 in the robot base frame, metres.
    tcp_velocity_m_s: TCP linear velocity (3,) float64 in the base frame, m/s
        (zeros when the source reports only a speed).
    qd_rad_s: joint velocities (6,) float64, rad/s (the robot link: by finite
        difference of two reads; zeros when unknown). The planner takes each link's
        own speed from them (ISO/TS 15066 5.5.4.2.3: the speed of every robot part).
    mode: movement mode of the current (or last) motion.
    stopped: a stop is in force (braking, or at rest after a stop).
    moving: any joint is moving.
    error_code: the controller's latched error (0 = none; docs/protocol.md).
    """

    t_s: float
    q_rad: FloatArray
    T_base_tcp: FloatArray
    tcp_velocity_m_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    qd_rad_s: FloatArray = field(default_factory=lambda: np.zeros(6))
    mode: MoveMode = "PTP"
    stopped: bool = False
    moving: bool = False
    error_code: int = 0

    @property
    def tcp_speed_m_s(self) -> float:
        """Magnitude of the TCP velocity, m/s."""
        return float(np.linalg.norm(self.tcp_velocity_m_s))


def state_at(history: Sequence[RobotState], t_s: float, max_gap_s: float) -> RobotState | None:
    """The robot state at time ``t_s``, interpolated from a time-ordered history.

    Joint angles, joint velocities and the TCP velocity are interpolated linearly
    between the two readings around ``t_s``; the TCP position likewise, its rotation
    is taken from the nearer reading (readings are 20 ms apart, thesis 4.5). Flags
    come from the nearer reading, except ``stopped``, which is true if either reading is stopped
    (fail safe). Returns None -- the planner then stops -- when ``t_s`` lies outside
    the history or the readings around it are more than ``max_gap_s`` apart.
    A reading exactly at ``t_s`` is returned as is.
    """
    if not history:
        return None
    times = [s.t_s for s in history]
    i = bisect.bisect_left(times, t_s)
    if i < len(times) and times[i] == t_s:
        return history[i]
    if i == 0 or i == len(times):
        return None
    before, after = history[i - 1], history[i]
    gap = after.t_s - before.t_s
    if gap > max_gap_s:
        return None
    w = (t_s - before.t_s) / gap
    near = before if w < 0.5 else after
    T = near.T_base_tcp.copy()
    T[:3, 3] = (1 - w) * before.T_base_tcp[:3, 3] + w * after.T_base_tcp[:3, 3]
    return replace(
        near,
        t_s=t_s,
        q_rad=(1 - w) * before.q_rad + w * after.q_rad,
        T_base_tcp=T,
        tcp_velocity_m_s=(1 - w) * before.tcp_velocity_m_s + w * after.tcp_velocity_m_s,
        qd_rad_s=(1 - w) * before.qd_rad_s + w * after.qd_rad_s,
        stopped=before.stopped or after.stopped,
    )

"""Speed and separation monitoring, metric (ISO/TS 15066 5.5.4; beyond the thesis, 7.2).

The protective separation distance (ISO/TS 15066 eq. 1, constant speeds)::

    S_p = S_h + S_r + S_s + C + Z_d + Z_r
    S_h = v_h (T_r + T_s)        the person approaching during reaction and stopping
    S_r = v_r T_r                the robot moving towards the person during the reaction
    S_s = min(v_r T_s / 2, D_s)  the robot braking on a linear ramp, at most D_s
    C                            intrusion distance (ISO 13855; thesis eq. 16: 48 mm)
    Z_d, Z_r                     position uncertainty of the person and of the robot

``v_h`` is 1.6 m/s, 2.0 m/s when the separation is below 0.5 m (ISO 13855 K;
thesis eq. 15). ``v_r`` is the robot's speed *towards* the person: the component
of its velocity along the line from its closest point to the person's closest
point (thesis 7.2 asks for the direction). ``T_s`` and ``D_s`` are the bounds of
the controller's braking model (:mod:`flexfence.robot.motion`: every joint ramps
down linearly within ``stop_time_s`` from full speed, the TCP within
``stop_distance_mm``), so the robot's real stop is never longer.

>>> p = SsmParameters(reaction_time_s=0.1, stop_time_s=0.2, stop_distance_max_m=0.5,
...                   intrusion_m=0.048, z_d_m=0.04, z_r_m=0.002)
>>> terms = protective_separation(0.25, p, human_speed_m_s=1.6)
>>> round(terms.s_h_m, 3), round(terms.s_r_m, 4), round(terms.s_s_m, 4), round(terms.total_m, 4)
(0.48, 0.025, 0.025, 0.62)
>>> round(max_robot_speed_m_s(0.62, p, 1.6), 6)
0.25
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SsmParameters:
    """The fixed terms of the protective separation, SI units.

    Attributes
    ----------
    reaction_time_s: T_r, the system's reaction time up to the controller starting to brake.
    stop_time_s: T_s, the braking time bound of the controller (from full speed).
    stop_distance_max_m: D_s, the largest braking distance of the TCP.
    intrusion_m: C, the intrusion distance.
    z_d_m: Z_d, position uncertainty of the person (camera noise).
    z_r_m: Z_r, position uncertainty of the robot (calibration residual + robot accuracy).
    human_speed_m_s: v_h far away (ISO 13855: 1.6 m/s).
    human_speed_near_m_s: v_h below ``near_separation_m`` (ISO 13855: 2.0 m/s).
    near_separation_m: where the near speed starts (0.5 m).
    """

    reaction_time_s: float
    stop_time_s: float
    stop_distance_max_m: float
    intrusion_m: float
    z_d_m: float
    z_r_m: float
    human_speed_m_s: float = 1.6
    human_speed_near_m_s: float = 2.0
    near_separation_m: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "reaction_time_s",
            "stop_time_s",
            "stop_distance_max_m",
            "intrusion_m",
            "z_d_m",
            "z_r_m",
            "human_speed_m_s",
            "human_speed_near_m_s",
            "near_separation_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")

    def human_speed_at(self, separation_m: float) -> float:
        """v_h (m/s) for a separation (m): the near speed below ``near_separation_m``.

        >>> SsmParameters(0.1, 0.2, 0.5, 0.0, 0.0, 0.0).human_speed_at(0.49)
        2.0
        """
        return (
            self.human_speed_near_m_s
            if separation_m < self.near_separation_m
            else (self.human_speed_m_s)
        )


@dataclass(frozen=True)
class SeparationTerms:
    """The terms of S_p for one robot speed, metres (ISO/TS 15066 eq. 1)."""

    s_h_m: float
    s_r_m: float
    s_s_m: float
    c_m: float
    z_d_m: float
    z_r_m: float

    @property
    def total_m(self) -> float:
        """S_p, metres."""
        return self.s_h_m + self.s_r_m + self.s_s_m + self.c_m + self.z_d_m + self.z_r_m


def stopping_distance_m(speed_m_s: float, params: SsmParameters) -> float:
    """S_s (m): braking distance from ``speed_m_s`` on the controller's linear ramp.

    >>> p = SsmParameters(0.1, 0.3, 0.5, 0.0, 0.0, 0.0)
    >>> stopping_distance_m(0.25, p), stopping_distance_m(4.0, p)
    (0.0375, 0.5)
    """
    return min(max(0.0, speed_m_s) * params.stop_time_s / 2.0, params.stop_distance_max_m)


def protective_separation(
    speed_towards_m_s: float, params: SsmParameters, human_speed_m_s: float
) -> SeparationTerms:
    """S_p and its terms (m) for the robot's speed towards the person (m/s, < 0 counts as 0)."""
    v_r = max(0.0, speed_towards_m_s)
    return SeparationTerms(
        s_h_m=human_speed_m_s * (params.reaction_time_s + params.stop_time_s),
        s_r_m=v_r * params.reaction_time_s,
        s_s_m=stopping_distance_m(v_r, params),
        c_m=params.intrusion_m,
        z_d_m=params.z_d_m,
        z_r_m=params.z_r_m,
    )


def protective_separation_m(
    speed_towards_m_s: float, params: SsmParameters, human_speed_m_s: float
) -> float:
    """S_p (m): ``protective_separation(...).total_m``, the same sum without the terms object.

    >>> p = SsmParameters(0.1, 0.2, 0.5, 0.048, 0.04, 0.002)
    >>> protective_separation_m(0.25, p, 1.6) == protective_separation(0.25, p, 1.6).total_m
    True
    """
    v_r = max(0.0, speed_towards_m_s)
    return (
        human_speed_m_s * (params.reaction_time_s + params.stop_time_s)
        + v_r * params.reaction_time_s
        + stopping_distance_m(v_r, params)
        + params.intrusion_m
        + params.z_d_m
        + params.z_r_m
    )


def max_robot_speed_m_s(
    separation_m: float, params: SsmParameters, human_speed_m_s: float
) -> float:
    """The largest speed towards the person (m/s) with S_p <= ``separation_m``.

    S_p grows with the speed (linearly, with a kink where the stopping distance
    reaches its bound), so the answer is found in closed form. Returns a
    negative number when even a robot at rest is too close (then: stop), and
    ``inf`` when no speed is too fast (zero reaction time and the braking
    distance bound reached).

    >>> p = SsmParameters(0.1, 0.2, 0.5, 0.0, 0.0, 0.0)
    >>> round(max_robot_speed_m_s(0.3 + 0.2, p, 1.0), 6)   # K = 0.3, (0.5-0.3)/(0.1+0.1)
    1.0
    """
    base = protective_separation_m(0.0, params, human_speed_m_s)
    room = separation_m - base
    if room < 0:
        return -1.0
    t_r, t_s = params.reaction_time_s, params.stop_time_s
    slope = t_r + t_s / 2.0
    v = room / slope if slope > 0 else math.inf
    if v * t_s / 2.0 <= params.stop_distance_max_m:
        return v
    # Beyond the kink the braking distance is at its bound; only the reaction term grows.
    room -= params.stop_distance_max_m
    return room / t_r if t_r > 0 else math.inf


def speed_towards_m_s(
    velocity_m_s: ArrayLike, robot_point_m: ArrayLike, object_point_m: ArrayLike
) -> float:
    """Signed speed (m/s) along the line from the robot's closest point to the object's.

    Positive: approaching. Points that coincide give the full speed (no direction
    is known, so the worst case).

    >>> speed_towards_m_s([0.3, 0.4, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0])
    0.3
    >>> speed_towards_m_s([0.3, 0.4, 0.0], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0])
    -0.4
    """
    v = np.asarray(velocity_m_s, dtype=np.float64)
    line = np.asarray(object_point_m, dtype=np.float64) - np.asarray(
        robot_point_m, dtype=np.float64
    )
    length = math.sqrt(float(line @ line))
    if length < 1e-9:
        return math.sqrt(float(v @ v))
    return float(v @ line) / length


@dataclass(frozen=True)
class StoppingEnvelope:
    """Where the TCP can still go before it stands (for the dashboard to draw).

    A capsule from ``start_m`` to ``end_m`` (float64 (3,), robot base frame, m)
    with ``radius_m``: the TCP runs on along its current velocity for the reaction
    time and then brakes. ``time_s`` is T_r + T_s, ``distance_m`` the length.
    """

    start_m: FloatArray
    end_m: FloatArray
    radius_m: float
    time_s: float
    distance_m: float


def stopping_envelope(
    tcp_position_m: ArrayLike, tcp_velocity_m_s: ArrayLike, params: SsmParameters
) -> StoppingEnvelope:
    """The stopping envelope of the TCP (3,) m moving at (3,) m/s (ISO/TS 15066 S_r + S_s).

    >>> p = SsmParameters(0.1, 0.3, 0.5, 0.0, 0.0, 0.01)
    >>> env = stopping_envelope([1.0, 0.0, 1.0], [0.25, 0.0, 0.0], p)
    >>> round(env.distance_m, 4), env.end_m.round(4).tolist(), env.radius_m
    (0.0625, [1.0625, 0.0, 1.0], 0.01)
    """
    p = np.asarray(tcp_position_m, dtype=np.float64)
    v = np.asarray(tcp_velocity_m_s, dtype=np.float64)
    speed = math.sqrt(float(v @ v))
    distance = speed * params.reaction_time_s + stopping_distance_m(speed, params)
    end = p + v * (distance / speed) if speed > 0 else p.copy()
    return StoppingEnvelope(
        start_m=p.copy(),
        end_m=end,
        radius_m=params.z_r_m,
        time_s=params.reaction_time_s + (params.stop_time_s if speed > 0 else 0.0),
        distance_m=distance,
    )

"""Pixel speed ramp (Thesis 5.4), ISO/TS 15066 separation, static zones, with worked numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flexfence.planning.speed import pixel_speed_fraction
from flexfence.planning.ssm import (
    SsmParameters,
    max_robot_speed_m_s,
    protective_separation,
    protective_separation_m,
    speed_towards_m_s,
    stopping_distance_m,
    stopping_envelope,
)
from flexfence.planning.zones import zone_speed

# The defaults: thesis 6.3 reaction, motion-core braking bounds, thesis C, 1 % of 4.12 m.
PARAMS = SsmParameters(
    reaction_time_s=0.333,
    stop_time_s=0.3,
    stop_distance_max_m=0.5,
    intrusion_m=0.048,
    z_d_m=0.0412,
    z_r_m=0.001,
)


@pytest.mark.parametrize(
    ("distance_px", "fraction"),
    [
        (100.0, 1.0),
        (15.0, 1.0),
        (14.9, 0.9),
        (14.0, 0.9),
        (12.0, 0.7),
        (10.0, 0.5),
        (7.0, 0.2),
        (5.99, 0.0),
        (5.0, 0.0),
        (1.0, 0.0),
        (0.0, 0.0),
        (math.nan, 1.0),
    ],
)
def test_pixel_ramp(distance_px: float, fraction: float) -> None:
    assert pixel_speed_fraction(distance_px) == pytest.approx(fraction)


def test_pixel_ramp_other_limits_and_bad_limits() -> None:
    assert pixel_speed_fraction(30.0, full_at_px=40.0, zero_at_px=20.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="below"):
        pixel_speed_fraction(3.0, full_at_px=5.0, zero_at_px=5.0)


def test_protective_separation_worked() -> None:
    # S_h = 1.6 (0.333 + 0.3) = 1.0128; S_r = 0.25 * 0.333 = 0.08325 (the thesis's 83.25 mm);
    # S_s = 0.25 * 0.3 / 2 = 0.0375; C + Z_d + Z_r = 0.048 + 0.0412 + 0.001.
    terms = protective_separation(0.25, PARAMS, 1.6)
    assert terms.s_h_m == pytest.approx(1.0128)
    assert terms.s_r_m == pytest.approx(0.08325)
    assert terms.s_s_m == pytest.approx(0.0375)
    assert terms.total_m == pytest.approx(1.22375)


def test_protective_separation_reproduces_thesis_6_3() -> None:
    # Thesis eq. 16 plus the robot's 250 mm/s: 1600 mm/s * 333 ms + 48 mm + 83.25 mm = 664.05 mm.
    thesis = SsmParameters(0.333, 0.0, 0.0, 0.048, 0.0, 0.0)
    assert protective_separation(0.25, thesis, 1.6).total_m == pytest.approx(0.66405)


@given(
    st.floats(-1.0, 5.0),
    st.floats(0.0, 2.5),
    st.floats(0.0, 0.5),
    st.floats(0.0, 0.5),
    st.floats(0.0, 1.0),
)
def test_the_plain_sum_is_the_terms_total(
    speed: float, human: float, t_r: float, t_s: float, d_s: float
) -> None:
    p = SsmParameters(t_r, t_s, d_s, 0.048, 0.04, 0.012)
    assert (
        protective_separation_m(speed, p, human) == protective_separation(speed, p, human).total_m
    )


def test_moving_away_counts_as_standing() -> None:
    assert protective_separation(-0.5, PARAMS, 1.6).total_m == pytest.approx(
        protective_separation(0.0, PARAMS, 1.6).total_m
    )


def test_human_speed_near() -> None:
    assert PARAMS.human_speed_at(0.45) == 2.0
    assert PARAMS.human_speed_at(0.5) == 1.6


def test_speed_that_keeps_a_separation() -> None:
    # Separation 1.2 m: K = 1.0128 + 0.0902 = 1.103; (1.2 - 1.103) / (0.333 + 0.15) = 0.200828.
    v = max_robot_speed_m_s(1.2, PARAMS, 1.6)
    assert v == pytest.approx(0.097 / 0.483)
    assert protective_separation(v, PARAMS, 1.6).total_m == pytest.approx(1.2)
    assert protective_separation(v * 1.01, PARAMS, 1.6).total_m > 1.2


def test_speed_beyond_the_braking_distance_bound() -> None:
    p = SsmParameters(0.333, 0.3, 0.05, 0.048, 0.0412, 0.001)
    # Room 0.897 m: v T_s / 2 would pass 0.05 m, so v = (0.897 - 0.05) / 0.333 = 2.5435 m/s.
    v = max_robot_speed_m_s(2.0, p, 1.6)
    assert v == pytest.approx(0.847 / 0.333)
    assert protective_separation(v, p, 1.6).total_m == pytest.approx(2.0)


def test_too_close_even_at_rest() -> None:
    assert max_robot_speed_m_s(1.0, PARAMS, 1.6) < 0


def test_directional_term() -> None:
    # Robot at the origin moving (0.3, 0.4) m/s; person straight ahead in x, then to the side.
    assert speed_towards_m_s([0.3, 0.4, 0.0], [0, 0, 0], [2.0, 0, 0]) == pytest.approx(0.3)
    assert speed_towards_m_s([0.3, 0.4, 0.0], [0, 0, 0], [0, 3.0, 0]) == pytest.approx(0.4)
    assert speed_towards_m_s([0.3, 0.4, 0.0], [0, 0, 0], [-1.0, 0, 0]) == pytest.approx(-0.3)
    # Along the 3-4-5 diagonal: the whole 0.5 m/s.
    assert speed_towards_m_s([0.3, 0.4, 0.0], [1, 1, 0], [1.6, 1.8, 0]) == pytest.approx(0.5)
    # Coinciding points: no direction, the full speed counts.
    assert speed_towards_m_s([0.3, 0.4, 0.0], [1, 1, 0], [1, 1, 0]) == pytest.approx(0.5)


def test_stopping_distance_and_envelope() -> None:
    assert stopping_distance_m(0.25, PARAMS) == pytest.approx(0.0375)
    assert stopping_distance_m(4.0, PARAMS) == pytest.approx(0.5)
    env = stopping_envelope([1.0, 0.2, 0.8], [0.0, -0.25, 0.0], PARAMS)
    # 0.25 * 0.333 + 0.0375 = 0.12075 m along -y.
    assert env.distance_m == pytest.approx(0.12075)
    np.testing.assert_allclose(env.end_m, [1.0, 0.2 - 0.12075, 0.8])
    assert env.time_s == pytest.approx(0.633)
    rest = stopping_envelope([1.0, 0.2, 0.8], [0.0, 0.0, 0.0], PARAMS)
    assert rest.distance_m == 0.0
    np.testing.assert_allclose(rest.end_m, rest.start_m)


def test_bad_parameters() -> None:
    with pytest.raises(ValueError, match="reaction_time_s"):
        SsmParameters(-0.1, 0.3, 0.5, 0.0, 0.0, 0.0)


def test_static_zones() -> None:
    pts = np.array([[3.0, 0.0, 1.0], [0.0, -2.4, 0.5]], np.float32)
    decision = zone_speed(pts, protective_m=2.25, warning_m=2.75, warning_fraction=0.3)
    assert (decision.field, decision.fraction) == ("warning", 0.3)
    assert decision.nearest_m == pytest.approx(2.4)
    inside = np.vstack([pts, [[1.5, 1.5, 1.8]]]).astype(np.float32)  # 2.12 m from axis 1
    assert zone_speed(inside, protective_m=2.25, warning_m=2.75, warning_fraction=0.3).field == (
        "protective"
    )
    far = np.array([[3.0, 0.0, 1.0]], np.float32)
    assert zone_speed(far, protective_m=2.25, warning_m=2.75, warning_fraction=0.3).fraction == 1.0
    nan = np.array([[math.nan, 0.0, 1.0]], np.float32)
    assert zone_speed(nan, protective_m=2.25, warning_m=2.75, warning_fraction=0.3).fraction == 0.0
    with pytest.raises(ValueError, match="shape"):
        zone_speed(np.zeros((3, 2)), protective_m=1.0, warning_m=2.0, warning_fraction=0.5)

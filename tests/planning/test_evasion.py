"""Evasion path (Thesis 5.5.4, 5.5.5, fig. 66-72, eq. 13) with worked numbers."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexfence.planning.evasion import (
    BorderlineProjector,
    SafetyBorderline,
    _blocking,
    _blocking_xy,
    borderline_to_plane,
    gamma,
    gamma_as_printed,
    plan_evasion,
    plan_evasion_reference,
    significant_mask,
    to_polar,
    wrap_angle,
)
from planning.fakes import assert_same_plan


def circle(radius_m: float, angles_deg: np.ndarray) -> np.ndarray:
    a = np.radians(angles_deg)
    return np.stack([radius_m * np.cos(a), radius_m * np.sin(a)], axis=1)


# ------------------------------------------------------------------ eq. 13


def test_gamma_corrected_against_printed_example() -> None:
    # The example: C = (1, 1), G = (1, -1), B = (2, 0); the line x = 1 meets the
    # ray through B at (1, 0) = 0.5 B.
    assert gamma((1, 1), (1, -1), (2, 0)) == pytest.approx(0.5)
    assert gamma_as_printed((1, 1), (1, -1), (2, 0)) == pytest.approx(-0.5)


@pytest.mark.parametrize(
    ("c", "g", "b"),
    [
        ((1.0, 1.0), (1.0, -1.0), (2.0, 0.0)),
        ((0.3, 1.2), (1.4, -0.2), (0.5, 0.5)),
        ((-1.0, 0.4), (-0.2, -1.3), (-0.3, -0.3)),
    ],
)
def test_gamma_is_where_the_ray_meets_the_line(
    c: tuple[float, float], g: tuple[float, float], b: tuple[float, float]
) -> None:
    gam = gamma(c, g, b)
    point = gam * np.asarray(b)
    # The point lies on line C-G: its cross product with the line direction vanishes.
    d = np.subtract(g, c)
    off = np.subtract(point, c)
    assert d[0] * off[1] - d[1] * off[0] == pytest.approx(0.0, abs=1e-12)
    assert gamma_as_printed(c, g, b) == pytest.approx(-gam)


def test_gamma_parallel_ray_is_infinite() -> None:
    assert gamma((1, 1), (1, -1), (0, 1)) == math.inf


# ------------------------------------------------------------------ polar form and ±180


def test_polar_and_wrap() -> None:
    angles, dist = to_polar(np.array([[-1.0, 1e-12], [-1.0, -1e-12], [0.0, -2.0]]))
    assert np.degrees(angles).round(6).tolist() == [180.0, -180.0, -90.0]
    assert dist.tolist() == pytest.approx([1.0, 1.0, 2.0])
    assert wrap_angle(math.radians(190)) == pytest.approx(math.radians(-170))


def test_significant_part_across_180() -> None:
    angles = np.radians([175.0, -175.0, 179.0, 0.0, 160.0, -160.0])
    mask = significant_mask(angles, math.radians(170), math.radians(-170))
    assert mask.tolist() == [True, True, True, False, False, False]
    # The other way round gives the same points.
    back = significant_mask(angles, math.radians(-170), math.radians(170))
    assert back.tolist() == mask.tolist()


def test_significant_part_as_in_the_thesis() -> None:
    # Thesis 5.5.4: alpha_current <= alpha <= alpha_goal when current <= goal.
    angles = np.radians([-30.0, -10.0, 0.0, 20.0, 40.0])
    mask = significant_mask(angles, math.radians(-10), math.radians(20))
    assert mask.tolist() == [False, True, True, True, False]


def test_evasion_across_180() -> None:
    # TCP at 170 deg, goal at -170 deg, both 1.2 m out; an object at 180 deg leaves 0.9 m.
    angles = np.array([a for a in range(-180, 180, 10) if a != -180], dtype=float)
    border = np.vstack([circle(2.0, angles), circle(0.9, np.array([180.0]))])
    c = 1.2 * np.array([math.cos(math.radians(170)), math.sin(math.radians(170))])
    g = 1.2 * np.array([math.cos(math.radians(-170)), math.sin(math.radians(-170))])
    plan = plan_evasion(c, g, border, margin_m=0.0)
    assert plan.status == "evade"
    np.testing.assert_allclose(plan.path_xy_m, np.array([[-0.9, 0.0], g]), atol=1e-12)


# ------------------------------------------------------------------ fig. 70-71


def _fig70_border() -> np.ndarray:
    # A far wall (3 m) all round except between -40 and 40 deg, where five points of an
    # object come nearer than the direct line x = 1 (the five crosses of fig. 70).
    far = circle(3.0, np.arange(40.0, 321.0, 20.0))
    near = np.array([[0.9, 0.3], [0.7, 0.1], [0.8, -0.1], [0.75, -0.3], [0.95, -0.4]])
    return np.vstack([far, near])


def test_shortest_path_worked_by_hand() -> None:
    # C = (1, 0.6), G = (1, -0.6): the straight line x = 1 is blocked by all five points.
    # By hand: C-(0.7, 0.1) passes (0.9, 0.3) on the far side (x 0.82 < 0.9 at y 0.3);
    # (0.7, 0.1)-(0.75, -0.3) passes (0.8, -0.1) (x 0.725 < 0.8); (0.75, -0.3)-G passes
    # (0.95, -0.4) (x 0.833 < 0.95); (0.7, 0.1)-G would leave (0.75, -0.3) behind
    # (x 0.871 > 0.75), so the path is C, (0.7, 0.1), (0.75, -0.3), G.
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), _fig70_border(), margin_m=0.0)
    assert plan.status == "evade"
    assert not plan.relocated
    np.testing.assert_allclose(plan.path_xy_m, [[0.7, 0.1], [0.75, -0.3], [1.0, -0.6]])


def test_shortest_path_turns_one_way() -> None:
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), _fig70_border(), margin_m=0.0)
    pts = np.vstack([[1.0, 0.6], plan.path_xy_m])
    turns = []
    for i in range(len(pts) - 2):
        (ax, ay), (bx, by) = pts[i + 1] - pts[i], pts[i + 2] - pts[i + 1]
        turns.append(ax * by - ay * bx)
    assert all(t > 0 for t in turns) or all(t < 0 for t in turns)


def test_points_behind_the_direct_line_are_dropped() -> None:
    # Only points beyond x = 1 in the span: gamma < 1 for all, the line is free.
    border = np.vstack([circle(3.0, np.arange(40.0, 321.0, 20.0)), [[1.5, 0.2], [1.2, -0.3]]])
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), border, margin_m=0.0)
    assert plan.status == "direct"
    np.testing.assert_allclose(plan.path_xy_m, [[1.0, -0.6]])


def test_margin_shrinks_the_borderline() -> None:
    # The same two points, 0.3 m margin: (1.2, -0.3) is pulled to 0.937 m out, inside x = 1.
    border = np.vstack([circle(3.0, np.arange(40.0, 321.0, 20.0)), [[1.5, 0.2], [1.2, -0.3]]])
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), border, margin_m=0.3)
    assert plan.status == "evade"
    l_near = math.hypot(1.2, -0.3) - 0.3
    expected = np.array([1.2, -0.3]) * l_near / math.hypot(1.2, -0.3)
    np.testing.assert_allclose(plan.path_xy_m, np.array([expected, [1.0, -0.6]]))


# ------------------------------------------------------------------ goal relocation


def test_goal_relocated_onto_the_safety_borderline() -> None:
    # 2 m all round, 0.8 m between -40 and -20 deg; margin 0.1 m leaves 0.7 m there.
    angles = np.arange(-180.0, 180.0, 10.0)
    radii = np.where((angles >= -40) & (angles <= -20), 0.8, 2.0)
    border = np.stack([radii * np.cos(np.radians(angles)), radii * np.sin(np.radians(angles))], 1)
    g = np.array([1.0, -0.6])  # 1.166 m out at -30.96 deg: blocked
    plan = plan_evasion((1.0, 0.6), g, border, margin_m=0.1)
    # On the chord between the 0.7 m points at -40 and -30 deg:
    # r = 0.7 cos(5 deg) / cos(-30.96 deg + 35 deg) = 0.69907 m.
    a_g = math.atan2(-0.6, 1.0)
    r = 0.7 * math.cos(math.radians(5)) / math.cos(a_g + math.radians(35))
    assert r == pytest.approx(0.69907, abs=1e-5)
    assert plan.relocated
    np.testing.assert_allclose(plan.goal_xy_m, g / np.linalg.norm(g) * r)
    np.testing.assert_allclose(plan.path_xy_m[-1], plan.goal_xy_m)


def test_goal_with_no_room_is_blocked() -> None:
    angles = np.arange(-180.0, 180.0, 10.0)
    radii = np.where((angles >= -40) & (angles <= -20), 0.45, 2.0)
    border = np.stack([radii * np.cos(np.radians(angles)), radii * np.sin(np.radians(angles))], 1)
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), border, margin_m=0.1, min_reach_m=0.4)
    assert plan.status == "blocked"
    assert "goal blocked" in plan.reason
    assert len(plan.path_xy_m) == 0


def test_tcp_beyond_the_safety_borderline_is_blocked() -> None:
    border = circle(1.0, np.arange(-180.0, 180.0, 10.0))
    plan = plan_evasion((0.95, 0.0), (0.5, 0.5), border, margin_m=0.1)
    assert plan.status == "blocked"
    assert "TCP beyond" in plan.reason


def test_path_past_the_base_is_no_free_path() -> None:
    # An object pushes the path within 0.3 m of axis 1 with a 0.4 m reach limit.
    angles = np.arange(-180.0, 180.0, 10.0)
    radii = np.where(np.abs(angles) <= 10, 0.3, 2.0)
    border = np.stack([radii * np.cos(np.radians(angles)), radii * np.sin(np.radians(angles))], 1)
    plan = plan_evasion((1.0, 0.6), (1.0, -0.6), border, margin_m=0.0, min_reach_m=0.4)
    assert plan.status == "blocked"
    assert "no free path" in plan.reason


def test_unknown_sector_is_blocked() -> None:
    # No borderline point between -60 and 60 deg: the safety borderline is 0 there.
    border = circle(2.0, np.arange(70.0, 291.0, 10.0))
    safety = SafetyBorderline(border, 0.0)
    assert safety.distance_at(0.0) == 0.0
    # Between the points at 180 and 190 deg: the chord, 2 cos(5 deg) at 185 deg.
    assert safety.distance_at(math.radians(185)) == pytest.approx(2.0 * math.cos(math.radians(5)))


# ------------------------------------------------------------------ TCP height (fig. 67)


def test_borderline_at_tcp_height() -> None:
    # A camera 4 m up at x = 1 looking straight down; a pixel ray 45 deg outwards in x.
    rays = np.zeros((1, 2, 3))
    rays[0, 0] = (0.0, 0.0, -1.0)
    s = math.sqrt(0.5)
    rays[0, 1] = (s, 0.0, -s)
    rc = np.array([[0, 0], [0, 1]])
    at_1m = borderline_to_plane(rc, rays, (1.0, 0.0, 4.0), 1.0)
    at_2m = borderline_to_plane(rc, rays, (1.0, 0.0, 4.0), 2.0)
    np.testing.assert_allclose(at_1m, [[1.0, 0.0], [4.0, 0.0]])
    # A higher TCP meets the ray nearer the camera: the blind spot moves with the height.
    np.testing.assert_allclose(at_2m, [[1.0, 0.0], [3.0, 0.0]])
    with pytest.raises(ValueError, match="outside"):
        borderline_to_plane(np.array([[0, 2]]), rays, (1.0, 0.0, 4.0), 1.0)


# ------------------------------------------------------------------ property


@st.composite
def scenes(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    n = 36
    base = np.arange(n) * (360.0 / n) - 180.0
    jitter = np.array(draw(st.lists(st.floats(-4.0, 4.0), min_size=n, max_size=n)))
    radii = np.array(draw(st.lists(st.floats(0.3, 3.0), min_size=n, max_size=n)))
    angles = np.radians(base + jitter)
    border = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    margin = draw(st.floats(0.0, 0.3))
    safety = SafetyBorderline(border, margin)
    a_c = math.radians(draw(st.floats(-180.0, 180.0)))
    r_c = draw(st.floats(0.05, 0.99)) * safety.distance_at(a_c)
    a_g = a_c + math.radians(draw(st.floats(-170.0, 170.0)))
    r_g = draw(st.floats(0.1, 3.5))
    c = np.array([r_c * math.cos(a_c), r_c * math.sin(a_c)])
    g = np.array([r_g * math.cos(a_g), r_g * math.sin(a_g)])
    return border, c, g, margin


@settings(max_examples=300, deadline=None)
@given(scenes())
def test_path_stays_on_the_robot_side(
    scene: tuple[np.ndarray, np.ndarray, np.ndarray, float],
) -> None:
    border, c, g, margin = scene
    plan = plan_evasion(c, g, border, margin_m=margin)
    safety = plan.safety
    if plan.status == "blocked":
        assert plan.reason
        return
    # The path ends at the goal, relocated onto the safety borderline at its angle if blocked.
    np.testing.assert_allclose(plan.path_xy_m[-1], plan.goal_xy_m)
    a_g = math.atan2(g[1], g[0])
    if plan.relocated:
        assert math.atan2(plan.goal_xy_m[1], plan.goal_xy_m[0]) == pytest.approx(a_g, abs=1e-9)
        assert np.linalg.norm(plan.goal_xy_m) == pytest.approx(safety.distance_at(a_g))
    else:
        np.testing.assert_allclose(plan.goal_xy_m, g)
    if plan.status == "direct":
        return
    # Every segment of the evasion path lies on the base's side of the safety borderline.
    vertices = np.vstack([c, plan.path_xy_m])
    t = np.linspace(0.0, 1.0, 101)[:, None]
    for a, b in itertools.pairwise(vertices):
        for p in a + t * (b - a):
            limit = safety.distance_at(math.atan2(p[1], p[0]))
            assert math.hypot(p[0], p[1]) <= limit + 1e-7


def test_projector_fast_path_agrees_with_the_reference() -> None:
    rng = np.random.default_rng(3)
    rays = rng.normal(size=(12, 16, 3))
    rays[..., 2] = -np.abs(rays[..., 2]) - 0.2
    rays[0, :4, 2] = 0.3  # a few rays point up and never reach the plane
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rc = np.stack([rng.integers(0, 12, 200), rng.integers(0, 16, 200)], axis=1)
    rc[:5] = [[0, 0], [0, 1], [0, 2], [0, 3], [11, 15]]
    origin = (1.0, -0.5, 4.0)
    projector = BorderlineProjector(rays, origin)
    for height in (0.0, 0.8, 1.9):
        np.testing.assert_allclose(
            projector.at_height(rc, height), borderline_to_plane(rc, rays, origin, height)
        )
    assert projector.at_height(rc, 4.5).shape == (0, 2)  # the camera is below the plane
    with pytest.raises(ValueError, match="outside"):
        projector.at_height(np.array([[0, 16]]), 1.0)


def test_printed_eq13_would_drop_every_blocking_point() -> None:
    # The five points of the fig. 70 example all block the line x = 1 (gamma > 1); the
    # printed formula makes every gamma negative, so all would be dropped.
    c, g = (1.0, 0.6), (1.0, -0.6)
    near = [(0.9, 0.3), (0.7, 0.1), (0.8, -0.1), (0.75, -0.3), (0.95, -0.4)]
    assert all(gamma(c, g, b) > 1 for b in near)
    assert all(gamma_as_printed(c, g, b) < 0 for b in near)


def test_tcp_a_little_beyond_after_reaching_a_subgoal() -> None:
    # The safety borderline is 0.9 m out; a TCP 10 mm beyond it (a reached sub-goal)
    # still plans with a 30 mm tolerance, 40 mm beyond does not.
    border = circle(1.0, np.arange(-180.0, 180.0, 5.0))
    r_poly = 0.9  # a borderline point lies at 0 deg
    tcp_near = (r_poly + 0.01, 0.0)
    tcp_far = (r_poly + 0.04, 0.0)
    goal = (0.5, 0.5)
    assert plan_evasion(tcp_near, goal, border, margin_m=0.1).status == "blocked"
    near = plan_evasion(tcp_near, goal, border, margin_m=0.1, tcp_tolerance_m=0.03)
    assert near.status != "blocked"
    far = plan_evasion(tcp_far, goal, border, margin_m=0.1, tcp_tolerance_m=0.03)
    assert far.status == "blocked" and "TCP beyond" in far.reason


def test_direct_line_free_but_ptp_arc_not() -> None:
    # TCP and goal 1.0 m out at +-30 deg: the chord passes 0.866 m from the base at 0 deg.
    # A point 0.9 m out at 0 deg lies beyond the chord (free) but inside the PTP arc,
    # which stays about 1.0 m out.
    far = circle(3.0, np.arange(40.0, 321.0, 20.0))
    c = (math.cos(math.radians(30)), math.sin(math.radians(30)))
    g = (math.cos(math.radians(-30)), math.sin(math.radians(-30)))
    near = np.vstack([far, [[0.9, 0.0]]])
    plan = plan_evasion(c, g, near, margin_m=0.0)
    assert plan.status == "direct" and not plan.ptp_free
    clear = np.vstack([far, [[1.2, 0.0]]])
    plan = plan_evasion(c, g, clear, margin_m=0.0)
    assert plan.status == "direct" and plan.ptp_free


# ------------------------------------------------------------------ fast form = reference


@st.composite
def any_scenes(draw: st.DrawFn) -> tuple[np.ndarray, tuple[float, float], tuple[float, float]]:
    """Borderlines in any order, with repeated angles, gaps and points at the base."""
    n = draw(st.integers(0, 80))
    angles = np.radians(np.array(draw(st.lists(st.floats(-180.0, 180.0), min_size=n, max_size=n))))
    radii = np.array(draw(st.lists(st.floats(0.0, 3.0), min_size=n, max_size=n)))
    border = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1).reshape(-1, 2)
    if n and draw(st.booleans()):  # the same angle twice (the stable sort keeps their order)
        border = np.vstack([border, border[: n // 2] * 0.9])
    if n > 3 and draw(st.booleans()):  # a dense ring, as the reachable space gives
        ring = np.radians(np.arange(-180.0, 180.0, 2.0))
        border = np.vstack([border, np.stack([2.0 * np.cos(ring), 2.0 * np.sin(ring)], 1)])

    def point() -> tuple[float, float]:
        a = math.radians(draw(st.floats(-180.0, 180.0)))
        r = draw(st.floats(0.0, 3.0))
        return (r * math.cos(a), r * math.sin(a))

    return border, point(), point()


@settings(max_examples=400, deadline=None)
@given(
    any_scenes(),
    st.floats(0.0, 0.4),
    st.sampled_from([0.0, 0.3]),
    st.sampled_from([0.0, 0.01]),
)
def test_fast_plan_agrees_with_the_reference(
    scene: tuple[np.ndarray, tuple[float, float], tuple[float, float]],
    margin: float,
    min_reach: float,
    tolerance: float,
) -> None:
    border, c, g = scene
    kwargs = {"margin_m": margin, "min_reach_m": min_reach, "tcp_tolerance_m": tolerance}
    assert_same_plan(
        plan_evasion(c, g, border, **kwargs), plan_evasion_reference(c, g, border, **kwargs)
    )


@settings(max_examples=200, deadline=None)
@given(scenes())
def test_fast_plan_agrees_with_the_reference_on_star_borderlines(
    scene: tuple[np.ndarray, np.ndarray, np.ndarray, float],
) -> None:
    border, c, g, margin = scene
    for min_reach in (0.0, 0.3):
        fast = plan_evasion(c, g, border, margin_m=margin, min_reach_m=min_reach)
        reference = plan_evasion_reference(c, g, border, margin_m=margin, min_reach_m=min_reach)
        assert_same_plan(fast, reference)


def test_fast_plan_agrees_with_the_reference_in_the_worked_examples() -> None:
    border = circle(2.0, np.arange(-180.0, 180.0, 5.0))
    blocked = np.vstack([border[np.abs(border[:, 1]) > 0.6], [[0.9, 0.3], [0.8, -0.1]]])
    cases = [
        ((1.0, 0.5), (1.0, -0.5), border),  # direct
        ((1.0, 0.6), (1.0, -0.6), blocked),  # evade
        ((-1.0, 0.1), (-1.0, -0.1), border),  # across +-180 deg
        ((1.0, 0.0), (-1.0, 0.0), blocked),  # opposite across the base
        ((3.0, 0.0), (1.0, 1.0), border),  # TCP beyond
        ((1.0, 0.0), (2.5, 2.5), border),  # goal relocated
        ((1.0, 0.0), (1.0, 1.0), np.empty((0, 2))),  # nothing known
    ]
    for c, g, b in cases:
        for margin in (0.0, 0.2):
            assert_same_plan(
                plan_evasion(c, g, b, margin_m=margin, min_reach_m=0.3),
                plan_evasion_reference(c, g, b, margin_m=margin, min_reach_m=0.3),
            )


def test_fast_plan_checks_its_inputs() -> None:
    border = circle(2.0, np.arange(-180.0, 180.0, 5.0))
    with pytest.raises(ValueError, match="current_xy_m"):
        plan_evasion((1.0, 0.0, 0.5), (1.0, 1.0), border, margin_m=0.1)
    with pytest.raises(ValueError, match="borderline_xy_m"):
        plan_evasion((1.0, 0.0), (1.0, 1.0), border[:, :1], margin_m=0.1)


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)), max_size=30),
)
def test_blocking_test_on_floats_is_the_reference(
    c: tuple[float, float], g: tuple[float, float], points: list[tuple[float, float]]
) -> None:
    b = np.array(points, dtype=np.float64).reshape(-1, 2)
    b = np.vstack([b, [c, g, (0.0, 0.0)], np.array([c]) * 2.0])  # on the line, at the base
    reference = _blocking(np.array(c), np.array(g), b)
    np.testing.assert_array_equal(_blocking_xy(*c, *g, b[:, 0], b[:, 1]), reference)
    # and each agrees with eq. 13 (corrected) where gamma is clear of 1
    for point, blocks in zip(b, reference, strict=True):
        value = gamma(c, g, point)
        if math.isfinite(value) and abs(value - 1.0) > 1e-6:
            assert blocks == (value > 1.0)

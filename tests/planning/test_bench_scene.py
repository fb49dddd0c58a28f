"""The planner benchmark measures what it says: an evading combined-mode cycle."""

from __future__ import annotations

import numpy as np

from flexfence.benchmarking import MODULES
from flexfence.benchmarking.planning import scene
from flexfence.planning.evasion import borderline_to_plane, plan_evasion, plan_evasion_reference
from flexfence.planning.inputs import PerceptionView
from flexfence.planning.planner import Planner
from flexfence.robot.state import RobotState
from planning.fakes import assert_same_plan


def test_bench_scene_evades_and_is_registered() -> None:
    planner, busy, empty, state = scene()
    assert isinstance(planner, Planner) and isinstance(state, RobotState)
    assert planner.mode == "combined"
    command = planner.step(busy, state, 0.0)
    assert (command.stop, command.mode) == (False, "LINEAR")
    assert planner.last_plan is not None and planner.last_plan.status == "evade"
    idle = planner.step(empty, state, 0.0)
    assert (idle.stop, idle.mode) == (False, "PTP")
    assert "planning" in MODULES


def test_fast_plan_is_the_reference_on_the_bench_borderlines() -> None:
    # The reachable-space borderlines of the benchmark, at several TCP heights and
    # positions: the planner's fast evasion path plans what the reference form plans.
    planner, busy, empty, state = scene()
    assert isinstance(planner, Planner) and isinstance(state, RobotState)
    view: PerceptionView = busy  # the shared stand-in is a PerceptionView
    projector = planner._projector
    assert projector is not None and view.borderline is not None
    goal = planner.routine.update(state.T_base_tcp[:3, 3])[:2, 3]
    statuses = set()
    for result in (busy, empty):
        assert result.borderline is not None
        for height in (0.3, 0.8, 1.4):
            border = projector.at_height(result.borderline, height)
            np.testing.assert_allclose(
                border,
                borderline_to_plane(
                    result.borderline, projector_rays(planner), projector.origin_m, height
                ),
            )
            for tcp in ((1.2, -0.5), (0.9, 0.4), (-0.6, 0.8), (0.3, -1.1)):
                for margin in (0.0, 0.243):
                    kwargs = {"margin_m": margin, "min_reach_m": 0.3, "tcp_tolerance_m": 0.01}
                    fast = plan_evasion(tcp, goal, border, **kwargs)
                    assert_same_plan(fast, plan_evasion_reference(tcp, goal, border, **kwargs))
                    statuses.add(fast.status)
    assert statuses == {"direct", "evade", "blocked"}


def projector_rays(planner: Planner) -> np.ndarray:
    T = np.asarray(planner.calibration.fit.T_robot_camera) if planner.calibration else None
    assert T is not None
    return planner.camera.unit_rays @ T[:3, :3].T

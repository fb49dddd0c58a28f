"""The commissioning check ``flexfence coverage`` (evaluation/coverage.py): the default
cell's report, the data files it loads, the picture and the exit code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from flexfence.config import CameraConfig, CellConfig
from flexfence.errors import DataFileError
from flexfence.evaluation.coverage import (
    BANDS_M,
    arm_reach_m,
    cell_coverage,
    coverage_report,
    protective_separation_at_rest_m,
)
from flexfence.perception.robot_model import capsules_in_camera
from flexfence.planning.routine import pose_tool_down
from flexfence.robot.kinematics import default_arm, inverse, link_capsules
from flexfence.runtime.components import cell_volume


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        check=False,
    )


def test_the_cell_volume_and_the_envelope_come_from_the_layout_and_the_arm() -> None:
    volume = cell_volume(CellConfig())
    assert volume.x_m == (-1.5, 4.0) and volume.y_m == (-2.6, 1.8) and volume.z_m == (0.0, 2.7)
    assert abs(arm_reach_m(default_arm()) - 1.5715) < 1e-3  # 0.2 + 0.6 + hypot(0.12, 0.62) + 0.14
    # ISO/TS 15066 at rest with the planner's terms: 1.6 m/s (T_r + T_s) + C + Z_d + Z_r, the
    # cell's own T_r = 0.1 + 0.1 + 0.01 + 0.02 s.
    s_p = protective_separation_at_rest_m(CellConfig(), None)
    assert abs(s_p - (1.6 * (0.23 + 0.3) + 0.048 + 0.01 * 4.12 + 0.001)) < 1e-9


def test_the_overhead_camera_alone_fails_with_its_right_wall_strip_in_the_report() -> None:
    overhead = CellConfig(cameras=[CameraConfig()])
    result = cell_coverage(overhead, Path("unused"), acquire=True, frames=20)
    report = result.report
    assert not report.passed and report.within_m3 > 0
    assert report.protective_separation_m > 0.9
    # The strip along the right wall (y about -2.2 m, x -0.8..0.6 m) is in every band.
    for band in report.bands:
        assert band.x_m is not None and band.y_m is not None
        assert band.x_m[0] <= -0.8 and band.x_m[1] >= 0.6 and band.y_m[0] <= -2.2
    assert [b.z_m for b in report.bands] == list(BANDS_M)
    assert sum(b.volume_m3 for b in report.bands) <= report.within_m3 + 1e-9
    text = "\n".join(report.lines())
    assert "FAIL" in text and "a person can wait there unseen" in text
    # Reachable space outside S_p of a far larger envelope would pass.
    far = coverage_report(result.space, reach_m=0.0, protective_separation_m=0.0)
    assert far.within_m3 <= report.within_m3


def test_the_default_cell_passes_and_its_routine_keeps_s_p_from_possibly_occupied_space() -> None:
    config = CellConfig()
    result = cell_coverage(config, Path("unused"), acquire=True, frames=20)
    report = result.report
    assert report.passed and report.within_m3 == 0.0
    assert all(band.volume_m3 == 0.0 and band.nearest_m is None for band in report.bands)
    assert "PASS" in "\n".join(report.lines())
    # Possibly occupied space is left only in the front right corner, beyond S_p.
    assert report.nearest_m is not None and report.nearest_m > report.protective_separation_m
    assert report.nearest_point_m is not None and report.nearest_point_m[0] > 2.0
    # The moving links at each of the routine's goals are farther than S_p from it, so
    # the empty cell does not hold the robot back.
    arm = default_arm()
    for goal_mm in config.planning.goals_mm:
        pose = pose_tool_down(np.asarray(goal_mm) / 1000.0)
        for solution in inverse(arm, pose):
            caps = capsules_in_camera(link_capsules(arm, solution.q_rad), np.eye(4))
            moving = result.space.link_distances(caps).distance_m[1:]
            assert moving.min() > report.protective_separation_m


def test_missing_data_files_say_what_to_do(tmp_path: Path) -> None:
    try:
        cell_coverage(CellConfig(), tmp_path)
    except DataFileError as exc:
        assert "flexfence run" in str(exc) and "--acquire" in str(exc)
    else:
        raise AssertionError("missing data files were not refused")


def test_the_command_loads_saved_data_files_writes_the_picture_and_exits_by_the_verdict(
    tmp_path: Path,
) -> None:
    from flexfence.geometry.calibration_file import save_calibration
    from flexfence.perception.background import save_background
    from flexfence.runtime.components import acquire_background_sim, truth_calibration
    from flexfence.sim.scenario import load_builtin
    from flexfence.sim.world import SimWorld

    config = CellConfig()
    scenario = load_builtin("shift")
    world = SimWorld(scenario, config, seed=0)
    data = tmp_path / ".flexfence"
    data.mkdir()
    for k, camera in enumerate(config.cameras):
        calibration = truth_calibration(world, k)
        save_calibration(calibration, data / f"calibration-{camera.id}.json")
        background = acquire_background_sim(
            scenario, config, seed=0, calibration=calibration, camera_index=k, n_frames=10
        )
        save_background(background, data / f"background-{camera.id}.npz")
    done = _run("coverage", "--json", "--out", "cov.png", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["passed"] is True and report["cameras"] == ["cam0", "cam1"]
    assert report["source"].startswith("data files in")
    assert np.isclose(report["protective_separation_m"], 0.938, atol=1e-3)
    png = (tmp_path / "cov.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # The overhead camera alone leaves the right wall's strip: exit 1.
    (tmp_path / "overhead.toml").write_text('[[cameras]]\nid = "cam0"\n')
    alone = _run("coverage", "--config", "overhead.toml", "--out", "cov.png", cwd=tmp_path)
    assert alone.returncode == 1, alone.stderr
    assert "FAIL" in alone.stdout and "a person can wait there unseen" in alone.stdout
    bad = _run("coverage", "--data-dir", "nowhere", cwd=tmp_path)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "--acquire" in bad.stderr

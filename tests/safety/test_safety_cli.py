"""`flexfence safety`: the scripted interface (issue 13) and the commissioning inputs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexfence.frames import CameraModel
from flexfence.safety.commissioning import StopTimeMeasurement, format_stop_times
from flexfence.sensors.recording import Recording, write_recording


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flexfence.cli", "safety", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def _json(*args: str) -> dict[str, float]:
    result = _run(*args, "--json")
    assert result.returncode == 0, result.stderr
    return dict(json.loads(result.stdout))


@pytest.mark.parametrize(
    ("T_ms", "S_mm", "S_R_mm"), [("333", 580.8, 664.05), ("389", 670.4, 767.65)]
)
def test_thesis_figures(T_ms: str, S_mm: float, S_R_mm: float) -> None:
    out = _json(
        "--reaction-time-ms", T_ms, "--detection-capability-mm", "20", "--robot-speed-mm-s", "250"
    )
    assert abs(out["S_mm"] - S_mm) < 0.1 and abs(out["S_with_robot_mm"] - S_R_mm) < 0.1
    assert out["K_mm_s"] == 1600 and out["C_mm"] == 48
    # TS 15066 with no stop time and the default Z_r, the planner's 1 mm
    assert out["Z_r_mm"] == 1.0 and abs(out["S_p_mm"] - (S_R_mm + 1.0)) < 0.1
    assert abs(out["S_2024_mm"] - S_mm) < 0.1
    bare = _json(
        "--reaction-time-ms", T_ms, "--detection-capability-mm", "20", "--robot-speed-mm-s", "250",
        "--robot-uncertainty-mm", "0",
    )  # fmt: skip
    assert abs(bare["S_p_mm"] - S_R_mm) < 0.1  # no stop time, no uncertainty


def test_default_robot_speed_is_the_reduced_speed_of_the_config() -> None:
    out = _json("--reaction-time-ms", "333", "--detection-capability-mm", "20")
    assert out["robot_speed_mm_s"] == 250 and abs(out["S_with_robot_mm"] - 664.05) < 0.1


@pytest.mark.parametrize(("v", "thesis_ms"), [("4000", 81), ("2000", 125)])
def test_required_reaction_time(v: str, thesis_ms: float) -> None:
    out = _json(
        "--target-distance-mm", "500", "--detection-capability-mm", "20", "--robot-speed-mm-s", v
    )
    assert abs(out["required_reaction_time_ms"] - thesis_ms) < 1.0
    assert out["required_reaction_time_k_rule_ms"] < out["required_reaction_time_ms"]


def test_readable_report() -> None:
    result = _run(
        "--reaction-time-ms",
        "333",
        "--detection-capability-mm",
        "20",
        "--target-distance-mm",
        "500",
    )
    assert result.returncode == 0, result.stderr
    assert "S = 580.80 mm" in result.stdout and "S_R = 664.05 mm" in result.stdout
    assert "commission with this one" in result.stdout


def test_commissioning_inputs(tmp_path: Path) -> None:
    stops = tmp_path / "stops.csv"
    for condition, ms in [("cold", 210.0), ("warm", 190.0)] * 5:
        add = _run("add-stop-time", str(stops), "--condition", condition, "--stop-time-ms", str(ms))
        assert add.returncode == 0, add.stderr
    assert "10 measurements" in add.stdout
    rng = np.random.default_rng(1)
    cam = CameraModel.from_fov(16, 12, 40.0, 30.0)
    d = (3.0 + 0.004 * rng.standard_normal((50, 12, 16))).astype(np.float32)
    rec = tmp_path / "empty.npz"
    write_recording(
        rec,
        Recording(d, np.full(d.shape, 900, np.uint16), np.arange(50, dtype=np.float64) * 0.1, cam),
    )
    out = _json(
        "--reaction-time-ms",
        "150",
        "--detection-capability-mm",
        "20",
        "--stop-times",
        str(stops),
        "--empty-cell",
        str(rec),
    )
    assert out["stop_times_n"] == 10 and out["stop_time_source"] == "measured"
    assert out["stop_time_ms"] == pytest.approx(out["stop_times_design_ms"])
    assert out["T_ms"] == pytest.approx(150 + out["stop_times_design_ms"])
    radial = 3 * out["noise_sigma_quantile_mm"]
    assert 3 * 4.0 < radial < 3 * 6.0  # 3 sigma of the 4 mm put in, at the 99 % pixel
    assert out["Z_d_mm"] == pytest.approx(
        np.hypot(radial, out["noise_pixel_footprint_mm"] / 2), abs=1e-3
    )
    assert out["S_2024_mm"] == pytest.approx(
        1600 * out["T_ms"] / 1000 + 48 + out["Z_d_mm"], abs=1e-3
    )


def test_errors_are_clear_and_without_traceback(tmp_path: Path) -> None:
    stops = tmp_path / "stops.csv"
    stops.write_text(format_stop_times([StopTimeMeasurement("cold", 0.2)] * 3))
    for args, message in [
        (["--reaction-time-ms", "100"], "--detection-capability-mm is required"),
        (["--detection-capability-mm", "20"], "give a reaction time, a target distance"),
        (["--reaction-time-ms", "100", "--detection-capability-mm", "50"], "above 40 mm"),
        (
            [
                "--reaction-time-ms",
                "100",
                "--detection-capability-mm",
                "20",
                "--stop-times",
                str(stops),
            ],
            "3 stop-time measurements: at least 10",
        ),
        (["add-stop-time", str(stops), "--condition", "hot", "--stop-time-ms", "5"], "cold"),
    ]:
        result = _run(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr and "Traceback" not in result.stderr


def test_empty_cell_from_mcap_gives_the_same_z_as_from_npz(tmp_path: Path) -> None:
    from flexfence.frames import Frame
    from flexfence.sensors.mcap_recording import McapRecorder

    rng = np.random.default_rng(2)
    cam = CameraModel.from_fov(16, 12, 40.0, 30.0)
    d = (2.5 + 0.006 * rng.standard_normal((30, 12, 16))).astype(np.float32)
    amplitude = np.full(d.shape, 900, np.uint16)
    npz = tmp_path / "empty.npz"
    write_recording(npz, Recording(d, amplitude, np.arange(30, dtype=np.float64) * 0.1, cam))
    mcap = tmp_path / "empty.mcap"
    with McapRecorder(mcap) as rec:
        for i in range(30):
            rec.write_frame(Frame(d[i], amplitude[i], i * 0.1, i), cam)
    args = ("--reaction-time-ms", "200", "--detection-capability-mm", "20", "--empty-cell")
    from_npz, from_mcap = _json(*args, str(npz)), _json(*args, str(mcap))
    assert from_npz["Z_d_mm"] > 0 and from_npz == from_mcap

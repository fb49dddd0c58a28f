"""The command line: sim, config show/check, errors without tracebacks."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from flexfence.config import load_config
from flexfence.sensors.recording import read_recording


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
        check=False,
    )


def test_sim_list_names_every_builtin() -> None:
    result = _run("sim", "--list")
    assert result.returncode == 0
    for name in ("empty", "cross", "touch", "box-left", "dark-clothes"):
        assert name in result.stdout


def test_sim_writes_a_recording_and_a_preview(tmp_path: Path) -> None:
    out, png = tmp_path / "run.npz", tmp_path / "run.png"
    result = _run(
        "sim", "--scenario", "cross", "--seconds", "1.5", "--out", str(out), "--preview", str(png)
    )
    assert result.returncode == 0, result.stderr
    recording = read_recording(out)
    assert recording.distance.shape == (15, 144, 176)
    assert np.allclose(np.diff(recording.timestamp), 0.1)
    assert recording.labels is not None and recording.label_names[10] == "person:walker"
    assert png.stat().st_size > 10_000
    assert "closest approach robot - walker" in result.stdout


def test_unknown_scenario_is_a_clear_error() -> None:
    result = _run("sim", "--scenario", "nobody-here")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "built-in scenarios: box-left, cross" in result.stderr


def test_bad_scenario_file_names_key_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('name = "bad"\nduration_s = -1\n')
    result = _run("sim", "--scenario-file", str(path))
    assert result.returncode == 2
    assert f"{path}:2: duration_s" in result.stderr


def test_config_show_prints_a_config_that_checks(tmp_path: Path) -> None:
    shown = _run("config", "show")
    assert shown.returncode == 0, shown.stderr
    path = tmp_path / "cell.toml"
    path.write_text(shown.stdout)
    assert _run("config", "check", str(path)).returncode == 0
    assert load_config(path).perception.offset_mm == 120.0


def test_config_check_reports_errors(tmp_path: Path) -> None:
    path = tmp_path / "cell.toml"
    path.write_text("[robot]\nport = 0\n")
    result = _run("config", "check", str(path))
    assert result.returncode == 2
    assert f"{path}:2: robot.port" in result.stderr


def test_perceive_writes_per_frame_results(tmp_path: Path) -> None:
    rec = tmp_path / "cross.npz"
    assert _run("sim", "--scenario", "cross", "--seconds", "3", "--out", str(rec)).returncode == 0
    out = tmp_path / "perceived.npz"
    result = _run(
        "perceive",
        "--input",
        str(rec),
        "--background-frames",
        "10",
        "--base-centre",
        "46,88",
        "--base-radius",
        "12",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    data = np.load(out)
    assert data["intrusion"].shape == (20, 144, 176) and data["intrusion"].dtype == bool
    assert data["regions"].dtype == np.int32
    for key in ("robot_region", "object_count", "distance_px", "distance_m", "collision"):
        assert data[key].shape == (20,)
    assert (data["robot_region"] > 0).all()


def test_perceive_refuses_bad_input(tmp_path: Path) -> None:
    rec = tmp_path / "cross.npz"
    assert _run("sim", "--scenario", "empty", "--seconds", "1", "--out", str(rec)).returncode == 0
    bad_centre = _run(
        "perceive",
        "--input",
        str(rec),
        "--background-frames",
        "5",
        "--base-centre",
        "twenty",
        "--base-radius",
        "9",
        "--out",
        str(tmp_path / "o"),
    )
    assert bad_centre.returncode == 2 and "ROW,COL" in bad_centre.stderr
    too_many = _run(
        "perceive",
        "--input",
        str(rec),
        "--background-frames",
        "50",
        "--out",
        str(tmp_path / "o.npz"),
    )
    assert too_many.returncode == 2 and "background" in too_many.stderr
    assert not (tmp_path / "o.npz").exists()


def test_calibrate_json_reports_residuals_and_truth(tmp_path: Path) -> None:
    import json

    out = tmp_path / "cal.json"
    result = _run("calibrate", "--method", "auto", "--json", "--frames", "20", "--out", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    for key in (
        "rms_residual_mm",
        "max_residual_mm",
        "true_error_mm",
        "true_error_deg",
        "base_centre_error_px",
    ):
        assert key in report
    assert report["true_error_mm"] < 10 and report["true_error_deg"] < 0.5
    assert out.exists()


def test_calibrate_refuses_collinear_manual_markers() -> None:
    result = _run(
        "calibrate", "--method", "three-point", "--frames", "20", "--marker-pixels", "1,1;1,2;1,3"
    )
    assert result.returncode == 2
    assert "collinear" in result.stderr and "Traceback" not in result.stderr


def test_perceive_saves_a_background_that_a_later_run_loads(tmp_path: Path) -> None:
    rec = tmp_path / "cross.npz"
    assert _run("sim", "--scenario", "cross", "--seconds", "2", "--out", str(rec)).returncode == 0
    bg = tmp_path / "background.npz"
    first = _run(
        "perceive",
        "--input",
        str(rec),
        "--background-frames",
        "8",
        "--save-background",
        str(bg),
        "--out",
        str(tmp_path / "a.npz"),
    )
    assert first.returncode == 0, first.stderr
    assert np.load(tmp_path / "a.npz")["intrusion"].shape[0] == 12
    second = _run(
        "perceive", "--input", str(rec), "--background", str(bg), "--out", str(tmp_path / "b.npz")
    )
    assert second.returncode == 0, second.stderr
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert np.array_equal(a["intrusion"], b["intrusion"][8:])
    other = tmp_path / "other.npz"
    assert (
        _run(
            "sim",
            "--scenario",
            "cross",
            "--seconds",
            "1",
            "--out",
            str(other),
            "--config",
            str(_small_camera(tmp_path)),
        ).returncode
        == 0
    )
    refused = _run(
        "perceive", "--input", str(other), "--background", str(bg), "--out", str(tmp_path / "c.npz")
    )
    assert refused.returncode == 2 and "Traceback" not in refused.stderr


def _small_camera(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text("[[cameras]]\nwidth_px = 88\nheight_px = 72\n")
    return path


def test_usage_errors_exit_2_without_a_traceback() -> None:
    result = _run("sim", "--bogus")
    assert result.returncode == 2
    assert "No such option" in result.stderr and "Traceback" not in result.stderr

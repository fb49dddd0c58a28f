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

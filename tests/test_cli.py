"""The command line: sim, config show/check, perceive, precedence, errors without tracebacks.

Precedence (every command): the default < the ``--config`` file < an option typed.
"""

import json
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

from flexfence.config import CellConfig, PerceptionConfig, load_config
from flexfence.frames import CameraModel
from flexfence.perception.offline import perceive_recording
from flexfence.sensors.recording import Recording, read_recording, write_recording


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
    assert recording.labels is not None and recording.label_names is not None
    assert recording.label_names[10] == "person:walker"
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
    path.write_text("[robot]\nport = 70000\n")
    result = _run("config", "check", str(path))
    assert result.returncode == 2
    assert f"{path}:2: robot.port" in result.stderr


def test_config_check_refuses_a_fast_robot_whose_goals_lie_in_its_margin(tmp_path: Path) -> None:
    """Reduced speed off at 4 m/s: the dynamic safety margin swallows the routine's goals,
    so the empty cell would stop; the check says so (and the planner stops with it)."""
    path = tmp_path / "fast.toml"
    path.write_text("[robot]\nreduced_speed = false\n[planning]\nfull_speed_tcp_mm_s = 4000\n")
    result = _run("config", "check", str(path))
    assert result.returncode == 2
    assert "planning.goals_mm: goal 0" in result.stderr and "safety margin" in result.stderr
    path.write_text(path.read_text() + "safety_margin_mm = 150\n")
    assert _run("config", "check", str(path)).returncode == 0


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
    # The same numbers as the library gives for the same recording and settings.
    recording = read_recording(rec)
    expected = perceive_recording(
        recording.distance,
        recording.amplitude,
        recording.timestamp,
        recording.camera,
        background_frames=10,
        base_centre_rc=(46.0, 88.0),
        base_radius_px=12.0,
    )
    assert set(data.files) == set(expected)
    for key, value in expected.items():
        assert np.array_equal(data[key], value, equal_nan=True), key
    assert data["frame_index"].tolist() == list(range(10, 30))
    assert np.allclose(data["timestamp"], recording.timestamp[10:])
    # The walker crosses the cell: it is seen, and the printed summary counts those frames.
    found = int(np.count_nonzero(data["object_count"]))
    assert found > 0
    assert f"frames with objects: {found} of 20" in result.stdout


# --- precedence: default < config file < option ---------------------------------------


def _tiny_recording(path: Path, n: int = 10) -> Path:
    """A 32x24 recording of a flat wall at 3 m with a 4x4 patch 150 mm nearer in every frame
    from frame 6 on: an intrusion at offsets below 150 mm, none above."""
    camera = CameraModel.from_fov(32, 24, 40.0, 30.0, camera_id="cam0")
    distance = np.full((n, 24, 32), 3.0, np.float32)
    distance[6:, 10:14, 20:24] = 2.85
    amplitude = np.full((n, 24, 32), 900, np.uint16)
    timestamp = np.arange(n, dtype=np.float64) / 10.0
    write_recording(path, Recording(distance, amplitude, timestamp, camera))
    return path


def _perceived(tmp_path: Path, name: str, *args: str) -> tuple[str, np.lib.npyio.NpzFile]:
    out = tmp_path / f"{name}.npz"
    result = _run("perceive", "--input", str(tmp_path / "tiny.npz"), "--out", str(out), *args)
    assert result.returncode == 0, result.stderr
    return result.stdout, np.load(out)


def test_perceive_precedence_default_file_flag(tmp_path: Path) -> None:
    _tiny_recording(tmp_path / "tiny.npz")
    cell = tmp_path / "cell.toml"
    cell.write_text("[perception]\noffset_mm = 200.0\nbackground_frames = 4\n")

    # Default: 120 mm (the patch is an intrusion) and 500 background frames (too many here).
    stdout, data = _perceived(tmp_path, "default", "--background-frames", "4")
    assert "offset filter 120 mm" in stdout
    assert data["intrusion"][-1].sum() == 16 and data["object_count"][-1] == 1
    too_many = _run("perceive", "--input", str(tmp_path / "tiny.npz"), "--out", "x.npz")
    assert too_many.returncode == 2 and "from 500 of them" in too_many.stderr

    # The file: 200 mm hides the patch; 4 background frames leave 6 to perceive.
    stdout, data = _perceived(tmp_path, "file", "--config", str(cell))
    assert "offset filter 200 mm" in stdout
    assert data["frame_index"].tolist() == [4, 5, 6, 7, 8, 9]
    assert not data["intrusion"].any() and not data["object_count"].any()

    # Options typed override the file: 100 mm shows the patch; 6 background frames leave 4.
    stdout, data = _perceived(
        tmp_path, "flag", "--config", str(cell), "--offset-mm", "100", "--background-frames", "6"
    )
    assert "offset filter 100 mm" in stdout
    assert data["frame_index"].tolist() == [6, 7, 8, 9]
    assert (data["intrusion"].sum(axis=(1, 2)) == 16).all()

    # An option is validated like the file: a negative offset is refused by name.
    bad = _run(
        "perceive", "--input", str(tmp_path / "tiny.npz"), "--out", "x.npz", "--offset-mm", "-5"
    )
    assert bad.returncode == 2 and "offset_mm" in bad.stderr and "Traceback" not in bad.stderr


def test_sim_seed_precedence_default_file_flag(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text("[sim]\nseed = 7\n")

    def render(name: str, *args: str) -> tuple[str, np.ndarray]:
        out = tmp_path / f"{name}.npz"
        base = ("sim", "--scenario", "empty", "--seconds", "0.1", "--out", str(out))
        result = _run(*base, *args)
        assert result.returncode == 0, result.stderr
        return result.stdout, read_recording(out).distance

    stdout, default = render("default")
    assert "seed 1" in stdout  # the scenario's own seed (empty.toml)
    stdout, from_file = render("file", "--config", str(cell))
    assert "seed 7" in stdout
    stdout, from_flag = render("flag", "--config", str(cell), "--seed", "9")
    assert "seed 9" in stdout
    _, flag_seven = render("seven", "--seed", "7")
    # The file's seed draws exactly what --seed 7 draws, and other seeds draw other noise.
    assert np.array_equal(from_file, flag_seven, equal_nan=True)
    assert not np.array_equal(from_file, default, equal_nan=True)
    assert not np.array_equal(from_file, from_flag, equal_nan=True)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _robot_sim_listens_on(*args: str) -> str:
    """Start ``flexfence robot-sim``, return the address it says it listens on, stop it."""
    with subprocess.Popen(
        [sys.executable, "-m", "flexfence.cli", "robot-sim", *args],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    ) as process:
        try:
            assert process.stderr is not None
            line = process.stderr.readline()
        finally:
            process.terminate()
            process.wait(timeout=30)
    assert "listening on" in line, line
    return line.rsplit(" ", 1)[-1].strip()


def test_robot_sim_port_precedence_default_file_flag(tmp_path: Path) -> None:
    assert CellConfig().robot.port == 7070  # the default, not started here (may be in use)
    file_port, flag_port = _free_port(), _free_port()
    cell = tmp_path / "cell.toml"
    cell.write_text(f"[robot]\nport = {file_port}\n")
    assert _robot_sim_listens_on("--config", str(cell)) == f"127.0.0.1:{file_port}"
    flag = _robot_sim_listens_on("--config", str(cell), "--port", str(flag_port))
    assert flag == f"127.0.0.1:{flag_port}"


def test_calibrate_seed_precedence_default_file_flag(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text("[sim]\nseed = 3\n")
    base = ("calibrate", "--method", "three-point", "--json", "--frames", "5")

    def report(*args: str) -> dict[str, object]:
        result = _run(*base, *args)
        assert result.returncode == 0, result.stderr
        return dict(json.loads(result.stdout))

    default, explicit_zero = report(), report("--seed", "0")
    from_file, flag_three = report("--config", str(cell)), report("--seed", "3")
    from_flag = report("--config", str(cell), "--seed", "0")
    assert default == explicit_zero  # the default seed is 0
    assert from_file == flag_three  # the file's seed is used ...
    assert from_file != default
    assert from_flag == default  # ... unless an option overrides it


def test_config_show_precedence_default_file(tmp_path: Path) -> None:
    cell = tmp_path / "cell.toml"
    cell.write_text("[perception]\noffset_mm = 90.0\n")
    shown = _run("config", "show", "--config", str(cell))
    assert shown.returncode == 0, shown.stderr
    data = tomllib.loads(shown.stdout)
    assert data["perception"]["offset_mm"] == 90.0
    assert data["perception"]["min_region_px"] == PerceptionConfig().min_region_px


def test_config_show_comments_name_every_source() -> None:
    plain = _run("config", "show")
    commented = _run("config", "show", "--comments")
    assert commented.returncode == 0, commented.stderr
    assert tomllib.loads(commented.stdout) == tomllib.loads(plain.stdout)
    lines = commented.stdout.splitlines()
    keys = [i for i, line in enumerate(lines) if line and not line.startswith(("#", "["))]
    keys = [i for i in keys if "=" in lines[i]]  # key lines (not continuation of arrays)
    for i in keys:
        assert lines[i - 1].startswith("#"), lines[i]
    offset = lines.index("offset_mm = 120.0")
    assert "Thesis 5.2.2.1" in lines[offset - 2]
    region = lines.index("min_region_px = 12")
    assert "chosen:" in " ".join(lines[region - 4 : region])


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


def test_evaluate_mode_and_method_precedence_file_flag(tmp_path: Path) -> None:
    # The defaults are the config tree's (planning.mode "combined", robot_method from the
    # calibration: "model"); here the file sets both and an option overrides the mode.
    assert CellConfig().planning.mode == "combined" and CellConfig().perception.robot_method is None
    cell = tmp_path / "cell.toml"
    cell.write_text('[planning]\nmode = "ssm"\n[perception]\nrobot_method = "thesis"\n')
    base = ("evaluate", "--scenario", "empty", "--seconds", "1", "--json", "--config", str(cell))
    flagged = _run(*base, "--mode", "off")
    assert flagged.returncode == 0, flagged.stderr
    data = json.loads(flagged.stdout)
    assert (data["mode"], data["robot_method"]) == ("off", "thesis")  # option, then file
    cell.write_text('[planning]\nmode = "off"\n[perception]\nrobot_method = "thesis"\n')
    from_file = _run(*base)
    assert from_file.returncode == 0, from_file.stderr
    data = json.loads(from_file.stdout)
    assert (data["mode"], data["robot_method"]) == ("off", "thesis")  # the file's values

"""Bad input on the command line: exit code 2, one message naming the file, key or option
and what is wrong, never a traceback (docs/safety.md, "Bad input")."""

from __future__ import annotations

import logging
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from flexfence import cli


def _flexfence(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *args: str
) -> tuple[int, str]:
    """Run the command line in this process: (exit code, stdout + stderr).

    An exception other than the CLI's own exit is a traceback for the user and fails
    the test by propagating.
    """
    monkeypatch.setattr(sys, "argv", ["flexfence", *args])
    # main() configures logging once per process; keep the test's handlers as they were.
    monkeypatch.setattr(logging, "basicConfig", lambda **_: None)
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out + out.err


def _refused(code: int, text: str, *needles: str) -> None:
    assert code == 2, text
    assert "Traceback" not in text
    for needle in needles:
        assert needle in text, text


# ------------------------------------------------------------------ config files

CONFIGS = {
    "nan-pose": (
        "[[cameras]]\nposition_m = [nan, 0.0, 4.0]\n",
        ["cameras.0.position_m", "finite number"],
    ),
    "inf-pose": (
        "[[cameras]]\nlook_at_m = [0.0, -inf, 0.0]\n",
        ["cameras.0.look_at_m", "finite number"],
    ),
    "look-at-is-position": (
        "[[cameras]]\nposition_m = [1.0, 0.0, 4.0]\nlook_at_m = [1.0, 0.0, 4.0]\n",
        ["cameras.0", "no viewing direction"],
    ),
    "up-along-axis": (
        "[[cameras]]\nposition_m = [0.0, 0.0, 4.0]\nlook_at_m = [0.0, 0.0, 0.0]\n"
        "image_up_m = [0.0, 0.0, 1.0]\n",
        ["cameras.0", "image_up_m", "viewing direction"],
    ),
    "allow-list": (
        '[robot]\nallowed_clients = ["127.0.0.1", "robot-cell.local"]\n',
        ["robot.allowed_clients", "'robot-cell.local' is not an IP address"],
    ),
    "monitor-list": (
        '[robot]\nmonitor_clients = ["10.0.0.0/33"]\n',
        ["robot.monitor_clients", "'10.0.0.0/33' is not an IP address"],
    ),
    "huge-image": (
        "[[cameras]]\nwidth_px = 100000\nheight_px = 100000\n",
        ["cameras.0.width_px", "cameras.0.height_px", "2048"],
    ),
    "warning-inside-protective": (
        "[planning]\nprotective_field_mm = 2000.0\nwarning_field_mm = 1000.0\n",
        ["planning.warning_field_mm", "inside the protective field"],
    ),
    "goal-5-m-away": (
        "[planning]\ngoals_mm = [[800.0, 500.0, 800.0], [5000.0, 0.0, 800.0]]\n",
        ["planning.goals_mm: goal 1 at (5000, 0, 800) mm", "out of the robot's reach"],
    ),
    "reaction-5-ms": (
        "[planning]\nreaction_time_ms = 5.0\n",
        ["planning.reaction_time_ms: 5 ms is below", "at least 120 ms"],
    ),
    "frame-age-below-latency": (
        "[perception]\nmax_frame_age_s = 0.05\n",
        ["perception.max_frame_age_s", "every frame would arrive stale"],
    ),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_check_refuses(
    name: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    text, needles = CONFIGS[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    code, out = _flexfence(capsys, monkeypatch, "config", "check", str(path))
    _refused(code, out, str(path), *needles)
    assert "OK" not in out


def test_config_check_accepts_the_defaults_silently(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from flexfence.config import CellConfig, to_toml

    path = tmp_path / "cell.toml"
    path.write_text(to_toml(CellConfig()))
    code, out = _flexfence(capsys, monkeypatch, "config", "check", str(path))
    assert (code, out.strip()) == (0, f"{path}: OK")


def test_a_directory_or_a_binary_file_as_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, out = _flexfence(capsys, monkeypatch, "config", "check", str(tmp_path))
    _refused(code, out, str(tmp_path), "is a directory")
    binary = tmp_path / "cell.toml"
    binary.write_bytes(b"\x00\xc0\xff\xfe" * 40)
    code, out = _flexfence(capsys, monkeypatch, "config", "check", str(binary))
    _refused(code, out, str(binary), "not a TOML text file", "byte 1")
    code, out = _flexfence(capsys, monkeypatch, "config", "show", "--config", str(binary))
    _refused(code, out, str(binary), "not a TOML text file")


# ------------------------------------------------------------------ scenario files


def test_box_without_volume_is_refused_by_its_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "box.toml"
    path.write_text(
        'name = "box"\nduration_s = 1.0\n\n[[objects]]\nname = "b"\n'
        "size_m = [0.4, 0.0, -0.3]\nposition_m = [1.5, 1.0]\n"
    )
    code, out = _flexfence(capsys, monkeypatch, "sim", "--scenario-file", str(path))
    _refused(code, out, f"{path}:6: objects.0.size_m", "longer than 0 m")


def test_binary_scenario_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "scenario.toml"
    path.write_bytes(bytes(range(256)))
    code, out = _flexfence(capsys, monkeypatch, "sim", "--scenario-file", str(path))
    _refused(code, out, str(path), "not a TOML text file", "byte 128")


# ------------------------------------------------------------------ data files


def _bomb(path: Path) -> None:
    """A tiny .npz whose one array claims 40 GB: refused from its header alone."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("distance.npy", "w") as member:
            header = {"descr": "<f4", "fortran_order": False, "shape": (1, 100000, 100000)}
            np.lib.format.write_array_header_1_0(member, header)
            member.write(bytes(1 << 16))


def _pickled(path: Path) -> None:
    np.savez(path, distance=np.array([{"frames": 1}], dtype=object))


def _mcap(path: Path) -> None:
    from mcap.writer import Writer

    with path.open("wb") as handle:
        writer = Writer(handle)
        writer.start()
        writer.finish()


DATA_FILES = {
    "zero-bytes": (lambda p: p.write_bytes(b""), "the file is empty"),
    "empty-archive": (lambda p: np.savez(p), "missing array 'distance'"),
    "pickled": (_pickled, "holds Python objects (pickled data)"),
    "zip-bomb": (_bomb, "more than 2 GiB"),
    "text": (lambda p: p.write_text("distance = 1\n"), "no zip archive"),
    "directory": (lambda p: p.mkdir(), "is a directory"),
}


@pytest.mark.parametrize("name", sorted(DATA_FILES))
def test_perceive_refuses_a_bad_recording(
    name: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    make, needle = DATA_FILES[name]
    path = tmp_path / "recording.npz"
    make(path)
    out_path = tmp_path / "out.npz"
    code, out = _flexfence(
        capsys, monkeypatch, "perceive", "--input", str(path), "--out", str(out_path)
    )
    _refused(code, out, str(path), needle)
    assert not out_path.exists()


def test_perceive_reads_mcap_by_its_content(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """An MCAP file given as a recording is read as MCAP (here: one without frames),
    not handed to numpy, whose message would speak of pickled data."""
    path = tmp_path / "run.npz"  # the wrong suffix: the content decides
    _mcap(path)
    code, out = _flexfence(
        capsys, monkeypatch, "perceive", "--input", str(path), "--out", str(tmp_path / "o.npz")
    )
    _refused(code, out, str(path))
    assert "pickle" not in out


def test_bad_background_and_calibration_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from flexfence.errors import DataFileError
    from flexfence.geometry.calibration_file import load_calibration
    from flexfence.perception.background import load_background

    _pickled(tmp_path / "bg.npz")
    with pytest.raises(DataFileError, match="pickled"):
        load_background(tmp_path / "bg.npz")
    _bomb(tmp_path / "bomb.npz")
    with pytest.raises(DataFileError, match="more than 2 GiB"):
        load_background(tmp_path / "bomb.npz")
    (tmp_path / "cal.json").mkdir()
    with pytest.raises(DataFileError, match="is a directory"):
        load_calibration(tmp_path / "cal.json")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(DataFileError, match="not a readable calibration file"):
        load_calibration(tmp_path / "bin.json")


def test_run_refuses_what_config_check_refuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The live run starts nothing (no data files, no controller) with such a config."""
    path = tmp_path / "cell.toml"
    path.write_text("[planning]\nreaction_time_ms = 5.0\n")
    data_dir = tmp_path / "data"
    code, out = _flexfence(
        capsys,
        monkeypatch,
        "run",
        "--config",
        str(path),
        "--headless",
        "--seconds",
        "1",
        "--data-dir",
        str(data_dir),
    )
    _refused(code, out, f"{path}: planning.reaction_time_ms: 5 ms is below")
    assert not data_dir.exists()


def test_safety_options_are_named_in_range_errors(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    code, out = _flexfence(
        capsys,
        monkeypatch,
        "safety",
        "--detection-capability-mm",
        "20",
        "--reaction-time-ms",
        "-5",
    )
    _refused(code, out, "--reaction-time-ms must be a number >= 0, got -5")
    assert "T_s" not in out

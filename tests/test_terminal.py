"""The operator's terminal: log lines and the one-line live status, help texts, output
paths."""

from __future__ import annotations

import io
import logging
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from rich.console import Console

from flexfence import cli

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")

STATUS = {
    "t_s": 1.0, "mode": "combined", "fps": 10.0, "reaction_ms": {"p99": 5.0},
    "stop_reason": "", "speed_fraction": 0.5, "command_reason": "ssm: person 1.20 m away",
}  # fmt: skip


class _NoKeys:
    interactive = False

    def __enter__(self) -> _NoKeys:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def wait(self, timeout_s: float) -> str:
        import time

        time.sleep(timeout_s)
        return ""


def test_a_log_record_prints_on_its_own_line_above_the_status() -> None:
    """A record logged while the live line shows goes through the same console, which
    clears the line first: it never sticks to the end of the status text."""
    logged: list[int] = []

    def status() -> dict[str, object]:
        if not logged:
            logging.getLogger("flexfence.test").warning("protective stop: no camera frame")
            logged.append(1)
        return STATUS

    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120)
    root_handlers = logging.getLogger().handlers[:]
    cli._live_status(SimpleNamespace(status=status), 0.4, keys=_NoKeys(), console=console)  # type: ignore[arg-type]
    assert logging.getLogger().handlers == root_handlers  # the run's own handlers are back
    lines = [_ANSI.sub("", line).strip("\r") for line in re.split(r"[\n\r]", out.getvalue())]
    record = [line for line in lines if "protective stop: no camera frame" in line]
    assert record, out.getvalue()
    assert all("fps" not in line for line in record)
    assert any("speed 50%" in line for line in lines)


def test_the_status_stays_one_line_however_long_the_reason() -> None:
    long = dict(STATUS, stop_reason="no camera frame for 900 ms (limit 300 ms); " * 6)
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=80)
    cli._live_status(SimpleNamespace(status=lambda: long), 0.2, keys=_NoKeys(), console=console)  # type: ignore[arg-type]
    shown = [_ANSI.sub("", line) for line in re.split(r"[\n\r]", out.getvalue())]
    status_lines = [line for line in shown if "STOP:" in line or "limit 300 ms" in line]
    assert status_lines and all(len(line) <= 80 for line in status_lines)
    assert all("STOP:" in line for line in status_lines)  # no continuation line


def _help(*args: str) -> str:
    result = subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args, "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return result.stdout


def test_help_texts_show_switches_without_a_type_and_keep_brackets() -> None:
    run_help = _help("run")
    assert "<bool>" not in run_help
    assert re.search(r"--json\s+Print one JSON summary", run_help)
    assert "config's [robot] section" in " ".join(_help("robot-sim").split())


def test_log_lines_carry_the_wall_clock_time() -> None:
    record = logging.LogRecord("flexfence.x", logging.WARNING, "", 0, "stop", None, None)
    text = logging.Formatter(cli.LOG_FORMAT, cli.LOG_DATE_FORMAT).format(record)
    assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} WARNING flexfence\.x: stop", text)


def test_an_output_into_a_missing_folder_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "no-such-folder" / "run.npz"
    monkeypatch.setattr(
        sys, "argv", ["flexfence", "sim", "--scenario", "empty", "--out", str(missing)]
    )
    monkeypatch.setattr(logging, "basicConfig", lambda **_: None)
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"--out {missing}: the folder {missing.parent} does not exist" in err
    assert not missing.parent.exists()

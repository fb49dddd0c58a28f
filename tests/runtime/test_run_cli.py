"""``flexfence run`` as a user runs it: a subprocess on 127.0.0.1."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flexfence.calibration import REFINE_POSES
from flexfence.config import CellConfig
from flexfence.geometry.calibration_file import save_calibration
from flexfence.perception.background import Background, save_background
from flexfence.runtime.components import truth_calibration
from flexfence.sim.scenario import Scenario
from flexfence.sim.world import SimWorld


def _flexfence(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flexfence.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
        check=False,
    )


@pytest.fixture
def data_dir(tmp_path: Path, cell: CellConfig, reach: Scenario, background: Background) -> Path:
    """A data directory with a background and a calibration of camera cam0."""
    data = tmp_path / "data"
    data.mkdir()
    save_background(background, data / "background-cam0.npz")
    save_calibration(truth_calibration(SimWorld(reach, cell)), data / "calibration-cam0.json")
    return data


def test_headless_json_run_prints_the_summary_and_exits_0(tmp_path: Path, data_dir: Path) -> None:
    out = _flexfence(
        "run", "--headless", "--seconds", "3", "--json", "--data-dir", str(data_dir), cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["scenario"] == "shift"
    assert summary["mode"] == "combined"  # the config's planning.mode
    assert summary["frames"] > 0
    for key in ("reaction_ms", "system_reaction_ms"):
        assert set(summary[key]) == {"count", "median", "p99", "max"}
    assert summary["reaction_ms"]["count"] >= 1
    assert isinstance(summary["protective_stops"], int)
    # The reaction threads' real-time priority: the default where permitted, else None.
    assert summary["realtime_priority"] in (None, 10)
    assert summary["contacts"] == 0
    assert "background loaded from" in out.stderr and "calibration loaded from" in out.stderr


def test_missing_files_are_acquired_and_saved(tmp_path: Path) -> None:
    config = tmp_path / "cell.toml"
    config.write_text("[perception]\nbackground_frames = 5\n")
    data = tmp_path / "fresh"
    out = _flexfence(
        "run",
        "--headless",
        "--seconds",
        "1",
        "--config",
        str(config),
        "--data-dir",
        str(data),
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    # Every camera of the default cell: cam0 above, cam1 in the back corner.
    assert "background of cam0: 5 frames acquired" in out.stderr
    assert f"automated calibration of cam0: {REFINE_POSES} poses" in out.stderr
    assert "automated calibration of cam1:" in out.stderr
    for cid in ("cam0", "cam1"):
        assert (data / f"background-{cid}.npz").exists()
        assert (data / f"calibration-{cid}.json").exists()
    assert "program reaction time" in out.stdout


def test_run_against_a_robot_address_where_no_controller_listens_keeps_it_stopped(
    tmp_path: Path, data_dir: Path
) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = _flexfence(
        "run",
        "--robot",
        f"127.0.0.1:{port}",
        "--headless",
        "--seconds",
        "2",
        "--json",
        "--data-dir",
        str(data_dir),
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    assert f"controller 127.0.0.1:{port} not reachable at start" in out.stderr
    summary = json.loads(out.stdout)
    assert summary["fault_kinds"].get("link") == 1  # one fault for the whole run
    assert "robot link down" in (summary["stop_reason_at_end"] or "")
    assert summary["goals_sent"] == 0


def test_usage_errors_exit_2(tmp_path: Path) -> None:
    out = _flexfence("run", "--mode", "fast", cwd=tmp_path)
    assert out.returncode == 2
    assert "--mode must be one of off, static-zones, speed, ssm, evasion, combined" in out.stderr
    out = _flexfence("run", "--robot", "localhost", cwd=tmp_path)
    assert out.returncode == 2 and "HOST:PORT" in out.stderr


def test_ctrl_c_stops_the_robot_then_everything_and_prints_the_summary(
    tmp_path: Path, data_dir: Path
) -> None:
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "flexfence.cli", "run", "--headless", "--data-dir", str(data_dir)],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 240
        assert proc.stderr is not None
        for line in proc.stderr:  # wait until the data files are ready (the last one's note)
            if ("background" in line and "cam1" in line) or time.monotonic() > deadline:
                break
        tasks = Path(f"/proc/{proc.pid}/task")

        def realtime_threads() -> int:
            """Threads under SCHED_FIFO (policy field of /proc/PID/task/TID/stat): the
            simulated controller's, then the runtime's link and camera once it runs."""
            n = 0
            with contextlib.suppress(OSError):
                for task in tasks.iterdir():
                    with contextlib.suppress(OSError, IndexError):
                        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
                        n += fields[38] == "1"  # field 41 of stat: the policy
            return n

        started = time.monotonic()
        while realtime_threads() < 3 and time.monotonic() - started < 60.0:
            time.sleep(0.1)
        if realtime_threads() < 3:
            time.sleep(8.0)  # no real-time scheduling here: give the start its time
        time.sleep(2.0)  # let it run a little: frames, a goal
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Ctrl-C: stopping the robot, then everything else" in err
    assert "Traceback" not in err
    # An orderly shutdown: the robot stopped, then control released and the link closed,
    # so the controller's watchdog has nothing to say.
    assert "watchdog" not in err and "not delivered" not in err, err
    assert "program reaction time" in out and "frames in" in out


def test_record_writes_an_mcap_of_the_run(tmp_path: Path, data_dir: Path) -> None:
    from flexfence.sensors.mcap_recording import read_mcap

    path = tmp_path / "run.mcap"
    out = _flexfence(
        "run",
        "--headless",
        "--seconds",
        "2",
        "--json",
        "--record",
        str(path),
        "--data-dir",
        str(data_dir),
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["record"] == str(path)
    contents = read_mcap(path)
    frames = contents.frames["cam0"]
    assert len(frames) == summary["frames"]
    assert contents.robot_states and contents.commands and contents.truth
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    # The final stop is recorded with its reason, as the event the supervisor raised (the
    # watchdogs' own stops go to the controller directly, not through the planner's
    # command channel; a planner command made after it carries the reason too).
    assert any(e.kind == "shutdown" and "runtime stopping" in e.reason for e in contents.events)

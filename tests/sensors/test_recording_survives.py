"""A recording survives what ends a run: SIGTERM, SIGKILL, a full disk.

Each fault is injected: signals to a real ``flexfence run --record`` subprocess, a
file that refuses writes with ENOSPC (``/dev/full`` for the subprocess, a fake file
object for the recorder itself), and files cut off where a killed writer left them.
"""

from __future__ import annotations

import errno
import json
import logging
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.errors import DataFileError
from flexfence.frames import Frame
from flexfence.sensors import mcap_recording
from flexfence.sensors.mcap_recording import (
    McapRecorder,
    McapReplaySource,
    RecordingError,
    read_mcap,
    read_mcap_recording,
)
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld
from sensors.live_runs import start_run


def _frames(n: int) -> tuple[Any, list[Frame]]:
    world = SimWorld(load_builtin("reach"), CellConfig(), seed=3)
    return world.cameras[0].model, [world.render(i * 0.1, i)[0][0].frame for i in range(n)]


def _same_frames(a: list[Frame], b: list[Frame]) -> bool:
    return len(a) == len(b) and all(
        x.seq == y.seq
        and x.timestamp == y.timestamp
        and x.distance.tobytes() == y.distance.tobytes()
        and x.amplitude.tobytes() == y.amplitude.tobytes()
        for x, y in zip(a, b, strict=True)
    )


class _Clock:
    """A stand-in for the recorder's ``time`` module: monotonic() as set by the test."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def monotonic(self) -> float:
        return self.now_s


# --- the reader: a file its writer never finished ---------------------------------------


def test_an_unfinished_file_reads_up_to_its_last_flush(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    camera, frames = _frames(8)
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path, cameras=[camera], flush_interval_s=3600.0)
    for frame in frames[:5]:
        rec.write_frame(frame)
    rec.flush()
    for frame in frames[5:]:  # written into the open chunk, never flushed: a SIGKILL now
        rec.write_frame(frame)
    killed = tmp_path / "killed.mcap"
    shutil.copyfile(path, killed)  # the bytes on disk at the kill
    rec.close()

    with caplog.at_level(logging.WARNING):
        contents = read_mcap(killed)
    assert contents.truncated
    assert _same_frames(contents.frames["cam0"], frames[:5])
    assert "killed.mcap was not finished" in caplog.text and "5" in caplog.text
    recording = read_mcap_recording(killed)
    assert len(recording) == 5
    with McapReplaySource(killed) as source:
        assert _same_frames([source.read() for _ in range(5)], frames[:5])
    # The finished file reads in full, without the warning.
    caplog.clear()
    full = read_mcap(path)
    assert not full.truncated and _same_frames(full.frames["cam0"], frames)
    assert "not finished" not in caplog.text


def test_a_file_cut_anywhere_reads_its_complete_chunks(tmp_path: Path) -> None:
    camera, frames = _frames(6)
    path = tmp_path / "run.mcap"
    with McapRecorder(path, cameras=[camera], compression="none") as rec:
        for frame in frames:
            rec.write_frame(frame)
            rec.flush()  # one chunk per frame
    data = path.read_bytes()
    seen = []
    for cut in np.linspace(len(data) * 0.2, len(data) - 1, 7).astype(int):
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        got = read_mcap(cut_path).frames.get("cam0", [])
        assert _same_frames(got, frames[: len(got)]), cut  # a prefix, bit for bit
        seen.append(len(got))
    assert seen == sorted(seen) and seen[-1] == len(frames)  # the cut before the summary


def test_a_broken_record_inside_an_unfinished_file_is_refused(tmp_path: Path) -> None:
    camera, frames = _frames(3)
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path, cameras=[camera], compression="none")
    for frame in frames:
        rec.write_frame(frame)
        rec.flush()
    data = bytearray(path.read_bytes())
    rec.close()
    data[len(data) // 2] ^= 0xFF  # a flipped byte in a complete chunk: its CRC fails
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    with pytest.raises(DataFileError, match=r"broken\.mcap: unreadable MCAP"):
        read_mcap(broken)


def test_the_recorder_flushes_at_least_every_interval(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    clock = _Clock()
    monkeypatch.setattr(mcap_recording, "time", clock)
    camera, frames = _frames(20)
    path = tmp_path / "run.mcap"
    rec = McapRecorder(path, cameras=[camera], flush_interval_s=0.5)
    for frame in frames:
        clock.now_s += 0.1  # 10 frames a second
        rec.write_frame(frame)
    killed = tmp_path / "killed.mcap"
    shutil.copyfile(path, killed)
    rec.close()
    got = read_mcap(killed).frames["cam0"]
    # What a kill loses: the frames since the last flush, at most 0.5 s of them.
    assert len(frames) - 5 <= len(got) < len(frames)
    assert _same_frames(got, frames[: len(got)])


# --- the recorder on a full disk ------------------------------------------------------------


class _FullDisk:
    """A file that takes ``room`` bytes and then refuses every write with ENOSPC."""

    def __init__(self, path: Path, room: int) -> None:
        self._file = open(path, "wb")
        self.room = room

    def write(self, data: bytes) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self._file.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def test_a_full_disk_is_a_recording_error_and_keeps_what_was_flushed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    camera, frames = _frames(10)
    path = tmp_path / "run.mcap"
    files: list[_FullDisk] = []

    def full_open(name: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        if mode == "wb":
            files.append(_FullDisk(Path(name), room=900_000))
            return files[-1]
        return open(name, mode, *args, **kwargs)

    monkeypatch.setattr(mcap_recording, "open", full_open, raising=False)
    rec = McapRecorder(path, cameras=[camera], compression="none")
    written = 0
    with pytest.raises(RecordingError, match=r"run\.mcap: recording failed: No space left"):
        for frame in frames:
            rec.write_frame(frame)
            rec.flush()
            written += 1
    assert 0 < written < len(frames)
    assert rec.error is not None and rec.error.errno == errno.ENOSPC
    with pytest.raises(RecordingError):  # every later write too, at once
        rec.write_event(1.0, "late", "after the disk filled")
    rec.close()  # no exception: the file stays as it was
    monkeypatch.undo()
    contents = read_mcap(path)
    assert contents.truncated and _same_frames(contents.frames["cam0"], frames[:written])


# --- a live run ended by a signal or a full disk ---------------------------------------------


def _wait_recording(proc: subprocess.Popen[str], path: Path, size: int, timeout_s: float) -> None:
    """Wait until the run has written ``size`` bytes of recording (frames have come)."""
    deadline = time.monotonic() + timeout_s
    while not (path.exists() and path.stat().st_size >= size):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "the run wrote no recording"
        time.sleep(0.1)


def test_sigterm_is_an_orderly_stop_that_finishes_the_recording(
    tmp_path: Path, run_data_dir: Path
) -> None:
    path = tmp_path / "run.mcap"
    proc = start_run(tmp_path, run_data_dir, "--record", str(path))
    try:
        _wait_recording(proc, path, 500_000, timeout_s=120)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "SIGTERM: stopping the robot, then everything else" in err
    assert "Traceback" not in err
    summary = json.loads(out)
    assert summary["seconds"] < 60 and summary["record_error"] is None
    contents = read_mcap(path)  # finished: summary and index
    assert not contents.truncated
    assert len(contents.frames["cam0"]) == summary["frames"] > 0
    # The robot was stopped first: the shutdown stop is in the recording.
    assert any(e.kind == "shutdown" for e in contents.events)


def test_sigkill_leaves_a_recording_readable_up_to_the_last_second(
    tmp_path: Path, run_data_dir: Path
) -> None:
    path = tmp_path / "run.mcap"
    proc = start_run(tmp_path, run_data_dir, "--record", str(path))
    try:
        _wait_recording(proc, path, 1_000_000, timeout_s=120)
        time.sleep(1.0)
        proc.kill()
        killed_at_s = time.time()
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    contents = read_mcap(path)
    assert contents.truncated
    frames = contents.frames["cam0"]
    assert len(frames) >= 5
    offset = float(contents.metadata["flexfence.clock"]["epoch_offset_s"])
    last_frame_epoch_s = frames[-1].timestamp + offset
    # At most about the last second is lost (a flush every 0.5 s, the recorder's queue).
    assert killed_at_s - last_frame_epoch_s < 1.5


def test_a_full_disk_stops_the_run_with_its_reason(tmp_path: Path, run_data_dir: Path) -> None:
    # /dev/full takes every open and refuses every write with ENOSPC.
    proc = start_run(tmp_path, run_data_dir, "--record", "/dev/full")
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    assert "Traceback" not in err
    assert "error: the run ended with a protective stop: " in err
    assert "No space left on device" in err
    summary = json.loads(out)  # the summary is printed
    assert summary["seconds"] < 30  # ended by the fault, not by --seconds 60
    assert summary["fault_kinds"].get("recorder") == 1
    assert "No space left on device" in summary["record_error"]


def test_record_into_a_directory_is_refused(tmp_path: Path, run_data_dir: Path) -> None:
    proc = start_run(tmp_path, run_data_dir, "--record", str(tmp_path))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert f"--record {tmp_path}" in err and "Traceback" not in err

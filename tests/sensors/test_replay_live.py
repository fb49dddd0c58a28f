"""``flexfence run --replay``: a recorded run of the default cell replays to the same
perception results and commands; a depth recording of another tool plays too."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.frames import CameraModel
from flexfence.geometry.calibration_file import save_calibration
from flexfence.perception.background import BackgroundBuilder, save_background
from flexfence.runtime.components import acquire_background_sim, truth_calibration
from flexfence.sensors.mcap_recording import read_mcap
from flexfence.sensors.replay import same_value
from flexfence.sim.scenario import load_builtin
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


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Backgrounds (20 frames) and exact calibrations of both cameras of the default cell."""
    cell, reach = CellConfig(), load_builtin("reach")
    data = tmp_path_factory.mktemp("data")
    world = SimWorld(reach, cell)
    for k, camera in enumerate(cell.cameras):
        background = acquire_background_sim(reach, cell, seed=1, n_frames=20, camera_index=k)
        save_background(background, data / f"background-{camera.id}.npz")
        save_calibration(truth_calibration(world, k), data / f"calibration-{camera.id}.json")
    return data


@pytest.fixture(scope="module")
def recorded(data_dir: Path) -> Path:
    """A 4 s live run of the default cell recorded with ``flexfence run --record``."""
    path = data_dir.parent / "run.mcap"
    out = _flexfence(
        "run",
        "--seconds",
        "4",
        "--headless",
        "--data-dir",
        str(data_dir),
        "--record",
        str(path),
        cwd=data_dir.parent,
    )
    assert out.returncode == 0, out.stderr
    return path


def test_a_recorded_run_replays_to_the_same_results_and_commands(
    tmp_path: Path, data_dir: Path, recorded: Path
) -> None:
    replayed = tmp_path / "replay.mcap"
    common = ("--headless", "--json", "--data-dir", str(data_dir))
    out = _flexfence(
        "run", "--replay", str(recorded), "--record", str(replayed), *common, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    summary = json.loads(out.stdout)
    original = read_mcap(recorded)
    n_frames = len(original.frames["cam0"])
    assert summary["replay"] == "flexfence" and summary["robot"] == "recorded"
    assert summary["cameras"] == ["cam0", "cam1"]
    assert summary["finished"] and summary["frames_recorded"] == n_frames
    # The recording's end is a stop, with its reason, as a camera that stops sending.
    assert "end of the recording" in summary["stop_reason_at_end"]
    same = summary["compared_with_recording"]
    assert same["results_recorded"] == len(original.results) + len(original.fused) > 0
    assert same["commands_recorded"] == len(original.commands) > 0
    # Nearly every recorded frame was perceived again (a frame either run skipped under
    # load is not compared) ...
    assert same["results_compared"] >= 0.8 * same["results_recorded"]
    assert same["commands_compared"] >= 0.8 * same["commands_recorded"]
    # ... and came out bit for bit the same (docs/cameras.md: where the clock could differ).
    assert same["results_identical"] == same["results_compared"]
    assert same["commands_identical"] == same["commands_compared"]

    # Read back independently from the replay's own recording: every result field but
    # the stage timings is identical for the captures both runs perceived.
    again = read_mcap(replayed)
    mine = {(r["camera_id"], r["timestamp"]): r for r in again.results}
    matched = 0
    for result in original.results:
        key = (result["camera_id"], result["timestamp"])
        if key in mine:
            matched += 1
            for name, value in result.items():
                if name != "timings_ms":
                    assert same_value(mine[key][name], value), (key, name)
    assert matched >= 0.8 * len(original.results)
    # The replay sent its commands to the recorded robot: nowhere.
    assert summary["moves_sent"] + summary["stops_sent"] >= 1


# --- a depth recording of another tool --------------------------------------------------


CAMERA = CameraModel(32, 24, 30.0, 30.0, 16.0, 12.0, "cam0")
K = [30.0, 0.0, 15.5, 0.0, 30.0, 11.5, 0.0, 0.0, 1.0]  # Foxglove: pixel centres at integers


def _z_image(z_m: np.ndarray, box: bool) -> np.ndarray:
    z = z_m.copy()
    if box:
        z[8:16, 10:20] = 1.2  # a box 1.2 m from the camera, on a floor 2.5 m away
    z[0, 0] = 0.0  # no measurement
    return z


def write_foxglove_depth(path: Path, encoding: str, n_frames: int, box_from: int) -> None:
    """An MCAP of JSON foxglove.RawImage z-depth images and a CameraCalibration, as a
    ROS bridge or the Foxglove SDK writes them (frame_id of the optical frame)."""
    from mcap.writer import Writer

    floor = np.full((24, 32), 2.5)
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        image_schema = writer.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        cal_schema = writer.register_schema("foxglove.CameraCalibration", "jsonschema", b"{}")
        image = writer.register_channel("/camera/depth/image_rect_raw", "json", image_schema)
        info = writer.register_channel("/camera/depth/camera_info", "json", cal_schema)
        frame_id = "camera_depth_optical_frame"
        for i in range(n_frames):
            t_ns = 1_700_000_000_000_000_000 + i * 100_000_000  # epoch times, 10 Hz
            stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
            if i == 0:
                calibration = {
                    "timestamp": stamp,
                    "frame_id": frame_id,
                    "width": 32,
                    "height": 24,
                    "distortion_model": "plumb_bob",
                    "D": [0.0] * 5,
                    "K": K,
                    "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                    "P": [30.0, 0, 15.5, 0, 0, 30.0, 11.5, 0, 0, 0, 1, 0],
                }
                writer.add_message(info, t_ns, json.dumps(calibration).encode(), t_ns)
            z = _z_image(floor, i >= box_from)
            if encoding == "32FC1":
                pixels, step = z.astype("<f4"), 32 * 4
            else:
                pixels, step = np.rint(z * 1000).astype("<u2"), 32 * 2
            message = {
                "timestamp": stamp,
                "frame_id": frame_id,
                "width": 32,
                "height": 24,
                "encoding": encoding,
                "step": step,
                "data": base64.b64encode(pixels.tobytes()).decode(),
            }
            writer.add_message(image, t_ns, json.dumps(message).encode(), t_ns)
        writer.finish()


@pytest.mark.parametrize("encoding", ["16UC1", "mono16", "32FC1"])
def test_a_foxglove_depth_recording_plays_with_radial_distance(
    tmp_path: Path, encoding: str
) -> None:
    from flexfence.sensors.depth import ray_scale
    from flexfence.sensors.replay import load_replay

    path = tmp_path / "other.mcap"
    write_foxglove_depth(path, encoding, n_frames=3, box_from=1)
    data = load_replay(path, ["cam0"])
    assert data.source == "foxglove" and not data.robot_states
    assert data.cameras == [CAMERA]  # the cell's id; K's centre moved by half a pixel
    assert any("camera_depth_optical_frame as cam0" in note for note in data.notes)
    frame = data.captures[1]
    assert frame.camera_id == "cam0" and frame.distance.dtype == np.float32
    assert frame.timestamp == pytest.approx(1_700_000_000.1, abs=1e-6)
    assert np.isnan(frame.distance[0, 0])  # 0 = no measurement
    radial = ray_scale(CAMERA)
    assert frame.distance[23, 31] == pytest.approx(2.5 * radial[23, 31], abs=1e-5)
    assert frame.distance[23, 31] > 2.5 + 0.05  # a corner ray is longer than its z
    assert frame.distance[12, 15] == pytest.approx(1.2 * radial[12, 15], abs=1e-5)
    assert not np.isnan(data.captures[0].distance[12, 15])


def test_the_fence_perceives_a_foxglove_recording_of_another_camera(tmp_path: Path) -> None:
    """A user's own camera: a background from its empty-cell frames, then the replay finds
    the box that comes in (the planner stops: no robot state in such a recording)."""
    from flexfence.sensors.replay import load_replay

    path = tmp_path / "other.mcap"
    write_foxglove_depth(path, "16UC1", n_frames=12, box_from=6)
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    builder = BackgroundBuilder(CAMERA, 5)
    for frame in load_replay(path, ["cam0"]).captures[:5]:
        builder.add(frame.distance, frame.amplitude)
    save_background(builder.finish(created_s=0.0), data_dir / "background-cam0.npz")
    config = tmp_path / "cell.toml"
    config.write_text(
        '[perception]\nrobot_method = "thesis"\n\n[[cameras]]\nid = "cam0"\ntype = "replay"\n'
        f"replay_file = '{path}'\nwidth_px = 32\nheight_px = 24\n"
        "intrinsics = [30.0, 30.0, 16.0, 12.0]\n"
    )
    out_path = tmp_path / "replayed.mcap"
    out = _flexfence(
        "run",
        "--config",
        str(config),
        "--headless",
        "--json",
        "--data-dir",
        str(data_dir),
        "--record",
        str(out_path),
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["replay"] == "foxglove" and summary["finished"]
    assert summary["frames"] >= 10
    assert "link" in summary["fault_kinds"]  # no robot in the recording: stopped
    results = read_mcap(out_path).results
    assert results
    empty = [r for r in results if r["timestamp"] < 1_700_000_000.55]
    boxed = [r for r in results if r["timestamp"] > 1_700_000_000.55]
    assert empty and boxed
    assert all(len(r["object_regions"]) == 0 for r in empty)
    assert all(len(r["object_regions"]) == 1 for r in boxed)
    assert all(r["intrusion"][8:16, 10:20].mean() > 0.8 for r in boxed)


def test_bad_replay_inputs_exit_2_with_the_reason(tmp_path: Path) -> None:
    out = _flexfence("run", "--replay", str(tmp_path / "missing.mcap"), cwd=tmp_path)
    assert out.returncode == 2 and "no such file" in out.stderr
    assert "Traceback" not in out.stderr


def test_a_recording_of_one_camera_cannot_feed_a_cell_of_two(tmp_path: Path) -> None:
    from flexfence.errors import DataFileError
    from flexfence.sensors.replay import load_replay

    path = tmp_path / "other.mcap"
    write_foxglove_depth(path, "16UC1", n_frames=2, box_from=9)
    with pytest.raises(DataFileError, match="perceives with cameras cam0, cam1; the recording"):
        load_replay(path, ["cam0", "cam1"])


def _replay_in_process(
    recorded: Path, data_dir: Path, robot: tuple[str, int], seconds: float
) -> dict:
    from flexfence.runtime.exchange import Exchange
    from flexfence.runtime.replay_run import ReplayRun, load_data_files
    from flexfence.sensors.replay import load_replay

    cell = CellConfig()
    data = load_replay(recorded, ["cam0", "cam1"])
    exchange = Exchange()
    backgrounds, calibrations, _ = load_data_files(exchange, data.cameras, data_dir, 0.0)
    run = ReplayRun(
        cell,
        load_builtin("shift"),
        data=data,
        backgrounds=backgrounds,
        calibrations=calibrations,
        mode="combined",
        robot=robot,
        exchange=exchange,
    )
    try:
        run.start()
        run.finished.wait(seconds)
    finally:
        run.stop()
    return run.summary()


def test_with_a_controller_the_replay_drives_it_instead_of_the_recorded_robot(
    data_dir: Path, recorded: Path
) -> None:
    from flexfence.runtime.controller_thread import ControllerThread

    controller = ControllerThread().start()
    try:
        summary = _replay_in_process(recorded, data_dir, ("127.0.0.1", controller.port), 2.0)
    finally:
        controller.stop()
    assert summary["robot"] == "controller" and "moves_sent" not in summary
    assert summary["frames"] > 0
    # The controller's robot is not the recorded one: no link fault, the results are
    # compared (the states differ: they need not be identical).
    assert "link" not in summary["fault_kinds"]
    assert summary["compared_with_recording"]["results_compared"] > 0


def test_an_unreachable_controller_is_a_link_fault_not_a_crash(
    data_dir: Path, recorded: Path
) -> None:
    import socket

    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    summary = _replay_in_process(recorded, data_dir, ("127.0.0.1", port), 1.0)
    assert summary["fault_kinds"].get("link") == 1
    assert summary["stop_reason_at_end"] is not None

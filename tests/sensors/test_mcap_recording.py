"""MCAP recordings: frames replay bit for bit, perception over them gives identical results,
every message kind round-trips, malformed files give clear errors."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.errors import DataFileError, DeviceError
from flexfence.evaluation.perception_quality import base_in_image
from flexfence.frames import CameraModel, Frame
from flexfence.perception.background import BackgroundBuilder
from flexfence.perception.pipeline import PerceptionPipeline, PerceptionResult
from flexfence.planning.command import Command
from flexfence.robot.state import RobotState
from flexfence.sensors.mcap_recording import (
    McapRecorder,
    McapReplaySource,
    decode_value,
    encode_value,
    read_mcap,
    read_mcap_recording,
)
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld

BACKGROUND_FRAMES = 5


def _sim_frames(n: int = 40) -> tuple[SimWorld, list[Frame]]:
    # "cross": the walker enters the cell during these four seconds
    world = SimWorld(load_builtin("cross"), CellConfig(), seed=3)
    period = 1.0 / world.cameras[0].config.frame_rate_hz
    return world, [world.render(i * period, i)[0][0].frame for i in range(n)]


def _same_frame(a: Frame, b: Frame) -> bool:
    return (
        a.distance.dtype == b.distance.dtype
        and a.distance.tobytes() == b.distance.tobytes()  # NaNs included, bit for bit
        and a.amplitude.tobytes() == b.amplitude.tobytes()
        and a.timestamp == b.timestamp
        and a.seq == b.seq
        and a.camera_id == b.camera_id
    )


def _pipeline(world: SimWorld, frames: list[Frame]) -> PerceptionPipeline:
    camera = world.cameras[0].model
    builder = BackgroundBuilder(camera, BACKGROUND_FRAMES)
    for frame in frames[:BACKGROUND_FRAMES]:
        builder.add(frame.distance, frame.amplitude)
    centre, radius = base_in_image(world)
    return PerceptionPipeline(
        camera, builder.finish(created_s=0.0), base_centre_rc=centre, base_radius_px=radius
    )


def _result_fields(result: PerceptionResult) -> dict[str, Any]:
    return {
        f.name: getattr(result, f.name)
        for f in dataclasses.fields(result)
        if f.name != "timings_ms"  # wall time, never the same twice
    }


def _assert_same(a: Any, b: Any, where: str) -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.tobytes() == b.tobytes(), where
    elif isinstance(a, float) and isinstance(b, float) and np.isnan(a):
        assert np.isnan(b), where
    elif isinstance(a, tuple | list):
        assert len(a) == len(b), where
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y, where)
    else:
        assert a == b, where


def test_frames_replay_bit_for_bit_and_perception_agrees(tmp_path: Path) -> None:
    world, frames = _sim_frames()
    camera = world.cameras[0].model
    assert any(np.isnan(f.distance).any() for f in frames)  # invalid pixels are in the test
    path = tmp_path / "run.mcap"
    with McapRecorder(path, cameras=[camera]) as rec:
        for frame in frames:
            rec.write_frame(frame)  # the model was given to the recorder

    with McapReplaySource(path) as source:
        assert source.camera == camera and source.camera.camera_id == camera.camera_id
        replayed = [source.read() for _ in frames]
        with pytest.raises(DeviceError, match="end of recording after 40 frames"):
            source.read()
    assert all(_same_frame(a, b) for a, b in zip(frames, replayed, strict=True))

    live, again = _pipeline(world, frames), _pipeline(world, replayed)
    objects_seen = 0
    for original, copy in zip(
        frames[BACKGROUND_FRAMES:], replayed[BACKGROUND_FRAMES:], strict=True
    ):
        a, b = live.process(original), again.process(copy)
        objects_seen += a.object_count
        fa, fb = _result_fields(a), _result_fields(b)
        assert fa.keys() == fb.keys()
        for key in fa:
            _assert_same(fa[key], fb[key], f"frame {original.seq}: {key}")
    assert objects_seen > 0  # the walker was found: the comparison covered real results


def test_results_states_commands_events_round_trip(tmp_path: Path) -> None:
    world, frames = _sim_frames(12)
    pipeline = _pipeline(world, frames)
    results = [pipeline.process(f) for f in frames[BACKGROUND_FRAMES:]]
    state = RobotState(
        t_s=0.55,
        q_rad=np.array([0.1, -0.2, 0.3, 0.0, np.pi, 1e-17]),
        T_base_tcp=np.eye(4),
        tcp_velocity_m_s=np.array([0.1, 0.0, -0.05]),
        mode="LINEAR",
        stopped=True,
        moving=False,
        error_code=3,
    )
    goal = np.eye(4)
    goal[:3, 3] = [0.4, -0.1, 0.6]
    commands = [
        Command(goal, 0.35, "LINEAR", reason="person near", numbers={"separation_m": 0.61}),
        Command.stop_with("no frame", age_s=float("inf")),
    ]
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        for frame, result in zip(frames[BACKGROUND_FRAMES:], results, strict=True):
            rec.write_frame(frame, world.cameras[0].model)
            rec.write_result(result)
        rec.write_robot_state(state)
        rec.write_command(commands[0], t_s=0.6)
        rec.write_command(commands[1])  # at the latest time written: the last frame's
        rec.write_event(0.7, "protective_stop", "no frame for 0.3 s", level="warning")
    contents = read_mcap(path)

    assert len(contents.results) == len(results)
    for original, back in zip(results, contents.results, strict=True):
        for key, value in _result_fields(original).items():
            if isinstance(value, tuple):
                value = list(value)
            _assert_same(value, back[key], key)
        assert back["timings_ms"].keys() == original.timings_ms.keys()

    (back_state,) = contents.robot_states
    for f in dataclasses.fields(state):
        _assert_same(getattr(state, f.name), getattr(back_state, f.name), f.name)
    (t0, c0), (t1, c1) = contents.commands
    assert (t0, t1) == (0.6, frames[-1].timestamp)
    assert (
        c0.goal is not None
        and np.array_equal(c0.goal, goal)
        and c0.mode == "LINEAR"
        and c0.speed_fraction == 0.35
    )
    assert c0.numbers == {"separation_m": 0.61} and c0.reason == "person near"
    assert c1.stop and c1.goal is None and c1.numbers == {"age_s": float("inf")}
    (event,) = contents.events
    assert (event.t_s, event.kind, event.reason, event.level) == (
        0.7,
        "protective_stop",
        "no frame for 0.3 s",
        3,
    )


def test_messages_are_strict_json_with_foxglove_schemas(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    world, frames = _sim_frames(6)
    path = tmp_path / "run.mcap"
    with McapRecorder(path) as rec:
        rec.write_frame(frames[0], world.cameras[0].model)
        rec.write_command(Command.stop_with("test", value=float("nan")))
    seen: dict[str, str] = {}
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            json.loads(message.data, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
            seen[channel.topic] = schema.name
            if schema.name == "foxglove.RawImage":
                body = json.loads(message.data)
                assert body["step"] * body["height"] == len(
                    __import__("base64").b64decode(body["data"])
                )
    assert seen == {
        "/cam0/camera_model": "flexfence.CameraModel",
        "/cam0/calibration": "foxglove.CameraCalibration",
        "/cam0/distance": "foxglove.RawImage",
        "/cam0/amplitude": "foxglove.RawImage",
        "/cam0/distance_mm": "foxglove.RawImage",
        "/planner/command": "flexfence.Command",
    }


def test_calibration_message_uses_integer_pixel_centres(tmp_path: Path) -> None:
    camera = CameraModel(8, 6, 10.0, 11.0, 4.0, 3.0, "c1")
    path = tmp_path / "cal.mcap"
    with McapRecorder(path) as rec:
        rec.write_camera(camera)
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        for _s, _channel, message in make_reader(stream).iter_messages(topics=["/c1/calibration"]):
            K = json.loads(message.data)["K"]
            assert K == [10.0, 0.0, 3.5, 0.0, 11.0, 2.5, 0.0, 0.0, 1.0]
    assert read_mcap(path).cameras == {"c1": camera}


def test_encode_value_round_trips_every_kind() -> None:
    value = {
        "a": np.arange(40, dtype=np.int32).reshape(5, 8),
        "b": np.array([np.nan, np.inf, -1.0], np.float64),
        "c": np.zeros((3, 3), bool),
        "d": float("nan"),
        "e": (1, 2),
        "f": None,
        "g": np.float32(2.5),
    }
    back = decode_value(json.loads(json.dumps(encode_value(value), allow_nan=False)))
    for key in ("a", "b", "c"):
        _assert_same(value[key], back[key], key)
    # JSON's NaN is null: a NaN number outside an array reads back as None (read_mcap
    # restores the NaN of a result's fields, which the message lists).
    assert back["d"] is None and back["e"] == [1, 2] and back["f"] is None and back["g"] == 2.5
    assert encode_value(value)["b"]["values"] == [None, "inf", -1.0]


def test_recorder_refuses_what_it_cannot_replay(tmp_path: Path) -> None:
    _, frames = _sim_frames(1)
    rec = McapRecorder(tmp_path / "x.mcap")
    with rec, pytest.raises(ValueError, match="give its CameraModel"):
        rec.write_frame(frames[0])
    with pytest.raises(ValueError, match="closed"):
        rec.write_event(0.0, "late", "after close")
    with McapRecorder(tmp_path / "y.mcap") as rec2, pytest.raises(ValueError, match="non-negative"):
        rec2.write_event(-1.0, "early", "before zero")
    with pytest.raises(ValueError, match="compression"):
        McapRecorder(tmp_path / "z.mcap", compression="gzip")


def test_malformed_files_are_data_file_errors(tmp_path: Path) -> None:
    with pytest.raises(DataFileError, match="no such file"):
        read_mcap(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(DataFileError, match="MCAP"):
        read_mcap(junk)
    world, frames = _sim_frames(3)
    good = tmp_path / "good.mcap"
    with McapRecorder(good, compression="none") as rec:
        for frame in frames:
            rec.write_frame(frame, world.cameras[0].model)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    # Cut before its first chunk ended: nothing of it is readable, said with the file's name.
    assert read_mcap(cut).truncated and not read_mcap(cut).frames
    with pytest.raises(DataFileError, match=r"cut\.mcap: no camera"):
        read_mcap_recording(cut)
    with pytest.raises(DataFileError, match="no camera 'camX'; cameras: cam0"):
        read_mcap_recording(good, "camX")


def test_record_command_writes_frames_and_truth(tmp_path: Path) -> None:
    out = tmp_path / "touch.mcap"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "flexfence.cli",
            "record",
            "--scenario",
            "touch",
            "--seconds",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "wrote 10 frames of cam0" in result.stdout
    recording = read_mcap_recording(out)
    assert recording.distance.shape == (10, 144, 176)
    assert np.allclose(np.diff(recording.timestamp), 0.1)
    assert recording.labels is not None and recording.label_names is not None
    assert recording.label_names[2] == "robot"
    # The frames are those the simulated world renders for the same scenario and seed.
    world = SimWorld(load_builtin("touch"), CellConfig())
    frame = [world.render(i * 0.1, i)[0][0].frame for i in range(4)][3]  # the rng in order
    assert frame.distance.tobytes() == recording.distance[3].tobytes()
    contents = read_mcap(out)
    assert len(contents.truth) == 10 and contents.metadata["flexfence.run"]["scenario"] == "touch"
    assert np.allclose(contents.truth[3]["robot_joints_rad"], world.truth_at(0.3).robot_joints_rad)


def test_channels_of_other_encodings_are_skipped(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        other = writer.register_channel("/other", "cdr", 0)
        writer.add_message(other, log_time=1, data=b"\x00\x01\x02", publish_time=1)
        schema = writer.register_schema("foxglove.Log", "jsonschema", b"{}")
        events = writer.register_channel("/events", "json", schema)
        body = {"t_s": 0.5, "name": "reset", "message": "operator", "level": 2}
        writer.add_message(events, log_time=2, data=json.dumps(body).encode(), publish_time=2)
        writer.finish()
    contents = read_mcap(path)
    assert [(e.kind, e.reason) for e in contents.events] == [("reset", "operator")]
    assert not contents.frames


def test_viewer_image_is_distance_in_millimetres(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    d = np.array([[1.2344, np.nan], [70.0, 0.0]], np.float32)
    frame = Frame(d, np.zeros((2, 2), np.uint16), 0.0)
    path = tmp_path / "v.mcap"
    with McapRecorder(path) as rec:
        rec.write_frame(frame, CameraModel(2, 2, 1.0, 1.0, 1.0, 1.0))
    with open(path, "rb") as stream:
        (message,) = [m for _s, _c, m in make_reader(stream).iter_messages(["/cam0/distance_mm"])]
    body = json.loads(message.data)
    mm = np.frombuffer(__import__("base64").b64decode(body["data"]), "<u2").reshape(2, 2)
    assert mm.tolist() == [[1234, 0], [65535, 0]]  # NaN -> 0, beyond 65.535 m clipped
    without = tmp_path / "w.mcap"
    with McapRecorder(without, viewer_images=False) as rec:
        rec.write_frame(frame, CameraModel(2, 2, 1.0, 1.0, 1.0, 1.0))
    with open(without, "rb") as stream:
        assert not list(make_reader(stream).iter_messages(["/cam0/distance_mm"]))


def test_record_command_usage_errors(tmp_path: Path) -> None:
    out = str(tmp_path / "x.mcap")
    for args, message in [
        (["--out", out], "give exactly one of --scenario NAME or --scenario-file FILE"),
        (["--scenario", "cross", "--seconds", "-1", "--out", out], "--seconds must be positive"),
    ]:
        result = subprocess.run(
            [sys.executable, "-m", "flexfence.cli", "record", *args],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert result.returncode == 2 and message in result.stderr, result.stderr
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_two_cameras_replay_separately(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    cams = [CameraModel.from_fov(8, 6, 40.0, 30.0, cid) for cid in ("cam0", "cam1")]
    frames = {
        cam.camera_id: [
            Frame(
                rng.uniform(1, 4, cam.shape).astype(np.float32),
                rng.integers(0, 4000, cam.shape).astype(np.uint16),
                0.1 * i,
                i,
                cam.camera_id,
            )
            for i in range(4)
        ]
        for cam in cams
    }
    path = tmp_path / "two.mcap"
    with McapRecorder(path) as rec:
        for i in range(4):
            for cam in cams:
                rec.write_frame(frames[cam.camera_id][i], cam)
    for camera_id in (None, "cam0", "cam1"):
        expected = frames[camera_id or "cam0"]
        with McapReplaySource(path, camera_id) as source:
            assert source.camera.camera_id == (camera_id or "cam0")
            got = [source.read() for _ in range(4)]
            with pytest.raises(DeviceError):
                source.read()
        assert all(_same_frame(a, b) for a, b in zip(expected, got, strict=True))
    recording = read_mcap_recording(path, "cam1")
    assert recording.camera == cams[1] and recording.labels is None
    assert recording.distance.tobytes() == np.stack([f.distance for f in frames["cam1"]]).tobytes()


def test_a_recorded_run_replays_to_its_recorded_results(tmp_path: Path) -> None:
    # A live run records its frames and results; offline, the frames replayed through a
    # fresh pipeline give back the recorded results, field for field and bit for bit.
    world, frames = _sim_frames(30)
    camera = world.cameras[0].model
    path = tmp_path / "live.mcap"
    live = _pipeline(world, frames)
    with McapRecorder(path, cameras=[camera]) as rec:
        for i, frame in enumerate(frames):
            rec.write_frame(frame)
            if i >= BACKGROUND_FRAMES:
                rec.write_result(live.process(frame))
    recorded = read_mcap(path).results

    with McapReplaySource(path) as source:
        played = [source.read() for _ in frames]
    offline = _pipeline(world, played)  # the background too is built from the file's frames
    replayed = [offline.process(frame) for frame in played[BACKGROUND_FRAMES:]]
    assert len(replayed) == len(recorded)
    assert sum(r.object_count for r in replayed) > 0
    for result, back in zip(replayed, recorded, strict=True):
        for key, value in _result_fields(result).items():
            _assert_same(list(value) if isinstance(value, tuple) else value, back[key], key)


def test_a_fused_run_of_two_cameras_replays_to_its_results(tmp_path: Path) -> None:
    # The default cell's two cameras, fused (model method) in a lock-step run: the
    # recording holds both cameras' frames; replayed with the second as companion,
    # through a fresh copy of the same perception, it gives back the fused results.
    import copy

    from flexfence.evaluation.campaign import lockstep_cell_data
    from flexfence.perception.fusion import FusedResult
    from flexfence.runtime.lockstep import run_lockstep

    config = CellConfig()
    cell = lockstep_cell_data(config, "model", 0)
    offline = copy.deepcopy(cell.perception)
    steps = [
        s
        for s in run_lockstep(
            load_builtin("reach"),
            config,
            seed=4,
            seconds=4.0,
            mode="combined",
            robot_method="model",
            background=cell.background,
            calibration=cell.calibration,
            perception=copy.deepcopy(cell.perception),
        )
        if s.result is not None and s.frame is not None
    ]
    frames = [s.frame for s in steps if s.frame is not None]
    path = tmp_path / "fused.mcap"
    cameras = [f.camera_id for f in (frames[0], *frames[0].companions)]
    assert cameras == ["cam0", "cam1"]
    models = [offline.pipelines[0].camera, offline.pipelines[1].camera]
    with McapRecorder(path, cameras=models) as rec:
        for s, frame in zip(steps, frames, strict=True):
            rec.write_frame(frame)
            rec.write_result(s.result)
    contents = read_mcap(path)
    assert len(contents.frames["cam1"]) == len(steps)
    # Each camera's result on its own topic, the fused fields apart.
    assert [r["camera_id"] for r in contents.results[:2]] == ["cam0", "cam1"]
    assert len(contents.results) == 2 * len(steps) and len(contents.fused) == len(steps)
    for s, fused in zip(steps, contents.fused, strict=True):
        assert fused["camera_ids"] == ["cam0", "cam1"]
        _assert_same(fused["separation_m"], s.result.separation_m, "separation_m")
        _assert_same(fused["object_points_m"], s.result.object_points_m, "object_points_m")
        assert fused["contact"] == s.result.contact
    with McapReplaySource(path, companion_ids=("cam1",)) as source:
        played = [source.read() for _ in steps]
    assert sum(s.result.contact_points + len(s.result.object_points_m) for s in steps) > 0
    for s, frame, live_frame in zip(steps, played, frames, strict=True):
        assert _same_frame(frame, live_frame)
        assert _same_frame(frame.companions[0], live_frame.companions[0])
        again = offline.process_frames([frame, *frame.companions], s.state)
        assert isinstance(again, FusedResult)
        for f in dataclasses.fields(again):
            if f.name == "results":
                for a, b in zip(again.results, s.result.results, strict=True):
                    for key, value in _result_fields(a).items():
                        _assert_same(value, _result_fields(b)[key], key)
            else:
                _assert_same(getattr(again, f.name), getattr(s.result, f.name), f.name)


def test_a_capture_lacking_a_companion_is_a_data_file_error(tmp_path: Path) -> None:
    cams = [CameraModel.from_fov(8, 6, 40.0, 30.0, cid) for cid in ("cam0", "cam1")]

    def frame(cid: str, i: int) -> Frame:
        return Frame(np.full((6, 8), 2.0, np.float32), np.zeros((6, 8), np.uint16), i, i, cid)

    path = tmp_path / "gap.mcap"
    with McapRecorder(path, cameras=cams) as rec:
        for i in range(4):
            rec.write_frame(frame("cam0", i))
            if i != 1:
                rec.write_frame(frame("cam1", i))
    with McapReplaySource(path, companion_ids=("cam1",)) as source:
        assert source.read().companions[0].seq == 0
        with pytest.raises(DataFileError, match="capture 1 lacks the frames of \\['cam1'\\]"):
            source.read()

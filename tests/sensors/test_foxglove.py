"""Foxglove's view of a run: the recording read back as a viewer reads it (the ``mcap``
library, Foxglove's protobuf schemas) and the live stream received by a plain WebSocket
client speaking the Foxglove WebSocket protocol."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import signal
import struct
import subprocess
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from flexfence.config import CellConfig
from flexfence.geometry.calibration_file import load_calibration
from flexfence.robot import kinematics
from flexfence.sensors.foxglove import LINK_FRAMES, CellScene
from flexfence.sensors.mcap_recording import McapRecorder, read_mcap
from sensors.live_runs import flexfence_command

FOXGLOVE_SCHEMAS = ("foxglove.FrameTransform", "foxglove.PointCloud", "foxglove.SceneUpdate")


def _foxglove_schema(name: str) -> bytes:
    """Foxglove's own protobuf schema of ``name``, as the SDK ships it."""
    import foxglove.messages

    schema = getattr(foxglove.messages, name.split(".")[1]).get_schema()
    assert schema.encoding == "protobuf"
    return bytes(schema.data)


def _decoder(name: str, data: bytes) -> Any:
    """The protobuf message class of ``name`` from a schema's FileDescriptorSet."""
    files = list(descriptor_pb2.FileDescriptorSet.FromString(data).file)
    pool = descriptor_pool.DescriptorPool()
    added: set[str] = set()
    while files:  # dependencies before the files that import them
        ready = [f for f in files if set(f.dependency) <= added]
        assert ready, "schema with unresolvable imports"
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            files.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


@pytest.fixture(scope="module")
def recorded_run(
    tmp_path_factory: pytest.TempPathFactory, run_data_dir: Path
) -> tuple[Path, float, float, dict[str, Any]]:
    """A 3 s ``flexfence run --record`` with a person in view from the start: the file,
    wall time before and after, its summary."""
    tmp = tmp_path_factory.mktemp("foxglove-run")
    path = tmp / "run.mcap"
    before_s = time.time()
    out = subprocess.run(
        flexfence_command(
            "run", "--headless", "--json", "--seconds", "3", "--record", str(path),
            "--scenario", "stand-near", "--data-dir", str(run_data_dir),
        ),
        capture_output=True,
        text=True,
        cwd=tmp,
        timeout=300,
        check=False,
    )  # fmt: skip
    after_s = time.time()
    assert out.returncode == 0, out.stderr
    return path, before_s, after_s, json.loads(out.stdout)


def _messages(path: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    from mcap.reader import make_reader

    by_topic: dict[str, list[tuple[Any, Any, Any]]] = defaultdict(list)
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            by_topic[channel.topic].append((schema, channel, message))
    return by_topic


def test_a_run_recording_carries_the_cell_in_foxglove_schemas(
    recorded_run: tuple[Path, float, float, dict[str, Any]], run_data_dir: Path
) -> None:
    path, before_s, after_s, _ = recorded_run
    by_topic = _messages(path)
    decoders = {}
    for topic, schema_name in (
        ("/tf", "foxglove.FrameTransform"),
        ("/perception/cam0/object_points", "foxglove.PointCloud"),
        ("/scene", "foxglove.SceneUpdate"),
    ):
        schema, channel, _ = by_topic[topic][0]
        assert schema.name == schema_name and schema.encoding == "protobuf"
        assert channel.message_encoding == "protobuf"
        assert schema.data == _foxglove_schema(schema_name)  # Foxglove's schema itself
        decoders[topic] = _decoder(schema_name, schema.data)

    # Every message of the run is on the UNIX epoch, and so is each header's timestamp.
    for messages in by_topic.values():
        for _, _, message in messages:
            assert before_s - 1 < message.log_time / 1e9 < after_s + 1
    tf = [(m.log_time, decoders["/tf"].FromString(m.data)) for _, _, m in by_topic["/tf"]]
    assert all(_ns(t.timestamp) == log_time for log_time, t in tf)
    pairs = {(t.parent_frame_id, t.child_frame_id) for _, t in tf}
    links = {("base", link) for link in LINK_FRAMES}
    assert {("world", "base"), ("base", "cam0"), ("base", "cam1")} | links <= pairs

    # base -> camera is the calibration's pose of the camera.
    cal = load_calibration(run_data_dir / "calibration-cam0.json")
    cam0 = next(t for _, t in tf if t.child_frame_id == "cam0")
    translation = [cam0.translation.x, cam0.translation.y, cam0.translation.z]
    np.testing.assert_allclose(translation, cal.T_robot_camera[:3, 3], atol=1e-9)

    # base -> link i is the kinematics' frame i at the recorded robot state's joints.
    contents = read_mcap(path)
    offset_s = float(contents.metadata["flexfence.clock"]["epoch_offset_s"])
    link_times = {log_time for log_time, t in tf if t.child_frame_id == "link1"}
    assert len(link_times) >= 10
    # (at most every 40 ms: a state in the middle of the run that has them)
    with_links = [s for s in contents.robot_states if round((s.t_s + offset_s) * 1e9) in link_times]
    state = with_links[len(with_links) // 2]
    at_ns = round((state.t_s + offset_s) * 1e9)
    frames = kinematics.joint_frames(kinematics.default_arm(), state.q_rad)
    got = {t.child_frame_id: t for log_time, t in tf if log_time == at_ns}
    for i, link in enumerate(LINK_FRAMES, start=1):
        p = got[link].translation
        np.testing.assert_allclose([p.x, p.y, p.z], frames[i][:3, 3], atol=1e-9)

    # Each camera's object points are its result's, x y z float32 in the base frame.
    results = [r for r in contents.results if r["camera_id"] == "cam0"]
    clouds = [decoders["/perception/cam0/object_points"].FromString(m.data)
              for _, _, m in by_topic["/perception/cam0/object_points"]]  # fmt: skip
    assert len(clouds) == len(results) > 0
    for cloud, result in zip(clouds, results, strict=True):
        assert cloud.frame_id == "base" and cloud.point_stride == 12
        assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8)]
        points = np.frombuffer(cloud.data, "<f4").reshape(-1, 3)
        expected = result["object_points_m"].reshape(-1, 3)
        np.testing.assert_array_equal(points, expected[np.isfinite(expected).all(axis=1)])
    assert any(len(c.data) for c in clouds)  # the scenario's person is seen

    # The scene: the robot's six capsules, the monitored volume, the static fields.
    scene = decoders["/scene"].FromString(by_topic["/scene"][-1][2].data)
    entities = {e.id: e for e in scene.entities}
    assert len(entities["robot"].cylinders) == 6 and len(entities["robot"].spheres) == 12
    assert len(entities["monitored_space"].lines[0].indices) == 24  # the box's 12 edges
    cell = CellConfig()
    radii = sorted(c.size.x / 2 for c in entities["static_zones"].cylinders)
    expected_radii = [cell.planning.protective_field_mm / 1e3, cell.planning.warning_field_mm / 1e3]
    np.testing.assert_allclose(radii, expected_radii)
    assert all(e.frame_id == "base" for e in scene.entities)
    separations = [
        e
        for _, _, m in by_topic["/scene"]
        for e in decoders["/scene"].FromString(m.data).entities
        if e.id == "separation" and e.lines
    ]
    assert separations and all(len(e.lines[0].points) == 2 for e in separations)

    # The possibly occupied space of the monitored-space model: its boundary voxels'
    # centres as points, now and then.
    schema, channel, _ = by_topic["/unmonitored_space"][0]
    assert schema.name == "foxglove.PointCloud" and schema.encoding == "protobuf"
    hidden = [decoders["/perception/cam0/object_points"].FromString(m.data)
              for _, _, m in by_topic["/unmonitored_space"]]  # fmt: skip
    assert 1 <= len(hidden) <= 3  # a 3 s run: every 2 s
    assert hidden[0].frame_id == "base"
    centres = np.frombuffer(hidden[0].data, "<f4").reshape(-1, 3)
    assert len(centres) > 10
    box = entities["monitored_space"].lines[0].points
    low = np.min([[p.x, p.y, p.z] for p in box], axis=0)
    high = np.max([[p.x, p.y, p.z] for p in box], axis=0)
    assert np.all((centres >= low) & (centres <= high))
    assert all(re.match(r"\d+\.\d\d m", e.texts[0].text) for e in separations)


def test_a_run_recording_writes_nan_as_null_and_images_on_the_epoch(
    recorded_run: tuple[Path, float, float, dict[str, Any]],
) -> None:
    path, before_s, after_s, summary = recorded_run
    by_topic = _messages(path)
    for topic, messages in by_topic.items():
        for _, channel, message in messages:
            if channel.message_encoding == "json":
                assert b'"nan"' not in message.data, topic  # JSON's NaN is null
    _, _, first = by_topic["/cam0/distance"][0]
    image = json.loads(first.data)
    stamp_s = image["timestamp"]["sec"] + image["timestamp"]["nsec"] / 1e9
    assert before_s - 1 < stamp_s < after_s + 1
    # The exact times stay on the runtime's clock, so a replay is unchanged.
    contents = read_mcap(path)
    assert len(contents.frames["cam0"]) == summary["frames"]
    assert not contents.truncated


def test_nan_results_read_back_as_nan(tmp_path: Path) -> None:
    from flexfence.planning.command import Command

    path = tmp_path / "x.mcap"
    with McapRecorder(path) as rec:
        rec.write_command(Command.stop_with("no object", separation_m=float("nan")), t_s=1.0)
    (_, command), = read_mcap(path).commands  # fmt: skip
    assert np.isnan(command.numbers["separation_m"])
    raw = _messages(path)["/planner/command"][0][2].data
    assert b'"separation_m":null' in raw


def test_the_recorder_writes_no_3d_topics_without_a_scene(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    scene = CellScene()
    with McapRecorder(path, scene=None) as rec:
        rec.write_event(1.0, "k", "r")
    assert set(_messages(path)) == {"/events"}
    assert scene.camera_transforms(1.0, "nowhere")[0].encode()  # world -> base alone


# --- the live stream ----------------------------------------------------------------------


async def _receive_live(url: str, topics: set[str], timeout_s: float) -> dict[str, list[bytes]]:
    """Subscribe to ``topics`` as a Foxglove client does; the payloads received per topic
    (at least one each), with each channel's advertisement."""
    import websockets

    got: dict[str, list[bytes]] = defaultdict(list)
    channels: dict[int, dict[str, Any]] = {}
    subscribed: dict[int, str] = {}
    subscribed_ids: dict[int, int] = {}
    from websockets.typing import Subprotocol

    async with websockets.connect(url, subprotocols=[Subprotocol("foxglove.sdk.v1")]) as ws:
        deadline = time.monotonic() + timeout_s
        while not (topics <= {t for t, p in got.items() if p}):
            remaining = deadline - time.monotonic()
            advertised = sorted(c["topic"] for c in channels.values())
            assert remaining > 0, f"received only {sorted(got)}; advertised {advertised}"
            try:
                raw = await asyncio.wait_for(ws.recv(), min(remaining, 1.0))
            except TimeoutError:
                continue
            if isinstance(raw, str):
                op = json.loads(raw)
                if op.get("op") == "status" and "Unknown channel" in op.get("message", ""):
                    # The SDK's server may not know a channel yet in the instant it first
                    # advertises it: subscribe again a moment later, as a viewer retries.
                    channel_id = int(op["message"].rsplit(" ", 1)[1])
                    sub = next(k for k, v in subscribed_ids.items() if v == channel_id)
                    await asyncio.sleep(0.2)
                    await ws.send(
                        json.dumps(
                            {
                                "op": "subscribe",
                                "subscriptions": [{"id": sub, "channelId": channel_id}],
                            }
                        )
                    )
                if op.get("op") == "advertise":
                    new = []
                    for channel in op["channels"]:
                        channels[channel["id"]] = channel
                        if channel["topic"] in topics:
                            sub = len(subscribed) + 1
                            subscribed[sub] = channel["topic"]
                            subscribed_ids[sub] = channel["id"]
                            new.append({"id": sub, "channelId": channel["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            opcode, sub, _log_time = struct.unpack_from("<BIQ", raw)
            assert opcode == 1  # message data
            got[subscribed[sub]].append(bytes(raw[13:]))
    got["advertised"] = [json.dumps(c).encode() for c in channels.values()]
    return got


def test_a_foxglove_client_receives_the_live_topics(tmp_path: Path, run_data_dir: Path) -> None:
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            flexfence_command(
                "run", "--headless", "--json", "--seconds", "60", "--foxglove", "0",
                "--data-dir", str(run_data_dir),
            ),
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            cwd=tmp_path,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while (found := re.search(r"ws://127\.0\.0\.1:\d+", err_path.read_text())) is None:
            assert proc.poll() is None, err_path.read_text()
            assert time.monotonic() < deadline
            time.sleep(0.1)
        topics = {"/tf", "/scene", "/perception/cam0/object_points", "/cam0/distance"}
        got = asyncio.run(_receive_live(found.group(0), topics, timeout_s=60))
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err_path.read_text()
    assert json.loads(out)["frames"] > 0
    advertised = {c["topic"]: c for c in map(json.loads, got["advertised"])}
    # The same schemas as the recording: Foxglove's protobuf ones, the JSON images.
    for topic, name in (("/tf", "foxglove.FrameTransform"), ("/scene", "foxglove.SceneUpdate")):
        channel = advertised[topic]
        assert channel["schemaName"] == name and channel["encoding"] == "protobuf"
        assert base64.b64decode(channel["schema"]) == _foxglove_schema(name)
    transform = _decoder("foxglove.FrameTransform", _foxglove_schema("foxglove.FrameTransform"))
    first = transform.FromString(got["/tf"][0])
    assert first.parent_frame_id in ("world", "base")
    assert abs(_ns(first.timestamp) / 1e9 - time.time()) < 120  # epoch time, not boot time
    image = json.loads(got["/cam0/distance"][0])
    assert image["encoding"] == "32FC1" and image["width"] * image["height"] > 0


def test_recordings_written_before_nan_became_null_still_read(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "old.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata("flexfence", {"format": "flexfence-mcap/1"})  # no flexfence.clock
        schema = writer.register_schema("flexfence.Command", "jsonschema", b"{}")
        channel = writer.register_channel("/planner/command", "json", schema)
        old = {
            "t_s": 2.5, "goal": None, "speed_fraction": 0.0, "mode": "PTP", "stop": True,
            "reason": "no frame", "numbers": {"age_s": "inf", "separation_m": "nan"},
        }  # fmt: skip
        writer.add_message(channel, 2_500_000_000, json.dumps(old).encode(), 2_500_000_000)
        schema = writer.register_schema("flexfence.PerceptionResult", "jsonschema", b"{}")
        channel = writer.register_channel("/perception/cam0", "json", schema)
        result = {"camera_id": "cam0", "timestamp": 2.5, "separation_m": "nan", "seq": 1}
        writer.add_message(channel, 2_500_000_000, json.dumps(result).encode(), 2_500_000_000)
        writer.finish()
    contents = read_mcap(path)
    (t_s, command), = contents.commands  # fmt: skip
    assert t_s == 2.5 and command.numbers["age_s"] == float("inf")
    assert np.isnan(command.numbers["separation_m"])
    assert np.isnan(contents.results[0]["separation_m"]) and not contents.truncated


def test_a_foxglove_port_that_cannot_be_had_is_refused(tmp_path: Path, run_data_dir: Path) -> None:
    from flexfence.sensors.foxglove import FoxgloveServer

    taken = FoxgloveServer(port=0)
    try:
        for port, says in ((70000, "--foxglove must be a port 0..65535"), (taken.port, "in use")):
            out = subprocess.run(
                flexfence_command(
                    "run", "--headless", "--seconds", "5", "--foxglove", str(port),
                    "--data-dir", str(run_data_dir),
                ),
                capture_output=True,
                text=True,
                cwd=tmp_path,
                timeout=300,
                check=False,
            )  # fmt: skip
            assert out.returncode == 2, out.stderr
            assert says in out.stderr and "Traceback" not in out.stderr
    finally:
        taken.close()

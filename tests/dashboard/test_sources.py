"""The publisher's mailbox, the layers and scene of a frame, and a recording's review."""

from __future__ import annotations

import base64
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dashboard.recorded import Run
from flexfence.dashboard.publisher import Publisher
from flexfence.dashboard.sources import LiveSource, ReviewSource, _geometries
from flexfence.dashboard.views import BITS, LAYERS, camera_layers, scene, static_scene
from flexfence.errors import DataFileError
from flexfence.runtime.exchange import Exchange


def _replay(run: Run, exchange: Exchange, upto: int | None = None) -> None:
    for entry in run.entries[:upto]:
        exchange.publish(entry.name, entry.value, entry.t_s)


def test_publisher_keeps_only_the_latest_frame_and_never_waits(run: Run) -> None:
    exchange = Exchange()
    publisher = Publisher().attach(exchange)
    results = run.of("result")
    assert publisher.slot().result is None
    _replay(run, exchange)
    slot = publisher.slot()
    assert publisher.seq == len(results)
    assert slot.result is results[-1].value  # the same object: nothing copied
    assert slot.frame.frame.seq == slot.result.result.primary.seq  # its own frame
    assert slot.command is run.of("command")[-1].value
    # A reader that never reads does not hold up a publisher: 10000 publications with
    # the slot never taken still return at once (overwritten, never queued).
    t0 = time.perf_counter()
    for k in range(10_000):
        exchange.publish("result", results[k % len(results)].value, 0.0)
    assert publisher.seq == len(results) + 10_000
    assert time.perf_counter() - t0 < 5.0  # a generous bound: no wait, no encoding
    publisher.detach()
    exchange.publish("result", results[0].value, 0.0)
    assert publisher.seq == len(results) + 10_000  # detached: no longer called


def test_publisher_logs_every_fault_raised_and_cleared(run: Run) -> None:
    exchange = Exchange()
    publisher = Publisher().attach(exchange)
    _replay(run, exchange)
    events = run.of("event")
    assert events, "the run raised no fault: the scenario no longer reaches the robot"
    assert len(publisher.events) == len(events)
    first = publisher.events[0]
    assert first.kind == events[0].value.key and events[0].value.reason in first.text


def _live(run: Run, exchange: Exchange, status: dict[str, Any] | None = None) -> LiveSource:
    from flexfence.dashboard.sources import Controls

    publisher = Publisher().attach(exchange)
    return LiveSource(
        publisher,
        run.config,
        _geometries(run.cameras, run.calibrations, run.backgrounds),
        status=lambda: dict(status or {}),
        controls=Controls(),
    )


def test_camera_layers_carry_what_perception_found(run: Run) -> None:
    exchange = Exchange()
    source = _live(run, exchange)
    assert source.view() is None  # nothing before the first result
    # The frame with the most intrusion pixels: the person near the robot.
    results = run.of("result")
    k = max(range(len(results)), key=lambda i: int(results[i].value.result.primary.intrusion.sum()))
    index = run.entries.index(results[k])
    _replay(run, exchange, index + 2)  # its result and its command
    view = source.view()
    assert view is not None and len(view.frames) == 2
    primary = results[k].value.result.primary
    layers = camera_layers(view, 0, source.geometries[0], run.config, source.arm)
    h, w = primary.intrusion.shape
    mask = np.frombuffer(base64.b64decode(layers["mask"]), np.uint8).reshape(h, w)
    assert np.array_equal((mask & BITS["intrusion"]) > 0, primary.intrusion)
    assert np.array_equal((mask & BITS["robot"]) > 0, primary.robot_mask)
    objects = np.isin(primary.regions, list(primary.object_regions))
    assert objects.any() and np.array_equal((mask & BITS["object"]) > 0, objects)
    # The model's silhouette lies on the robot's pixels it explains (exact calibration).
    silhouette = (mask & BITS["silhouette"]) > 0
    assert (silhouette & primary.robot_mask).sum() > 0.8 * primary.robot_mask.sum()
    assert ((mask & BITS["outline"]) > 0).sum() < silhouette.sum()
    assert layers["images"]["amplitude"].startswith("data:image/png;base64,")
    assert set(layers["images"]) == {"amplitude", "distance"}
    assert layers["borderline"] is not None and len(layers["borderline"]) > 3
    # Only what is asked for is made.
    few = camera_layers(view, 0, source.geometries[0], run.config, source.arm, ["intrusion"])
    assert few["images"] == {}
    few_mask = np.frombuffer(base64.b64decode(few["mask"]), np.uint8)
    assert not (few_mask & BITS["silhouette"]).any()


def test_scene_is_in_the_robot_frame(run: Run) -> None:
    exchange = Exchange()
    source = _live(run, exchange)
    _replay(run, exchange)
    view = source.view()
    assert view is not None
    out = scene(view, source.geometries, source.arm)
    assert [c["id"] for c in out["cameras"]] == ["cam0", "cam1"]
    points = np.frombuffer(base64.b64decode(out["cameras"][0]["points"]), "<f4").reshape(-1, 3)
    # The overhead camera sees the floor: most of its points lie at z = 0 of the base frame.
    assert np.median(np.abs(points[:, 2])) < 0.05
    assert len(out["capsules"]) == 6
    tcp = view.state.T_base_tcp[:3, 3] if view.state is not None else None
    assert tcp is not None
    ends = np.array([c["b"] for c in out["capsules"]])
    assert np.min(np.linalg.norm(ends - tcp, axis=1)) < 1e-6  # the tool capsule ends at the TCP
    st = static_scene(run.config, None, source.geometries)
    assert st["zones"]["protective_m"] == run.config.planning.protective_field_mm / 1000.0


def test_live_view_while_the_runtime_publishes(run: Run) -> None:
    """Views read while another thread publishes are whole: each result with its frame."""
    exchange = Exchange()
    source = _live(run, exchange)
    stop = threading.Event()

    def publish() -> None:
        for _ in range(1000):  # bounded
            if stop.is_set():
                return
            _replay(run, exchange)

    thread = threading.Thread(target=publish)
    thread.start()
    seen = 0
    try:
        end = time.monotonic() + 10.0
        while seen < 300 and time.monotonic() < end:
            view = source.view()
            if view is not None:
                fused = view.fused
                assert view.frames[0].seq == fused.primary.seq
                seen += 1
    finally:
        stop.set()
        thread.join()
    assert seen > 0


def test_review_marks_every_stop_and_steps_frame_by_frame(run: Run) -> None:
    source = ReviewSource(run.recording, run.config, data_dir=run.data_dir)
    assert source.notes == []
    timeline = source.timeline()
    frames = run.of("frame")
    assert timeline["frames"] == len(frames)
    raised = [e.value for e in run.of("event") if e.value.raised]
    stops = [m for m in timeline["marks"] if m["kind"] in ("stop", "latch")]
    assert raised and len([m for m in stops if m["key"] != "command"]) == len(raised)
    for mark in timeline["marks"]:
        t = timeline["times_s"][mark["index"]]
        assert t <= mark["t_s"] + 1e-9  # the frame at or before the mark
    view = source.view(5)
    assert view is not None and view.seq == frames[5].value.frame.seq
    assert view.results[0] is not None and view.results[0]["seq"] == view.seq
    assert view.state is not None and view.command is not None
    status = source.status(5)
    assert status["index"] == 5 and status["mode"] == "review"
    # Each frame's status names the faults in force at its capture, none when none is.
    events = [e.value for e in run.of("event")]
    shown = 0
    for k, entry in enumerate(frames):
        t = entry.value.frame.timestamp
        in_force = {e.key for e in events if e.t_s <= t and e.raised} - {
            e.key for e in events if e.t_s <= t and not e.raised
        }
        reason = source.status(k)["stop_reason"]
        assert (reason is None) == (not in_force), (k, reason, in_force)
        shown += reason is not None
    assert shown > 0


def test_review_without_data_files_says_what_is_missing(run: Run, tmp_path: Path) -> None:
    source = ReviewSource(run.recording, run.config, data_dir=tmp_path)
    assert any("no calibration file" in n for n in source.notes)
    view = source.view(0)
    assert view is not None
    layers = camera_layers(view, 0, source.geometries[0], run.config, source.arm)
    assert "calibration" in layers["notes"]["silhouette"]


def test_review_of_a_broken_file_is_a_data_file_error(run: Run, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(DataFileError, match=r"bad\.mcap"):
        ReviewSource(bad, run.config)


def test_layer_names_match_the_page() -> None:
    from importlib import resources

    page = (resources.files("flexfence.dashboard") / "static" / "index.html").read_text()
    for name in LAYERS:
        assert f'data-layer="{name}"' in page

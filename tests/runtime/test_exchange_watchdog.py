"""Exchange, supervisor and timing on their own."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flexfence.config import CellConfig
from flexfence.errors import DataFileError
from flexfence.perception.background import Background
from flexfence.runtime.exchange import Entry, Exchange
from flexfence.runtime.timing import Distribution, FrameTimes, Timing
from flexfence.runtime.watchdog import FaultEvent, Supervisor
from flexfence.sim.camera import camera_model_from_config


def test_publish_numbers_each_name_and_snapshot_is_one_instant() -> None:
    ex = Exchange()
    assert ex.latest("frame") is None
    assert ex.publish("frame", "a", 1.0).seq == 1
    assert ex.publish("frame", "b", 2.0).seq == 2
    assert ex.publish("command", "go", 2.5).seq == 1
    snap = ex.snapshot()
    assert set(snap) == {"frame", "command"}
    assert snap["frame"] == Entry("frame", "b", 2, 2.0)
    ex.publish("frame", "c", 3.0)
    assert snap["frame"].value == "b"  # a snapshot does not change afterwards
    assert ex.snapshot("frame", "nothing").value("nothing", "default") == "default"


def test_snapshots_are_never_torn() -> None:
    """A writer publishes (i, array of i) as publication i; readers always see a value
    whole, with the seq that belongs to it."""
    ex = Exchange()
    stop = threading.Event()
    bad: list[Any] = []

    def write() -> None:
        i = 0
        while not stop.is_set():
            i += 1
            ex.publish("state", (i, np.full(1000, i)), float(i))

    def read() -> None:
        while not stop.is_set():
            entry = ex.snapshot("state").get("state")
            if entry is None:
                continue
            i, values = entry.value
            if entry.seq != i or not np.all(values == i):
                bad.append(entry)

    threads = [threading.Thread(target=write)] + [threading.Thread(target=read) for _ in range(2)]
    for t in threads:
        t.start()
    ex.wait_for("state", 2000, timeout_s=30.0)
    stop.set()
    for t in threads:
        t.join()
    assert not bad


def test_subscribers_get_every_publication_and_can_leave() -> None:
    ex = Exchange()
    got: list[int] = []
    unsubscribe = ex.subscribe("result", lambda e: got.append(e.seq))

    def broken(entry: Entry[Any]) -> None:
        raise RuntimeError("subscriber bug")

    ex.subscribe("result", broken)
    ex.publish("result", 1, 0.0)
    ex.publish("result", 2, 0.1)
    unsubscribe()
    ex.publish("result", 3, 0.2)
    assert got == [1, 2]


def test_data_files_go_through_the_exchange(tmp_path: Path, background: Background) -> None:
    ex = Exchange()
    camera = camera_model_from_config(CellConfig().cameras[0])
    ex.save_background(background, tmp_path / "bg.npz", 1.0)
    loaded = ex.load_background(tmp_path / "bg.npz", camera, 2.0)
    entry = ex.latest("background")
    assert entry is not None and entry.seq == 2 and entry.value is loaded
    other_cell = CellConfig.model_validate({"cameras": [{"id": "b"}]})
    other = camera_model_from_config(other_cell.cameras[0])
    with pytest.raises(DataFileError, match="'b'"):
        ex.load_background(tmp_path / "bg.npz", other, 3.0)
    assert ex.load_config(None, 4.0) == CellConfig()


def test_faults_stop_and_clear_with_their_cause() -> None:
    events: list[FaultEvent] = []
    sup = Supervisor(on_event=events.append)
    assert sup.raise_fault("link", "robot link lost", 1.0)
    assert not sup.raise_fault("link", "robot link lost", 1.1)  # already in force
    sup.raise_fault("frame-age", "frame 3 is 400 ms old", 1.2)
    assert sup.stop_reason() == "robot link lost; frame 3 is 400 ms old"
    assert sup.clear("link", 2.0)
    assert not sup.clear("link", 2.1)  # nothing left to clear
    assert sup.stop_reason() == "frame 3 is 400 ms old"
    assert sup.clear("frame-age", 3.0)
    assert sup.stop_reason() is None
    assert sup.stops_raised == 2
    assert [(e.key, e.raised) for e in events] == [
        ("link", True),
        ("frame-age", True),
        ("link", False),
        ("frame-age", False),
    ]


def test_reaction_times_are_measured_from_availability_and_capture() -> None:
    timing = Timing(stop_reaction_s=0.02)
    times = FrameTimes(seq=4, capture_s=10.0, available_s=10.05)
    timing.commanded(times, 10.053)
    timing.acknowledged(times, 10.054)
    assert timing.reaction_ms.values() == pytest.approx([4.0])
    assert timing.system_reaction_ms.values() == pytest.approx([74.0])
    assert timing.command_ms.values() == pytest.approx([3.0])
    assert Distribution().summary() == {"count": 0, "median": None, "p99": None, "max": None}


class _ResettablePlanner:
    """A fake planner whose operator reset is refused once, then accepted."""

    latched = False
    latch_reason = ""

    def __init__(self) -> None:
        self.resets = 0

    def step(self, result: Any, state: Any, now_s: float) -> Any:
        from flexfence.planning.command import Command

        return Command(goal=None, speed_fraction=1.0, reason="fake")

    def reset_contact(self, result: Any) -> bool:
        self.resets += 1
        return self.resets > 1


def test_the_fence_resets_the_contact_latch_through_the_planner_only() -> None:
    """One owner of the latch: the fence's reset is the planner's, the supervisor holds no
    contact fault (a refused reset leaves the planner's stop; an accepted one ends it)."""
    from flexfence.clock import SimClock
    from flexfence.robot.motion import MotionCore
    from flexfence.runtime.fence import Fence
    from flexfence.runtime.inprocess import InProcessLink

    clock = SimClock()
    camera = camera_model_from_config(CellConfig().cameras[0])
    planner = _ResettablePlanner()
    fence = Fence(
        camera=camera,
        client=InProcessLink(MotionCore(clock=clock), clock),
        perception=None,
        planner=planner,
        clock=clock,
        frame_period_s=0.1,
        max_frame_age_s=0.3,
        link_period_s=0.02,
        stop_reaction_s=0.02,
        problems={"background": "no background (test)"},
    )
    fence.supervisor.clear("background", 0.1)
    assert fence.supervisor.stop_reason() is None
    assert not fence.reset_contact()  # the planner refuses
    assert planner.resets == 1
    assert fence.reset_contact()
    assert planner.resets == 2 and fence.supervisor.stop_reason() is None

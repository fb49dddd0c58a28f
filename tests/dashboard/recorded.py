"""A short lock-step run of the default cell (two cameras, the model method) whose
exchange publications are kept and recorded to MCAP: the dashboard's live and
recorded input, with real frames, perception results, states, commands and faults."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flexfence.config import CellConfig
from flexfence.runtime.components import acquire_background_sim, truth_calibration
from flexfence.runtime.exchange import Entry
from flexfence.runtime.lockstep import Lockstep
from flexfence.sensors.mcap_recording import McapRecorder
from flexfence.sim.scenario import load_builtin
from flexfence.sim.world import SimWorld

SECONDS = 6.0
"""Simulated seconds of the run: the person of ``reach`` comes within reach, so the
planner slows and stops the robot."""

FAULT_AT = 20
"""Frame at which the perception stage is reported stopped for five frames (a fault)."""


@dataclass
class Run:
    """The run's publications in order, its recording and its data files."""

    config: CellConfig
    entries: list[Entry[Any]] = field(default_factory=list)
    recording: Path = Path()
    data_dir: Path = Path()
    backgrounds: list[Any] = field(default_factory=list)
    calibrations: list[Any] = field(default_factory=list)
    cameras: list[Any] = field(default_factory=list)

    def of(self, name: str) -> list[Entry[Any]]:
        return [e for e in self.entries if e.name == name]


def make_run(root: Path) -> Run:
    """Run, record and keep the lock-step run (module docstring) under ``root``."""
    from flexfence.geometry.calibration_file import save_calibration
    from flexfence.perception.background import save_background

    config = CellConfig()
    scenario = load_builtin("reach")
    world = SimWorld(scenario, config)
    indices = range(len(config.cameras))
    calibrations = [truth_calibration(world, camera_index=k) for k in indices]
    backgrounds = [
        acquire_background_sim(
            scenario, config, seed=1, n_frames=10, calibration=calibrations[k], camera_index=k
        )
        for k in indices
    ]
    data_dir = root / "data"
    data_dir.mkdir()
    cameras = [world.cameras[k].model for k in indices]
    for camera, bg, cal in zip(cameras, backgrounds, calibrations, strict=True):
        save_background(bg, data_dir / f"background-{camera.camera_id}.npz")
        save_calibration(cal, data_dir / f"calibration-{camera.camera_id}.json")
    out = Run(config, recording=root / "run.mcap", data_dir=data_dir)
    out.backgrounds, out.calibrations, out.cameras = backgrounds, calibrations, cameras
    lock = Lockstep(
        scenario,
        config,
        seed=1,
        seconds=SECONDS,
        mode="combined",
        robot_method="model",
        background=backgrounds,
        calibration=calibrations,
    )
    with McapRecorder(out.recording, cameras=cameras) as rec:
        writers = {
            "frame": lambda e: rec.write_frame(e.value.frame),
            "result": lambda e: rec.write_result(e.value.result),
            "robot_state": lambda e: rec.write_robot_state(e.value),
            "command": lambda e: rec.write_command(e.value.command, e.t_s),
            "event": lambda e: rec.write_event(
                e.value.t_s,
                e.value.key,
                f"{'protective stop' if e.value.raised else 'cleared'}: {e.value.reason}",
                "warning" if e.value.raised else "info",
            ),
        }

        def keep(entry: Entry[Any]) -> None:
            out.entries.append(entry)
            writers[entry.name](entry)

        for name in writers:
            lock.fence.exchange.subscribe(name, keep)
        for k, _step in enumerate(lock):
            # A fault of its own, frames going on: the fence told the perception stage
            # is off for half a second (the operator's stage switch: a protective stop
            # until it runs again).
            if k == FAULT_AT:
                lock.fence.stage_stopped("perception")
            elif k == FAULT_AT + 5:
                lock.fence.stage_started("perception")
    return out

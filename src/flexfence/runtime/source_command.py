"""``flexfence run`` on a recording (``--replay``, cameras type ``replay``) or on a real
depth camera (cameras type ``realsense``, ``ifm``, ``orbbec``): docs/cameras.md.

The command's own part: load the recording or open the device, the data files, run until
the recording ends (or ``seconds``, or Ctrl-C), print the summary. Errors are
:class:`~flexfence.errors.FlexfenceError` s, which the CLI prints with exit code 2.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flexfence.config import CellConfig
from flexfence.errors import ConfigError
from flexfence.runtime.exchange import Exchange
from flexfence.runtime.replay_run import (
    DeviceRun,
    ReplayRun,
    check_cameras_match,
    load_data_files,
)
from flexfence.sim.scenario import Scenario

Echo = Callable[[str], None]


def run_on_source(
    cfg: CellConfig,
    spec: Scenario,
    kind: str,
    replay_file: Path | None,
    mode: str,
    robot: tuple[str, int] | None,
    data_dir: Path,
    record_to: Path | None,
    seconds: float | None,
    *,
    json_: bool,
    echo: Echo,
    out: Echo,
) -> None:
    """Run the fence on source ``kind`` (``replay`` with ``replay_file``, or a device type);
    ``echo`` takes the notes (stderr), ``out`` the summary (stdout)."""
    if kind == "replay":
        assert replay_file is not None
        _run_replay(
            cfg, spec, replay_file, mode, robot, data_dir, record_to, seconds, json_, echo, out
        )
    else:
        _run_device(cfg, spec, mode, robot, data_dir, record_to, seconds, json_, echo, out)


def _recorder(record_to: Path | None) -> Any:
    if record_to is None:
        return None
    from flexfence.sensors.mcap_recording import McapRecorder

    return McapRecorder(record_to).open()


def _run_replay(
    cfg: CellConfig,
    spec: Scenario,
    path: Path,
    mode: str,
    robot: tuple[str, int] | None,
    data_dir: Path,
    record_to: Path | None,
    seconds: float | None,
    json_: bool,
    echo: Echo,
    out: Echo,
) -> None:
    from flexfence.runtime.components import perceiving_cameras
    from flexfence.sensors.replay import load_replay

    ids = [cfg.cameras[k].id for k in perceiving_cameras(cfg, None)]
    data = load_replay(path, ids)
    notes = check_cameras_match(cfg, data.cameras)
    exchange = Exchange()
    backgrounds, calibrations, found = load_data_files(exchange, data.cameras, data_dir, 0.0)
    for note in [*data.notes, *notes, *found]:
        echo(note)
    run = ReplayRun(
        cfg,
        spec,
        data=data,
        backgrounds=backgrounds,
        calibrations=calibrations,
        mode=mode,
        robot=robot,
        exchange=exchange,
        recorder=_recorder(record_to),
    )
    try:
        run.start()
        run.finished.wait(seconds)
    except KeyboardInterrupt:
        echo("\nCtrl-C: stopping the robot, then everything else")
    finally:
        run.stop()
    summary = run.summary()
    if record_to is not None:
        summary["record"] = str(record_to)
        echo(f"recorded to {record_to}")
    if json_:
        out(json.dumps(summary, sort_keys=True))
        return
    same = summary["compared_with_recording"]
    out(
        f"{summary['frames']} of {summary['frames_recorded']} recorded frames replayed "
        f"({summary['fps']:.1f} fps), mode {summary['mode']}, robot {summary['robot']}"
    )
    out(f"protective stops sent: {summary['protective_stops']}; faults: {summary['faults']}")
    for key, count in sorted(summary["fault_kinds"].items()):
        out(f"  {key}: {count}")
    out(
        f"perception results equal to the recording's: {same['results_identical']} of "
        f"{same['results_compared']} compared ({same['results_recorded']} recorded)"
    )
    out(
        f"commands equal to the recording's: {same['commands_identical']} of "
        f"{same['commands_compared']} compared ({same['commands_recorded']} recorded)"
    )


def _run_device(
    cfg: CellConfig,
    spec: Scenario,
    mode: str,
    robot: tuple[str, int] | None,
    data_dir: Path,
    record_to: Path | None,
    seconds: float | None,
    json_: bool,
    echo: Echo,
    out: Echo,
) -> None:
    from flexfence.sensors.devices import open_device

    camera = cfg.cameras[0]
    if robot is None:
        raise ConfigError(
            f"cameras type {camera.type!r}: a real camera needs the real controller: give "
            "--robot HOST:PORT"
        )
    source = open_device(camera)
    source.connect()
    try:
        notes = check_cameras_match(cfg, [source.camera])
        exchange = Exchange()
        backgrounds, calibrations, found = load_data_files(exchange, [source.camera], data_dir, 0.0)
    except BaseException:
        source.disconnect()
        raise
    for note in [*notes, *found]:
        echo(note)
    run = DeviceRun(
        cfg,
        spec,
        source=source,
        backgrounds=backgrounds,
        calibrations=calibrations,
        mode=mode,
        robot=robot,
        exchange=exchange,
        recorder=_recorder(record_to),
    )
    try:
        run.start()
        threading.Event().wait(seconds)
    except KeyboardInterrupt:
        echo("\nCtrl-C: stopping the robot, then everything else")
    finally:
        run.stop()
    summary = run.summary()
    out(json.dumps(summary, sort_keys=True) if json_ else json.dumps(summary, indent=2))

"""The ``flexfence`` command line.

Errors that flexfence raises on purpose are printed without a traceback and
end the command with exit code 2 (docs/safety.md, "Bad input"). An output file
must go into a folder that exists: a mistyped folder name is refused, not made.

Precedence of every setting: the built-in default (thesis value or chosen, see
``flexfence config show --comments``) < the ``--config`` file < an option typed on
the command line. Every option that overrides a config value therefore defaults
to "not given" (None) and changes only what the user typed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from flexfence.errors import ConfigError, FlexfenceError

# Plain help texts (no rich markup): a switch shows no value type, and "[robot]" in a
# help text stays as written.
HELP_MARKUP = None

app = typer.Typer(
    add_completion=False,
    rich_markup_mode=HELP_MARKUP,
    no_args_is_help=True,
    help="flexfence: a flexible fence for an industrial robot arm watched by depth cameras.",
)
config_app = typer.Typer(
    no_args_is_help=True, rich_markup_mode=HELP_MARKUP, help="Show or check a cell configuration."
)
app.add_typer(config_app, name="config")


def _load_config(path: Path | None, command: str | None = None) -> Any:
    """The cell config; with ``command``, one that runs the thesis's arm only refuses a
    URDF ``robot.model`` (docs/robot.md)."""
    from flexfence.config import CellConfig, load_config
    from flexfence.robot.description import require_thesis_arm

    cfg = load_config(path) if path is not None else CellConfig()
    if command is not None:
        require_thesis_arm(cfg.robot.model, command)
    return cfg


@contextlib.contextmanager
def _quiet_logs() -> Any:
    """Within the block flexfence logs only errors."""
    logger = logging.getLogger("flexfence")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _check_output(option: str, path: Path | None, *, folder: bool = False) -> None:
    """Refuse an output path whose folder does not exist, or that names a directory (or,
    with ``folder``, a file): a mistyped folder name is an error, not a new folder."""
    if path is None:
        return
    parent = path.parent
    if not parent.is_dir():
        what = "is not a folder" if parent.exists() else "does not exist"
        raise ConfigError(f"{option} {path}: the folder {parent} {what}; create it first")
    if folder and path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {path}: is a file, not a folder")
    if not folder and path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file name")


# --- config ----------------------------------------------------------------------


@config_app.command("show")
def config_show(
    config: Annotated[
        Path | None, typer.Option(help="Cell config TOML (default: thesis values).")
    ] = None,
    comments: Annotated[
        bool,
        typer.Option(
            "--comments", help="Precede every key with its description and source as a comment."
        ),
    ] = False,
) -> None:
    """Print the effective configuration as TOML."""
    from flexfence.config import to_toml

    typer.echo(to_toml(_load_config(config), comments=comments), nl=False)


def _refuse_config_problems(path: Path, cfg: Any) -> None:
    """Raise :class:`ConfigError` listing what ``config check`` finds unworkable."""
    from flexfence.runtime.components import config_problems

    with _quiet_logs():
        problems = config_problems(cfg)
    if problems:
        raise ConfigError("\n".join(f"{path}: {problem}" for problem in problems))


@config_app.command("check")
def config_check(
    file: Annotated[Path, typer.Argument(help="Cell config TOML to validate.")],
) -> None:
    """Validate a config file; every problem is reported with its key path and line."""
    from flexfence.config import load_config
    from flexfence.runtime.components import config_problems

    config = load_config(file)
    # The planner built for the check logs what it finds; the check reports it once, below.
    with _quiet_logs():
        problems = config_problems(config)
    if problems:
        for problem in problems:
            typer.echo(f"{file}: {problem}", err=True)
        raise typer.Exit(2)
    typer.echo(f"{file}: OK")


# --- sim ---------------------------------------------------------------------------


@app.command()
def sim(
    scenario: Annotated[str | None, typer.Option(help="Built-in scenario name.")] = None,
    scenario_file: Annotated[Path | None, typer.Option(help="Scenario TOML file.")] = None,
    seconds: Annotated[float | None, typer.Option(help="Length (default: the scenario's).")] = None,
    out: Annotated[Path | None, typer.Option(help="Write the recording (.npz) here.")] = None,
    preview: Annotated[Path | None, typer.Option(help="Write a PNG contact sheet here.")] = None,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            help="Seed of the cameras' noise and timing (default: config sim.seed, else the "
            "scenario's)."
        ),
    ] = None,
    camera: Annotated[
        str | None, typer.Option(help="Camera id to record (default: first).")
    ] = None,
    list_: Annotated[bool, typer.Option("--list", help="List the built-in scenarios.")] = False,
) -> None:
    """Render a scenario in the simulated cell to a recording (docs/recording-format.md)."""
    from flexfence.sim.scenario import builtin_names, load_builtin, load_scenario_file

    if list_:
        for name in builtin_names():
            typer.echo(f"{name:14s} {load_builtin(name).description}")
        return
    if (scenario is None) == (scenario_file is None):
        raise ConfigError("give exactly one of --scenario NAME or --scenario-file FILE (or --list)")
    _check_output("--out", out)
    _check_output("--preview", preview)
    spec = load_builtin(scenario) if scenario is not None else load_scenario_file(scenario_file)  # type: ignore[arg-type]
    cfg = _load_config(config, "flexfence sim")
    duration = spec.duration_s if seconds is None else seconds
    if duration <= 0:
        raise ConfigError(f"--seconds must be positive, got {seconds}")
    recording, summary = _render(
        spec, cfg, duration, cfg.sim.seed if seed is None else seed, camera
    )
    if out is not None:
        from flexfence.sensors.recording import write_recording

        write_recording(out, recording)
        typer.echo(f"wrote {len(recording)} frames to {out}")
    if preview is not None:
        from flexfence.ui.preview import write_preview

        write_preview(preview, recording, title=f"scenario {spec.name}")
        typer.echo(f"wrote preview to {preview}")
    for line in summary:
        typer.echo(line)


def _render(
    spec: Any, cfg: Any, duration_s: float, seed: int | None, camera_id: str | None
) -> tuple[Any, list[str]]:
    from flexfence.sim.record import record
    from flexfence.sim.world import SimWorld

    world = SimWorld(spec, cfg, seed=seed)
    ids = [c.config.id for c in world.cameras]
    if camera_id is not None and camera_id not in ids:
        raise ConfigError(f"unknown camera {camera_id!r}; cameras: {', '.join(ids)}")
    index = ids.index(camera_id) if camera_id is not None else 0
    cam = world.cameras[index]
    with typer.progressbar(
        length=max(1, round(duration_s * cam.config.frame_rate_hz)),
        label=f"rendering {spec.name}",
        file=sys.stderr,
    ) as bar:
        recording = record(world, duration_s, index, lambda done, _: bar.update(1))
    n = len(recording)
    size = f"{cam.model.width_px}x{cam.model.height_px}"
    summary = [f"{n} frames of {size} at {cam.config.frame_rate_hz:g} fps, seed {world.seed}"]
    separation = recording.truth_separation_m
    assert separation is not None
    for i, person in enumerate(world.people):
        column = separation[:, i]
        if not np.isfinite(column).any():
            continue
        d = float(np.nanmin(column))
        state = "CONTACT" if d <= 0 else f"{d * 1000:.0f} mm"
        summary.append(f"closest approach robot - {person.spec.name}: {state}")
    return recording, summary


# --- record --------------------------------------------------------------------------


@app.command()
def record(
    out: Annotated[Path, typer.Option(help="Write the MCAP recording here.")],
    scenario: Annotated[str | None, typer.Option(help="Built-in scenario name.")] = None,
    scenario_file: Annotated[Path | None, typer.Option(help="Scenario TOML file.")] = None,
    seconds: Annotated[float | None, typer.Option(help="Length (default: the scenario's).")] = None,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    seed: Annotated[int | None, typer.Option(help="Override the scenario's seed.")] = None,
) -> None:
    """Record the simulated cell's frames and ground truth to MCAP (docs/recording-format.md)."""
    from flexfence.sensors.mcap_recording import record_world
    from flexfence.sim.scenario import load_builtin, load_scenario_file
    from flexfence.sim.world import SimWorld

    if (scenario is None) == (scenario_file is None):
        raise ConfigError("give exactly one of --scenario NAME or --scenario-file FILE")
    _check_output("--out", out)
    spec = load_builtin(scenario) if scenario is not None else load_scenario_file(scenario_file)  # type: ignore[arg-type]
    duration = spec.duration_s if seconds is None else seconds
    if duration <= 0:
        raise ConfigError(f"--seconds must be positive, got {seconds}")
    world = SimWorld(spec, _load_config(config, "flexfence record"), seed=seed)
    with typer.progressbar(length=1, label=f"recording {spec.name}", file=sys.stderr) as bar:

        def progress(done: int, total: int) -> None:
            bar.length = total
            bar.update(done - bar.pos)

        summary = record_world(
            world,
            out,
            duration,
            metadata={"scenario": spec.name, "seed": str(world.seed)},
            progress=progress,
        )
    typer.echo(
        f"wrote {summary.frames} frames of {', '.join(summary.cameras)} "
        f"({summary.seconds:g} s) to {out}"
    )
    for name, d in summary.closest_m.items():
        state = "CONTACT" if d <= 0 else f"{d * 1000:.0f} mm"
        typer.echo(f"closest approach robot - {name}: {state}")


# --- perceive ------------------------------------------------------------------------


def _pixel_pair(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        row, col = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--base-centre must be ROW,COL (two numbers), got {text!r}") from None
    return (row, col)


@app.command()
def perceive(
    input_: Annotated[
        Path, typer.Option("--input", help="Recording (.npz, or MCAP: its first camera).")
    ],
    out: Annotated[Path, typer.Option(help="Write the per-frame results (.npz) here.")],
    background: Annotated[
        Path | None, typer.Option(help="Background file (default: build from the first frames).")
    ] = None,
    background_frames: Annotated[
        int | None,
        typer.Option(help="Frames that build the background (default: config, 500)."),
    ] = None,
    base_centre: Annotated[
        str | None, typer.Option(help="Virtual robot base centre, pixels ROW,COL.")
    ] = None,
    base_radius: Annotated[float | None, typer.Option(help="Virtual base radius, pixels.")] = None,
    offset_mm: Annotated[
        float | None,
        typer.Option(help="Offset filter, mm (default: config perception.offset_mm, 120)."),
    ] = None,
    save_background: Annotated[
        Path | None, typer.Option(help="Also save the background built from the first frames.")
    ] = None,
    calibration: Annotated[
        Path | None,
        typer.Option(help="Calibration (JSON): the robot's model finds the robot."),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
) -> None:
    """Run the perception pipeline over a recording (thesis 4.3, 5.1-5.5.3, 7.2)."""
    from flexfence.geometry.calibration_file import load_calibration
    from flexfence.perception.background import load_background
    from flexfence.perception.background import save_background as write_background
    from flexfence.perception.offline import learn_background, perceive_recording
    from flexfence.sensors.recording import write_npz_atomic

    if background is not None and (background_frames is not None or save_background):
        raise ConfigError("give --background FILE or --background-frames K, not both")
    _check_output("--out", out)
    _check_output("--save-background", save_background)
    recording = _read_any_recording(input_)
    cfg = _load_config(config, "flexfence perceive")
    if offset_mm is not None:
        cfg = _with_perception(cfg, offset_mm=offset_mm)
    record = load_calibration(calibration, recording.camera) if calibration is not None else None
    method = cfg.perception.robot_method or ("model" if record is not None else "thesis")
    if method == "model" and record is None:
        raise ConfigError("perception.robot_method is 'model': give --calibration FILE")
    joints = recording.robot_joints_rad
    if method == "model" and joints is None:
        raise ConfigError(
            f"{input_}: the recording has no 'robot_joints_rad', which the robot model needs; "
            "record with the robot's joints or set perception.robot_method = 'thesis'"
        )
    bg = load_background(background, recording.camera) if background is not None else None
    distance, amplitude, timestamp = recording.distance, recording.amplitude, recording.timestamp
    exclude_robot = method == "model" and record is not None and joints is not None
    if save_background is not None:
        # Build the background here, keep it, and perceive only the frames after it.
        k = cfg.perception.background_frames if background_frames is None else background_frames
        if not 0 < k < len(recording):
            raise ConfigError(
                f"the recording has {len(recording)} frames: cannot build a background from {k}"
            )
        bg = learn_background(
            distance[:k],
            amplitude[:k],
            recording.camera,
            cfg.perception,
            calibration=record if exclude_robot else None,
            robot_joints_rad=joints[:k] if exclude_robot and joints is not None else None,
        )
        write_background(bg, save_background)
        typer.echo(f"wrote background of {k} frames to {save_background}")
        distance, amplitude, timestamp = distance[k:], amplitude[k:], timestamp[k:]
        joints = None if joints is None else joints[k:]
        background_frames = None
    bars: dict[str, Any] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if stage not in bars:
            for bar in bars.values():
                bar.render_finish()
            bars[stage] = typer.progressbar(length=total, label=stage, file=sys.stderr)
        bars[stage].update(done - bars[stage].pos)

    try:
        result = perceive_recording(
            distance,
            amplitude,
            timestamp,
            recording.camera,
            background=bg,
            background_frames=background_frames,
            base_centre_rc=_pixel_pair(base_centre),
            base_radius_px=base_radius,
            config=cfg.perception.model_copy(update={"robot_method": method}),
            progress=progress,
            calibration=record,
            robot_joints_rad=joints,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    finally:
        for bar in bars.values():
            bar.render_finish()
    if save_background is not None:
        result["frame_index"] = result["frame_index"] + (len(recording) - len(distance))
    write_npz_atomic(out, result)
    n = len(result["collision"])
    found = int(np.count_nonzero(result["object_count"]))
    typer.echo(f"offset filter {cfg.perception.offset_mm:g} mm")
    typer.echo(f"wrote {n} perceived frames to {out} (robot method: {method})")
    typer.echo(f"frames with objects: {found} of {n}; collisions: {int(result['collision'].sum())}")
    if method == "model":
        typer.echo(
            f"contacts: {int(result['contact'].sum())}; frames with model mismatch pixels: "
            f"{int(np.count_nonzero(result['model_mismatch_px']))}"
        )
        if np.isfinite(result["separation_m"]).any():
            typer.echo(f"smallest separation: {np.nanmin(result['separation_m']):.3f} m")
    elif found:
        typer.echo(f"closest object: {np.nanmin(result['distance_m']):.3f} m")


def _with_perception(cfg: Any, **values: Any) -> Any:
    """``cfg`` with perception values replaced, validated as if read from a file."""
    from flexfence.config import CellConfig, ConfigError

    data = cfg.model_dump()
    data["perception"].update(values)
    try:
        return CellConfig.model_validate(data)
    except ValueError as exc:
        raise ConfigError(f"invalid option: {exc}") from exc


# --- calibrate -----------------------------------------------------------------------


@app.command()
def calibrate(
    method: Annotated[
        str, typer.Option(help="three-point (thesis 5.5.2) or auto (thesis 7.2).")
    ] = "auto",
    out: Annotated[Path | None, typer.Option(help="Write the calibration file here.")] = None,
    json_: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    frames: Annotated[int | None, typer.Option(help="Frames per marker / per pose.")] = None,
    marker_pixels: Annotated[
        str | None,
        typer.Option(help="three-point: the balls' pixels by hand, 'r1,c1;r2,c2;r3,c3'."),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    seed: Annotated[
        int | None, typer.Option(help="Seed of the simulated cell (default: config sim.seed, 0).")
    ] = None,
    robot: Annotated[
        str | None,
        typer.Option(
            help="HOST:PORT of a controller (e.g. `flexfence robot-sim`) to move over TCP; "
            "the simulated cell's robot follows the joints it reports."
        ),
    ] = None,
    camera: Annotated[
        str | None,
        typer.Option(help="Id of the camera to calibrate (default: the first, cam0)."),
    ] = None,
) -> None:
    """Calibrate camera to robot on the simulated cell and print the residuals."""
    from flexfence.evaluation.calibration_score import calibrate_and_score

    if method not in ("three-point", "auto"):
        raise ConfigError(f"--method must be three-point or auto, got {method!r}")
    _check_output("--out", out)
    pixels = None
    if marker_pixels is not None:
        pairs = [_pixel_pair(part) for part in marker_pixels.split(";")]
        pixels = [(int(p[0]), int(p[1])) for p in pairs if p is not None]
    cfg = _load_config(config, "flexfence calibrate")
    if seed is None:
        seed = cfg.sim.seed if cfg.sim.seed is not None else 0
    ids = [c.id for c in cfg.cameras]
    if camera is not None and camera not in ids:
        raise ConfigError(f"--camera {camera!r} is not in the cell; its cameras: {', '.join(ids)}")
    options: dict[str, Any] = {
        "config": cfg,
        "seed": seed,
        "frames": frames,
        "marker_pixels": pixels,
        "camera_index": 0 if camera is None else ids.index(camera),
    }
    with contextlib.ExitStack() as stack:
        if robot is not None:
            from flexfence.calibration.tcp import ControllerRobot
            from flexfence.robot.client import RobotClient

            host, port = _host_port(robot)
            client = stack.enter_context(RobotClient(host, port, control=True, reconnect=False))
            options["robot"] = ControllerRobot(client)
        calibration = calibrate_and_score(method, out_path=out, **options)  # type: ignore[arg-type]
    tolerance_m = cfg.perception.calibration_error_m
    problem = calibration.result.to_record().check_tolerance(tolerance_m)
    report = {
        **calibration.to_json(),
        "tolerance_mm": tolerance_m * 1e3,
        "within_tolerance": problem is None,
    }
    if json_:
        typer.echo(json.dumps(report, sort_keys=True))
        return
    result, score = calibration.result, calibration.score
    typer.echo(f"method {result.method}: {len(result.observations)} points")
    for i, residual in enumerate(result.fit.residuals_m * 1e3, start=1):
        typer.echo(f"  point {i:2d}: residual {residual:7.2f} mm")
    row, col = result.base_centre_rc
    rms_mm, max_mm = result.fit.rms_residual_m * 1e3, result.fit.max_residual_m * 1e3
    typer.echo(f"rms {rms_mm:.2f} mm, max {max_mm:.2f} mm")
    typer.echo(
        f"predicted error anywhere in the work space: {result.predicted_error_m * 1e3:.1f} mm "
        f"(tolerance {tolerance_m * 1e3:.0f} mm, perception.calibration_error_m)"
    )
    if problem is not None:
        typer.echo(f"ABOVE THE TOLERANCE: {problem}")
    typer.echo(
        f"base centre (row, col) ({row:.2f}, {col:.2f}), radius {result.base_radius_px:.1f} px"
    )
    typer.echo(
        f"against the simulation's truth: {score.error_mm:.2f} mm, "
        f"{score.error_deg:.3f} deg, worst work-space point {score.workspace_error_mm:.2f} mm, "
        f"base centre {score.base_centre_error_px:.2f} px"
    )
    if calibration.out_path is not None:
        typer.echo(f"wrote {calibration.out_path}")


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"--robot must be HOST:PORT, got {text!r}")
    return host, int(port)


# --- robot-sim ---------------------------------------------------------------------


@app.command("robot-sim")
def robot_sim(
    host: Annotated[
        str | None, typer.Option(help="Address to listen on (config: robot.host).")
    ] = None,
    port: Annotated[
        int | None, typer.Option(help="TCP port, 0 = any free one (config: robot.port).")
    ] = None,
    allow: Annotated[
        list[str] | None,
        typer.Option(help="Client address or CIDR that may control the robot (repeatable)."),
    ] = None,
    monitor: Annotated[
        list[str] | None, typer.Option(help="Address that may connect read-only (repeatable).")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
) -> None:
    """Run the simulated robot controller speaking the XML protocol (docs/protocol.md).

    Every controller setting comes from the config's [robot] section; an option given
    here overrides only its own key.
    """
    import asyncio

    from flexfence.robot.controller_sim import SimController, robot_with, serve

    robot = robot_with(
        _load_config(config).robot,
        host=host,
        port=port if port else None,  # 0 (any free port) is for the command line only
        allowed_clients=tuple(allow) if allow else None,
        monitor_clients=tuple(monitor) if monitor else None,
    )
    listen_port = 0 if port == 0 else robot.port

    def ready(controller: SimController) -> None:
        typer.echo(f"simulated controller listening on {robot.host}:{controller.port}", err=True)

    try:
        asyncio.run(serve(robot.host, listen_port, robot=robot, ready=ready))
    except KeyboardInterrupt:
        typer.echo("stopped", err=True)


# --- safety ------------------------------------------------------------------------

safety_app = typer.Typer(
    invoke_without_command=True,
    rich_markup_mode=HELP_MARKUP,
    help="Safety-distance report and commissioning calculator (docs/safety.md).",
)
app.add_typer(safety_app, name="safety")


def _mm(value: float | None) -> float | None:
    return None if value is None else value / 1000.0


def _check_non_negative(options: dict[str, float | None]) -> None:
    """Raise :class:`ConfigError` naming the first option given as a negative or not finite
    number (the formulas' own checks would name their symbols, in SI units)."""
    import math

    for name, value in options.items():
        if value is not None and not (math.isfinite(value) and value >= 0.0):
            raise ConfigError(f"{name} must be a number >= 0, got {value:g}")


@safety_app.callback()
def safety(
    ctx: typer.Context,
    detection_capability_mm: Annotated[
        float | None, typer.Option(help="Detection capability d of the sensing, mm.")
    ] = None,
    reaction_time_ms: Annotated[
        float | None,
        typer.Option(help="Reaction time t1 (or the whole T when no stop time is given), ms."),
    ] = None,
    target_distance_mm: Annotated[
        float | None, typer.Option(help="Target distance: print the reaction time it needs.")
    ] = None,
    robot_speed_mm_s: Annotated[
        float | None,
        typer.Option(help="Robot speed V_R, mm/s (default: config robot.reduced_tcp_speed_mm_s)."),
    ] = None,
    stop_time_ms: Annotated[
        float | None, typer.Option(help="Robot stop time t2, ms (or --stop-times).")
    ] = None,
    stop_times: Annotated[
        Path | None, typer.Option(help="Stop-time measurements file (docs/safety.md).")
    ] = None,
    empty_cell: Annotated[
        Path | None,
        typer.Option(help="Recording (.npz or .mcap) of the empty cell: measures Z_d."),
    ] = None,
    noise_frames: Annotated[
        int | None, typer.Option(help="Use only the first K frames of --empty-cell.")
    ] = None,
    noise_quantile: Annotated[
        float, typer.Option(help="Which pixel's noise counts for Z_d (0.99: all but 1 %).")
    ] = 0.99,
    noise_k_sigma: Annotated[float, typer.Option(help="Coverage factor on that noise.")] = 3.0,
    position_uncertainty_mm: Annotated[
        float | None, typer.Option(help="Z_d given instead of measured, mm.")
    ] = None,
    robot_uncertainty_mm: Annotated[
        float | None,
        typer.Option(help="Z_r, mm (default: config planning.robot_uncertainty_mm)."),
    ] = None,
    human_speed_mm_s: Annotated[
        float, typer.Option(help="ISO/TS 15066 human approach speed v_h, mm/s.")
    ] = 1600.0,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    json_: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """EN 999 / EN ISO 13855 minimum distance, the robot's travel, ISO/TS 15066 S_p, the
    2024 form, and the reaction time a target distance needs (thesis 6.2.2-6.4)."""
    from flexfence.safety.commissioning import (
        read_stop_times,
        sensing_uncertainty,
        summarise_stop_times,
    )
    from flexfence.safety.report import safety_report

    if ctx.invoked_subcommand is not None:
        return
    if detection_capability_mm is None:
        raise ConfigError("--detection-capability-mm is required")
    _check_non_negative(
        {
            "--detection-capability-mm": detection_capability_mm,
            "--reaction-time-ms": reaction_time_ms,
            "--target-distance-mm": target_distance_mm,
            "--robot-speed-mm-s": robot_speed_mm_s,
            "--stop-time-ms": stop_time_ms,
            "--position-uncertainty-mm": position_uncertainty_mm,
            "--robot-uncertainty-mm": robot_uncertainty_mm,
            "--human-speed-mm-s": human_speed_mm_s,
        }
    )
    if robot_speed_mm_s is None or robot_uncertainty_mm is None:
        cell = _load_config(config)
        if robot_speed_mm_s is None:
            robot_speed_mm_s = cell.robot.reduced_tcp_speed_mm_s
        if robot_uncertainty_mm is None:
            robot_uncertainty_mm = cell.planning.robot_uncertainty_mm
    try:
        summary = summarise_stop_times(read_stop_times(stop_times)) if stop_times else None
        sensing = None
        if empty_cell is not None:
            recording = _read_any_recording(empty_cell)
            frames = (
                recording.distance if noise_frames is None else recording.distance[:noise_frames]
            )
            sensing = sensing_uncertainty(
                frames, recording.camera, k_sigma=noise_k_sigma, quantile=noise_quantile
            )
        report = safety_report(
            detection_capability_m=detection_capability_mm / 1000.0,
            robot_speed_m_s=robot_speed_mm_s / 1000.0,
            reaction_time_s=_mm(reaction_time_ms),
            target_m=_mm(target_distance_mm),
            stop_time_s=_mm(stop_time_ms),
            stop_times=summary,
            sensing=sensing,
            human_uncertainty_m=_mm(position_uncertainty_mm),
            robot_uncertainty_m=robot_uncertainty_mm / 1000.0,
            human_speed_m_s=human_speed_mm_s / 1000.0,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if json_:
        typer.echo(json.dumps(report.to_json(), sort_keys=True))
    else:
        for line in report.lines():
            typer.echo(line)


@safety_app.command("add-stop-time")
def safety_add_stop_time(
    file: Annotated[Path, typer.Argument(help="Stop-time measurements file (made if missing).")],
    condition: Annotated[str, typer.Option(help="cold or warm.")],
    stop_time_ms: Annotated[float, typer.Option(help="Stop signal to standstill, ms.")],
    stop_distance_mm: Annotated[
        float | None, typer.Option(help="Distance travelled while stopping, mm.")
    ] = None,
    speed_mm_s: Annotated[
        float | None, typer.Option(help="TCP speed at the stop signal, mm/s.")
    ] = None,
    note: Annotated[str, typer.Option(help="Free text: load, axis, pose.")] = "",
) -> None:
    """Record one robot stop-time measurement (EN ISO 13855:2024 asks for cold and warm)."""
    _check_output("FILE", file)
    from flexfence.safety.commissioning import StopTimeMeasurement, append_stop_time

    try:
        measurement = StopTimeMeasurement(
            condition,  # type: ignore[arg-type]
            stop_time_ms / 1000.0,
            _mm(stop_distance_mm),
            _mm(speed_mm_s),
            note,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    n = append_stop_time(file, measurement)
    typer.echo(f"{file}: {n} measurements")


def _read_any_recording(path: Path) -> Any:
    """A recording of one camera from an MCAP or a ``.npz`` file, told apart by content."""
    from flexfence.persistence import is_mcap

    if is_mcap(path):
        from flexfence.sensors.mcap_recording import read_mcap_recording

        return read_mcap_recording(path)
    from flexfence.sensors.recording import read_recording

    return read_recording(path)


# --- run ---------------------------------------------------------------------------


DEFAULT_RUN_SCENARIO = "shift"
"""The built-in looping scenario ``flexfence run`` starts with."""


@app.command()
def run(
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    scenario: Annotated[
        str | None, typer.Option(help=f"Built-in scenario (default {DEFAULT_RUN_SCENARIO}).")
    ] = None,
    scenario_file: Annotated[Path | None, typer.Option(help="Scenario TOML file.")] = None,
    robot: Annotated[
        str | None,
        typer.Option(help="External controller HOST:PORT instead of the simulated one."),
    ] = None,
    mode: Annotated[
        str | None,
        typer.Option(
            help="Planner mode: off, static-zones, speed, ssm, evasion, combined "
            "(default: config planning.mode, combined)."
        ),
    ] = None,
    seconds: Annotated[
        float | None, typer.Option(help="Stop after this many seconds (default: until Ctrl-C).")
    ] = None,
    headless: Annotated[bool, typer.Option(help="No live status line or progress bars.")] = False,
    json_: Annotated[
        bool, typer.Option("--json", help="Print one JSON summary object at the end.")
    ] = False,
    data_dir: Annotated[
        Path, typer.Option(help="Where the background and calibration files are kept.")
    ] = Path(".flexfence"),
    seed: Annotated[
        int | None, typer.Option(help="Seed (default: config sim.seed, else the scenario's).")
    ] = None,
    record_to: Annotated[
        Path | None,
        typer.Option(
            "--record",
            help="Record frames, results, robot states, commands, events and the cell in 3-D "
            "to MCAP (docs/recording-format.md).",
        ),
    ] = None,
    foxglove: Annotated[
        int | None,
        typer.Option(
            "--foxglove",
            metavar="PORT",
            help="Stream the recording's topics live to Foxglove over WebSocket on this port "
            "of 127.0.0.1 (0: any free port).",
        ),
    ] = None,
    replay: Annotated[
        Path | None,
        typer.Option(
            "--replay",
            help="Run on this MCAP recording at its own pace instead of the simulated cell "
            "(as cameras type 'replay'; docs/cameras.md).",
        ),
    ] = None,
    dashboard: Annotated[
        bool | None,
        typer.Option(
            "--dashboard/--no-dashboard",
            help="Serve the live dashboard (default: on, off with --headless; docs/dashboard.md).",
        ),
    ] = None,
    dashboard_host: Annotated[
        str, typer.Option(help="Address the dashboard listens on (not loopback: a warning).")
    ] = "127.0.0.1",
    dashboard_port: Annotated[
        int, typer.Option(help="Port of the dashboard (0: a free one).")
    ] = 8765,
) -> None:
    """Run the fence live: simulated cell, controller over TCP, camera, perception, planner."""

    from flexfence.runtime.components import PLANNER_MODES
    from flexfence.runtime.exchange import Exchange
    from flexfence.runtime.run import LiveRun, parse_host_port, prepare_data_files
    from flexfence.sim.scenario import load_builtin, load_scenario_file

    if scenario is not None and scenario_file is not None:
        raise ConfigError("give at most one of --scenario NAME and --scenario-file FILE")
    if mode is not None and mode not in PLANNER_MODES:
        raise ConfigError(f"--mode must be one of {', '.join(PLANNER_MODES)}; got {mode!r}")
    if seconds is not None and seconds <= 0:
        raise ConfigError(f"--seconds must be positive, got {seconds}")
    if foxglove is not None and not 0 <= foxglove < 65536:
        raise ConfigError(f"--foxglove must be a port 0..65535, got {foxglove}")
    _check_output("--record", record_to)
    _check_output("--data-dir", data_dir, folder=True)
    _check_port(dashboard_port)
    address = parse_host_port(robot) if robot is not None else None
    spec = (
        load_scenario_file(scenario_file)
        if scenario_file is not None
        else load_builtin(scenario or DEFAULT_RUN_SCENARIO)
    )
    exchange = Exchange()
    from flexfence.clock import WallClock

    clock = WallClock()
    cfg = exchange.load_config(config, clock.now())
    if config is not None:
        _refuse_config_problems(config, cfg)
    from flexfence.robot.description import require_thesis_arm

    require_thesis_arm(cfg.robot.model, "flexfence run")
    run_mode = cfg.planning.mode if mode is None else mode
    from flexfence.sensors.devices import camera_source_kind

    source_kind, replay_file = camera_source_kind(cfg, replay)
    if source_kind != "simulated":  # a recording or a real camera (docs/cameras.md)
        from flexfence.runtime.source_command import run_on_source

        run_on_source(
            cfg,
            spec,
            source_kind,
            replay_file,
            run_mode,
            address,
            data_dir,
            record_to,
            seconds,
            json_=json_,
            echo=lambda text: typer.echo(text, err=True),
            out=typer.echo,
        )
        return
    # an option typed, else the config's sim.seed, else the scenario's own seed
    run_seed = seed if seed is not None else cfg.sim.seed if cfg.sim.seed is not None else spec.seed
    data = prepare_data_files(
        exchange,
        cfg,
        spec,
        data_dir,
        seed=run_seed,
        clock=clock,
        progress=None if headless else _acquisition_progress(),
    )
    for note in data.notes:
        typer.echo(note, err=True)
    server = None
    if dashboard if dashboard is not None else not headless:
        server = _start_dashboard(cfg, data, dashboard_host, dashboard_port)
    recorder = _run_recorder(record_to, foxglove, cfg, data, clock)
    # A stop asked for while the cell starts is kept and carried out once it has started:
    # an exception inside the start-up would leave the controller and the file half made.
    asked: list[int] = []
    previous_sigint = signal.signal(signal.SIGINT, lambda signum, frame: asked.append(signum))
    previous_sigterm = signal.signal(signal.SIGTERM, lambda signum, frame: asked.append(signum))
    try:
        live = LiveRun(
            cfg,
            spec,
            seed=run_seed,
            mode=run_mode,
            data=data,
            robot=address,
            exchange=exchange,
            clock=clock,
            recorder=recorder,
            cell_process=True,  # the simulated cell on the other core, as a real cell is
        )
    except BaseException:
        signal.signal(signal.SIGINT, previous_sigint)
        signal.signal(signal.SIGTERM, previous_sigterm)
        if recorder is not None:
            recorder.close()
        if server is not None:
            server.stop()
        raise
    signal.signal(signal.SIGINT, previous_sigint)
    signal.signal(signal.SIGTERM, _on_sigterm)
    space = getattr(getattr(live.fence.perception, "perception", None), "monitored_space", None)
    if recorder is not None and recorder.scene is not None and space is not None:
        recorder.scene.show_monitored_space(space)
    try:
        if server is not None:
            server.source.attach_run(live).static()  # the static scene before the stages
        if asked:
            raise _Terminated() if asked[0] == signal.SIGTERM else KeyboardInterrupt()
        live.start()
        if headless:
            live.wait(seconds)
        else:
            _live_status(live, seconds)
    except _Terminated:
        typer.echo("\nSIGTERM: stopping the robot, then everything else", err=True)
    except KeyboardInterrupt:
        typer.echo("\nCtrl-C: stopping the robot, then everything else", err=True)
    finally:
        # A second SIGTERM must not cut the orderly stop short (SIGKILL still ends it).
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        live.stop()  # the robot first, then everything else
        if server is not None:
            server.stop()
        signal.signal(signal.SIGTERM, previous_sigterm)
    summary = live.summary()
    failure = live.failure
    if recorder is not None and recorder.error is not None and failure is None:
        failure = str(recorder.error)  # finishing the file failed (the disk filled at the end)
        summary["record_error"] = failure
    summary["progress_relative_to_empty"] = _relative_to_empty(summary, cfg, spec, run_seed)
    if record_to is not None:
        summary["record"] = str(record_to)
        typer.echo(f"recorded to {record_to}", err=True)
    if json_:
        typer.echo(json.dumps(summary, sort_keys=True))
    else:
        _print_run_summary(summary)
    if failure is not None:
        typer.echo(f"error: the run ended with a protective stop: {failure}", err=True)
        raise typer.Exit(1)


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a service manager's stop, ``kill``): the same orderly stop as Ctrl-C."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated()


def _run_recorder(record_to: Path | None, port: int | None, cfg: Any, data: Any, clock: Any) -> Any:
    """The recorder of ``flexfence run``: the MCAP file, the live Foxglove stream, or both
    (one recorder makes every message once for both); None for neither."""
    if record_to is None and port is None:
        return None
    import time

    from flexfence.sensors.foxglove import CellScene, FoxgloveServer
    from flexfence.sensors.mcap_recording import McapRecorder, RecordingError

    scene = CellScene.of(cfg, {c.camera_id: c.T_robot_camera for c in data.calibrations})
    mirrors = []
    if port is not None:
        try:
            server = FoxgloveServer(port=port)
        except OSError as exc:
            raise ConfigError(f"--foxglove {port}: {exc}") from None
        typer.echo(f"Foxglove live stream at {server.url}", err=True)
        mirrors.append(server)
    recorder = McapRecorder(
        record_to,
        epoch_offset_s=time.time() - clock.now(),  # log times on the UNIX epoch
        scene=scene,
        mirrors=mirrors,
    )
    try:
        return recorder.open()
    except RecordingError as exc:
        recorder.close()
        raise ConfigError(f"--record {record_to}: {exc.strerror}") from None


def _check_port(port: int) -> None:
    if not 0 <= port < 65536:
        raise ConfigError(f"--dashboard-port must be 0-65535 (0: a free one), got {port}")


def _start_dashboard(cfg: Any, data: Any, host: str, port: int) -> Any:
    """Serve the dashboard of the live run still to be built from a process of its own
    (started before the controller's connection opens); prints its URL and the token."""
    from flexfence.dashboard.process import DashboardProcess
    from flexfence.dashboard.server import new_token
    from flexfence.dashboard.sources import LiveSource

    server = DashboardProcess(LiveSource.for_cell(cfg, data), host, port, new_token()).start()
    _announce_dashboard(server.url, server.token)
    return server


def _announce_dashboard(url: str, token: str) -> None:
    typer.echo(f"dashboard: {url}#token={token}", err=True)
    typer.echo(f"operator token: {token}", err=True)


# --- review ------------------------------------------------------------------------


@app.command()
def review(
    recording: Annotated[Path, typer.Argument(help="MCAP recording (flexfence run --record).")],
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    data_dir: Annotated[
        Path,
        typer.Option(
            help="Calibration and background files of the recording's cameras, if kept "
            "(the robot model's silhouette, the path and the 3-D points need them)."
        ),
    ] = Path(".flexfence"),
    dashboard_host: Annotated[
        str, typer.Option(help="Address the page listens on (not loopback: a warning).")
    ] = "127.0.0.1",
    dashboard_port: Annotated[int, typer.Option(help="Port of the page (0: a free one).")] = 8765,
    seconds: Annotated[
        float | None, typer.Option(help="Serve this long (default: until Ctrl-C).")
    ] = None,
) -> None:
    """Open a recording in the dashboard: timeline of stops, play, step, layers, 3-D view."""
    import time

    from flexfence.dashboard.server import Dashboard, DashboardServer
    from flexfence.dashboard.sources import ReviewSource

    _check_port(dashboard_port)
    if seconds is not None and seconds <= 0:
        raise ConfigError(f"--seconds must be positive, got {seconds}")
    source = ReviewSource(recording, _load_config(config), data_dir=data_dir)
    for note in source.notes:
        typer.echo(note, err=True)
    server = DashboardServer(Dashboard(source).prepare(), dashboard_host, dashboard_port).start()
    typer.echo(
        f"reviewing {recording}: {source.timeline()['frames']} frames, "
        f"{len(source.timeline()['marks'])} marks",
        err=True,
    )
    _announce_dashboard(server.url, server.dashboard.token)
    try:
        end = None if seconds is None else time.monotonic() + seconds
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        typer.echo("", err=True)
    finally:
        server.stop()


def _relative_to_empty(summary: dict[str, Any], cfg: Any, spec: Any, seed: int) -> float | None:
    """The run's progress over that of the same routine in the empty cell, mode off (a
    lock-step run without perception of up to 2 simulated minutes: a rate)."""
    from flexfence.evaluation.oracle import empty_progress_per_min

    seconds = float(summary["seconds"])
    if seconds <= 0:
        return None
    baseline = empty_progress_per_min(spec, cfg, seed=seed, seconds=min(seconds, 120.0))
    return float(summary["progress_per_min"]) / baseline if baseline > 0 else None


def _acquisition_progress() -> Any:
    bars: dict[str, Any] = {}

    def progress(task: str, done: int, total: int) -> None:
        bar = bars.get(task)
        if bar is None:
            for other in bars.values():
                other.render_finish()
            label = "acquiring background" if task == "background" else "automated calibration"
            bar = bars[task] = typer.progressbar(length=total, label=label, file=sys.stderr)
            bar.render_progress()
        bar.update(done - bar.pos)
        if done >= total:
            bar.render_finish()

    return progress


def _status_line(status: dict[str, Any]) -> str:
    speed = status.get("speed_fraction")
    speed_text = "-" if speed is None else f"{speed * 100:.0f}%"
    reaction = status["reaction_ms"]
    p99 = reaction.get("p99")
    parts = [
        f"t {status['t_s']:6.1f} s",
        f"mode {status['mode']}",
        f"{status['fps']:4.1f} fps",
        f"reaction p99 {'-' if p99 is None else f'{p99:.1f} ms'}",
    ]
    if status["stop_reason"]:
        parts.append(f"STOP: {status['stop_reason']}")
    else:
        parts.append(f"speed {speed_text} ({status.get('command_reason') or '-'})")
    return " | ".join(parts)


RESET_KEY = "r"
"""The key that asks for the operator reset of a contact latch in the live run."""
MESSAGE_S = 4.0
"""How long the answer to a reset stays on the live line, s."""


class _Keys:
    """Single key presses from a terminal's stdin, without Enter, while in the block.

    Not a terminal (a pipe, a file, a test runner): no keys, and the terminal is left
    alone. The terminal's own settings come back on leaving, Ctrl-C included (cbreak
    keeps the interrupt key).
    """

    def __init__(self, stream: Any = None) -> None:
        self.stream = sys.stdin if stream is None else stream
        self._saved: Any = None

    def __enter__(self) -> _Keys:
        try:
            import termios
            import tty

            if self.stream.isatty():
                fd = self.stream.fileno()
                self._saved = termios.tcgetattr(fd)
                tty.setcbreak(fd)
        except (ImportError, OSError, ValueError):  # no termios (Windows), no real stream
            self._saved = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._saved)
            self._saved = None

    @property
    def interactive(self) -> bool:
        """Keys are read (stdin is a terminal)."""
        return self._saved is not None

    def wait(self, timeout_s: float) -> str:
        """The keys pressed within ``timeout_s`` (sleeps that long without a terminal)."""
        import time

        if not self.interactive:
            time.sleep(timeout_s)
            return ""
        import os
        import select

        ready, _, _ = select.select([self.stream], [], [], timeout_s)
        return os.read(self.stream.fileno(), 64).decode(errors="ignore") if ready else ""


class _ConsoleLogHandler(logging.Handler):
    """Log records printed through a rich console, so that they appear above its live status
    line instead of glued onto it (rich moves the live line down under each print)."""

    def __init__(self, console: Any) -> None:
        super().__init__()
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        from rich.text import Text

        try:
            # A Text is printed as written: a "[robot]" in a message is no markup.
            self.console.print(Text(self.format(record)), soft_wrap=True)
        except Exception:
            self.handleError(record)


@contextlib.contextmanager
def _logs_through(console: Any) -> Any:
    """Within the block every log record goes through ``console`` (same format and level)."""
    root = logging.getLogger()
    saved = root.handlers[:]
    handler = _ConsoleLogHandler(console)
    handler.setFormatter(logging.Formatter(LOG_FORMAT, LOG_DATE_FORMAT))
    for old in saved:
        if old.formatter is not None:
            handler.setFormatter(old.formatter)
            break
    root.handlers = [handler]
    try:
        yield
    finally:
        root.handlers = saved


def _live_status(
    live: Any, seconds: float | None, keys: _Keys | None = None, console: Any = None
) -> None:
    """The one-line live status on stderr (``console``: a rich console instead) until
    ``seconds`` have passed or Ctrl-C; log records print above it."""
    import time

    from rich.console import Console
    from rich.live import Live
    from rich.text import Text

    console = Console(stderr=True) if console is None else console
    end = None if seconds is None else time.monotonic() + seconds
    message, message_until = "", 0.0
    with (
        _Keys() if keys is None else keys as reader,
        _logs_through(console),
        Live(Text(""), console=console, refresh_per_second=8, transient=False) as view,
    ):
        hint = f" | {RESET_KEY}: operator reset" if reader.interactive else ""
        while (end is None or time.monotonic() < end) and getattr(live, "failure", None) is None:
            line = _status_line(live.status())
            if time.monotonic() < message_until:
                line = f"{line} | {message}"
            view.update(Text(line + hint, overflow="ellipsis", no_wrap=True))
            if RESET_KEY in reader.wait(0.125).lower():
                message, message_until = live.reset_contact(), time.monotonic() + MESSAGE_S
                console.log(message)
    if not console.is_terminal:
        console.print()  # a terminal gets its line end from Live; a pipe or file does not


def _print_run_summary(summary: dict[str, Any]) -> None:
    def dist(d: dict[str, Any]) -> str:
        if not d.get("count"):
            return "no samples"
        return f"median {d['median']:.2f}, p99 {d['p99']:.2f}, max {d['max']:.2f} ms ({d['count']})"

    typer.echo(
        f"{summary['frames']} frames in {summary['seconds']:.1f} s ({summary['fps']:.1f} fps), "
        f"scenario {summary['scenario']}, mode {summary['mode']}"
    )
    typer.echo(f"protective stops sent: {summary['protective_stops']}; faults: {summary['faults']}")
    for key, count in sorted(summary["fault_kinds"].items()):
        typer.echo(f"  {key}: {count}")
    typer.echo(f"contacts in the world: {summary['contacts']}")
    relative = summary.get("progress_relative_to_empty")
    share = "" if relative is None else f", {relative:.0%} of the empty cell's"
    typer.echo(
        f"goals reached: {summary['goals_reached']} (progress {summary['progress_goals']:.2f}, "
        f"{summary['progress_per_min']:.2f} a minute{share})"
    )
    typer.echo(f"program reaction time: {dist(summary['reaction_ms'])}")
    typer.echo(f"system reaction time:  {dist(summary['system_reaction_ms'])}")


# --- evaluate ----------------------------------------------------------------------


@app.command()
def evaluate(
    scenario: Annotated[str | None, typer.Option(help="Built-in scenario name.")] = None,
    scenario_file: Annotated[Path | None, typer.Option(help="Scenario TOML file.")] = None,
    campaign: Annotated[
        int | None, typer.Option(help="Draw and run N random incursions instead.")
    ] = None,
    mode: Annotated[
        str | None,
        typer.Option(
            help="Planner mode: off, static-zones, speed, ssm, evasion, combined "
            "(default: config planning.mode, combined)."
        ),
    ] = None,
    robot_method: Annotated[
        str | None,
        typer.Option(
            help="How perception finds the robot: thesis or model "
            "(default: config perception.robot_method, else model)."
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(help="Seed (default: config sim.seed, else the scenario's; campaigns: 0)."),
    ] = None,
    seconds: Annotated[
        float | None, typer.Option(help="Length of a run (default: the scenario's; campaign 4 s).")
    ] = None,
    oracle: Annotated[
        bool,
        typer.Option(
            "--oracle",
            help="Also run the oracle (SSM on the true separation, no perception: the "
            "cell's throughput limit) for progress_relative_to_oracle.",
        ),
    ] = False,
    relative: Annotated[
        bool, typer.Option(help="Also run the empty cell for goals_per_min_relative.")
    ] = False,
    out: Annotated[
        Path | None, typer.Option(help="Campaign: write table, JSON, scenarios, plots here.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Campaign: worker processes.")] = 2,
    exact_calibration: Annotated[
        bool,
        typer.Option(
            help="Use the simulation's exact camera calibrations, an idealisation "
            "(default: each camera's automated calibration, as flexfence run makes it)."
        ),
    ] = False,
    json_: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
) -> None:
    """Run scenarios in lock-step and measure safety and productivity (docs/evaluation.md)."""
    from flexfence.evaluation import campaign as evaluation

    cfg = _load_config(config, "flexfence evaluate")
    mode = cfg.planning.mode if mode is None else mode
    robot_method = robot_method or cfg.perception.robot_method or "model"
    seed = cfg.sim.seed if seed is None else seed
    if campaign is not None:
        if scenario is not None or scenario_file is not None:
            raise ConfigError("give --campaign N or a scenario, not both")
        if campaign < 1:
            raise ConfigError(f"--campaign must be at least 1, got {campaign}")
        _check_output("--out", out, folder=True)
        _evaluate_campaign(
            campaign, seed or 0, cfg, seconds, workers, out, json_, exact_calibration
        )
        return
    if (scenario is None) == (scenario_file is None):
        raise ConfigError(
            "give exactly one of --scenario NAME, --scenario-file FILE or --campaign N"
        )
    from flexfence.sim.scenario import load_builtin, load_scenario_file

    spec = load_builtin(scenario) if scenario is not None else load_scenario_file(scenario_file)  # type: ignore[arg-type]
    metrics = evaluation.evaluate_scenario(
        spec,
        cfg,
        mode=mode,
        robot_method=robot_method,
        seed=seed,
        seconds=seconds,
        relative_to_empty=relative,
        relative_to_oracle=oracle,
        exact_calibration=exact_calibration,
    )
    data = {
        "scenario": spec.name,
        "mode": mode,
        "robot_method": robot_method,
        "calibration": "exact" if exact_calibration else "acquired",
        **metrics.as_json(),
    }
    if json_:
        typer.echo(json.dumps(data, sort_keys=True))
        return
    for key, value in data.items():
        if key != "people":
            typer.echo(f"{key:24s} {value}")
    for person in metrics.people:
        typer.echo(
            f"person {person.name}: min separation {person.min_separation_m} m while moving, "
            f"required then {person.required_at_min_m} m"
        )


_CALIBRATION_LABELS = {
    "acquired": "acquired (each camera's automated calibration, as flexfence run makes it)",
    "exact": "exact (the simulation's truth, an idealisation: --exact-calibration)",
}


def _evaluate_campaign(
    n: int,
    seed: int,
    cfg: Any,
    seconds: float | None,
    workers: int,
    out: Path | None,
    json_: bool,
    exact_calibration: bool,
) -> None:
    from flexfence.evaluation.campaign import CAMPAIGN_SECONDS, run_campaign
    from flexfence.evaluation.campaign_report import format_table, write_outputs

    bars: list[Any] = []

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(typer.progressbar(length=total, label=f"{n} incursions", file=sys.stderr))
        bars[0].update(done - bars[0].pos)

    try:
        result = run_campaign(
            n,
            seed,
            cfg,
            seconds=CAMPAIGN_SECONDS if seconds is None else seconds,
            workers=workers,
            progress=progress,
            exact_calibration=exact_calibration,
        )
    finally:
        for bar in bars:
            bar.render_finish()
    if out is not None:
        write_outputs(result, out)
    if json_:
        data = result.as_json()
        data.pop("runs")
        typer.echo(json.dumps(data, sort_keys=True))
        return
    typer.echo(f"calibrations: {_CALIBRATION_LABELS.get(result.calibration, result.calibration)}")
    typer.echo(format_table(result))
    if out is not None:
        typer.echo(f"wrote table, campaign.json, scenarios/ and plots to {out}")


# --- coverage ----------------------------------------------------------------------


@app.command()
def coverage(
    config: Annotated[Path | None, typer.Option(help="Cell config TOML.")] = None,
    data_dir: Annotated[
        Path,
        typer.Option(help="Where flexfence run keeps each camera's background and calibration."),
    ] = Path(".flexfence"),
    acquire: Annotated[
        bool,
        typer.Option(
            "--acquire",
            help="Acquire the backgrounds in the simulated cell, with the simulation's exact "
            "calibration, instead of loading the data files.",
        ),
    ] = False,
    frames: Annotated[
        int | None,
        typer.Option(
            help="Background frames with --acquire (default perception.background_frames)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated cameras with --acquire.")] = 0,
    out: Annotated[
        Path, typer.Option(help="Write the picture of the cell from above (PNG) here.")
    ] = Path("coverage.png"),
    json_: Annotated[
        bool, typer.Option("--json", help="Print the report as one JSON object.")
    ] = False,
) -> None:
    """Commissioning check: where the cameras monitor the cell, and where a person could wait
    unseen within the protective separation distance of the robot's reach (docs/coverage.md).

    Exits 0 when no such space is found, 1 when some is (the report says where).
    """
    from flexfence.evaluation.coverage import cell_coverage, write_coverage_png

    if frames is not None and frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    _check_output("--out", out)
    result = cell_coverage(
        _load_config(config, "flexfence coverage"),
        data_dir,
        acquire=acquire,
        seed=seed,
        frames=frames,
    )
    write_coverage_png(result.space, result.report, result.camera_positions_m, out)
    if json_:
        typer.echo(json.dumps({**result.report.to_json(), "picture": str(out)}, sort_keys=True))
    else:
        for line in result.report.lines():
            typer.echo(line)
        typer.echo(f"wrote {out}")
    if not result.report.passed:
        raise SystemExit(1)


# --- bench -------------------------------------------------------------------------


@app.command()
def bench(
    json_: Annotated[
        bool, typer.Option("--json", help="Print one JSON object of medians.")
    ] = False,
) -> None:
    """Measure the speed figures (medians in ms) of every benchmarked part."""
    from flexfence.benchmarking import run_all

    results = run_all(progress=None if json_ else typer.echo)
    if json_:
        typer.echo(json.dumps(results, sort_keys=True))
    else:
        for key, value in sorted(results.items()):
            typer.echo(f"{key:28s} {value:10.3f}")


LOG_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
"""Log lines carry the local wall-clock time, so the operator can tell when a stop came."""
LOG_DATE_FORMAT = "%H:%M:%S"


def main() -> None:
    """Entry point: run the app, turning flexfence errors into a message and exit code 2."""
    logging.basicConfig(level=logging.WARNING, format=LOG_FORMAT, datefmt=LOG_DATE_FORMAT)
    try:
        # Without standalone mode click hands back an Exit's code instead of exiting.
        code = app(standalone_mode=False)
    except FlexfenceError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise SystemExit(2) from None
    except typer.Abort:
        raise SystemExit(1) from None
    except Exception as exc:
        # Usage errors (typer's click exceptions) know how to show themselves and their exit
        # code; anything else is a bug and keeps its traceback.
        show, code = getattr(exc, "show", None), getattr(exc, "exit_code", None)
        if callable(show) and isinstance(code, int):
            show()
            raise SystemExit(code) from None
        raise
    if isinstance(code, int) and code != 0:
        raise SystemExit(code)


if __name__ == "__main__":
    main()

"""Scenario evaluation and campaigns on the lock-step runner (docs/evaluation.md).

:func:`evaluate_scenario` runs one scenario under one planner mode and robot
method through the runtime's lock-step runner
(:func:`flexfence.runtime.lockstep.run_lockstep`) and measures it
(:func:`flexfence.evaluation.metrics.compute_metrics`).

:func:`run_campaign` draws N incursions (:mod:`flexfence.evaluation.incursions`),
runs each under every mode and both robot methods, plus the empty cell under
each, on a pool of worker processes, and aggregates the figures per mode and
method (:class:`ModeSummary`). Productivity is relative to the empty cell run
in mode ``off`` with the same method: the robot's routine with nobody there
and nothing watching. :func:`format_table` and :func:`write_outputs` turn a
:class:`CampaignResult` into a text table, JSON, scenario files and PNG plots.
"""

from __future__ import annotations

import copy
import logging
import math
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from flexfence.config import CellConfig
from flexfence.errors import ConfigError
from flexfence.evaluation.incursions import CAMPAIGN_SECONDS, draw_incursions, empty_cell, kind_of
from flexfence.evaluation.metrics import (
    RunMetrics,
    SeparationModel,
    StepView,
    WorkGoals,
    compute_metrics,
    progress_per_min,
)
from flexfence.runtime.components import work_routine
from flexfence.sim.scenario import Scenario

log = logging.getLogger(__name__)

MODES = ("off", "static-zones", "speed", "ssm", "evasion", "combined")
"""The planner modes (docs/planning.md), in the order tables list them."""
ROBOT_METHODS = ("thesis", "model")
"""How perception finds the robot: the thesis's region (5.2.4.3) or the robot model."""
BASELINE_MODE = "off"
EMPTY = "empty"


class Runner(Protocol):
    """The lock-step runner's signature (``run_lockstep``)."""

    def __call__(
        self,
        scenario: Scenario,
        config: CellConfig,
        *,
        seed: int,
        seconds: float,
        mode: str,
        robot_method: str,
        background: Any = None,
        calibration: Any = None,
        perception: Any = None,
    ) -> Iterable[StepView]: ...


@dataclass(frozen=True)
class CellData:
    """What every run of a campaign shares, made once; None lets the runner make its own.

    ``perception`` is a pipeline built by the runtime's own builder and never used: each
    run gets a deep copy of it (a fresh pipeline, without building its lookup tables
    again, which costs more than a short run's perception). ``calibration_source`` says
    where the calibrations come from: ``acquired`` (the automated calibration, as
    ``flexfence run`` makes it), ``exact`` (the simulation's truth), or ``runner`` (the
    runner makes its own; the lock-step runner's are acquired).
    """

    background: Any = None
    calibration: Any = None
    perception: Any = None
    calibration_source: str = "runner"


NO_CELL_DATA = CellData()
Prepare = Callable[[CellConfig, str, int], CellData]
"""Makes the cell data for a robot method once per campaign: ``(config, method, seed)``."""


def lockstep_runner() -> Runner:
    """The runtime's lock-step runner (imported on use: the runtime is a heavier room)."""
    from flexfence.runtime.lockstep import run_lockstep

    runner: Runner = run_lockstep
    return runner


def no_cell_data(config: CellConfig, robot_method: str, seed: int) -> CellData:
    """Let the runner build its own background, calibration and perception on every run."""
    return NO_CELL_DATA


def lockstep_cell_data(
    config: CellConfig, robot_method: str, seed: int, *, exact_calibration: bool = False
) -> CellData:
    """What ``flexfence run`` makes before it starts, made once with the runtime's builders.

    For each camera perception uses (``perceiving_cameras``): its automated calibration
    (``acquire_calibration_sim``, made once per process for a cell, seed and camera, so
    both robot methods share it), then a background of the campaign's empty cell with
    the robot working its routine and its model's pixels left out; and a perception for
    ``robot_method`` from them. ``exact_calibration``: the simulation's exact
    calibrations instead of the acquired ones (an idealisation).
    """
    from flexfence.runtime.components import (
        CalibrationSource,
        acquire_background_sim,
        build_cell_perception,
        cell_calibrations,
        perceiving_cameras,
    )

    empty = empty_cell(CAMPAIGN_SECONDS, seed)
    indices = perceiving_cameras(config, robot_method)
    source: CalibrationSource = "exact" if exact_calibration else "acquired"
    calibrations = cell_calibrations(config, indices, seed=seed, source=source)
    backgrounds = [
        acquire_background_sim(empty, config, seed=seed, calibration=cal, camera_index=k)
        for k, cal in zip(indices, calibrations, strict=True)
    ]
    perception = build_cell_perception(config, backgrounds, calibrations, robot_method)
    if len(indices) == 1:
        return CellData(backgrounds[0], calibrations[0], perception, source)
    return CellData(backgrounds, calibrations, perception, source)


def exact_lockstep_cell_data(config: CellConfig, robot_method: str, seed: int) -> CellData:
    """:func:`lockstep_cell_data` with the simulation's exact calibrations."""
    return lockstep_cell_data(config, robot_method, seed, exact_calibration=True)


def work_goals(config: CellConfig, scenario: Scenario | None = None) -> WorkGoals:
    """The routine the planner drives in this scenario (:func:`work_routine`: the scenario's
    robot waypoints, else ``planning.goals_mm``), for counting goals on the truth."""
    routine = work_routine(config, scenario)
    return WorkGoals(np.array([g[:3, 3] for g in routine.goals], dtype=float), routine.tolerance_m)


def check_mode(mode: str, robot_method: str) -> None:
    """Raise :class:`ConfigError` naming the choices for an unknown mode or method."""
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r}; modes: {', '.join(MODES)}")
    if robot_method not in ROBOT_METHODS:
        raise ConfigError(
            f"unknown robot method {robot_method!r}; methods: {', '.join(ROBOT_METHODS)}"
        )


def evaluate_scenario(
    scenario: Scenario,
    config: CellConfig,
    *,
    mode: str,
    robot_method: str,
    seed: int | None = None,
    seconds: float | None = None,
    runner: Runner | None = None,
    cell_data: CellData = NO_CELL_DATA,
    baseline_progress_per_min: float | None = None,
    relative_to_empty: bool = False,
    relative_to_oracle: bool = False,
    separation: SeparationModel | None = None,
    keep_trace: bool = False,
    exact_calibration: bool = False,
) -> RunMetrics:
    """Run ``scenario`` under ``mode`` and ``robot_method`` in lock-step and measure it.

    ``relative_to_oracle`` also runs the oracle (:func:`~flexfence.evaluation.oracle.run_oracle`:
    SSM on the true separation, the cell's throughput limit) and sets ``oracle_relative``.

    ``seed`` defaults to the scenario's, ``seconds`` to its ``duration_s``.
    ``relative_to_empty`` also runs :func:`empty_baseline` (the same robot routine,
    nobody in the cell, mode ``off``) and sets ``goals_per_min_relative`` from it;
    ``baseline_progress_per_min`` gives that baseline's ``progress_per_min`` directly.
    ``separation`` and ``keep_trace`` are those of
    :func:`flexfence.evaluation.metrics.compute_metrics`; the goals are counted on the
    true TCP against the routine the planner drives (:func:`work_goals`).

    Calibrations not in ``cell_data`` are the runner's own (the lock-step runner's: the
    automated calibration, as ``flexfence run`` makes it); ``exact_calibration`` gives
    the runner the simulation's exact ones instead.
    """
    check_mode(mode, robot_method)
    built_for = getattr(cell_data.perception, "robot_method", robot_method)
    if built_for != robot_method:
        raise ValueError(
            f"the shared perception is for {built_for!r}, the run for {robot_method!r}"
        )
    duration = scenario.duration_s if seconds is None else seconds
    if duration <= 0:
        raise ConfigError(f"seconds must be positive, got {duration}")
    run = lockstep_runner() if runner is None else runner
    run_seed = scenario.seed if seed is None else seed
    if exact_calibration and cell_data.calibration is None:
        from flexfence.runtime.components import cell_calibrations, perceiving_cameras

        exact = cell_calibrations(
            config, perceiving_cameras(config, robot_method), seed=run_seed, source="exact"
        )
        cell_data = replace(
            cell_data,
            calibration=exact[0] if len(exact) == 1 else exact,
            calibration_source="exact",
        )
    if relative_to_empty and baseline_progress_per_min is None:
        baseline_progress_per_min = empty_baseline(
            scenario,
            config,
            robot_method=robot_method,
            seed=seed,
            seconds=duration,
            runner=run,
            cell_data=cell_data,
        ).progress_per_min
    extra = (
        {} if cell_data.perception is None else {"perception": copy.deepcopy(cell_data.perception)}
    )
    steps = run(
        scenario,
        config,
        seed=run_seed,
        seconds=duration,
        mode=mode,
        robot_method=robot_method,
        background=cell_data.background,
        calibration=cell_data.calibration,
        **extra,
    )
    metrics = compute_metrics(
        steps,
        baseline_progress_per_min=baseline_progress_per_min,
        goals=work_goals(config, scenario),
        separation=separation,
        keep_trace=keep_trace,
    )
    if relative_to_oracle:
        limit = oracle_progress_per_min(scenario, config, seed=seed, seconds=duration)
        if limit > 0:
            metrics = replace(metrics, oracle_relative=metrics.progress_per_min / limit)
    return metrics


def oracle_progress_per_min(
    scenario: Scenario, config: CellConfig, *, seed: int | None, seconds: float
) -> float:
    """``progress_per_min`` of the oracle run (:mod:`flexfence.evaluation.oracle`)."""
    from flexfence.evaluation.oracle import run_oracle

    steps = run_oracle(
        scenario, config, seed=scenario.seed if seed is None else seed, seconds=seconds
    )
    return progress_per_min(steps, work_goals(config, scenario))


def empty_baseline(
    scenario: Scenario,
    config: CellConfig,
    *,
    robot_method: str,
    seed: int | None = None,
    seconds: float | None = None,
    runner: Runner | None = None,
    cell_data: CellData = NO_CELL_DATA,
) -> RunMetrics:
    """The scenario's robot routine in the empty cell, mode ``off``: productivity's 100 %."""
    empty = Scenario(
        name=f"{scenario.name}-empty",
        seed=scenario.seed,
        duration_s=scenario.duration_s,
        robot=scenario.robot,
    )
    return evaluate_scenario(
        empty,
        config,
        mode=BASELINE_MODE,
        robot_method=robot_method,
        seed=seed,
        seconds=seconds,
        runner=runner,
        cell_data=cell_data,
    )


# --- campaigns ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RunRecord:
    """One run of a campaign: which incursion (index -1: the empty cell), mode, method."""

    index: int
    scenario: str
    kind: str
    mode: str
    robot_method: str
    metrics: RunMetrics


@dataclass(frozen=True)
class ModeSummary:
    """The figures of one mode and robot method over a campaign's incursions.

    Attributes
    ----------
    runs: incursions run; runs_with_contact: of them with a contact while the robot moved.
    contacts, contact_time_s: summed over the runs (the numbers that must be zero).
    object_contacts: the robot touching a box while moving, summed.
    min_separation_m, min_margin_m: smallest over the runs (None: nobody near a moving robot).
    runs_below_required: runs with a frame closer than the protective separation.
    protective_stops_per_run: mean; time_stopped_fraction: stopped time over run time.
    latch_frames_max: most frames from a contact with a stopped robot to the latch (None:
        no such contact); contacts_not_latched: such contacts that never latched.
    hidden_contacts: such contacts the camera never saw (``RunMetrics.hidden_contacts``).
    latches_without_contact: summed.
    productivity: mean of the runs' goals per minute over the empty cell's in mode ``off``.
    person_detected_fraction: detected person-frames over visible person-frames (None: none).
    phantom_region_frames: summed.
    empty_false_stops, empty_productivity: the empty cell run of this mode and method.
    """

    mode: str
    robot_method: str
    runs: int
    runs_with_contact: int
    contacts: int
    contact_time_s: float
    object_contacts: int
    min_separation_m: float | None
    min_margin_m: float | None
    runs_below_required: int
    protective_stops_per_run: float
    time_stopped_fraction: float
    latch_frames_max: int | None
    contacts_not_latched: int
    hidden_contacts: int
    latches_without_contact: int
    productivity: float | None
    person_detected_fraction: float | None
    phantom_region_frames: int
    empty_false_stops: int | None
    empty_productivity: float | None


@dataclass(frozen=True)
class CampaignResult:
    """Everything a campaign measured; ``wall_s`` is how long it took (machine-dependent);
    ``calibration`` where the runs' calibrations came from (:class:`CellData`)."""

    n: int
    seed: int
    seconds: float
    modes: tuple[str, ...]
    robot_methods: tuple[str, ...]
    scenarios: tuple[Scenario, ...]
    records: tuple[RunRecord, ...]
    empty: tuple[RunRecord, ...]
    summaries: tuple[ModeSummary, ...]
    wall_s: float
    workers: int
    calibration: str = "runner"

    def summary(self, mode: str, robot_method: str) -> ModeSummary:
        for s in self.summaries:
            if s.mode == mode and s.robot_method == robot_method:
                return s
        raise KeyError((mode, robot_method))

    def productivity_ratio(self, mode: str, other: str, robot_method: str) -> float | None:
        """Mean productivity of ``mode`` over that of ``other`` (same method)."""
        a = self.summary(mode, robot_method).productivity
        b = self.summary(other, robot_method).productivity
        return None if a is None or b is None or b == 0 else a / b

    def worst(self, mode: str) -> RunRecord | None:
        """The worst incursion run of a mode (either method): longest contact, then least margin."""
        runs = [r for r in self.records if r.mode == mode]
        if not runs:
            return None

        def badness(r: RunRecord) -> tuple[float, float]:
            m = r.metrics
            margin = math.inf if m.min_margin_m is None else m.min_margin_m
            return (-m.contact_time_s, margin)

        return min(runs, key=badness)

    def as_json(self) -> dict[str, object]:
        """Summaries, ratios and every run's figures, JSON-ready."""
        ratios = {
            method: self.productivity_ratio("combined", "static-zones", method)
            for method in self.robot_methods
            if "combined" in self.modes and "static-zones" in self.modes
        }
        return {
            "n": self.n,
            "seed": self.seed,
            "seconds_per_run": self.seconds,
            "modes": list(self.modes),
            "robot_methods": list(self.robot_methods),
            "wall_s": self.wall_s,
            "workers": self.workers,
            "calibration": self.calibration,
            "summaries": [_summary_json(s) for s in self.summaries],
            "productivity_combined_over_static_zones": ratios,
            "runs": [_record_json(r) for r in self.records],
            "empty_cell": [_record_json(r) for r in self.empty],
        }


def _summary_json(s: ModeSummary) -> dict[str, object]:
    return {k: getattr(s, k) for k in ModeSummary.__dataclass_fields__}


def _record_json(r: RunRecord) -> dict[str, object]:
    return {
        "index": r.index,
        "scenario": r.scenario,
        "kind": r.kind,
        "mode": r.mode,
        "robot_method": r.robot_method,
        **r.metrics.as_json(),
    }


# Worker-process state, set once per worker by _init_worker (process pools pickle little).
_WORKER: dict[str, Any] = {}


def _init_worker(config: CellConfig, runner: Runner | None, cell: dict[str, CellData]) -> None:
    # Thousands of runs each log their protective stops; the figures carry them instead.
    logging.getLogger("flexfence").setLevel(logging.ERROR)
    _WORKER["config"] = config
    _WORKER["runner"] = runner
    _WORKER["cell"] = cell


def _run_task(
    key: tuple[int, str, str], scenario: Scenario
) -> tuple[tuple[int, str, str], RunMetrics]:
    _, mode, method = key
    metrics = evaluate_scenario(
        scenario,
        _WORKER["config"],
        mode=mode,
        robot_method=method,
        runner=_WORKER["runner"],
        cell_data=_WORKER["cell"][method],
        keep_trace=True,
    )
    return key, metrics


def _name(index: int, scenarios: Sequence[Scenario]) -> str:
    return "the empty cell" if index < 0 else scenarios[index].name


def _summarise(
    mode: str, method: str, runs: Sequence[RunRecord], empty: RunRecord | None
) -> ModeSummary:
    metrics = [r.metrics for r in runs]
    seps = [m.min_separation_m for m in metrics if m.min_separation_m is not None]
    margins = [m.min_margin_m for m in metrics if m.min_margin_m is not None]
    latch = [f for m in metrics for f in m.collision_latch_frames]
    latched = [f for f in latch if f is not None]
    prods = [m.goals_per_min_relative for m in metrics if m.goals_per_min_relative is not None]
    visible = sum(m.person_frames for m in metrics)
    seconds = sum(m.seconds_simulated for m in metrics)
    return ModeSummary(
        mode=mode,
        robot_method=method,
        runs=len(metrics),
        runs_with_contact=sum(1 for m in metrics if m.contacts),
        contacts=sum(m.contacts for m in metrics),
        contact_time_s=float(sum(m.contact_time_s for m in metrics)),
        object_contacts=sum(m.object_contacts for m in metrics),
        min_separation_m=min(seps) if seps else None,
        min_margin_m=min(margins) if margins else None,
        runs_below_required=sum(
            1 for m in metrics if any(p.frames_below_required for p in m.people)
        ),
        protective_stops_per_run=(
            sum(m.protective_stops for m in metrics) / len(metrics) if metrics else 0.0
        ),
        time_stopped_fraction=(
            sum(m.time_stopped_s for m in metrics) / seconds if seconds > 0 else 0.0
        ),
        latch_frames_max=max(latched) if latched else None,
        contacts_not_latched=len(latch) - len(latched),
        hidden_contacts=sum(m.hidden_contacts for m in metrics),
        latches_without_contact=sum(m.latches_without_contact for m in metrics),
        productivity=float(np.mean(prods)) if prods else None,
        person_detected_fraction=(
            sum(m.person_frames_detected for m in metrics) / visible if visible else None
        ),
        phantom_region_frames=sum(m.phantom_region_frames for m in metrics),
        empty_false_stops=None if empty is None else empty.metrics.false_stops,
        empty_productivity=None if empty is None else empty.metrics.goals_per_min_relative,
    )


def run_campaign(
    n: int,
    seed: int,
    config: CellConfig | None = None,
    *,
    modes: Sequence[str] = MODES,
    robot_methods: Sequence[str] = ROBOT_METHODS,
    seconds: float = CAMPAIGN_SECONDS,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    runner: Runner | None = None,
    prepare: Prepare = lockstep_cell_data,
    exact_calibration: bool = False,
) -> CampaignResult:
    """Draw ``n`` incursions from ``seed`` and run each under every mode and method.

    Parameters
    ----------
    n, seed:
        How many incursions, and the seed they are drawn from (same seed, same campaign).
    modes, robot_methods:
        Which to run (default: all). The empty cell runs once per mode and method.
    seconds:
        Length of every run, s.
    workers:
        Worker processes; 1 runs everything in this process (no pickling: any runner).
        With more, ``runner`` must be picklable (a module-level function).
    progress:
        Called ``(done, total)`` after every run.
    runner:
        The lock-step runner; default :func:`flexfence.runtime.lockstep.run_lockstep`.
    prepare:
        Makes the background and calibration once per method, shared by every run
        (default: :func:`lockstep_cell_data`: as ``flexfence run`` makes them, the
        automated calibration first).
    exact_calibration:
        The default ``prepare`` takes the simulation's exact calibrations instead
        (:func:`exact_lockstep_cell_data`; an idealisation, labelled in the result).
    """
    for mode in modes:
        for method in robot_methods:
            check_mode(mode, method)
    if seconds <= 0:
        raise ConfigError(f"seconds must be positive, got {seconds}")
    cfg = CellConfig() if config is None else config
    started = time.perf_counter()
    scenarios = draw_incursions(n, np.random.default_rng(seed), seconds)
    if exact_calibration and prepare is lockstep_cell_data:
        prepare = exact_lockstep_cell_data
    cell = {method: prepare(cfg, method, seed) for method in robot_methods}
    sources = sorted({data.calibration_source for data in cell.values()})
    empty = empty_cell(seconds, seed)
    tasks: list[tuple[tuple[int, str, str], Scenario]] = []
    for mode in modes:
        for method in robot_methods:
            tasks.append(((-1, mode, method), empty))
    if BASELINE_MODE not in modes:  # the productivity baseline runs in any case
        for method in robot_methods:
            tasks.append(((-1, BASELINE_MODE, method), empty))
    for mode in modes:
        for method in robot_methods:
            for i, scenario in enumerate(scenarios):
                tasks.append(((i, mode, method), scenario))

    results: dict[tuple[int, str, str], RunMetrics] = {}
    total = len(tasks)
    if workers <= 1:
        package_log = logging.getLogger("flexfence")
        level = package_log.level
        _init_worker(cfg, runner, cell)
        try:
            for done, (key, scenario) in enumerate(tasks, start=1):
                results[key] = _run_task(key, scenario)[1]
                if progress is not None:
                    progress(done, total)
        finally:
            package_log.setLevel(level)
    else:
        context = multiprocessing.get_context("spawn")  # MuJoCo and threads: no fork
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=context,
            initializer=_init_worker,
            initargs=(cfg, runner, cell),
        ) as pool:
            futures = {pool.submit(_run_task, key, scenario): key for key, scenario in tasks}
            for done, future in enumerate(as_completed(futures), start=1):
                try:
                    key, metrics = future.result()
                except Exception as exc:  # a failed run is a bug: name it, stop the campaign
                    index, mode, method = futures[future]
                    for pending in futures:
                        pending.cancel()
                    raise RuntimeError(
                        f"campaign run failed: incursion {index} ({_name(index, scenarios)}), "
                        f"mode {mode}, method {method}: {exc}"
                    ) from exc
                results[key] = metrics
                if progress is not None:
                    progress(done, total)

    baseline = {m: results[(-1, BASELINE_MODE, m)].progress_per_min for m in robot_methods}

    def record(key: tuple[int, str, str]) -> RunRecord:
        index, mode, method = key
        metrics = results[key]
        if baseline[method] > 0:
            metrics = replace(
                metrics, goals_per_min_relative=metrics.progress_per_min / baseline[method]
            )
        scenario = empty if index < 0 else scenarios[index]
        kind = EMPTY if index < 0 else kind_of(scenario)
        return RunRecord(index, scenario.name, kind, mode, method, metrics)

    records = tuple(record((i, mo, me)) for mo in modes for me in robot_methods for i in range(n))
    empties = tuple(record((-1, mo, me)) for mo in modes for me in robot_methods)
    summaries = tuple(
        _summarise(
            mo,
            me,
            [r for r in records if r.mode == mo and r.robot_method == me],
            next((e for e in empties if e.mode == mo and e.robot_method == me), None),
        )
        for mo in modes
        for me in robot_methods
    )
    return CampaignResult(
        n=n,
        seed=seed,
        seconds=seconds,
        modes=tuple(modes),
        robot_methods=tuple(robot_methods),
        scenarios=tuple(scenarios),
        records=records,
        empty=empties,
        summaries=summaries,
        wall_s=time.perf_counter() - started,
        workers=max(1, workers),
        calibration="+".join(sources),
    )

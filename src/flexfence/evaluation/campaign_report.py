"""A campaign's table, JSON, scenario files and PNG plots (docs/evaluation.md).

The plots use matplotlib's object-oriented API on the Agg canvas (no display,
no global backend state): ``worst_runs.png`` shows, for the worst incursion
of every mode, the separation to the nearest person beside the protective
separation required then, and the robot's speed with the stops;
``per_mode.png`` the contacts and the productivity per mode and method.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flexfence.evaluation.campaign import CampaignResult, ModeSummary
from flexfence.persistence import atomic_open

_COLUMNS: tuple[tuple[str, str], ...] = (
    ("mode", "mode"),
    ("method", "robot_method"),
    ("runs", "runs"),
    ("contact runs", "runs_with_contact"),
    ("contacts", "contacts"),
    ("contact s", "contact_time_s"),
    ("min sep m", "min_separation_m"),
    ("min margin m", "min_margin_m"),
    ("runs < S_p", "runs_below_required"),
    ("stops/run", "protective_stops_per_run"),
    ("stopped %", "time_stopped_fraction"),
    ("latch max fr", "latch_frames_max"),
    ("unlatched", "contacts_not_latched"),
    ("hidden", "hidden_contacts"),
    ("latch w/o contact", "latches_without_contact"),
    ("productivity %", "productivity"),
    ("empty false stops", "empty_false_stops"),
    ("person found %", "person_detected_fraction"),
    ("phantom fr", "phantom_region_frames"),
)
_PERCENT = {"time_stopped_fraction", "productivity", "person_detected_fraction"}


def _cell(summary: ModeSummary, field: str) -> str:
    value = getattr(summary, field)
    if value is None:
        return "-"
    if field in _PERCENT:
        return f"{100.0 * value:.1f}"
    if isinstance(value, float):
        return f"{value:.3f}" if field.endswith("_m") else f"{value:.2f}"
    return str(value)


def format_table(result: CampaignResult) -> str:
    """The per-mode, per-method table as plain text, with the productivity ratio below."""
    header = [title for title, _ in _COLUMNS]
    rows = [[_cell(s, field) for _, field in _COLUMNS] for s in result.summaries]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.append("")
    lines.append(
        f"{result.n} incursions x {len(result.modes)} modes x {len(result.robot_methods)} methods"
        f" ({result.seconds:g} s each, seed {result.seed}) in {result.wall_s:.0f} s"
        f" on {result.workers} worker(s)"
    )
    if "combined" in result.modes and "static-zones" in result.modes:
        for method in result.robot_methods:
            ratio = result.productivity_ratio("combined", "static-zones", method)
            text = "-" if ratio is None else f"{ratio:.2f}"
            lines.append(f"productivity combined / static-zones ({method}): {text}")
    return "\n".join(lines)


def _without_none(value: Any) -> Any:
    # TOML has no null: an unset optional value is simply left out.
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_without_none(v) for v in value]
    return value


def write_outputs(result: CampaignResult, out_dir: str | Path) -> list[Path]:
    """Write ``table.txt``, ``campaign.json``, ``scenarios/*.toml`` and the two PNGs.

    The scenario files rerun any incursion with ``flexfence evaluate --scenario-file``.
    Returns the paths written.
    """
    import tomli_w

    out = Path(out_dir)
    written: list[Path] = []
    with atomic_open(out / "table.txt", "w") as handle:
        handle.write(format_table(result) + "\n")
    written.append(out / "table.txt")
    with atomic_open(out / "campaign.json", "w") as handle:
        json.dump(result.as_json(), handle, indent=1, sort_keys=True)
    written.append(out / "campaign.json")
    for scenario in result.scenarios:
        path = out / "scenarios" / f"{scenario.name}.toml"
        with atomic_open(path, "w") as handle:
            handle.write(tomli_w.dumps(_without_none(scenario.model_dump(mode="json"))))
        written.append(path)
    written.append(plot_worst_runs(result, out / "worst_runs.png"))
    written.append(plot_per_mode(result, out / "per_mode.png"))
    return written


def _shade(ax: Any, t_s: np.ndarray, flags: np.ndarray, color: str, label: str) -> None:
    """Shade the spans of ``t_s`` where ``flags`` holds."""
    if not flags.any():
        return
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.1
    first = True
    for i in np.flatnonzero(flags):
        ax.axvspan(
            t_s[i], t_s[i] + dt, color=color, alpha=0.25, lw=0, label=label if first else None
        )
        first = False


def plot_worst_runs(result: CampaignResult, path: str | Path) -> Path:
    """Separation vs required separation and robot speed over time, worst run of each mode."""
    from matplotlib.figure import Figure

    modes = list(result.modes)
    fig = Figure(figsize=(11, 2.4 * max(1, len(modes))), layout="constrained")
    axes = fig.subplots(max(1, len(modes)), 2, squeeze=False)
    for row, mode in enumerate(modes):
        left, right = axes[row]
        worst = result.worst(mode)
        if worst is None or worst.metrics.trace is None:
            left.set_title(f"{mode}: no run")
            continue
        tr = worst.metrics.trace
        left.plot(tr.t_s, tr.separation_m, label="separation (truth)")
        left.plot(tr.t_s, tr.required_m, "--", label="required S_p")
        left.axhline(0.0, color="black", lw=0.5)
        _shade(left, tr.t_s, tr.moving & (tr.separation_m <= 0), "red", "contact, moving")
        m = worst.metrics
        left.set_title(
            f"{mode}: {worst.scenario} ({worst.robot_method}); contacts {m.contacts},"
            f" {m.contact_time_s:.1f} s",
            fontsize=9,
        )
        left.set_ylabel("m")
        left.legend(fontsize=7, loc="upper right")
        right.plot(tr.t_s, tr.robot_speed_m_s, color="tab:green", label="robot speed")
        _shade(right, tr.t_s, tr.stop, "orange", "stop command")
        right.set_ylabel("m/s")
        right.legend(fontsize=7, loc="upper right")
        if row == len(modes) - 1:
            left.set_xlabel("time s")
            right.set_xlabel("time s")
    fig.savefig(path, dpi=90)
    return Path(path)


def _grouped_bars(ax: Any, modes: Sequence[str], methods: Sequence[str], values: Any) -> None:
    width = 0.8 / max(1, len(methods))
    x = np.arange(len(modes))
    for k, method in enumerate(methods):
        heights = [values(mode, method) for mode in modes]
        ax.bar(x + k * width, heights, width, label=method)
    ax.set_xticks(x + width * (len(methods) - 1) / 2, list(modes), rotation=20, fontsize=8)
    ax.legend(fontsize=8)


def plot_per_mode(result: CampaignResult, path: str | Path) -> Path:
    """Contacts (while moving) and productivity per mode, one bar per robot method."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 3.6), layout="constrained")
    contacts_ax, prod_ax = fig.subplots(1, 2)
    modes, methods = list(result.modes), list(result.robot_methods)
    _grouped_bars(contacts_ax, modes, methods, lambda mo, me: result.summary(mo, me).contacts)
    contacts_ax.set_title(f"contacts with the robot moving ({result.n} incursions)", fontsize=9)

    def productivity(mode: str, method: str) -> float:
        value = result.summary(mode, method).productivity
        return 0.0 if value is None else 100.0 * value

    _grouped_bars(prod_ax, modes, methods, productivity)
    prod_ax.set_title("productivity, % of the empty cell's goals per minute", fontsize=9)
    fig.savefig(path, dpi=90)
    return Path(path)

"""Speed measurements reported by ``flexfence bench`` (never asserted in tests).

Each module here has ``run() -> dict[str, float]`` returning medians in
milliseconds under stable keys; :func:`run_all` merges them into the one
JSON object that ``flexfence bench --json`` prints.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable

import numpy as np

# Modules in the order they run; a newly benchmarked part adds its own.
MODULES = ("render", "perception", "protocol", "planning")


def median_ms(function: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    """Median wall time of ``function()`` in milliseconds over ``repeats`` calls."""
    for _ in range(warmup):
        function()
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        function()
        times[i] = time.perf_counter() - start
    return float(np.median(times) * 1000.0)


def run_all(progress: Callable[[str], object] | None = None) -> dict[str, float]:
    """Run every benchmark module that is present; returns the merged medians."""
    results: dict[str, float] = {}
    for name in MODULES:
        try:
            module = importlib.import_module(f"flexfence.benchmarking.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"flexfence.benchmarking.{name}":
                raise
            continue
        if progress is not None:
            progress(f"benchmarking {name} ...")
        results.update(module.run())
    return results

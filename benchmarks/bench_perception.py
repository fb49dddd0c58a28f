"""Print each perception stage's median and the total per frame (README, Speed).

Run: ``PYTHONPATH=src python benchmarks/bench_perception.py``. One core
(``cv2.setNumThreads(1)``); numpy's own threads are not used by these stages.
"""

from __future__ import annotations

import json
import sys

from flexfence.benchmarking.perception import measure_monitored_space, run_stages

LIMITS_MS = {"176x144": 1.0, "640x480": 10.0}


def main() -> int:
    results = run_stages()
    for size, stages in results.items():
        print(f"perception {size} (median ms per frame, limit {LIMITS_MS[size]} ms)")
        for stage, ms in stages.items():
            if stage not in ("total", "wall"):
                print(f"  {stage:<16} {ms:8.3f}")
        print(f"  {'total':<16} {stages['total']:8.3f}")
        print(f"  {'wall (call)':<16} {stages['wall']:8.3f}")
    figures = {f"perception_{size}_ms": stages["wall"] for size, stages in results.items()}
    figures["monitored_space_ms"] = measure_monitored_space()
    ms = figures["monitored_space_ms"]
    print(f"monitored space query (default cell, both cameras): {ms:.3f} ms")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())

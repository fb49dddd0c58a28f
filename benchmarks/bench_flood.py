"""A monitor's stop while another connection floods the simulated controller; prints median
and p99 of the stop's round trip (docs/protocol.md, "Fair service, idle connections, room for
stop sources")."""

import numpy as np

from flexfence.benchmarking.flood import stop_during_flood

if __name__ == "__main__":
    seen = stop_during_flood()
    print(
        f"stop during a flood: median {np.median(seen.stop_ms):.3f} ms   "
        f"p99 {np.percentile(seen.stop_ms, 99):.3f} ms   max {seen.stop_ms.max():.3f} ms   "
        f"(n = {seen.stop_ms.size}; {seen.flood_replies} flood replies; controlling client "
        f"{seen.controller_reads} reads, longest {seen.controller_max_rtt_ms:.1f} ms, errors "
        f"{list(seen.controller_errors)}; SCHED_FIFO {seen.realtime})"
    )

"""Round trip of a pose read and a goal write on loopback; prints median and p99."""

import numpy as np

from flexfence.benchmarking.protocol import measure

if __name__ == "__main__":
    for name, ms in measure().items():
        print(
            f"{name:12s} median {np.median(ms):7.3f} ms   p99 {np.percentile(ms, 99):7.3f} ms"
            f"   (n = {len(ms)})"
        )

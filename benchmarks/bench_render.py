"""Render speed of the simulated cell; prints the medians (docs/simulation.md)."""

from flexfence.benchmarking.render import run

if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:24s} {value:8.2f} ms (median)")

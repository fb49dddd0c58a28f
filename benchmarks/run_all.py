"""Every benchmark: the same figures as ``flexfence bench``."""

from flexfence.benchmarking import run_all

if __name__ == "__main__":
    for key, value in sorted(run_all(progress=print).items()):
        print(f"{key:28s} {value:10.3f}")

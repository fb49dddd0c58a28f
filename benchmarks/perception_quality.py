"""Perception quality figures on the simulated cell (offset 120 mm, plausibility filter on)."""

import json

from flexfence.evaluation.perception_quality import run

if __name__ == "__main__":
    print(json.dumps(run(frames=3000), indent=2))

"""Quality figures of both robot methods on the simulated cell.

Runs the five person cases of tests/perception/scenarios (next to the base,
under the arm, touching the moving arm, entering from the side, reaching fast)
plus the built-in ``touch``, and 3,000 frames of the working empty cell, through
the ``model`` and ``thesis`` methods; prints one table and, with ``--json``, one
JSON object. Usage: ``python benchmarks/perception_model_quality.py [--json]
[--empty-frames N] [--robot PATH.urdf --scenarios DIR]``.

With ``--robot`` the arm of a URDF stands in the simulated cell and in the
perception's robot model (docs/robot.md, Any arm from its URDF), and the cases are
read from ``--scenarios`` (the same file names, ``touch.toml`` for the built-in
``touch``): ``benchmarks/ur5e-scenarios`` holds the cases for the UR5e on its
pedestal (``src/flexfence/robot/descriptions/ur5e/ur5e-pedestal.urdf``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from flexfence.evaluation.model_quality import METHODS, Figures, run_scenario
from flexfence.robot.urdf import UrdfDescription
from flexfence.sim.scenario import Scenario, load_builtin, load_scenario_file

SCENARIOS = Path(__file__).resolve().parent.parent / "tests" / "perception" / "scenarios"
CASES = (
    "model-next-to-base",
    "model-under-arm",
    "model-touch-moving",
    "model-enter-side",
    "model-reach-fast",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--empty-frames", type=int, default=3000)
    parser.add_argument("--background-frames", type=int, default=200)
    parser.add_argument("--robot", type=Path, help="URDF of the arm (default: the thesis's)")
    parser.add_argument("--scenarios", type=Path, default=SCENARIOS, help="folder of the cases")
    args = parser.parse_args()
    robot = None if args.robot is None else UrdfDescription.load(args.robot)

    def load_case(name: str) -> Scenario:
        path = args.scenarios / f"{name}.toml"
        if name == "touch" and not path.exists():
            return load_builtin("touch")
        return load_scenario_file(path, robot)

    figures: dict[str, dict[str, Figures]] = {}
    for name in (*CASES, "touch"):
        figures[name] = run_scenario(
            load_case(name), background_frames=args.background_frames, robot=robot
        )
    figures["model-empty-working"] = run_scenario(
        load_case("model-empty-working"),
        frames=args.empty_frames,
        background_frames=args.background_frames,
        robot=robot,
    )
    out = {case: {m: f.as_dict() for m, f in per.items()} for case, per in figures.items()}
    if args.json:
        print(json.dumps(out, indent=2, sort_keys=True))
        return
    print(
        f"{'case':22s} {'method':7s} {'found':>7s} {'contacts':>9s} {'false':>6s} "
        f"{'over>0.1':>9s} {'max over':>9s} {'obj frames':>11s} {'mismatch':>9s}"
    )
    for case, per in figures.items():
        for method in METHODS:
            f = per[method]
            found = "-" if math.isnan(f.found_fraction) else f"{100 * f.found_fraction:6.1f}%"
            over = (
                "-"
                if math.isnan(f.overestimated_fraction)
                else f"{100 * f.overestimated_fraction:8.1f}%"
            )
            print(
                f"{case:22s} {method:7s} {found:>7s} {f.contacts_flagged:4d}/{f.contacts:<4d} "
                f"{f.false_contacts:6d} {over:>9s} {f.max_overestimate_m:9.3f} "
                f"{f.frames_with_objects:5d}/{f.frames:<5d} {f.model_mismatch_frames:9d}"
            )


if __name__ == "__main__":
    main()

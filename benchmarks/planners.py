"""Grasp planners on partial vs complete clouds, in MuJoCo, on the YCB objects (no completion model).

    python -m benchmarks.planners [--objects KEY ...] [--trials N] [--seed S] [--workers W] [--out DIR]

Paired trials: each seeded trial settles one object in a random pose and observes it once; the
antipodal planner then plans on the ground-truth complete cloud (``oracle/antipodal``) and on the
noise-free partial cloud (``partial/antipodal``), the one-sided planner on both
(``partial/one-sided``, ``oracle/one-sided``), and every grasp is executed from the same physics
state (protocol: ``sim.tasks.execution``). Writes the grasp benchmark's outputs into ``--out``
(summary.md, summary.json, trials.json/csv, timings.csv, success_per_object.png) and prints the
table; ``docs/grasping.md`` records a run of it. Resumes an interrupted run in the same ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

CONDITIONS = ("oracle/antipodal", "partial/antipodal", "partial/one-sided", "oracle/one-sided")


def main(argv=None) -> int:
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.report import write_outputs
    from benchmarks.grasp.runner import run_trials
    from sim.assets import AssetError, load_catalog, require_installed
    from sim.tasks.trials import TrialConfig, with_occluders

    p = argparse.ArgumentParser(prog="python -m benchmarks.planners", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", nargs="*", default=[], help="catalog keys (default: all 21)")
    p.add_argument("--trials", type=int, default=20, help="trials per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--conditions", nargs="*", default=list(CONDITIONS), help="SOURCE/PLANNER pairs")
    p.add_argument("--occluder-probability", type=float, default=0.0)
    p.add_argument("--depth-noise", choices=("none", "realsense"), default="none")
    p.add_argument("--out", type=Path, default=Path("runs/planners"))
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        objects = tuple(e.key for e in load_catalog().resolve(a.objects or None))
        require_installed(objects)
        trial = TrialConfig(seed=a.seed, depth_noise=a.depth_noise)
        trial = with_occluders(trial, a.occluder_probability)
        config = BenchmarkConfig(conditions=tuple(Condition.parse(c) for c in a.conditions), objects=objects,
                                 trials_per_object=a.trials, trial=trial, out=a.out, workers=a.workers,
                                 progress=not a.no_progress)
        records = run_trials(config)
    except (AssetError, KeyError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    summary = write_outputs(config, records)
    from benchmarks.grasp.report import markdown

    print(markdown(summary))
    print(f"outputs in {config.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

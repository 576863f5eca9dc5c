"""What K completions of a trial's view cost, and the completion-aware planner beside the antipodal one.

    python -m devtools.completion_variants [--model hgacnet] [--objects KEY ...] [--trials N] [--k 8]
        [--threads 2] [--repeats 3] [--out-file PATH]

On real full-protocol trial setups (occluders, RealSense-like depth noise), times side by side, interleaved trial by
trial, on the same clouds:

* completions: one (``K = 1``, what ``--completions-per-trial 1`` runs), ``K`` as ``K`` full calls batched
  (:meth:`hgac.Completer.complete_batch`, every variant's image encoded again) and ``K`` sharing one image
  encoding (:meth:`hgac.Completer.complete_views`, what ``--completions-per-trial K`` runs), with the largest
  difference between the two ``K`` batches (they must agree to float rounding);
* planner calls on the first completion: ``antipodal``, ``completion-aware`` with one completion and with the
  ``K - 1`` others as alternatives (the robustness check, :mod:`sim.planning.completion_aware`).

The issue's targets: the completion-aware planner at ``K = 1`` within 2x the antipodal planner's time; ``K``
completions plus the completion-aware planner over them within 1 s per trial on 2 cores. Prints medians per trial
(seconds) and the ratios; ``--out-file`` also writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from dataclasses import dataclass

import numpy as np
import torch

from benchmarks.grasp.sources import SourceCloud, partial_variants, plan_context
from hgac.completer import Completer
from sim.planning import make_planner
from sim.tasks.protocols import protocol_settings
from sim.tasks.trials import TrialWorld
from tooling.cli import config_from_args, option
from tooling.files import atomic_write


@dataclass(frozen=True)
class VariantsCommand:
    model: str = option("hgacnet", "a shipped completion model")
    objects: tuple[str, ...] = option(("025_mug", "006_mustard_bottle", "004_sugar_box", "035_power_drill"),
                                      "catalog keys (full-protocol trials)")
    trials: int = option(2, "trials per object")
    k: int = option(8, "completions per trial")
    threads: int = option(2, "torch threads (the machine's 2 cores)")
    repeats: int = option(3, "timed repeats of each measurement per trial (the median is kept)")
    out_file: str | None = option(None, "also write the per-trial medians and the summary here (JSON)")


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def measure_trial(setup, completer: Completer, seed: int, cmd: VariantsCommand) -> dict:
    """The medians of one trial's completions and planner calls (seconds), and the two checks of agreement."""
    antipodal, aware = make_planner("antipodal"), make_planner("completion-aware")
    variants = partial_variants(setup, cmd.k, seed)
    rgb = setup.rgb_crop
    completer.complete_views(variants[:1], rgb)  # warm the allocator on this cloud size
    one_s, one = _timed(lambda: completer(variants[0], rgb), cmd.repeats)
    batch_s, batch = _timed(lambda: completer.complete_batch(variants, [rgb] * cmd.k), cmd.repeats)
    views_s, views = _timed(lambda: completer.complete_views(variants, rgb), cmd.repeats)
    cloud = views[0].astype(np.float64)
    one_ctx = plan_context(setup, SourceCloud(cloud, None), cmd.model, seed)
    k_ctx = plan_context(setup, SourceCloud(cloud, None, alternatives=tuple(v.astype(np.float64) for v in views[1:])),
                         cmd.model, seed)
    # the trial's table plane is the world's z = 0 (sim.tasks.trials)
    anti_s, _ = _timed(lambda: antipodal.plan(cloud, np.random.default_rng(0), table_height=0.0), cmd.repeats)
    aware1_s, _ = _timed(lambda: aware.plan(cloud, np.random.default_rng(0), table_height=0.0, context=one_ctx),
                         cmd.repeats)
    awarek_s, _ = _timed(lambda: aware.plan(cloud, np.random.default_rng(0), table_height=0.0, context=k_ctx),
                         cmd.repeats)
    return {"complete_1_s": one_s, "complete_k_batch_s": batch_s, "complete_k_views_s": views_s,
            "plan_antipodal_s": anti_s, "plan_aware_1_s": aware1_s, "plan_aware_k_s": awarek_s,
            "max_diff_views_vs_batch_m": float(np.abs(views - batch).max()),
            "max_diff_first_vs_single_m": float(np.abs(views[0] - one).max())}


def main(argv=None) -> int:
    cmd = config_from_args(VariantsCommand, argv, "python -m devtools.completion_variants", __doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    if cmd.k < 2:
        raise SystemExit("--k must be >= 2")
    torch.set_num_threads(cmd.threads)
    completer = Completer.from_pretrained(cmd.model)
    trial = protocol_settings("full")["trial"]
    load0 = os.getloadavg()
    rows = []
    for key in cmd.objects:
        with TrialWorld(key, trial) as world:
            for index in range(cmd.trials):
                rows.append({"object": key, "trial": index,
                             **measure_trial(world.setup(index), completer, trial.seed, cmd)})
    load1 = os.getloadavg()

    def med(field: str) -> float:
        return statistics.median(r[field] for r in rows)

    summary = {
        "model": cmd.model, "k": cmd.k, "threads": cmd.threads, "trials": len(rows),
        **{f"median_{f}": med(f) for f in ("complete_1_s", "complete_k_batch_s", "complete_k_views_s",
                                             "plan_antipodal_s", "plan_aware_1_s", "plan_aware_k_s")},
        "aware_1_over_antipodal": med("plan_aware_1_s") / med("plan_antipodal_s"),
        "views_speedup_over_batch": med("complete_k_batch_s") / med("complete_k_views_s"),
        "k_trial_s": med("complete_k_views_s") + med("plan_aware_k_s"),
        "max_diff_views_vs_batch_m": max(r["max_diff_views_vs_batch_m"] for r in rows),
        "load_before": load0[0], "load_after": load1[0],
    }
    print(f"{cmd.model}, K = {cmd.k}, {cmd.threads} torch threads, {len(rows)} full-protocol trials "
          f"(median over trials of the median of {cmd.repeats} repeats, seconds)")
    print(f"  completion, K = 1                       {summary['median_complete_1_s']:.3f}")
    print(f"  completions, K = {cmd.k}, each image encoded  {summary['median_complete_k_batch_s']:.3f}")
    print(f"  completions, K = {cmd.k}, one image encoding  {summary['median_complete_k_views_s']:.3f}   "
          f"({summary['views_speedup_over_batch']:.2f}x faster; largest difference "
          f"{summary['max_diff_views_vs_batch_m']:.1e} m)")
    print(f"  planner antipodal                        {summary['median_plan_antipodal_s']:.3f}")
    print(f"  planner completion-aware, K = 1          {summary['median_plan_aware_1_s']:.3f}   "
          f"({summary['aware_1_over_antipodal']:.2f}x antipodal; target <= 2x)")
    print(f"  planner completion-aware, K = {cmd.k}          {summary['median_plan_aware_k_s']:.3f}")
    print(f"  K = {cmd.k} per trial (completions + planner)   {summary['k_trial_s']:.3f}   (target <= 1 s)")
    print(f"  load average before {load0[0]:.2f}, after {load1[0]:.2f}")
    if cmd.out_file:
        with atomic_write(cmd.out_file, "w") as fh:
            fh.write(json.dumps({"summary": summary, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

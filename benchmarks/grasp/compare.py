"""One table from several benchmark runs of the same trials (one per completion model).

    python -m benchmarks.grasp.compare runs/grasp/hgacnet-full runs/grasp/hgacnet-no-image-full [--out-file FILE.md]
        [--plot FILE.png] [--by-condition] [--baseline partial/PLANNER] [--unpaired]

The runs must share their trials (seed, protocol, objects): their ``partial`` and ``oracle`` conditions under a
planner two runs both ran are then the same trials with the same outcomes, which is checked, and each run adds its
model's columns (runs with other ``--planner`` sets add their planners' ``partial`` and ``oracle`` columns too).
Prints a markdown table of success per object and group (95% Wilson intervals) and each model's gap closed, and with
``--plot`` the same as grouped bars (one bar per condition). Runs made with different simulator (MuJoCo) versions
are not paired (a release changes outcomes trial by trial): ``--unpaired`` sets their rates side by side instead.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.grasp.report import (
    gap_closed,
    gap_text,
    outcomes,
    paired_comparisons,
    paired_table,
    plot_success,
    points_text,
    rate_text,
    success_table,
)
from benchmarks.grasp.stats import gap_closed_interval
from tooling.cli import config_from_args, option, run_command
from tooling.files import atomic_write, read_json
from tooling.provenance import SIMULATOR, describe_differences


def load(out: Path) -> tuple[dict, dict, dict]:
    out = Path(out)
    for name in ("summary.json", "trials.json"):
        if not (out / name).is_file():
            raise ValueError(f"{out} has no {name}: not a finished benchmark run")
    fix = "rerun the benchmark in that folder (the same command resumes and rewrites it)"
    summary = read_json(out / "summary.json", fix=fix)
    trials = read_json(out / "trials.json", fix=fix)
    for path, doc, keys in ((out / "summary.json", summary, ("conditions", "objects", "overall")),
                            (out / "trials.json", trials, ("config", "trials"))):
        if missing := [k for k in keys if k not in doc]:
            raise ValueError(f"{path} is not a benchmark {path.stem} (no {', '.join(missing)}); {fix}")
    try:
        return summary, trials["config"], {(t["object"], t["trial"]): t for t in trials["trials"]}
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{out / 'trials.json'} holds a trial that is not a trial record ({exc!r}); {fix}") from None


def merge(outs: list[Path]) -> tuple[dict, list[dict]]:
    """The runs as one summary (``conditions``, ``objects``, ``overall`` as in a run's summary.json) with every
    model's column between the shared partial and oracle ones, and the runs' own summaries."""
    runs = [load(o) for o in outs]
    base_summary, base_config, base_trials = runs[0]
    baseline = ("partial", "oracle")
    shared: dict[str, tuple[dict, dict, Path]] = {}  # a partial or oracle label -> the first run that has it
    for (summary, config, trials), out in zip(runs, outs, strict=True):
        if config["trial"] != base_config["trial"] or set(trials) != set(base_trials):
            raise ValueError(f"{out} ran other trials than {outs[0]} (seed, protocol or objects differ)")
        for lab in summary["conditions"]:
            if lab.split("/")[0] not in baseline:
                continue
            if lab not in shared:
                shared[lab] = (summary, trials, out)
                continue
            _, first, first_out = shared[lab]
            for key, t in trials.items():  # a planner both runs ran: the same trials must have the same outcomes
                if t["conditions"].get(lab) != first[key]["conditions"].get(lab):
                    raise ValueError(f"{out} and {first_out} disagree on {lab} of trial {key}: not comparable")
    columns = [(summary, lab) for lab, (summary, _, _) in shared.items() if lab.startswith("partial/")]
    for summary, _, _ in runs:
        columns += [(summary, lab) for lab in summary["conditions"] if lab.split("/")[0] not in baseline]
    columns += [(summary, lab) for lab, (summary, _, _) in shared.items() if lab.startswith("oracle/")]
    labels = [lab for _, lab in columns]
    repeated = sorted({lab for lab in labels if labels.count(lab) > 1})
    if repeated:  # one column would silently show the other run's numbers
        raise ValueError(f"more than one run has {', '.join(repeated)}: rerun one with a distinct label "
                         "(--model CONFIG@TAG, e.g. hgacnet@seed1) to compare them")
    merged = {
        "conditions": [lab for _, lab in columns],
        "objects": {key: {"split": o["split"],
                          "conditions": {lab: s["objects"][key]["conditions"][lab] for s, lab in columns}}
                    for key, o in base_summary["objects"].items()},
        "overall": {group: {lab: s["overall"][group][lab] for s, lab in columns} for group in base_summary["overall"]},
    }
    owner = {lab: trials for (summary, _, trials) in runs for lab in summary["conditions"]}
    owner.update({lab: trials for lab, (_, trials, _) in shared.items()})
    records = [{"object": key[0], "status": "ok" if all(owner[lab][key]["status"] == "ok" for lab in labels) else
                "crashed", "conditions": {lab: owner[lab][key]["conditions"].get(lab) for lab in labels}}
               for key in base_trials]
    merged["paired"] = paired_comparisons(records, labels)
    merged["records"] = records
    return merged, [summary for summary, _, _ in runs]


def best_partial(merged: dict, baseline: str | None = None) -> str | None:
    """``baseline`` (checked to be a ``partial/*`` column), else the ``partial/*`` column with the highest success
    over all trials: the best partial-only pipeline."""
    partials = [lab for lab in merged["conditions"] if lab.startswith("partial/")]
    if baseline is not None:
        if baseline not in partials:
            raise ValueError(f"--baseline {baseline} is not a partial-cloud condition of these runs "
                             f"({', '.join(partials) or 'none'})")
        return baseline
    return max(partials, key=lambda lab: merged["overall"]["all"][lab]["rate"]) if partials else None


def best_pipeline_gaps(merged: dict, baseline: str | None = None) -> list[str]:
    """Gap closed by every completion condition against the best partial-only pipeline and the oracle under its
    best planner (the ``partial/*`` and ``oracle/*`` columns with the highest success over all trials), per split,
    with paired bootstrap intervals: ``(c - best partial) / (best oracle - best partial)``."""
    overall = merged["overall"]["all"]
    oracles = [lab for lab in merged["conditions"] if lab.startswith("oracle/")]
    best_p = best_partial(merged, baseline)
    if best_p is None or not oracles:
        return []
    best_o = max(oracles, key=lambda lab: overall[lab]["rate"])
    records = merged["records"]
    split = {key: o["split"] for key, o in merged["objects"].items()}
    groups = {"all": records, **{s: [r for r in records if split.get(r["object"]) == s]
                                 for s in dict.fromkeys(split.values())}}
    which = f"the partial-only pipeline `{best_p}`" if baseline else f"the best partial-only pipeline (`{best_p}`)"
    lines = [f"Gap closed against {which} and the oracle under its best planner (`{best_o}`), paired bootstrap 95% "
             "intervals:", ""]
    for lab in merged["conditions"]:
        if lab.split("/")[0] in ("partial", "oracle"):
            continue
        parts = []
        for g, rows in groups.items():
            if not rows:
                continue
            rate = {t: float(np.mean(outcomes(rows, t))) for t in (best_p, lab, best_o)}
            value = gap_closed(rate[lab], rate[best_p], rate[best_o])
            ci = gap_closed_interval(*(outcomes(rows, t) for t in (best_p, lab, best_o)), [r["object"] for r in rows])
            parts.append(f"{g} {gap_text(value, ci)}")
        lines.append(f"* `{lab}`: " + ", ".join(parts))
    return [*lines, ""]


def run_environment(out: Path) -> dict | None:
    """The environment that started the run in ``out`` (its ``run.json``), None when not recorded."""
    path = Path(out) / "run.json"
    return read_json(path, fix="it records the run's settings: restore it").get("environment") \
        if path.is_file() else None


def simulator_versions(outs: list[Path]) -> dict[Path, str | None]:
    """The simulator version each run was made with (None: not recorded, a run of an older hgac)."""
    return {Path(out): (run_environment(out) or {}).get(SIMULATOR) for out in outs}


def check_same_simulator(outs: list[Path]) -> None:
    """Refuse to pair runs made with different simulator versions: a release changes outcomes trial by trial."""
    versions = simulator_versions(outs)
    if len({v for v in versions.values() if v is not None}) > 1:
        named = ", ".join(f"{out}: {SIMULATOR} {v}" for out, v in versions.items())
        raise ValueError(f"the runs were made with different {SIMULATOR} versions ({named}), so their trials cannot be "
                         "paired; rerun them under one version (constraints.txt pins the benchmark's), or pass "
                         "--unpaired to set their success rates side by side")


def machine_notes(outs: list[Path]) -> list[str]:
    """One line per run made in another environment than the first (versions, CPU capability: run.json)."""
    env = run_environment
    base = env(outs[0])
    notes = []
    for out in outs[1:]:
        there = env(out)
        diff = describe_differences(base, there) if base and there else ""
        if diff:  # trials agree bitwise only where docs/portability.md says so; partial/oracle were checked above
            notes.append(f"* note: `{out}` ran in another environment than `{outs[0]}` "
                         f"({diff.replace(' there', f' in {outs[0]}').replace(' here', f' in {out}')})")
    return notes


def unpaired(outs: list[Path]) -> str:
    """Every run's success rates per group side by side, each column named by its run; no paired statistics."""
    runs = [(Path(out), load(out)[0]) for out in outs]
    versions = simulator_versions(outs)
    columns = [(out, summary, lab) for out, summary in runs for lab in summary["conditions"]]
    groups = list(dict.fromkeys(g for _, summary in runs for g in summary["overall"]))
    lines = [f"Success rates side by side, NOT paired trial by trial: the runs were made with different simulator "
             f"versions ({', '.join(f'`{out}`: {SIMULATOR} {versions[out]}' for out, _ in runs)}), so the same "
             "trial may have another outcome in each; compare the rates and their intervals only.", "",
             "| group | " + " | ".join(f"`{out.name}`: `{lab}`" for out, _, lab in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for g in groups:
        cells = [rate_text(summary["overall"][g][lab]) if g in summary["overall"] else "-"
                 for _, summary, lab in columns]
        lines.append(f"| **{g}** | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def by_condition(merged: dict, groups: tuple[str, ...] = ("all", "known", "unknown"),
                 baseline: str | None = None) -> list[str]:
    """One row per condition (for many runs, where the per-object table grows too wide): its success in each of
    ``groups`` and its paired difference to the best partial-only pipeline (the ``partial/*`` column with the
    highest success over all trials, or ``baseline``)."""
    overall = merged["overall"]
    groups = tuple(g for g in groups if g in overall)
    base = best_partial(merged, baseline)
    pairs = {(q["a"], q["b"]): q for q in merged["paired"]}
    lines = ["| condition | " + " | ".join(groups) + f" | vs `{base}`, paired | McNemar p |",
             "|---|" + "---|" * (len(groups) + 2)]
    for lab in merged["conditions"]:
        diff = p = ""
        q = pairs.get((base, lab)) or pairs.get((lab, base))
        if lab != base and q is not None:
            sign = 1 if q["b"] == lab else -1  # the table's rows are always lab - base
            diff = points_text(sign * q["diff"], sorted(sign * x for x in q["ci95"]) if q["ci95"] else None,
                               q.get("no_interval"))
            p = f"{q['p']:.2g}"
        cells = " | ".join(rate_text(overall[g][lab]) for g in groups)
        lines.append(f"| `{lab}` | {cells} | {diff} | {p} |")
    return [*lines, ""]


def compare(outs: list[Path], layout: str = "objects", baseline: str | None = None) -> str:
    check_same_simulator(outs)
    merged, summaries = merge(outs)
    if layout == "conditions":
        return "\n".join([*by_condition(merged, baseline=baseline), *best_pipeline_gaps(merged, baseline)]) + "\n"
    lines = [*success_table(merged), ""]
    lines += machine_notes(outs)
    lines += [*paired_table(merged["paired"]), ""]
    lines += best_pipeline_gaps(merged, baseline)
    for summary in summaries:
        for planner, gaps in summary.get("gap_closed", {}).items():
            cis = summary.get("gap_closed_ci95", {}).get(planner, {})
            vals = ", ".join(f"{g} {gap_text(v, cis.get(g))}" for g, v in gaps.items())
            lines.append(f"* gap closed by `{summary['model']}` ({planner}): {vals}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class CompareCommand:
    runs: tuple[Path, ...] = option((), "benchmark output folders", positional=True)
    out_file: Path | None = option(None, "also write the table into this file")
    plot: Path | None = option(None, "also draw success per object per condition into this PNG file")
    by_condition: bool = option(False, "one row per condition (success over all, known and unknown objects, the "
                                "paired difference to the best partial-only pipeline) and the gap closed against "
                                "the best pipelines, instead of the per-object table")
    baseline: str | None = option(None, "the partial-cloud condition the gaps and differences are taken against "
                                  "(e.g. partial/one-sided; default: the best partial-only pipeline of the runs)")
    unpaired: bool = option(False, "set the runs' success rates side by side without pairing their trials (for runs "
                            "made with different simulator versions, which compare refuses to pair)")


def main(argv=None) -> int:
    a = config_from_args(CompareCommand, argv, "python -m benchmarks.grasp.compare", __doc__)

    def body() -> int:
        layout = "conditions" if a.by_condition else "objects"
        table = unpaired(a.runs) if a.unpaired else compare(a.runs, layout, a.baseline)
        if a.plot is not None and not a.unpaired:
            plot_success(merge(a.runs)[0], a.plot)
        print(table)
        if a.out_file is not None:
            a.out_file.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(a.out_file, "w") as fh:
                fh.write(table)
        return 0

    return run_command(body, interrupted="interrupted: nothing was written")


if __name__ == "__main__":
    sys.exit(main())

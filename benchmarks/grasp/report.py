"""Summaries of grasp trials: success rates with confidence intervals, failure modes, gap closed,
timings; written as JSON, CSV, a markdown table and plots."""

from __future__ import annotations

import csv
import json
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from benchmarks.grasp.config import BenchmarkConfig
from benchmarks.grasp.plan import RunPlan
from benchmarks.grasp.stats import gap_closed_interval, paired_difference
from sim.tasks.feasibility import REASONS
from tooling.files import atomic_write, json_safe, read_json
from tooling.provenance import environment, outcome_versions

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default); (nan, nan) for n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # at 0 or n successes a bound is exactly 0 or 1 (in floats, centre - half can round to 5e-17)
    return (0.0 if successes == 0 else max(0.0, centre - half)), (1.0 if successes == n else min(1.0, centre + half))


def _rate(rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(bool(r["success"]) for r in rows)
    lo, hi = wilson_interval(k, n)
    return {"n": n, "successes": k, "rate": k / n if n else float("nan"), "ci95": [lo, hi],
            "failure_modes": dict(sorted(Counter(r["failure_mode"] for r in rows).items()))}


def condition_rows(records: list[dict], label: str) -> list[dict]:
    """Every trial's result under one condition (a trial that crashed in setup counts as crashed)."""
    out = []
    for r in records:
        c = r["conditions"].get(label) if r["status"] == "ok" else None
        out.append(c if c is not None else {"success": False, "failure_mode": "crashed"})
    return out


def gap_closed(model: float, partial: float, oracle: float) -> float:
    """(model - partial) / (oracle - partial): 0 = no better than the partial cloud, 1 = as good as the truth.

    NaN when the oracle does not beat the partial cloud (there is no gap to close, and the ratio's sign
    would flip: a model worse than the partial cloud would look like progress)."""
    if not all(np.isfinite([model, partial, oracle])) or oracle <= partial:
        return float("nan")
    return (model - partial) / (oracle - partial)


def summarize(config: BenchmarkConfig, records: list[dict]) -> dict:
    labels = [c.label for c in config.conditions]
    by_object: dict[str, dict] = {}
    for key in config.objects:
        rows = [r for r in records if r["object"] == key]
        by_object[key] = {"split": rows[0]["split"] if rows else "", "conditions": {
            lab: _rate(condition_rows(rows, lab)) for lab in labels}}
        model = config.model
        if model is not None:
            ms = [r["conditions"][c.label]["cloud_metrics"] for r in rows if r["status"] == "ok"
                  for c in config.conditions if c.source == model and r["conditions"].get(c.label, {}).get(
                      "cloud_metrics")]
            by_object[key]["completion"] = _mean_metrics(ms)
    groups = {"all": records}
    for split in ("known", "unknown"):
        sel = [r for r in records if r["split"] == split]
        if sel:
            groups[split] = sel
    for name, upright in (("upright poses", True), ("random poses", False)):
        sel = [r for r in records if r.get("upright") is upright]
        if sel:
            groups[name] = sel
    if any("feasibility" in r for r in records):  # trials some grasp of this gripper could win (sim.tasks.feasibility)
        groups["feasible trials"] = [r for r in records if (r.get("feasibility") or {}).get("feasible")]
    for key in config.objects:
        rows = [r for r in records if r["object"] == key and "feasibility" in r]
        if rows:
            by_object[key]["feasibility"] = {
                "n": len(rows), "feasible": sum(bool(r["feasibility"]["feasible"]) for r in rows),
                "reasons": dict(sorted(Counter(r["feasibility"]["reason"] for r in rows).items()))}
    overall = {g: {lab: _rate(condition_rows(rows, lab)) for lab in labels} for g, rows in groups.items()}
    gaps, gap_cis = {}, {}
    if config.model is not None:
        for planner in dict.fromkeys(c.planner for c in config.conditions):
            trio = [f"{s}/{planner}" for s in ("partial", config.model, "oracle")]
            if all(t in labels for t in trio):
                gaps[planner] = {g: gap_closed(*(overall[g][t]["rate"] for t in (trio[1], trio[0], trio[2])))
                                 for g in overall}
                gap_cis[planner] = {g: gap_closed_interval(*(outcomes(rows, t) for t in trio),
                                                           [r["object"] for r in rows])
                                    for g, rows in groups.items()}
    paired = paired_comparisons(records, labels)
    retention = {}
    for c in config.conditions:  # P(success | the oracle succeeded with the same planner)
        won = [r for r in records if r["status"] == "ok"
               and (r["conditions"].get(f"oracle/{c.planner}") or {}).get("success")]
        if won and f"oracle/{c.planner}" in labels:
            retention[c.label] = _rate(condition_rows(won, c.label))
    return {"conditions": labels, "model": config.model, "checkpoint": config.checkpoint,
            "objects": by_object, "overall": overall, "gap_closed": gaps, "gap_closed_ci95": gap_cis,
            "paired": paired, "headline": headline(config, overall, paired), "retention": retention,
            "rejections": rejection_totals(records, labels), "contacts": contact_totals(records, labels),
            "timings": timing_summary(records, labels),
            "n_trials": len(records), "crashed_setups": sum(r["status"] != "ok" for r in records)}


def rejection_totals(records: list[dict], labels: list[str]) -> dict[str, dict[str, int]]:
    """Per condition, each planner stage's rejection count summed over the trials that recorded one (a crashed
    condition records none), and ``trials``: how many did. Stages as in docs/planning.md."""
    out: dict[str, dict[str, int]] = {}
    for lab in labels:
        total: Counter = Counter()
        n = 0
        for r in records:
            c = r["conditions"].get(lab) if r["status"] == "ok" else None
            counts = (c or {}).get("rejections")
            if counts is None:
                continue
            n += 1
            total.update({k: int(v) for k, v in counts.items() if isinstance(v, (int, float))})
        if n:
            out[lab] = {"trials": n, **total}
    return out


def contact_totals(records: list[dict], labels: list[str]) -> dict[str, dict[str, int]]:
    """Per condition, over its executed grasps: ``grasps``, and the pads' contacts ``on_observed`` /
    ``on_predicted`` (the rule of :func:`sim.planning.context.grasp_contacts`), ``both_observed`` (grasps whose
    two contacts lie on observed points) and ``success_both_observed`` / ``success_some_predicted``."""
    out: dict[str, dict[str, int]] = {}
    for lab in labels:
        t = dict.fromkeys(("grasps", "on_observed", "on_predicted", "both_observed", "success_both_observed",
                           "success_some_predicted"), 0)
        for r in records:
            c = r["conditions"].get(lab) if r["status"] == "ok" else None
            if not c or "contacts" not in c:
                continue
            on = [x.get("on") for x in c["contacts"]]
            t["grasps"] += 1
            t["on_observed"] += on.count("observed")
            t["on_predicted"] += on.count("predicted")
            both = len(on) == 2 and on.count("observed") == 2
            t["both_observed"] += both
            if c.get("success"):
                t["success_both_observed" if both else "success_some_predicted"] += 1
        if t["grasps"]:
            out[lab] = t
    return out


def rejection_table(summary: dict) -> list[str]:
    """Markdown rows of :func:`rejection_totals`: one row per condition, one column per stage (planner order)."""
    rej = summary.get("rejections") or {}
    if not rej:
        return []
    stages: list[str] = []
    for counts in rej.values():
        stages += [k for k in counts if k not in stages and k != "trials"]
    lines = ["Candidates rejected at each stage of the planners, summed over the trials (stages: docs/planning.md; "
             "`-`: the planner has no such stage):", "",
             "| condition | trials | " + " | ".join(stages) + " |", "|---|---|" + "---|" * len(stages)]
    for lab, counts in rej.items():
        lines.append(f"| `{lab}` | {counts['trials']} | " + " | ".join(str(counts[k]) if k in counts else "-"
                                                                        for k in stages) + " |")
    contacts = summary.get("contacts") or {}
    if contacts:
        lines += ["", "Where the executed grasps' contacts lie (a contact within 3 mm of an observed point is on "
                  "observed points, else on predicted ones; `sim.planning.context.grasp_contacts`):", "",
                  "| condition | grasps | contacts on observed | on predicted | both on observed | held (both "
                  "observed) | held (some predicted) |", "|---|---|---|---|---|---|---|"]
        for lab, t in contacts.items():
            lines.append(f"| `{lab}` | {t['grasps']} | {t['on_observed']} | {t['on_predicted']} | "
                         f"{t['both_observed']} | {t['success_both_observed']} | {t['success_some_predicted']} |")
    return lines


def headline(config: BenchmarkConfig, overall: dict, paired: list[dict]) -> list[dict]:
    """The practitioner's question, as paired comparisons: the completion under each planner against the best
    partial-only pipeline (the partial cloud under whichever planner succeeds most) and against the partial
    cloud under the same planner. Empty without a completion model."""
    model = config.model
    planners = list(dict.fromkeys(c.planner for c in config.conditions))
    partials = [f"partial/{p}" for p in planners if f"partial/{p}" in overall["all"]]
    if model is None or not partials:
        return []
    best = max(partials, key=lambda lab: overall["all"][lab]["rate"])
    by_pair = {(q["a"], q["b"]): q for q in paired}
    rows = []
    for p in planners:
        lab = f"{model}/{p}"
        for base, what in ((best, "the best partial-only pipeline"), (f"partial/{p}", "the partial cloud")):
            q = by_pair.get((base, lab)) or by_pair.get((lab, base))
            if q is None or (what == "the partial cloud" and base == best):
                continue
            sign = 1 if q["a"] == base else -1  # report completion minus baseline
            lo, hi = (sign * v for v in q["ci95"])
            row = {"condition": lab, "baseline": base, "baseline_is": what, "n": q["n"],
                   "diff": sign * q["diff"], "ci95": sorted([lo, hi]), "p": q["p"]}
            if "no_interval" in q:
                row["no_interval"] = q["no_interval"]
            rows.append(row)
    return rows


def outcomes(records: list[dict], label: str) -> list[bool]:
    """Success of every trial under ``label`` (a crashed setup counts as a failure), in record order."""
    return [bool(c["success"]) for c in condition_rows(records, label)]


def paired_comparisons(records: list[dict], labels: list[str]) -> list[dict]:
    """Every pair of conditions on the same trials: ``b - a`` with its paired bootstrap interval and McNemar p."""
    groups = [r["object"] for r in records]
    return [{"a": a, "b": b, **paired_difference(outcomes(records, a), outcomes(records, b), groups)}
            for i, a in enumerate(labels) for b in labels[i + 1:]]


def _mean_metrics(rows: list[dict]) -> dict:
    if not rows:
        return {}
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def trial_timing(record: dict, labels: list[str]) -> dict[str, float]:
    """Wall seconds of one trial split into rendering, physics (settling + grasp execution), planning, completion
    and the rest of the setup (view and occluder sampling, depth noise, back-projection, cloud sampling).

    ``total_s`` sums the parts; ``wall_s`` is the trial's wall clock, less than the sum when the conditions ran
    side by side on threads (the parts then each count their own thread's time). Records written before
    settling was timed apart count the whole setup but rendering as physics; before the wall clock was
    recorded, ``wall_s`` is the sum."""
    t = record.get("timings", {})
    render = t.get("render_s", 0.0)
    if "settle_s" in t:
        physics = t["settle_s"]
        other = t.get("setup_s", 0.0) - render - physics
    else:
        physics, other = t.get("setup_s", 0.0) - render, 0.0
    plan = completion = 0.0
    for lab in labels:
        c = t.get(lab, {})
        physics += c.get("execute_s", 0.0)
        plan += c.get("plan_s", 0.0)
        completion += c.get("cloud_s", 0.0)
    total = render + physics + plan + completion + other
    return {"render_s": render, "physics_s": physics, "plan_s": plan, "completion_s": completion,
            "other_s": other, "total_s": total, "wall_s": t.get("wall_s", total)}


def timing_summary(records: list[dict], labels: list[str]) -> dict:
    rows = [trial_timing(r, labels) for r in records if r["status"] == "ok" and r.get("timings")]
    if not rows:
        return {}
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    per_plan = [r["timings"][lab]["plan_s"] for r in records if r["status"] == "ok" for lab in labels
                if "plan_s" in r.get("timings", {}).get(lab, {})]
    med["plan_per_call_s"] = float(np.median(per_plan)) if per_plan else float("nan")
    med["n"] = len(rows)
    return {"median": med}


# ---------------------------------------------------------------------------------------------- writers
def rate_text(rate: dict) -> str:
    """``45% [30, 60]``: a success rate with its 95% interval; ``-`` without trials."""
    if not rate["n"]:
        return "-"
    lo, hi = rate["ci95"]
    return f"{100 * rate['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def success_table(summary: dict) -> list[str]:
    """Markdown rows: success per object and per group (bold) for every condition of ``summary``
    (its ``conditions``, ``objects`` and ``overall``), as ``rate% [95% interval]``."""
    labels = summary["conditions"]
    lines = ["| object | split | " + " | ".join(f"`{lab}`" for lab in labels) + " |",
             "|---|---|" + "---|" * len(labels)]
    for key, o in summary["objects"].items():
        cells = " | ".join(rate_text(o["conditions"][lab]) for lab in labels)
        lines.append(f"| {key} | {o['split']} | {cells} |")
    for g, rates in summary["overall"].items():
        lines.append(f"| **{g}** | | " + " | ".join(f"**{rate_text(rates[lab])}**" for lab in labels) + " |")
    return lines


def gap_text(value: float | None, ci: dict | None) -> str:
    """``0.71 [0.20, 1.05]``: gap closed with its bootstrap interval (``n/a`` without a gap). An undefined bound is
    NaN in memory and null once read back from ``summary.json``."""
    text = f"{value:.2f}" if _finite(value) else "n/a"
    low, high = ci["ci95"] if ci else (None, None)
    if _finite(low, high):
        text += f" [{low:.2f}, {high:.2f}]"
    elif ci and ci.get("no_interval"):
        text += f" (no interval: {ci['no_interval']})"
    return text


def paired_table(pairs: list[dict]) -> list[str]:
    """Markdown rows of :func:`paired_comparisons`: difference in success, its interval, discordant trials, p."""
    lines = ["Paired differences on the same trials (`b` - `a`, percentage points; 95% interval from a bootstrap "
             "over trials within objects; exact McNemar p on the discordant trials):", "",
             "| `b` vs `a` | n | difference [95% CI] | a failed, b succeeded / a succeeded, b failed | McNemar p |",
             "|---|---|---|---|---|"]
    for q in pairs:
        diff = points_text(q["diff"], q["ci95"], q.get("no_interval"))
        lines.append(f"| `{q['b']}` vs `{q['a']}` | {q['n']} | {diff} | {q['n01']} / {q['n10']} | {q['p']:.3g} |")
    return lines


def _finite(*values) -> bool:
    return all(v is not None and np.isfinite(v) for v in values)


def points_text(diff: float | None, ci95, no_interval: str | None = None, unit: str = "") -> str:
    """``+5 [-3, +12]``: a difference of rates in percentage points (followed by ``unit``) with its interval; ``n/a``
    without trials, and the reason in place of an interval that could not be computed (NaN in memory, null in
    ``summary.json``)."""
    text = (f"{100 * diff:+.0f}" if _finite(diff) else "n/a") + unit
    lo, hi = ci95 if ci95 else (None, None)
    if _finite(lo, hi):
        return f"{text} [{100 * lo:+.0f}, {100 * hi:+.0f}]"
    return f"{text} (no interval: {no_interval or 'undefined'})"


def markdown(summary: dict) -> str:
    labels = summary["conditions"]
    lines = success_table(summary)
    lines += ["", "Success rate with its 95% Wilson interval, over "
              f"{summary['n_trials']} trials (each trial: one seeded pose and view, every condition on it).", ""]
    modes = sorted({m for rates in summary["overall"]["all"].values() for m in rates["failure_modes"]})
    lines += ["| condition | " + " | ".join(modes) + " |", "|---|" + "---|" * len(modes)]
    for lab in labels:
        fm = summary["overall"]["all"][lab]["failure_modes"]
        lines.append(f"| `{lab}` | " + " | ".join(str(fm.get(m, 0)) for m in modes) + " |")
    if summary.get("rejections"):
        lines += ["", *rejection_table(summary)]
    if summary["gap_closed"]:
        lines += ["", "Gap closed by the completion, (model - partial) / (oracle - partial), with its paired "
                  "bootstrap 95% interval (trials resampled within objects):", ""]
        for planner, g in summary["gap_closed"].items():
            cis = summary.get("gap_closed_ci95", {}).get(planner, {})
            lines.append(f"* {planner}: " + ", ".join(f"{k} {gap_text(v, cis.get(k))}" for k, v in g.items()))
    unreachable = {k: o["feasibility"] for k, o in summary["objects"].items()
                   if "feasibility" in o and o["feasibility"]["feasible"] == 0}
    if any("feasibility" in o for o in summary["objects"].values()):
        n_feasible = sum(o["feasibility"]["feasible"] for o in summary["objects"].values() if "feasibility" in o)
        lines += ["", f"Feasible trials (some grasp of this gripper passes the geometric checks on the true mesh at "
                  f"the settled pose, `sim/tasks/feasibility.py`): {n_feasible} of {summary['n_trials']}."]
        for key, f in unreachable.items():
            why = ", ".join(f"{REASONS[r]} ({n})" for r, n in f["reasons"].items())
            lines.append(f"* out of reach in all {f['n']} trials: `{key}`: {why}")
    if summary.get("retention"):
        lines += ["", "Retention, P(success | the oracle succeeded with the same planner): " + ", ".join(
            f"`{lab}` {rate_text(r)}" for lab, r in summary["retention"].items())]
    if summary.get("headline"):
        lines += ["", "Does the completion pay off? (completion minus baseline, paired on the same trials):", ""]
        for h in summary["headline"]:
            diff = points_text(h["diff"], h["ci95"], h.get("no_interval"), unit=" points")
            lines.append(f"* `{h['condition']}` vs {h['baseline_is']} `{h['baseline']}`: {diff}, "
                         f"McNemar p = {h['p']:.3g}")
    if summary.get("paired"):
        lines += ["", *paired_table(summary["paired"])]
    t = summary["timings"].get("median")
    if t:
        wall = t.get("wall_s", t["total_s"])
        lines += ["", f"Median wall time per trial ({t['n']} trials, all conditions): {wall:.2f} s;"
                  f" time in each part (medians, summed over the trial's conditions; {t['total_s']:.2f} s in all): "
                  f"rendering {t['render_s']:.3f} + physics {t['physics_s']:.3f} + planning {t['plan_s']:.3f} + "
                  f"completion {t['completion_s']:.3f} + other setup {t.get('other_s', 0.0):.3f} s; one planner call "
                  f"{1000 * t['plan_per_call_s']:.0f} ms."]
    if summary.get("made_with"):
        lines += ["", provenance_text(summary["made_with"])]
    return "\n".join(lines) + "\n"


def made_with(out: Path) -> dict:
    """The versions of the libraries that decide outcomes (``tooling.provenance.OUTCOME_LIBRARIES``) in this process,
    which writes the summary, and, when they differ, those of the process that started the run (``run.json``)."""
    here = environment()
    started = (read_json(out / "run.json").get("environment") or {}) if (out / "run.json").is_file() else {}
    record = {"versions": outcome_versions(here)}
    if started and outcome_versions(started) != record["versions"]:
        record["started_with"] = outcome_versions(started)
    return record


def provenance_text(made: dict) -> str:
    """One line naming what made the results: ``Made with mujoco 4.1.0, torch 2.14.1, ... (torch CPU kernels AVX2).``"""
    def libs(versions: dict) -> str:
        names = ", ".join(f"{k} {v}" for k, v in versions.items() if k != "cpu_capability" and v is not None)
        return f"{names} (torch CPU kernels {versions.get('cpu_capability')})"

    text = f"Made with {libs(made['versions'])}."
    if made.get("started_with"):
        text += f" The run was started with {libs(made['started_with'])}."
    return text


def write_outputs(config: BenchmarkConfig, records: list[dict], identity: dict | None = None) -> dict:
    """Write trials.json (sorted, no timings), trials.csv, timings.csv, summary.json/md, plots; return the summary.

    ``identity``: the run's as it settled it (``OUT/run.json``); computed here when not given
    (:meth:`benchmarks.grasp.plan.RunPlan.identity`)."""
    out = config.out
    identity = RunPlan.of(config).identity() if identity is None else identity
    labels = [c.label for c in config.conditions]
    results = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    trial_rows = [["object", "split", "trial", "seed", "upright", "occlusion_ratio", "partial_points", "condition",
                   "success", "failure_mode", "n_grasps", "cd_mm2", "fscore@5mm", "detail"]]
    for r in records:
        for lab in labels:
            c = condition_rows([r], lab)[0]
            m = c.get("cloud_metrics", {})
            detail = c.get("outcome", {}).get("detail", c.get("error", r.get("error", "")))
            trial_rows.append([r["object"], r["split"], r["trial"], r["seed"], r.get("upright", ""),
                               r.get("occlusion_ratio", ""), r.get("partial_points", ""), lab, int(bool(c["success"])),
                               c["failure_mode"], c.get("n_grasps", ""), m.get("cd_mm2", ""), m.get("fscore@5mm", ""),
                               detail])
    parts = ("render_s", "physics_s", "plan_s", "completion_s", "other_s", "total_s", "wall_s")
    timing_rows = [["object", "trial", *parts]]
    for r in records:
        if r["status"] == "ok":
            t = trial_timing(r, labels)
            timing_rows.append([r["object"], r["trial"], *(f"{t[k]:.5f}" for k in parts)])
    summary = summarize(config, records)
    plot_success(summary, out / "success_per_object.png")
    plot_headline(summary, out / "headline.png")
    if config.model is not None:
        plot_completion_vs_success(config, records, out / "completion_vs_success.png")
    summary["made_with"] = made_with(out)
    text = markdown(summary)
    with atomic_write(out / "trials.json", "w") as fh:
        json.dump({"config": identity, "trials": results}, fh, indent=1, sort_keys=True)
    for name, rows in (("trials.csv", trial_rows), ("timings.csv", timing_rows)):
        with atomic_write(out / name, "w") as fh:
            csv.writer(fh).writerows(rows)
    with atomic_write(out / "summary.json", "w") as fh:
        json.dump(json_safe(summary), fh, indent=1, allow_nan=False)
    with atomic_write(out / "summary.md", "w") as fh:
        fh.write(text)
    return summary


def _save_figure(fig, path: Path) -> None:
    """Lay out, write atomically (a temporary PNG renamed into place) and close a figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


PLANNER_HATCHES = ("", "///", "...", "xxx", "\\\\\\", "ooo")
"""Hatch of each planner in the order the conditions name them (the first planner plain)."""


def condition_styles(labels: list[str]) -> tuple[dict[str, tuple], dict[str, str]]:
    """A colour per cloud source (``partial`` grey, ``oracle`` black, each completion its own) and a hatch per
    planner, so that no two conditions of a figure look alike, however many runs ``compare`` joins."""
    import matplotlib

    sources = list(dict.fromkeys(lab.split("/")[0] for lab in labels))
    planners = list(dict.fromkeys(lab.split("/", 1)[-1] for lab in labels))
    models = [s for s in sources if s not in ("partial", "oracle")]
    name = "tab10" if len(models) <= 8 else "tab20"
    palette = matplotlib.colormaps[name]
    skip = {7} if name == "tab10" else {14, 15}  # the palette's greys: partial's colour
    shades = [palette(i) for i in range(palette.N) if i not in skip]
    colour = {"partial": (0.6, 0.6, 0.6, 1.0), "oracle": (0.15, 0.15, 0.15, 1.0)}
    colour.update({m: shades[i % len(shades)] for i, m in enumerate(models)})
    colors = {lab: colour[lab.split("/")[0]] for lab in labels}
    hatches = {lab: PLANNER_HATCHES[planners.index(lab.split("/", 1)[-1]) % len(PLANNER_HATCHES)] for lab in labels}
    return colors, hatches


def plot_success(summary: dict, path: Path) -> None:
    """Grouped bars: success rate per object per condition, with 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = summary["conditions"]
    objects = list(summary["objects"]) + [g for g in summary["overall"]]
    fig, ax = plt.subplots(figsize=(min(24.0, max(8.0, 0.18 * len(objects) * len(labels))), 4.5))
    width = 0.8 / len(labels)
    x = np.arange(len(objects))
    colors, hatches = condition_styles(labels)
    for j, lab in enumerate(labels):
        rates = [summary["objects"][o]["conditions"][lab] if o in summary["objects"] else summary["overall"][o][lab]
                 for o in objects]
        r = np.array([q["rate"] for q in rates])
        lo = np.array([q["ci95"][0] for q in rates])
        hi = np.array([q["ci95"][1] for q in rates])
        ax.bar(x + (j - (len(labels) - 1) / 2) * width, r, width, label=lab, color=colors[lab], hatch=hatches[lab],
               edgecolor="white", linewidth=0.3,
               yerr=np.clip(np.stack([r - lo, hi - r]), 0, None), capsize=2, error_kw={"lw": 0.7})
    ax.set_xticks(x, [o.split("_", 1)[-1] if o in summary["objects"] else o.upper() for o in objects],
                  rotation=60, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("grasp success (95% CI)")
    ax.legend(fontsize=8, ncol=min(7, len(labels)), loc="lower center", bbox_to_anchor=(0.5, 1.01), frameon=False)
    _save_figure(fig, path)


def plot_headline(summary: dict, path: Path) -> None:
    """One figure: success per condition with 95% intervals over all and over feasible trials (left), and gap
    closed per planner with its bootstrap interval (right, when a completion model ran)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = summary["conditions"]
    groups = [g for g in ("all", "feasible trials") if g in summary["overall"]]
    gaps = summary.get("gap_closed") or {}
    fig, axes = plt.subplots(1, 2 if gaps else 1, figsize=(10 if gaps else 6.5, 3.8),
                             gridspec_kw={"width_ratios": [3, 1.4]} if gaps else None, squeeze=False)
    ax = axes[0, 0]
    width = 0.8 / len(groups)
    x = np.arange(len(labels))
    for j, g in enumerate(groups):
        rates = [summary["overall"][g][lab] for lab in labels]
        r = np.array([q["rate"] for q in rates])
        lo, hi = np.array([q["ci95"][0] for q in rates]), np.array([q["ci95"][1] for q in rates])
        n = rates[0]["n"]
        ax.bar(x + (j - (len(groups) - 1) / 2) * width, r, width, label=f"{g} ({n} trials)",
               yerr=np.clip(np.stack([r - lo, hi - r]), 0, None), capsize=3, error_kw={"lw": 0.8})
    ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("grasp success (95% Wilson CI)")
    ax.legend(fontsize=8, loc="upper left")
    if gaps:
        ax = axes[0, 1]
        cis = summary.get("gap_closed_ci95") or {}
        names, vals, err = [], [], []
        for planner, by_group in gaps.items():
            for g in groups:
                v = by_group.get(g)
                ci = (cis.get(planner) or {}).get(g, {}).get("ci95", [float("nan")] * 2)
                names.append(f"{planner}\n{g}")
                vals.append(v if v is not None else float("nan"))
                err.append([v - ci[0], ci[1] - v] if v is not None and np.isfinite(ci).all() else [0, 0])
        xs = np.arange(len(names))
        ax.bar(xs, np.nan_to_num(vals), 0.6, color="tab:green", yerr=np.array(err).T, capsize=3)
        ax.axhline(0, color="k", lw=0.6)
        ax.axhline(1, color="k", lw=0.6, ls=":")
        ax.set_xticks(xs, names, fontsize=7)
        ax.set_ylabel("gap closed (95% bootstrap CI)")
        ax.set_title(f"{summary.get('model')}\n0: partial, 1: oracle", fontsize=8)
    _save_figure(fig, path)


def plot_completion_vs_success(config: BenchmarkConfig, records: list[dict], path: Path) -> None:
    """Completion Chamfer distance (mm^2, log) of each trial against whether the grasp on it held, per planner."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model = config.model
    conds = [c for c in config.conditions if c.source == model]
    fig, axes = plt.subplots(1, len(conds), figsize=(4.5 * len(conds), 3.8), squeeze=False)
    for ax, cond in zip(axes[0], conds, strict=True):
        pts = defaultdict(list)
        for r in records:
            c = r["conditions"].get(cond.label) if r["status"] == "ok" else None
            if c and c.get("cloud_metrics"):
                pts[bool(c["success"])].append(c["cloud_metrics"]["cd_mm2"])
        data = [pts[False], pts[True]]
        ax.boxplot(data, tick_labels=[f"failed (n={len(pts[False])})", f"held (n={len(pts[True])})"],
                   showfliers=False)
        rng = np.random.default_rng(0)
        for i, d in enumerate(data):
            ax.scatter(np.full(len(d), i + 1) + rng.uniform(-0.12, 0.12, len(d)), d, s=8, alpha=0.5)
        ax.set_yscale("log")
        ax.set_ylabel("completion CD (mm^2)")
        ax.set_title(cond.label, fontsize=9)
    _save_figure(fig, path)

"""Paired statistics of the grasp benchmark, checked against scipy on synthetic outcomes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from benchmarks.grasp.stats import bootstrap_indices, gap_closed_interval, mcnemar_exact, paired_difference


def _pairs(n: int, pa: float, pb: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random(n) < pa, rng.random(n) < pb


@pytest.mark.parametrize("n, pa, pb, seed", [(40, 0.3, 0.6, 0), (120, 0.5, 0.55, 1), (15, 0.2, 0.2, 2),
                                             (300, 0.1, 0.9, 3)])
def test_mcnemar_exact_equals_scipys_binomial_test(n, pa, pb, seed):
    a, b = _pairs(n, pa, pb, seed)
    got = mcnemar_exact(a, b)
    n01, n10 = int(np.sum(~a & b)), int(np.sum(a & ~b))
    assert (got["n01"], got["n10"]) == (n01, n10)
    assert got["p"] == pytest.approx(stats.binomtest(n01, n01 + n10, 0.5).pvalue, rel=1e-9)


def test_mcnemar_without_discordant_trials_is_one():
    a = np.array([True, False, True])
    assert mcnemar_exact(a, a) == {"n01": 0, "n10": 0, "p": 1.0}


def test_paired_bootstrap_interval_matches_scipy_on_one_stratum():
    a, b = _pairs(200, 0.35, 0.55, 4)
    got = paired_difference(a, b, ["obj"] * len(a), n_boot=20_000, seed=0)
    ref = stats.bootstrap((a.astype(float), b.astype(float)), lambda x, y, axis=-1: (y - x).mean(axis=axis),
                          paired=True, vectorized=True, method="percentile", n_resamples=20_000,
                          random_state=np.random.default_rng(1)).confidence_interval
    assert got["diff"] == pytest.approx(b.mean() - a.mean())
    assert got["ci95"][0] == pytest.approx(ref.low, abs=0.01)  # Monte Carlo error of two 20k bootstraps
    assert got["ci95"][1] == pytest.approx(ref.high, abs=0.01)
    assert got["ci95"][0] < got["diff"] < got["ci95"][1]


def test_bootstrap_resamples_within_objects_and_is_seeded():
    groups = ["mug"] * 3 + ["can"] * 5
    idx = bootstrap_indices(groups, n_boot=500, seed=7, min_stratum=3)
    assert idx.shape == (500, 8)
    assert set(idx[:, :3].ravel()) <= {0, 1, 2} and set(idx[:, 3:].ravel()) <= {3, 4, 5, 6, 7}
    assert np.array_equal(idx, bootstrap_indices(groups, n_boot=500, seed=7, min_stratum=3))
    # objects with fewer trials than min_stratum: resampled across objects (a 2-trial stratum's bootstrap
    # variance is half the true one)
    mixed = bootstrap_indices(groups, n_boot=500, seed=7)
    assert set(mixed[:, :3].ravel()) & {3, 4, 5, 6, 7}
    # an object where both conditions always agree adds no variance: the interval is that of the other object
    a = np.array([1, 1, 1, 0, 0, 1, 0, 1], dtype=bool)
    b = np.array([1, 1, 1, 1, 1, 1, 0, 0], dtype=bool)
    q = paired_difference(a, b, groups, seed=0)
    assert q["diff"] == pytest.approx(1 / 8) and q["ci95"][0] <= q["diff"] <= q["ci95"][1]
    wide = paired_difference(np.tile(a, 2), np.tile(b, 2), groups * 2, seed=0)  # 6 and 10 trials per object
    assert wide["ci95"][0] <= wide["diff"] <= wide["ci95"][1]
    same = paired_difference(a, a, groups)
    assert same["ci95"] == [0.0, 0.0] and same["p"] == 1.0


def test_gap_closed_interval():
    rng = np.random.default_rng(5)
    n = 400
    partial, model, oracle = rng.random(n) < 0.2, rng.random(n) < 0.5, rng.random(n) < 0.8
    got = gap_closed_interval(partial, model, oracle, ["o"] * n)
    point = (model.mean() - partial.mean()) / (oracle.mean() - partial.mean())
    assert got["undefined"] == 0.0 and got["ci95"][0] < point < got["ci95"][1]
    assert 0.05 < got["ci95"][1] - got["ci95"][0] < 0.4
    # no gap to close (the oracle no better than the partial cloud): no interval
    flat = gap_closed_interval(partial, model, partial, ["o"] * n)
    assert np.isnan(flat["ci95"]).all() and flat["undefined"] == 1.0


def test_lengths_must_match():
    with pytest.raises(ValueError, match="equal lengths"):
        paired_difference([True, False], [True], ["a", "a"])


def test_summary_carries_paired_differences_and_gap_interval():
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.report import markdown, summarize

    conditions = tuple(Condition.parse(f"{s}/antipodal") for s in ("partial", "tiny", "oracle"))
    config = BenchmarkConfig(conditions=conditions, objects=("a", "b"), trials_per_object=30)
    rng = np.random.default_rng(0)
    records = []
    for key in ("a", "b"):
        for i in range(30):
            ok = {"partial": rng.random() < 0.2, "tiny": rng.random() < 0.5, "oracle": rng.random() < 0.8}
            records.append({"object": key, "trial": i, "status": "ok", "split": "known", "upright": False,
                            "conditions": {f"{s}/antipodal": {"success": bool(v), "failure_mode":
                                                              "success" if v else "slipped"}
                                           for s, v in ok.items()}})
    summary = summarize(config, records)
    pairs = {(q["a"], q["b"]): q for q in summary["paired"]}
    assert set(pairs) == {("partial/antipodal", "tiny/antipodal"), ("partial/antipodal", "oracle/antipodal"),
                          ("tiny/antipodal", "oracle/antipodal")}
    q = pairs[("partial/antipodal", "tiny/antipodal")]
    succ = {lab: np.array([r["conditions"][lab]["success"] for r in records]) for lab in summary["conditions"]}
    assert q["diff"] == pytest.approx(succ["tiny/antipodal"].mean() - succ["partial/antipodal"].mean())
    assert q["p"] == pytest.approx(mcnemar_exact(succ["partial/antipodal"], succ["tiny/antipodal"])["p"])
    ci = summary["gap_closed_ci95"]["antipodal"]["all"]["ci95"]
    assert ci[0] < summary["gap_closed"]["antipodal"]["all"] < ci[1]
    text = markdown(summary)
    assert "McNemar" in text and f"{summary['gap_closed']['antipodal']['all']:.2f} [{ci[0]:.2f}" in text


def test_headline_compares_the_completion_with_the_best_partial_only_pipeline():
    from benchmarks.grasp.__main__ import conditions_for
    from benchmarks.grasp.config import BenchmarkConfig
    from benchmarks.grasp.report import summarize

    conditions = conditions_for("tiny", ["antipodal", "one-sided"])
    assert [c.label for c in conditions] == ["partial/antipodal", "tiny/antipodal", "oracle/antipodal",
                                             "partial/one-sided", "tiny/one-sided", "oracle/one-sided"]
    config = BenchmarkConfig(conditions=conditions, objects=("a",), trials_per_object=40)
    rates = {"partial/antipodal": 0.2, "tiny/antipodal": 0.6, "oracle/antipodal": 0.8,
             "partial/one-sided": 0.5, "tiny/one-sided": 0.55, "oracle/one-sided": 0.6}
    rng = np.random.default_rng(1)
    records = [{"object": "a", "trial": i, "status": "ok", "split": "known", "upright": False,
                "conditions": {lab: {"success": bool(rng.random() < r), "failure_mode": "x"}
                               for lab, r in rates.items()}} for i in range(40)]
    summary = summarize(config, records)
    succ = {lab: np.mean([r["conditions"][lab]["success"] for r in records]) for lab in rates}
    best = max(("partial/antipodal", "partial/one-sided"), key=succ.get)
    rows = {(h["condition"], h["baseline"]): h for h in summary["headline"]}
    h = rows[("tiny/antipodal", best)]
    assert h["diff"] == pytest.approx(succ["tiny/antipodal"] - succ[best]) and h["ci95"][0] <= h["diff"]
    assert ("tiny/one-sided", "partial/one-sided") in rows or best == "partial/one-sided"
    assert set(summary["gap_closed"]) == {"antipodal", "one-sided"}


def test_gap_text_reads_an_undefined_interval_back_from_json():
    """summary.json writes an undefined bound (NaN) as null; compare reads it back and must not crash."""
    from benchmarks.grasp.report import gap_text

    assert gap_text(0.5, {"ci95": [0.2, 0.9]}) == "0.50 [0.20, 0.90]"
    assert gap_text(-0.57, {"ci95": [None, None]}) == "-0.57"
    assert gap_text(-0.57, {"ci95": [float("nan"), float("nan")]}) == "-0.57"
    assert gap_text(None, None) == "n/a"


def test_gap_closed_against_the_best_pipelines():
    """compare's headline gap: against the partial-only and oracle conditions with the best overall success."""
    from benchmarks.grasp.compare import best_pipeline_gaps

    rates = {"partial/a": 0.3, "partial/b": 0.5, "m/b": 0.6, "oracle/a": 0.7, "oracle/b": 0.9}
    records = []
    for key in ("k1", "k2"):
        for t in range(60):  # exactly the wanted rate per object, each condition winning a prefix of the trials
            records.append({"object": key, "status": "ok",
                            "conditions": {lab: {"success": t < round(r * 60)} for lab, r in rates.items()}})
    overall = {lab: {"rate": float(np.mean([r["conditions"][lab]["success"] for r in records]))} for lab in rates}
    merged = {"conditions": list(rates), "overall": {"all": overall}, "records": records,
              "objects": {"k1": {"split": "known"}, "k2": {"split": "unknown"}}}
    lines = best_pipeline_gaps(merged)
    assert "(`partial/b`) and the oracle under its best planner (`oracle/b`)" in lines[0]
    assert "pipeline `partial/a` and" in best_pipeline_gaps(merged, "partial/a")[0]
    row = [line for line in lines if line.startswith("* `m/b`")]
    assert len(row) == 1 and row[0].startswith("* `m/b`: all 0.25 [")
    assert "known 0.25" in row[0] and "unknown 0.25" in row[0]
    assert not any(line.startswith("* `partial/") or line.startswith("* `oracle/") for line in lines)
    assert best_pipeline_gaps({**merged, "conditions": ["m/b", "oracle/b"]}) == []


def test_every_condition_of_a_figure_has_its_own_look():
    """Colour per cloud source, hatch per planner: no two of 7 sources x 3 planners alike (tab10 alone repeats)."""
    from benchmarks.grasp.report import condition_styles

    sources = ["partial", "hgacnet", "hgacnet-no-image", "xmfnet", "registration", "symmetry", "oracle"]
    labels = [f"{s}/{p}" for s in sources for p in ("antipodal", "one-sided", "completion-aware")]
    colors, hatches = condition_styles(labels)
    assert len({(colors[lab], hatches[lab]) for lab in labels}) == len(labels)
    assert len({colors[f"{s}/antipodal"] for s in sources}) == len(sources)
    assert {hatches[f"{s}/one-sided"] for s in sources} == {hatches["partial/one-sided"]}


def test_one_row_per_condition_against_a_baseline():
    from benchmarks.grasp.compare import by_condition
    from benchmarks.grasp.report import paired_comparisons

    rates = {"partial/a": 0.3, "partial/b": 0.5, "m/b": 0.6, "oracle/b": 0.9}
    records = [{"object": key, "status": "ok",
                "conditions": {lab: {"success": t < round(r * 60)} for lab, r in rates.items()}}
               for key in ("k1", "k2") for t in range(60)]
    labels = list(rates)
    overall = {"all": {lab: {"n": 120, "rate": r, "ci95": [r - 0.1, r + 0.1]} for lab, r in rates.items()}}
    merged = {"conditions": labels, "overall": overall, "paired": paired_comparisons(records, labels)}
    rows = by_condition(merged)
    assert rows[0] == "| condition | all | vs `partial/b`, paired | McNemar p |"
    row = {line.split("|")[1].strip(): line for line in rows[2:] if line}
    assert row["`m/b`"].split("|")[3].strip().startswith("+10 [")  # m/b - partial/b, whatever the pair's order
    assert row["`partial/a`"].split("|")[3].strip().startswith("-20 [")
    assert row["`partial/b`"].split("|")[3].strip() == ""
    assert by_condition(merged, baseline="partial/a")[0].startswith("| condition | all | vs `partial/a`")
    with pytest.raises(ValueError, match="--baseline m/b is not a partial-cloud condition"):
        by_condition(merged, baseline="m/b")

"""The clutter benchmark (``benchmarks.grasp --scene packed|pile``): journal, resume, seeded outputs, summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.grasp.clutter import ClutterBenchmark, markdown, run_rounds, summarize
from benchmarks.grasp.config import Condition
from sim.tasks.clutter import ClutterConfig

pytestmark = pytest.mark.ycb

POOL = ("005_tomato_soup_can", "009_gelatin_box", "025_mug", "061_foam_brick", "010_potted_meat_can")


def _config(out, rounds=2, scene="packed", workers=1) -> ClutterBenchmark:
    task = ClutterConfig(scene=scene, n_objects=3, pool=POOL, camera_height=240, camera_width=320)
    return ClutterBenchmark(task=task, conditions=(Condition("partial", "antipodal"), Condition("oracle", "antipodal")),
                            rounds=rounds, out=out, progress=False, workers=workers)


class _Killed(Exception):
    pass


def test_an_interrupted_run_resumes_to_the_same_bytes(ycb_all, tmp_path):
    whole = _config(tmp_path / "whole")
    records = run_rounds(whole)
    assert [r["round"] for r in records] == [0, 1]

    cut = _config(tmp_path / "cut")

    def die(record, trace):
        raise _Killed  # after the first round is journalled: what a kill -9 leaves

    with pytest.raises(_Killed):
        run_rounds(cut, on_round=die)
    assert len((cut.out / "rounds.jsonl").read_text().splitlines()) == 1
    run_rounds(cut)
    assert (cut.out / "rounds.json").read_bytes() == (whole.out / "rounds.json").read_bytes()

    summary = json.loads((whole.out / "summary.json").read_text())
    for label in ("partial/antipodal", "oracle/antipodal"):
        c = summary["conditions"][label]
        assert c["rounds"] == 2 and 0 <= c["successes"] <= c["attempts"]
        assert c["removed"] == c["successes"] and c["objects"] == sum(len(r["present"]) for r in records)
        if c["attempts"]:
            assert c["gsr"] == pytest.approx(c["successes"] / c["attempts"])
            assert c["gsr_ci95"][0] <= c["gsr"] <= c["gsr_ci95"][1]
    assert "GSR" in (whole.out / "summary.md").read_text()

    # two workers: each round in a process of the pool, journalled as it finishes; the same bytes
    par = _config(tmp_path / "par", workers=2)
    run_rounds(par)
    assert (par.out / "rounds.json").read_bytes() == (whole.out / "rounds.json").read_bytes()
    assert (par.out / "summary.md").read_bytes() != b""


def test_other_settings_are_refused_in_the_folder(ycb_all, tmp_path):
    run_rounds(_config(tmp_path / "a", rounds=1))
    with pytest.raises(ValueError, match="another configuration"):
        run_rounds(_config(tmp_path / "a", rounds=1, scene="pile"))


def _fake(rounds: list[tuple[int, int, int, int]]) -> list[dict]:
    """Round records of one condition ``c``: (attempts, successes, removed, objects) per round."""
    return [{"round": i, "wall_s": 1.0, "conditions": {"x/p": {"attempts": a, "successes": s, "lenient_successes": s,
                                                              "removed": r, "objects": o, "end": "failures",
                                                              "steps": [{"success": True, "outcome": "success"}]},
                                                       "y/p": {"attempts": a, "successes": a, "lenient_successes": a,
                                                              "removed": o, "objects": o, "end": "cleared",
                                                              "steps": []}}}
            for i, (a, s, r, o) in enumerate(rounds)]


def test_rates_are_ratios_of_sums_and_the_interval_brackets_them(tmp_path):
    config = ClutterBenchmark(task=ClutterConfig(), conditions=(Condition("x", "p"), Condition("y", "p")), rounds=4,
                              out=tmp_path)
    s = summarize(config, _fake([(4, 2, 2, 5), (2, 0, 0, 5), (5, 4, 4, 5), (3, 3, 3, 5)]))
    x = s["conditions"]["x/p"]
    assert x["gsr"] == pytest.approx(9 / 14) and x["dr"] == pytest.approx(9 / 20)
    assert x["gsr_ci95"][0] < x["gsr"] < x["gsr_ci95"][1]
    (pair,) = s["paired"]
    assert pair["gsr"] == pytest.approx(1 - 9 / 14) and pair["dr"] == pytest.approx(1 - 9 / 20)
    assert 0 < pair["dr_ci95"][0] <= pair["dr"] <= pair["dr_ci95"][1]
    assert np.isfinite(s["median_round_s"]) and "x/p" in markdown(s)
    assert x["failure_modes"] == {"success": 4} and s["conditions"]["y/p"]["failure_modes"] == {}


def test_gsr_gap_closed_against_the_same_planner_and_the_best_pipelines(tmp_path):
    """partial GSR 1/2, the model 3/4, the oracle 1 on every round: gap closed (3/4 - 1/2) / (1 - 1/2) = 0.5, and
    the interval is that value (every replicate has the same rates)."""
    def cond(attempts, successes):
        return {"attempts": attempts, "successes": successes, "lenient_successes": successes, "removed": successes,
                "objects": 5, "end": "failures", "steps": []}

    records = [{"round": i, "wall_s": 1.0, "conditions": {"partial/p": cond(4, 2), "m/p": cond(4, 3),
                                                          "oracle/p": cond(4, 4)}} for i in range(6)]
    conditions = (Condition("partial", "p"), Condition("m", "p"), Condition("oracle", "p"))
    s = summarize(ClutterBenchmark(task=ClutterConfig(), conditions=conditions, rounds=6, out=tmp_path), records)
    gaps = {g["against"]: g for g in s["gap_closed"]}
    assert set(gaps) == {"same planner", "best"}
    for g in gaps.values():
        assert g["condition"] == "m/p" and g["value"] == pytest.approx(0.5) and g["ci95"] == pytest.approx([0.5, 0.5])
    assert "| m/p | partial/p and oracle/p | 0.50 [0.50, 0.50] |" in markdown(s)
    no_gap = [{**r, "conditions": {**r["conditions"], "oracle/p": cond(4, 2)}} for r in records]
    (g, _) = summarize(ClutterBenchmark(task=ClutterConfig(), conditions=conditions, rounds=6, out=tmp_path),
                       no_gap)["gap_closed"]
    assert np.isnan(g["value"]) and np.isnan(g["ci95"]).all()


def test_the_command_line_refuses_bad_clutter_input_with_one_line(ycb_all, tmp_path, capsys):
    from benchmarks.grasp.__main__ import main

    assert main(["--scene", "pile", "--model", "partial", "--trials", "2", "--out", str(tmp_path)]) == 2
    assert "--trials: not available with --scene pile" in capsys.readouterr().err
    assert main(["--scene", "packed", "--model", "partial", "--scene-objects", "3", "--objects", "025_mug",
                 "061_foam_brick", "--out", str(tmp_path)]) == 2
    assert "holds 2 objects, fewer than the 3" in capsys.readouterr().err
    assert main(["--model", "partial", "--view", "vgn", "--out", str(tmp_path)]) == 2
    assert "--view vgn is a clutter view" in capsys.readouterr().err
    assert not (tmp_path / "run.json").exists()  # refused before any round


def test_every_round_is_recorded_and_a_round_replays_to_its_record(ycb_all, tmp_path, capsys):
    from rerun.chunk import RrdReader

    from benchmarks.grasp.__main__ import main
    from benchmarks.grasp.recording import read_entity

    out = tmp_path / "run"
    args = ["--scene", "packed", "--scene-objects", "3", "--objects", *POOL, "--model", "partial", "--planner",
            "antipodal", "--rounds", "1", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    (record,) = json.loads((out / "rounds.json").read_text())
    lines = [r["TextLog:text"][0].split(" | ") for r in read_entity([out / "recording.rrd"], "trial/info")]
    labels = ("partial/antipodal", "oracle/antipodal")  # --model partial: partial and oracle
    # one line per step, condition by condition, each starting with the step's outcome
    assert [(line[0], line[1]) for line in lines] == [(s["outcome"], label) for label in labels
                                                      for s in record["conditions"][label]["steps"]]
    entities = {c.entity_path for c in RrdReader(out / "recording.rrd").stream()}
    assert {"/world/camera/rgb", "/world/camera/depth", "/world/camera/segmentation"} <= entities
    for label in labels:  # each seen object's cloud of the condition's source, each object's mesh, the grasps
        source = label.split("/")[0]
        steps = record["conditions"][label]["steps"]
        for s in steps:
            for key in s["seen"]:
                i = record["objects"].index(key)
                assert {f"/world/clouds/{source}/{i}", f"/world/objects/{i}/mesh"} <= entities
        if any("grasp" in s for s in steps):
            assert f"/world/grasps/{source}_antipodal" in entities
    capsys.readouterr()

    assert main(["replay", str(out), "--round", "0", "--rrd", str(tmp_path / "r0.rrd")]) == 0
    assert "replay matches the recorded round" in capsys.readouterr().out
    assert (tmp_path / "r0.rrd").stat().st_size > 0
    # a journal edited after the run: the replay says it differs
    journal = out / "rounds.jsonl"
    rec = json.loads(journal.read_text().splitlines()[0])
    rec["conditions"]["partial/antipodal"]["removed"] += 1
    journal.write_text(json.dumps(rec) + "\n")
    assert main(["replay", str(out), "--round", "0"]) == 1
    assert "REPLAY DIFFERS" in capsys.readouterr().out
    assert main(["replay", str(out), "--round", "5"]) == 2
    assert "has no finished round 5" in capsys.readouterr().err

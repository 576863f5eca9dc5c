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


def test_the_command_line_refuses_bad_clutter_input_with_one_line(ycb_all, tmp_path, capsys):
    from benchmarks.grasp.__main__ import main

    assert main(["--scene", "pile", "--model", "partial", "--trials", "2", "--out", str(tmp_path)]) == 2
    assert "--trials: not available with --scene pile" in capsys.readouterr().err
    assert main(["--scene", "packed", "--model", "partial", "--scene-objects", "3", "--objects", "025_mug",
                 "061_foam_brick", "--out", str(tmp_path)]) == 2
    assert "holds 2 objects, fewer than the 3" in capsys.readouterr().err
    assert not (tmp_path / "run.json").exists()  # refused before any round

"""The grasp benchmark: statistics, journal and resume, determinism, crashes, recording, replay, CLI."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from benchmarks.grasp.config import BenchmarkConfig, Condition
from benchmarks.grasp.report import gap_closed, wilson_interval
from benchmarks.grasp.runner import TrialJournal as Journal
from sim.tasks.protocols import protocol_settings
from sim.tasks.trials import TrialConfig

KEY = "005_tomato_soup_can"
CONDITIONS = (Condition("partial", "antipodal"), Condition("oracle", "antipodal"), Condition("partial", "one-sided"))
SMALL_CAMERA = dict(camera_height=240, camera_width=320)


def _config(out: Path, trials: int = 2, **kw) -> BenchmarkConfig:
    base = dict(conditions=CONDITIONS, objects=(KEY,), trials_per_object=trials,
                trial=TrialConfig(**SMALL_CAMERA), out=out, progress=False)
    base.update(kw)
    return BenchmarkConfig(**base)


def test_wilson_interval_matches_reference_values():
    # reference values of the 95% Wilson score interval (e.g. statsmodels proportion_confint(method="wilson"))
    assert wilson_interval(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    assert wilson_interval(20, 20) == pytest.approx((0.838875, 1.0), abs=1e-6)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_gap_closed():
    assert gap_closed(0.5, 0.2, 0.8) == pytest.approx(0.5)
    assert gap_closed(0.2, 0.2, 0.8) == 0.0 and gap_closed(0.8, 0.2, 0.8) == 1.0
    assert np.isnan(gap_closed(0.5, 0.5, 0.5))


def test_condition_and_config_checks(tmp_path):
    assert Condition.parse("oracle/antipodal") == Condition("oracle", "antipodal")
    with pytest.raises(ValueError, match="SOURCE/PLANNER"):
        Condition.parse("oracle")
    with pytest.raises(ValueError, match="repeat"):
        _config(tmp_path, conditions=(CONDITIONS[0], CONDITIONS[0]))
    with pytest.raises(ValueError, match="one completion model"):
        _config(tmp_path, conditions=(Condition("hgacnet", "antipodal"), Condition("xmfnet", "antipodal")))
    with pytest.raises(ValueError, match="unknown protocol"):
        protocol_settings("quick")


def test_journal_drops_a_line_cut_short_by_a_crash(tmp_path):
    j = Journal(tmp_path / "trials.jsonl")
    j.append({"object": "a", "trial": 0, "x": 1})
    j.append({"object": "a", "trial": 1, "x": 2})
    with open(j.path, "a") as fh:
        fh.write('{"object": "a", "trial": 2, "x"')  # killed mid-write
    assert set(j.load()) == {("a", 0), ("a", 1)}
    assert j.path.read_text().endswith("\n") and len(j.path.read_text().splitlines()) == 2
    j.append({"object": "a", "trial": 2, "x": 3})
    assert j.load()[("a", 2)]["x"] == 3


def test_gap_closed_is_undefined_without_a_gap():
    assert np.isnan(gap_closed(0.55, 0.6, 0.5))  # the oracle does worse than the partial cloud


@pytest.fixture(scope="module")
def run_two(tmp_path_factory, ycb_all):
    """Two trials of the soup can under three conditions, with a recording."""
    from benchmarks.grasp.__main__ import run

    out = tmp_path_factory.mktemp("grasp") / "two"
    config = _config(out, rerun=out / "recording.rrd")
    summary = run(config)
    return config, summary


def test_run_writes_every_output(run_two):
    config, summary = run_two
    out = config.out
    for name in ("trials.json", "trials.csv", "timings.csv", "summary.json", "summary.md", "success_per_object.png",
                 "recording.rrd", "run.json", "trials.jsonl"):
        assert (out / name).is_file(), name
    trials = json.loads((out / "trials.json").read_text())["trials"]
    assert [t["trial"] for t in trials] == [0, 1]
    for t in trials:
        assert t["status"] == "ok" and set(t["conditions"]) == {c.label for c in CONDITIONS}
        assert "timings" not in t
        for c in t["conditions"].values():
            assert c["failure_mode"] in {"success", "no_grasp_found", "collision_on_approach", "empty_close",
                                         "slip_during_lift", "dropped_during_shake", "physics_unstable"}
            assert c["success"] == (c["failure_mode"] == "success")
    rates = summary["objects"][KEY]["conditions"]
    assert rates["oracle/antipodal"]["n"] == 2
    # the antipodal planner on the complete cloud of a can grasps it
    assert rates["oracle/antipodal"]["successes"] >= 1
    t = summary["timings"]["median"]
    assert t["total_s"] > 0 and t["plan_s"] > 0 and t["physics_s"] > 0 and t["render_s"] > 0 and t["other_s"] > 0
    assert 0 < t["wall_s"] < 10
    assert "oracle/antipodal" in (out / "summary.md").read_text()


def test_same_seed_same_results_file_and_resume(run_two, tmp_path):
    """A run interrupted after one trial and resumed writes the same trials.json as the uninterrupted run."""
    from benchmarks.grasp.__main__ import run

    config, _ = run_two
    out = tmp_path / "resumed"
    run(replace(config, out=out, trials_per_object=1, rerun=None))
    journal = (out / "trials.jsonl").read_text()
    seen = []
    from benchmarks.grasp import runner

    summary = runner.run_trials(replace(config, out=out, rerun=None), on_trial=lambda r, t: seen.append(r["trial"]))
    assert seen == [1]  # only the missing trial ran
    assert (out / "trials.jsonl").read_text().startswith(journal)
    from benchmarks.grasp.report import write_outputs

    write_outputs(replace(config, out=out, rerun=None), summary)
    assert (out / "trials.json").read_bytes() == (config.out / "trials.json").read_bytes()


def test_two_workers_give_the_same_results_file(run_two, tmp_path):
    from benchmarks.grasp.report import write_outputs
    from benchmarks.grasp.runner import run_trials

    config, _ = run_two
    two = replace(config, out=tmp_path / "two-workers", workers=2, rerun=None)
    write_outputs(two, run_trials(two))
    assert (two.out / "trials.json").read_bytes() == (config.out / "trials.json").read_bytes()


def test_conditions_on_threads_give_the_same_results_and_motion(run_two, tmp_path):
    """One thread or one per cloud source (each on its own fork of the scene): the same trials.json, and the same
    recorded motion of every condition."""
    from benchmarks.grasp.report import write_outputs
    from benchmarks.grasp.runner import TrialRunner, run_trials

    config, _ = run_two
    results = {}
    for threads in (1, 3):
        c = replace(config, out=tmp_path / f"threads-{threads}", threads=threads, rerun=None)
        write_outputs(c, run_trials(c))
        results[threads] = (c.out / "trials.json").read_bytes()
        timings = json.loads((c.out / "trials.jsonl").read_text().splitlines()[0])["timings"]
        assert 0 < timings["wall_s"]
    assert results[1] == results[3]
    traces = {}
    for threads in (1, 2):
        runner = TrialRunner(replace(config, threads=threads, rerun=None))
        assert runner.threads == threads
        try:
            record, traces[threads] = runner.run(KEY, 1, record_motion=True)
        finally:
            runner.close()
    one, two = traces[1], traces[2]
    labels = [c.label for c in CONDITIONS]  # recordings list clouds and motion in the config's order
    assert list(one.motion) == list(two.motion) == labels
    assert list(one.clouds) == list(two.clouds) == list(dict.fromkeys(c.source for c in CONDITIONS))
    assert record["status"] == "ok" and any(len(m["t"]) for m in one.motion.values())
    for label in one.motion:
        for k, v in one.motion[label].items():
            assert np.array_equal(v, two.motion[label][k]), (label, k)
    with pytest.raises(ValueError, match="threads"):
        replace(config, threads=0)


def test_a_failing_source_group_stops_the_trial_only_once_the_others_are_done(run_two):
    """An error outside a condition's own handling ends the trial, but not while another group still steps
    on its fork of the shared model (the next setup would edit that model)."""
    import threading
    import time

    from benchmarks.grasp.runner import TrialRunner

    config, _ = run_two
    runner = TrialRunner(replace(config, threads=2, rerun=None))
    group = runner._group
    started, finished = threading.Event(), threading.Event()

    def flaky(world, setup, conds, scene, record_motion):
        if conds[0].source == "partial":
            started.wait(5)  # let the other group get going first
            raise RuntimeError("broken source")
        started.set()
        time.sleep(0.3)
        out = group(world, setup, conds, scene, record_motion)
        finished.set()
        return out

    runner._group = flaky
    try:
        with pytest.raises(RuntimeError, match="broken source"):
            runner.run(KEY, 0)
        assert started.is_set() and finished.is_set()  # run() returned only after the running group ended
    finally:
        runner.close()


def test_a_folder_is_written_by_one_run_at_a_time(run_two, tmp_path):
    from benchmarks.grasp.runner import run_folder, run_trials

    config, _ = run_two
    busy = replace(config, out=tmp_path / "busy", rerun=None)
    with run_folder(busy.out), pytest.raises(ValueError, match="another benchmark run"):
        run_trials(busy)
    # the whole command, refused by the lock, leaves nothing in the folder the other run holds
    from benchmarks.grasp.__main__ import run

    held = replace(config, out=tmp_path / "held", rerun=tmp_path / "held" / "recording.rrd")
    with run_folder(held.out):
        before = sorted(p.name for p in held.out.iterdir())
        with pytest.raises(ValueError, match="another benchmark run"):
            run(held)
        assert sorted(p.name for p in held.out.iterdir()) == before  # no run.json, no recording part


def test_crashed_trials_are_retried_on_resume(run_two, tmp_path):
    from benchmarks.grasp.runner import TrialJournal as Journal
    from benchmarks.grasp.runner import run_trials

    config, _ = run_two
    out = tmp_path / "retry"
    shutil.copytree(config.out, out)
    records = Journal(out / "trials.jsonl").load()
    crashed = dict(records[(KEY, 1)], status="crashed", error="RuntimeError: transient", conditions={})
    (out / "trials.jsonl").write_text(json.dumps(records[(KEY, 0)]) + "\n" + json.dumps(crashed) + "\n")
    seen = []
    again = run_trials(replace(config, out=out, rerun=None), on_trial=lambda r, t: seen.append(r["trial"]))
    assert seen == [1] and again[1]["status"] == "ok"


def test_other_settings_cannot_resume_into_a_results_folder(run_two, tmp_path):
    from benchmarks.grasp.runner import run_trials

    config, _ = run_two
    out = tmp_path / "copy"
    shutil.copytree(config.out, out)
    other = replace(config, out=out, rerun=None, trial=replace(config.trial, seed=1))
    with pytest.raises(ValueError, match="another configuration.*trial"):
        run_trials(other)



def test_other_assets_cannot_resume_into_a_results_folder(run_two, tmp_path, monkeypatch):
    """run.json records a hash of every installed object a trial uses (the object and its occluders): results
    simulated on other meshes, masses or hulls are refused instead of being mixed with the new ones."""
    import benchmarks.grasp.plan
    from benchmarks.grasp.plan import RunPlan
    from benchmarks.grasp.runner import run_trials
    from sim.tasks.trials import trial_occluders

    config, _ = run_two
    ident = RunPlan.of(config).identity()
    assert set(ident["assets_sha256"]) == {KEY, *trial_occluders(config.trial, KEY)}
    out = tmp_path / "copy"
    shutil.copytree(config.out, out)
    real = benchmarks.grasp.plan.asset_fingerprint
    monkeypatch.setattr(benchmarks.grasp.plan, "asset_fingerprint", lambda k: real(k) if k != KEY else "0" * 64)
    with pytest.raises(ValueError, match="another configuration.*assets_sha256"):
        run_trials(replace(config, out=out, rerun=None))


def test_a_crashing_condition_is_recorded_and_the_run_goes_on(run_two, tmp_path):
    from benchmarks.grasp.runner import TrialRunner

    config, _ = run_two
    runner = TrialRunner(replace(config, out=tmp_path))

    def broken(setup):
        raise RuntimeError("model exploded")

    runner.sources["oracle"] = broken
    record, _ = runner.run(KEY, 0)
    runner.close()
    assert record["status"] == "ok"
    assert record["conditions"]["oracle/antipodal"]["failure_mode"] == "crashed"
    assert "model exploded" in record["conditions"]["oracle/antipodal"]["error"]
    assert record["conditions"]["partial/antipodal"]["failure_mode"] != "crashed"


def test_recording_is_valid_and_small(run_two):
    config, _ = run_two
    rrd = config.out / "recording.rrd"
    rerun_bin = Path(sys.executable).with_name("rerun")
    assert rerun_bin.is_file(), "the rerun-sdk wheel ships the rerun binary"
    res = subprocess.run([str(rerun_bin), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    per_trial = rrd.stat().st_size / config.trials_per_object
    assert per_trial < 1.5e6, f"{per_trial / 1e3:.0f} kB per trial"


def test_the_recording_reads_back_as_the_trials_ran(run_two):
    """Read back with Rerun's own reader: one slot per condition in run order, each slot's outcome that of the
    trial record, and the object at the record's settled pose when each slot starts."""
    from benchmarks.grasp.recording import SLOT_SECONDS, condition_slots, read_entity, recording_parts

    config, _ = run_two
    parts = recording_parts(config.out / "recording.rrd")
    trials = json.loads((config.out / "trials.json").read_text())["trials"]
    slots = condition_slots(parts)
    labels = [c.label for c in CONDITIONS]
    assert [(s["object"], s["trial"], s["condition"]) for s in slots] == [
        (KEY, t["trial"], label) for t in trials for label in labels]
    assert [s["replay_time"] for s in slots] == [SLOT_SECONDS * i for i in range(len(slots))]
    poses = read_entity(parts, "world/object")
    for slot in slots:
        record = trials[slot["trial"]]
        assert slot["outcome"] == record["conditions"][slot["condition"]]["failure_mode"]
        at = [r for r in poses if r["replay_time"] == slot["replay_time"]][-1]
        assert np.allclose(at["Transform3D:translation"][0], record["object_pose"]["position"], atol=1e-6)
        rotation = np.reshape(at["Transform3D:mat3x3"][0], (3, 3)).T  # stored column-major
        assert np.allclose(rotation, record["object_pose"]["rotation"], atol=1e-6)


def test_replay_reproduces_the_recorded_outcome(run_two, tmp_path):
    from benchmarks.grasp.__main__ import outcomes, replay

    config, _ = run_two
    new, old = replay(config.out, f"{KEY}:1", rrd=tmp_path / "replay.rrd")
    assert outcomes(new) == outcomes(old)
    assert (tmp_path / "replay.rrd").stat().st_size > 0
    with pytest.raises(ValueError, match="OBJECT:INDEX"):
        replay(config.out, "025_mug")
    with pytest.raises(ValueError, match="no finished trial"):
        replay(config.out, f"{KEY}:7")


def test_cli_errors_are_clear(tmp_path, capsys):
    from benchmarks.grasp.__main__ import main

    rc = main(["--model", "hgacnet-no-local", "--objects", KEY, "--trials", "1", "--out", str(tmp_path / "x")])
    assert rc == 2 and "--checkpoint" in capsys.readouterr().err
    rc = main(["--model", "hgacnet", "--checkpoint", str(tmp_path / "missing.pt"), "--objects", KEY,
               "--out", str(tmp_path / "y")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--objects", "not_an_object", "--out", str(tmp_path / "z")])
    assert exc.value.code == 2 and "unknown YCB object 'not_an_object'" in capsys.readouterr().err
    for bad, says in ((["--threads", "0"], "threads"), (["--address", "auto"], "--backend ray"),
                      (["--workers", "-3"], "workers must be >= 1")):
        rc = main([*bad, "--objects", KEY, "--out", str(tmp_path / "w")])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith("error: ") and says in err, err


def test_the_model_label_must_match_the_checkpoint_and_a_bad_one_leaves_no_run(tmp_path, capsys):
    from benchmarks.grasp.__main__ import main
    from hgac.models import pretrained_path

    shipped = pretrained_path("hgacnet-cpu")
    for label in ("xmfnet", "hgacnet-no-image", "banana"):  # all would label hgacnet-cpu's results wrongly
        out = tmp_path / label
        rc = main(["--model", label, "--checkpoint", str(shipped), "--objects", KEY, "--trials", "1",
                   "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and "holds a 'hgacnet-cpu' model" in err and "--model hgacnet" in err, err
        assert not out.exists()
    from hgac.models.pretrained import check_model_checkpoint as check_checkpoint

    assert check_checkpoint("hgacnet@retrained", shipped) == shipped  # a tagged variant of the same config
    with pytest.raises(ValueError, match="pass --model hgacnet@a "):
        check_checkpoint("xmfnet@a", shipped)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(shipped.read_bytes()[:100_000])
    out = tmp_path / "bad"
    rc = main(["--model", "hgacnet", "--checkpoint", str(truncated), "--objects", KEY, "--trials", "1",
               "--out", str(out)])
    assert rc == 2 and "cannot read checkpoint" in capsys.readouterr().err
    assert not (out / "run.json").exists(), "a refused checkpoint must not claim the results folder"


def test_every_model_name_resolves_to_a_shipped_model_and_a_damaged_one_is_refused(tmp_path, monkeypatch):
    import hgac.models.pretrained as pretrained

    for name in pretrained.list_pretrained():  # each shipped config, and its name without -cpu
        assert pretrained.model_checkpoint(name.removesuffix("-cpu")) == pretrained.pretrained_path(name)
    assert pretrained.check_model_checkpoint("hgacnet") == pretrained.pretrained_path("hgacnet-cpu")
    with pytest.raises(ValueError, match="no checkpoint is shipped for --model 'hgacnet-no-mscf'"):
        pretrained.model_checkpoint("hgacnet-no-mscf")
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(pretrained.weights_dir() / "hgacnet-cpu.json", models)
    raw = bytearray((pretrained.weights_dir() / "hgacnet-cpu.pt").read_bytes())
    raw[len(raw) // 3] ^= 0xFF
    (models / "hgacnet-cpu.pt").write_bytes(raw)
    monkeypatch.setattr(pretrained, "weights_dir", lambda: models)
    with pytest.raises(ValueError, match="damaged or were replaced"):
        pretrained.check_model_checkpoint("hgacnet")
    (models / "hgacnet-cpu.pt").unlink()
    with pytest.raises(ValueError, match="shipped weights of 'hgacnet-cpu' are missing"):
        pretrained.model_checkpoint("hgacnet", verify=False)


@pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")
def test_a_completion_model_condition(tmp_path, ycb_all):
    """A (tiny, untrained) checkpoint plugs in as a cloud source: its completions are scored against the truth."""
    from tiny_config import TINY

    from benchmarks.grasp.__main__ import conditions_for, run
    from hgac.models import create_model
    from hgac.models.checkpoint import save_checkpoint

    model = create_model("hgacnet", seed=0, **TINY).eval()
    ckpt = save_checkpoint(tmp_path / "tiny.pt", model, model.config.to_dict(), model_name="tiny")
    config = _config(tmp_path / "out", trials=1, conditions=conditions_for("tiny", "antipodal"), checkpoint=str(ckpt),
                     threads=2)
    summary = run(config)
    serial = replace(config, out=tmp_path / "serial", threads=1, rerun=None)
    run(serial)  # the completion in a thread of its own beside the baselines, or all in turn: the same results
    assert (serial.out / "trials.json").read_bytes() == (config.out / "trials.json").read_bytes()
    assert summary["model"] == "tiny" and set(summary["gap_closed"]) == {"antipodal"}
    metrics = summary["objects"][KEY]["completion"]
    assert metrics["cd_mm2"] > 0 and 0 <= metrics["fscore@5mm"] <= 1
    assert (config.out / "completion_vs_success.png").is_file()
    rec = json.loads((config.out / "trials.json").read_text())["trials"][0]
    assert rec["conditions"]["tiny/antipodal"]["cloud_metrics"]["cd_mm2"] == pytest.approx(metrics["cd_mm2"])
    from benchmarks.grasp.compare import compare

    with pytest.raises(ValueError, match="more than one run has tiny/antipodal"):  # not one column shown twice
        compare([config.out, serial.out])


@pytest.mark.filterwarnings("ignore::hgac.models.image_encoder.RandomImageEncoderWarning")
def test_ship_copies_the_best_or_the_last_checkpoint_with_its_provenance(tmp_path):
    import torch
    from tiny_config import TINY

    from hgac.models import create_model
    from hgac.models.checkpoint import load_model, read_checkpoint, save_checkpoint
    from hgac.models.ship import main as ship
    from tooling.files import sha256_file

    run, data = tmp_path / "run", tmp_path / "data"
    data.mkdir()
    (data / "dataset.json").write_text(json.dumps({"generator": {"seed": 7}, "objects": [{"key": "025_mug"}]}))
    model = create_model("hgacnet", seed=0, **TINY)
    save_checkpoint(run / "best.pt", model, model.config.to_dict(), model_name="tiny")
    (run / "train_config.json").write_text(json.dumps({"data": str(data), "config": "hgacnet-cpu", "epochs": 2,
                                                       "per_object": False, "lr_milestones": [0.6, 0.85]}))
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in (
        {"kind": "train", "step": 1}, {"kind": "val", "step": 2, "cd": 0.5}, {"kind": "val", "step": 4, "cd": 0.3},
        {"kind": "val", "step": 6, "cd": 0.4})) + "\n")
    assert ship([str(run), "--name", "tiny-cpu", "--out", str(tmp_path / "models")]) == 0
    shipped = tmp_path / "models" / "tiny-cpu.pt"
    prov = json.loads((tmp_path / "models" / "tiny-cpu.json").read_text())
    assert shipped.read_bytes() == (run / "best.pt").read_bytes()
    assert prov["sha256"] == sha256_file(shipped)
    assert prov["best_validation"]["step"] == 4 and prov["steps"] == 6
    assert prov["dataset"]["generator"]["seed"] == 7 and prov["dataset"]["objects"] == ["025_mug"]
    assert "--lr-milestones 0.6 0.85" in prov["train_command"] and "--per-object" not in prov["train_command"]
    assert prov["shipped_checkpoint"] == "best" and prov["shipped_validation"]["step"] == 4
    assert [(v["step"], v["cd"]) for v in prov["validation_curve"]] == [(2, 0.5), (4, 0.3), (6, 0.4)]
    assert ship([str(tmp_path / "nothing"), "--name", "x", "--out", str(tmp_path / "models")]) == 2

    # --checkpoint last: the end of training, without what only --resume reads
    assert ship([str(run), "--name", "tiny-last", "--checkpoint", "last", "--out", str(tmp_path / "models")]) == 2
    save_checkpoint(run / "last.pt", model, model.config.to_dict(), model_name="tiny",
                    training={"step": 6, "optimizer": {"state": {}}, "scheduler": {}, "rng": {"torch": 1}})
    assert ship([str(run), "--name", "tiny-last", "--checkpoint", "last", "--out", str(tmp_path / "models")]) == 0
    last = tmp_path / "models" / "tiny-last.pt"
    prov = json.loads((tmp_path / "models" / "tiny-last.json").read_text())
    assert prov["sha256"] == sha256_file(last) and prov["shipped_checkpoint"] == "last"
    assert prov["shipped_validation"]["step"] == 6 and prov["best_validation"]["step"] == 4
    payload = read_checkpoint(last)
    assert payload["training"] == {"step": 6}
    loaded, _ = load_model(last)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v)
    (run / "last.pt").write_bytes((run / "last.pt").read_bytes()[:5000])
    assert ship([str(run), "--name", "tiny-cut", "--checkpoint", "last", "--out", str(tmp_path / "models")]) == 2
    assert not (tmp_path / "models" / "tiny-cut.pt").exists()


def test_compare_joins_runs_of_the_same_trials_and_refuses_others(run_two, tmp_path):
    from benchmarks.grasp.compare import compare, main, merge

    config, summary = run_two
    table = compare([config.out, config.out])
    assert table.splitlines()[0].count("`partial/antipodal`") == 1 and KEY in table
    merged, _ = merge([config.out])
    assert merged["objects"][KEY]["conditions"] == summary["objects"][KEY]["conditions"]
    assert main([str(config.out), "--plot", str(tmp_path / "bars.png")]) == 0
    assert main([str(config.out), "--out-file", str(tmp_path / "new" / "table.md")]) == 0  # its folder is made
    assert (tmp_path / "new" / "table.md").read_text().startswith("| object |")
    assert (tmp_path / "bars.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = tmp_path / "other"
    shutil.copytree(config.out, other)
    trials = json.loads((other / "trials.json").read_text())
    trials["trials"][0]["conditions"]["oracle/antipodal"]["failure_mode"] = "empty_close"
    (other / "trials.json").write_text(json.dumps(trials))
    with pytest.raises(ValueError, match="disagree on oracle/antipodal"):
        compare([config.out, other])
    with pytest.raises(ValueError, match="not a finished benchmark run"):
        compare([config.out, tmp_path / "missing"])




def test_compare_joins_runs_of_other_planner_sets(run_two, tmp_path):
    """A run with another planner set adds its planners' partial and oracle columns; a label both runs have must
    agree trial by trial."""
    from benchmarks.grasp.compare import merge

    config, summary = run_two
    other = tmp_path / "aware"
    shutil.copytree(config.out, other)
    for name in ("summary.json", "trials.json"):  # the same run as if made with --planner antipodal completion-aware
        text = (other / name).read_text().replace("/one-sided", "/completion-aware")
        (other / name).write_text(text)
    merged, _ = merge([config.out, other])
    assert merged["conditions"] == ["partial/antipodal", "partial/one-sided", "partial/completion-aware",
                                    "oracle/antipodal"]
    row = merged["objects"][KEY]["conditions"]
    assert row["partial/completion-aware"] == summary["objects"][KEY]["conditions"]["partial/one-sided"]
    trials = json.loads((other / "trials.json").read_text())
    trials["trials"][0]["conditions"]["partial/antipodal"]["failure_mode"] = "empty_close"
    (other / "trials.json").write_text(json.dumps(trials))
    with pytest.raises(ValueError, match="disagree on partial/antipodal"):
        merge([config.out, other])


def _with_simulator_version(run_folder: Path, version: str) -> None:
    """Rewrite ``run.json`` as if the run had been started with another MuJoCo."""
    path = run_folder / "run.json"
    ident = json.loads(path.read_text())
    ident["environment"]["mujoco"] = version
    path.write_text(json.dumps(ident))


def test_a_run_is_not_resumed_under_another_simulator_version(run_two, tmp_path):
    """A MuJoCo release changes outcomes: resuming is refused, naming both versions, before any trial runs."""
    import mujoco

    from benchmarks.grasp.runner import run_trials

    config, _ = run_two
    out = tmp_path / "copy"
    shutil.copytree(config.out, out)
    (out / "trials.jsonl").write_text((out / "trials.jsonl").read_text().splitlines()[0] + "\n")
    _with_simulator_version(out, "3.0.0")
    journal = (out / "trials.jsonl").read_bytes()
    with pytest.raises(ValueError, match=rf"made with mujoco 3\.0\.0 \(here: {re.escape(mujoco.__version__)}\)"):
        run_trials(replace(config, out=out, rerun=None))
    assert (out / "trials.jsonl").read_bytes() == journal


def test_the_summary_names_the_versions_that_decide_outcomes(run_two):
    import mujoco
    import numpy

    config, summary = run_two
    versions = json.loads((config.out / "summary.json").read_text())["made_with"]["versions"]
    assert versions["mujoco"] == mujoco.__version__ and versions["numpy"] == numpy.__version__
    assert set(versions) >= {"mujoco", "torch", "numpy", "scipy", "trimesh", "coacd", "fpsample", "cpu_capability"}
    assert f"Made with mujoco {mujoco.__version__}, torch " in (config.out / "summary.md").read_text()


def test_compare_refuses_to_pair_runs_of_different_simulator_versions(run_two, tmp_path, capsys):
    from benchmarks.grasp.compare import compare, main

    config, summary = run_two
    other = tmp_path / "other-mujoco"
    shutil.copytree(config.out, other)
    _with_simulator_version(other, "3.0.0")
    with pytest.raises(ValueError, match=r"different mujoco versions .*other-mujoco: mujoco 3\.0\.0.*--unpaired"):
        compare([config.out, other])
    assert main([str(config.out), str(other), "--unpaired"]) == 0
    table = capsys.readouterr().out
    assert "NOT paired" in table and "McNemar" not in table
    rate = summary["overall"]["all"]["oracle/antipodal"]
    assert f"{100 * rate['rate']:.0f}% [" in table.splitlines()[4]


def test_a_summary_that_fails_keeps_the_trials_and_says_how_to_rebuild_it(run_two, monkeypatch):
    import benchmarks.grasp.__main__ as command

    config, _ = run_two
    records = [r for r in json.loads((config.out / "trials.json").read_text())["trials"]]

    def broken(*_):
        raise ValueError("min() arg is an empty sequence")

    monkeypatch.setattr(command, "write_outputs", broken)
    with pytest.raises(RuntimeError, match=r"all 2 trials finished and are kept in .*trials\.jsonl.*empty sequence.*"
                                           r"the same command runs no trial again and rewrites the summary"):
        command.write_summary(config, records)

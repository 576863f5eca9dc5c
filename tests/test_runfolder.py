"""tooling.runfolder.RunFolder: one writer, the identity settled once (refuse or resume), a durable journal, atomic
writes; and the grasp benchmark computing its identity once per run through it."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
from pathlib import Path

import pytest

from tooling.provenance import SIMULATOR, EnvironmentMismatchWarning, environment
from tooling.runfolder import Journal, RunFolder

IDENT = {"seed": 0, "objects": ["025_mug"]}
SETTLE = dict(what="the run in x", fix="restore it")


def _folder(path: Path) -> RunFolder:
    return RunFolder(path, busy=f"another run is writing to {path}")


def _hold(path: str, ready, release) -> None:  # a second process holding the folder
    with _folder(Path(path)):
        ready.set()
        release.wait(30)


def test_a_second_writer_is_refused_and_the_lock_is_released_after(tmp_path):
    with _folder(tmp_path / "out") as folder:
        assert folder.path.is_dir() and (folder.path / ".lock").is_file()
        with pytest.raises(ValueError, match="another run is writing to"), _folder(tmp_path / "out"):
            pass
    with _folder(tmp_path / "out"):  # released on leaving the block
        pass
    ctx = multiprocessing.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(str(tmp_path / "out"), ready, release))
    p.start()
    try:
        assert ready.wait(60)
        with pytest.raises(ValueError, match="another run is writing to"), _folder(tmp_path / "out"):
            pass
    finally:
        release.set()
        p.join(30)


def test_a_writer_killed_with_sigkill_leaves_the_folder_free(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(str(tmp_path / "out"), ready, release))
    p.start()
    assert ready.wait(60)
    os.kill(p.pid, signal.SIGKILL)
    p.join(30)
    with _folder(tmp_path / "out"):  # the kernel dropped the dead process's lock
        pass


def test_the_identity_is_computed_once_written_then_checked(tmp_path):
    calls = []

    def identity() -> dict:
        calls.append(1)
        return dict(IDENT)

    with _folder(tmp_path) as folder:
        assert folder.identity is None
        assert folder.settle_identity("run.json", identity, record={"note": "kept"}, **SETTLE) is None
        assert calls == [1] and folder.identity == IDENT
        with pytest.raises(RuntimeError, match="settled once"):
            folder.settle_identity("run.json", identity, **SETTLE)
        assert calls == [1]
    doc = json.loads((tmp_path / "run.json").read_text())
    assert doc == {**IDENT, "note": "kept", "environment": environment()}
    with _folder(tmp_path) as folder:  # a resume: the recorded document comes back, the file is not rewritten
        before = (tmp_path / "run.json").read_bytes()
        assert folder.settle_identity("run.json", dict(IDENT), record={"note": "other"}, **SETTLE)["note"] == "kept"
        assert (tmp_path / "run.json").read_bytes() == before


def test_other_settings_are_refused_and_the_folder_is_left_alone(tmp_path):
    with _folder(tmp_path) as folder:
        folder.settle_identity("run.json", IDENT, **SETTLE)
    before = (tmp_path / "run.json").read_bytes()
    with _folder(tmp_path) as folder, pytest.raises(ValueError, match=r"differs in: seed"):
        folder.settle_identity("run.json", {**IDENT, "seed": 1}, **SETTLE)
    assert folder.identity is None  # a refused folder has no identity
    with _folder(tmp_path) as folder, pytest.raises(KeyError, match="mine"):
        folder.settle_identity("run.json", {**IDENT, "seed": 1}, refused=lambda old, differ: KeyError(f"mine {differ}"),
                      **SETTLE)
    assert (tmp_path / "run.json").read_bytes() == before


def test_another_simulator_version_is_refused_another_environment_warned_about(tmp_path):
    path = tmp_path / "run.json"
    path.write_text(json.dumps({**IDENT, "environment": {**environment(), SIMULATOR: "0.0.1", "numpy": "0.0.1"}}))
    with _folder(tmp_path) as folder, pytest.raises(ValueError, match=rf"{SIMULATOR} 0.0.1 \(here: "):
        folder.settle_identity("run.json", IDENT, same_environment=(SIMULATOR,), **SETTLE)
    path.write_text(json.dumps({**IDENT, "environment": {**environment(), "numpy": "0.0.1"}}))
    with _folder(tmp_path) as folder, pytest.warns(EnvironmentMismatchWarning, match="numpy"):
        assert folder.settle_identity("run.json", IDENT, same_environment=(SIMULATOR,), **SETTLE) is not None


def test_a_damaged_identity_file_is_named(tmp_path):
    (tmp_path / "run.json").write_text('{"seed": 0')
    with _folder(tmp_path) as folder, pytest.raises(ValueError, match=r"run.json is damaged.*restore it"):
        folder.settle_identity("run.json", IDENT, **SETTLE)


def test_a_merge_hook_owns_the_document(tmp_path):
    def merge(old: dict, new: dict) -> dict | None:
        if old["kind"] != new["kind"]:
            raise ValueError("another kind")
        items = sorted(set(old["items"]) | set(new["items"]))
        return None if items == old["items"] else {**new, "items": items}

    with _folder(tmp_path) as folder:  # first write: the document as given (no environment added)
        assert folder.settle_identity("dataset.json", {"kind": "a", "items": [1]}, merge=merge, **SETTLE) is None
    assert json.loads((tmp_path / "dataset.json").read_text()) == {"kind": "a", "items": [1]}
    first = (tmp_path / "dataset.json").read_bytes()
    assert first == json.dumps({"kind": "a", "items": [1]}, indent=1, sort_keys=True).encode()
    with _folder(tmp_path) as folder:  # nothing new: the bytes stay
        kept = folder.settle_identity("dataset.json", {"kind": "a", "items": [1]}, merge=merge, **SETTLE)
        assert kept["items"] == [1]
    assert (tmp_path / "dataset.json").read_bytes() == first
    with _folder(tmp_path) as folder:
        folder.settle_identity("dataset.json", {"kind": "a", "items": [2]}, merge=merge, **SETTLE)
        assert folder.identity == {"kind": "a", "items": [1, 2]}  # what the file now holds
    assert json.loads((tmp_path / "dataset.json").read_text())["items"] == [1, 2]
    grown = (tmp_path / "dataset.json").read_bytes()
    with _folder(tmp_path) as folder, pytest.raises(ValueError, match="another kind"):
        folder.settle_identity("dataset.json", {"kind": "b", "items": [3]}, merge=merge, **SETTLE)
    assert (tmp_path / "dataset.json").read_bytes() == grown


def test_resume_of_a_state_file_refuses_or_hands_it_to_the_check(tmp_path):
    def refuse(path: Path) -> Exception:
        return FileExistsError(f"{path} holds a run")

    with _folder(tmp_path) as folder:
        assert folder.resume("last.pt", allowed=False, check=lambda p: 1 / 0, refuse=refuse) is None  # fresh
        (tmp_path / "last.pt").write_text("state")
        with pytest.raises(FileExistsError, match="last.pt holds a run"):
            folder.resume("last.pt", allowed=False, check=lambda p: p.read_text(), refuse=refuse)
        assert folder.resume("last.pt", allowed=True, check=lambda p: p.read_text(), refuse=refuse) == "state"


def test_journal_drops_a_last_line_cut_short_and_names_a_damaged_one(tmp_path):
    j = Journal(tmp_path / "log.jsonl", key=lambda r: r["id"], kind="a record with an id")
    assert j.records() == [] and j.load() == {}
    j.append({"id": 0, "x": 1})
    j.append({"id": 1, "x": 2})
    with open(j.path, "a") as fh:
        fh.write('{"id": 2, "x"')  # killed mid-write
    assert [n for n, _ in j.records()] == [1, 2]
    assert j.path.read_text().endswith("\n") and len(j.path.read_text().splitlines()) == 2
    j.append({"id": 1, "x": 3})
    assert j.load() == {0: {"id": 0, "x": 1}, 1: {"id": 1, "x": 3}}  # a later line wins
    with open(j.path, "a") as fh:
        fh.write('{"x": 4}\n{"id": 5, "x"')
    with pytest.raises(ValueError, match=r"log.jsonl, line 4, is not a record with an id"):
        j.load()
    assert j.path.read_text().endswith('{"id": 5, "x"')  # a refused journal stays as it was
    bad = Journal(tmp_path / "bad.jsonl")
    bad.path.write_text('{"id": 0}\nnot json\n')
    with pytest.raises(ValueError, match=r"bad.jsonl, line 2, is damaged"):
        bad.records()
    with pytest.raises(TypeError, match="no load"):
        bad.load()


def test_a_failed_append_names_the_file_and_what_to_do(tmp_path):
    (tmp_path / "blocker").write_text("a file, not a folder")
    j = Journal(tmp_path / "blocker" / "log.jsonl", next_step="free some space")
    with pytest.raises(OSError, match=r"cannot write .*log.jsonl.*free some space"):
        j.append({"id": 0})


def test_atomic_writes_into_the_folder(tmp_path):
    with _folder(tmp_path) as folder:
        assert folder.write_json("a.json", {"b": 1, "a": [1]}) == tmp_path / "a.json"
        with folder.atomic_write("t.txt", "w") as fh:
            fh.write("old")
        with pytest.raises(RuntimeError), folder.atomic_write("t.txt", "w") as fh:
            fh.write("half")
            raise RuntimeError("killed mid-write")
    assert (tmp_path / "a.json").read_text() == '{\n "a": [\n  1\n ],\n "b": 1\n}'
    assert (tmp_path / "t.txt").read_text() == "old"  # untouched by the failed write, no temporary left
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock", "a.json", "t.txt"]


def test_an_unlocked_folder_for_ranks_that_share_it(tmp_path):
    with _folder(tmp_path / "out"), RunFolder(tmp_path / "out", busy="x", lock=False) as rank:
        assert rank.path.is_dir()


@pytest.mark.ycb
def test_the_benchmark_computes_its_identity_once_per_run(tmp_path, ycb, monkeypatch):
    """``RunPlan.identity()`` hashes every asset and the checkpoint: a recorded run computes it once, and
    run.json, the recording and trials.json hold that one."""
    from benchmarks.grasp.__main__ import run
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.plan import RunPlan
    from sim.tasks.trials import TrialConfig

    ycb(["005_tomato_soup_can"])
    calls = []
    real = RunPlan.identity

    def counted(self):
        calls.append(1)
        return real(self)

    monkeypatch.setattr(RunPlan, "identity", counted)
    out = tmp_path / "run"
    config = BenchmarkConfig(conditions=(Condition("oracle", "antipodal"),), objects=("005_tomato_soup_can",),
                             trials_per_object=1, trial=TrialConfig(camera_height=240, camera_width=320), out=out,
                             progress=False, rerun=out / "recording.rrd")
    run(config)
    assert len(calls) == 1
    ident = {k: v for k, v in json.loads((out / "run.json").read_text()).items() if k != "environment"}
    assert json.loads((out / "trials.json").read_text())["config"] == ident

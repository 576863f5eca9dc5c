"""Completer plugins: the observation they see, how they are loaded and identified, their errors, and a plugin in a
folder outside the project run through the grasp benchmark with two worker processes."""

from __future__ import annotations

import json
import textwrap
from dataclasses import replace

import numpy as np
import pytest

from hgac.plugins import check_completion, load_plugin, parse_model_args, probe_observation

PLUGIN = '''
import numpy as np

version = "{version}"
calls = []


def make(lift="0.0"):
    """Returns the partial cloud and a copy shifted up by ``lift`` metres: deterministic, no torch."""
    shift = np.array([0.0, 0.0, float(lift)])
    calls.append(lift)

    def complete(obs):
        assert obs.partial.shape[1] == 3 and obs.rgb_crop.dtype == np.uint8 and obs.depth.ndim == 2
        return np.vstack([obs.partial, obs.partial + shift])

    return complete


def broken_factory():
    raise RuntimeError("no weights here")


def nan_completer():
    return lambda obs: np.full((10, 3), np.nan)


def buggy_factory(k="1"):
    return len(k) + "x"  # a TypeError of the factory's own, not of its arguments


not_callable = 3
'''


@pytest.fixture
def plugin_folder(tmp_path, monkeypatch):
    """A folder outside the project holding ``my_method.py``, as the working folder."""
    folder = tmp_path / "user"
    folder.mkdir()
    (folder / "my_method.py").write_text(PLUGIN.format(version="1.0"))
    monkeypatch.chdir(folder)
    monkeypatch.syspath_prepend(str(folder))
    yield folder
    import sys

    sys.modules.pop("my_method", None)


def test_the_probe_observation_is_a_consistent_view():
    """Its points project onto the depth patch at their own depth: a free-space test of a completer sees them as
    observed surface, not as free space (the probe must not make a correct completer fail)."""
    obs = probe_observation()
    assert obs.camera_position.tolist() == [0.0, -0.6, 0.03]
    proj = obs.project(obs.partial)
    assert proj.inside.all()
    measured = obs.depth[proj.rows, proj.cols]
    assert np.allclose(measured, proj.z, atol=0.01)


def test_completions_and_model_args_are_checked():
    assert check_completion([[0, 0, 1]], "x").dtype == np.float64
    with pytest.raises(ValueError, match=r"x returned an array of shape \(4,\), not \(M, 3\)"):
        check_completion(np.zeros(4), "x")
    with pytest.raises(ValueError, match=r"x returned an array of shape \(0, 3\)"):
        check_completion(np.zeros((0, 3)), "x")
    with pytest.raises(ValueError, match="x returned 1 points with NaN or inf"):
        check_completion([[0, 0, 0], [np.inf, 0, 0]], "x")
    assert parse_model_args(["k=8", "path=a=b"]) == {"k": "8", "path": "a=b"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_model_args(["k"])
    with pytest.raises(ValueError, match="given twice"):
        parse_model_args(["k=1", "k=2"])


def test_plugins_load_by_module_and_attribute_and_say_what_is_wrong(plugin_folder):
    plugin = load_plugin("my_method:make")
    assert plugin.target == "my_method:make" and plugin.version == "1.0"
    complete = plugin.make({"lift": "0.5"})
    out = complete(probe_observation())
    assert out.shape == (800, 3) and np.allclose(out[400:, 2] - out[:400, 2], 0.5)
    assert load_plugin("my_method:make", version="2.0").version == "2.0"
    with pytest.raises(ValueError, match="module 'no_such_module' does not import"):
        load_plugin("no_such_module:make")
    with pytest.raises(ValueError, match="has no attribute 'nothing'"):
        load_plugin("my_method:nothing")
    with pytest.raises(ValueError, match="is a int, not a factory"):
        load_plugin("my_method:not_callable")
    with pytest.raises(ValueError, match="no completer plugin of that name is installed"):
        load_plugin("no-such-registered-name")
    with pytest.raises(ValueError, match="factory my_method:broken_factory raised RuntimeError: no weights here"):
        load_plugin("my_method:broken_factory").make({})
    with pytest.raises(ValueError, match="does not take --model-arg size"):
        plugin.make({"size": "3"})
    with pytest.raises(ValueError, match="factory my_method:buggy_factory raised TypeError"):
        load_plugin("my_method:buggy_factory").make({"k": "2"})


def test_a_plugin_travels_to_a_worker_as_its_spec_and_a_probe_refuses_a_bad_one(plugin_folder):
    """A pool's worker gets the run's plugin pickled: it arrives loaded again from its spec, with the same target and
    version (``--model-version`` included); :func:`hgac.plugins.probe_plugin` refuses a completer that cannot
    complete the probe observation, naming the plugin."""
    import pickle

    from hgac.plugins import probe_plugin

    for version in (None, "2.0"):
        plugin = load_plugin("my_method:make", version)
        again = pickle.loads(pickle.dumps(plugin))
        assert (again.spec, again.target, again.version, again.factory) == (plugin.spec, plugin.target,
                                                                             plugin.version, plugin.factory)
    assert probe_plugin(plugin, {"lift": "0.5"}) is plugin
    with pytest.raises(ValueError, match="does not take --model-arg size"):
        probe_plugin(plugin, {"size": "3"})
    with pytest.raises(ValueError, match=r"plugin my_method:nan_completer \(on a probe observation\) returned 10 "):
        probe_plugin(load_plugin("my_method:nan_completer"), {})


def test_a_plugin_without_a_version_is_identified_by_its_source(plugin_folder):
    import sys

    (plugin_folder / "my_method.py").write_text(PLUGIN.format(version="").replace('version = ""', ""))
    first = load_plugin("my_method:make").version
    assert first.startswith("sha256:")
    sys.modules.pop("my_method")
    (plugin_folder / "my_method.py").write_text(PLUGIN.format(version="").replace('version = ""', "# edited"))
    assert load_plugin("my_method:make").version != first


def _config(out, **kw):
    from benchmarks.grasp.__main__ import GraspCommand

    return replace(GraspCommand(model="my_method:make", objects=("005_tomato_soup_can",), trials=2, out=out,
                                planner=("one-sided",), record=False, progress=False, **kw).benchmark_config())


def test_a_plugin_runs_in_two_worker_processes_and_a_changed_plugin_is_refused_on_resume(plugin_folder, ycb):
    """The same outcomes with 1 and 2 workers (the factory runs in each spawned worker), the completion scored
    against the ground truth, the plugin's identity in run.json; editing the plugin pins the folder."""
    from benchmarks.grasp.__main__ import run

    ycb(["005_tomato_soup_can"])
    one = run(_config(plugin_folder / "one", model_arg=("lift=0.01",)))
    two = run(replace(_config(plugin_folder / "two", model_arg=("lift=0.01",)), workers=2))
    trials = [json.loads((plugin_folder / name / "trials.json").read_text())["trials"] for name in ("one", "two")]
    assert trials[0] == trials[1]
    label = "my_method:make/one-sided"
    assert one["conditions"] == ["partial/one-sided", label, "oracle/one-sided"] == two["conditions"]
    for t in trials[0]:
        metrics = t["conditions"][label]["cloud_metrics"]
        assert metrics["cd_mm2"] > 0 and t["conditions"][label]["failure_mode"] != "crashed"
    ident = json.loads((plugin_folder / "one" / "run.json").read_text())
    assert ident["plugin"] == {"target": "my_method:make", "version": "1.0", "args": {"lift": "0.01"}}
    import sys

    sys.modules.pop("my_method")
    (plugin_folder / "my_method.py").write_text(PLUGIN.format(version="1.1"))
    with pytest.raises(ValueError, match="another configuration.*plugin"):
        run(_config(plugin_folder / "one", model_arg=("lift=0.01",)))
    with pytest.raises(ValueError, match="another configuration.*plugin"):  # other arguments: another method
        run(_config(plugin_folder / "two", model_arg=("lift=0.02",)))


@pytest.mark.parametrize(("model", "args", "message"), [
    ("no_such_module:make", (), "module 'no_such_module' does not import"),
    ("my_method:nothing", (), "has no attribute 'nothing'"),
    ("my_method:broken_factory", (), "raised RuntimeError: no weights here"),
    ("my_method:nan_completer", (), "on a probe observation) returned 10 points with NaN"),
    ("my_method:make", ("depth=3",), "does not take --model-arg depth"),
])
def test_a_bad_plugin_is_one_error_line_before_any_trial_and_writes_nothing(plugin_folder, capsys, ycb, model, args,
                                                                           message):
    from benchmarks.grasp.__main__ import main

    ycb(["005_tomato_soup_can"])
    out = plugin_folder / "refused"
    argv = ["--model", model, "--objects", "005_tomato_soup_can", "--trials", "1", "--out", str(out), "--no-record",
            "--no-progress"]
    assert main(argv + (["--model-arg", *args] if args else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not out.exists() or not any(out.iterdir())


def test_a_completer_that_fails_on_one_trial_crashes_that_trial_only(plugin_folder, ycb):
    """The second trial's completion has the wrong shape: that condition is ``crashed`` with the reason, the other
    conditions of the trial and the other trial are untouched; nothing falls back to the partial cloud."""
    from benchmarks.grasp.__main__ import run

    ycb(["005_tomato_soup_can"])
    (plugin_folder / "flaky.py").write_text(textwrap.dedent('''
        import numpy as np

        def make():
            calls = []

            def complete(obs):
                calls.append(1)
                return np.zeros((5, 2)) if len(calls) == 2 else obs.partial

            return complete
        '''))
    config = _config(plugin_folder / "flaky")
    config = replace(config, conditions=tuple(replace(c, source="flaky:make") if c.source == "my_method:make" else c
                                              for c in config.conditions))
    run(config)
    trials = json.loads((plugin_folder / "flaky" / "trials.json").read_text())["trials"]
    first, second = (t["conditions"]["flaky:make/one-sided"] for t in trials)
    assert first["failure_mode"] != "crashed"
    assert second["failure_mode"] == "crashed" and "shape (5, 2), not (M, 3)" in second["error"]
    assert second["success"] is False
    assert trials[1]["conditions"]["partial/one-sided"]["failure_mode"] != "crashed"


def test_hgac_evaluate_scores_a_plugin_on_a_dataset_split(plugin_folder, small_dataset):
    """A plugin that returns the observed points scores exactly as the ``partial`` baseline (duplicated points do
    not change a Chamfer distance); its identity is in metrics.json."""
    from hgac.evaluate import EvaluateConfig, evaluate

    plugin = evaluate(EvaluateConfig(data=small_dataset, model="my_method:make", model_arg=("lift=0.0",),
                                     progress=False, out=plugin_folder / "eval"))
    assert "completer plugin `my_method:make` (version `1.0`; lift=0.0)" in (plugin_folder / "eval" / "metrics.md"
                                                                            ).read_text()
    partial = evaluate(EvaluateConfig(data=small_dataset, model="partial", progress=False))
    assert plugin["model"]["plugin"] == {"target": "my_method:make", "version": "1.0", "args": {"lift": "0.0"}}
    a, b = plugin["aggregates"]["overall"]["mean"], partial["aggregates"]["overall"]["mean"]
    assert a.keys() == b.keys() and plugin["aggregates"]["overall"]["n"] == partial["aggregates"]["overall"]["n"] > 0
    assert all(a[k] == pytest.approx(b[k], rel=1e-9) for k in a), (a, b)
    with pytest.raises(ValueError, match="model_arg and model_version are for a completer plugin"):
        EvaluateConfig(data=small_dataset, model="partial", model_arg=("lift=0.0",))


def test_export_then_completions_gives_the_outcomes_of_the_same_completer_in_process(plugin_folder, ycb,
                                                                                     monkeypatch):
    """The file workflow: export the observations, complete them with the plugin's function as another environment
    would (reading only observations/), grasp on the files: the same outcomes and completion metrics, trial for
    trial, as the plugin run in-process. Missing, extra and malformed files are refused before any trial. Each run
    resolves its model once (benchmarks.grasp.plan): the plugin loaded once, the completion files read and hashed
    once."""
    from my_method import make

    import benchmarks.grasp.files
    import benchmarks.grasp.plan
    from benchmarks.grasp.__main__ import ExportCommand, GraspCommand, main, run
    from benchmarks.grasp.files import export_observations, load_observation

    ycb(["005_tomato_soup_can"])
    obs_dir = plugin_folder / "obs"
    export = ExportCommand(out=obs_dir, objects=("005_tomato_soup_can",), trials=2, progress=False).export()
    manifest = json.loads(export_observations(export).read_text())
    assert [t["id"] for t in manifest["trials"]] == ["000000", "000001"]
    files = sorted((obs_dir / "observations").glob("*.npz"))
    with np.load(files[0]) as z:  # what a method reads: no ground truth, no identity, no pose
        assert not {"complete", "object_key", "T_world_object", "class_index"} & set(z.files)
    complete = make(lift="0.01")
    (obs_dir / "completions").mkdir()
    for f in files:
        np.save(obs_dir / "completions" / f"{f.stem}.npy", complete(load_observation(f)))

    calls: dict[str, int] = {}

    def counted(module, name):
        real = getattr(module, name)

        def wrapper(*args, **kwargs):
            calls[name] = calls.get(name, 0) + 1
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, wrapper)

    counted(benchmarks.grasp.plan, "load_plugin")
    counted(benchmarks.grasp.plan, "CompletionFiles")
    counted(benchmarks.grasp.files, "completions_fingerprint")
    in_process = _config(plugin_folder / "in-process", model_arg=("lift=0.01",))
    run(in_process)
    assert calls == {"load_plugin": 1}
    # the same column name as the in-process run: each condition's planner draws from a generator seeded by its name
    from_files = GraspCommand(model="my_method:make", completions=obs_dir, objects=("005_tomato_soup_can",), trials=2,
                              out=plugin_folder / "from-files", planner=("one-sided",), record=False,
                              progress=False).benchmark_config()
    run(from_files)
    assert calls == {"load_plugin": 1, "CompletionFiles": 1, "completions_fingerprint": 1}
    a, b = (json.loads((plugin_folder / name / "trials.json").read_text())["trials"]
            for name in ("in-process", "from-files"))
    for ta, tb in zip(a, b, strict=True):
        ca, cb = ta["conditions"]["my_method:make/one-sided"], tb["conditions"]["my_method:make/one-sided"]
        assert ca["outcome"] == cb["outcome"] and ca["grasp"] == cb["grasp"]
        assert ca["cloud_metrics"] == cb["cloud_metrics"]
        assert ta["conditions"]["partial/one-sided"] == tb["conditions"]["partial/one-sided"]

    argv = ["--model", "mine", "--completions", str(obs_dir), "--objects", "005_tomato_soup_can", "--trials", "2",
            "--planner", "one-sided", "--no-record", "--no-progress", "--out", str(plugin_folder / "refused")]
    (obs_dir / "completions" / "000001.npy").unlink()
    np.save(obs_dir / "completions" / "000007.npy", np.zeros((3, 3)))
    np.save(obs_dir / "completions" / "000000.npy", np.zeros((3, 2)))
    assert main(argv) == 2
    assert not (plugin_folder / "refused").exists()


def test_bad_completion_files_are_listed(plugin_folder, ycb, capsys):
    from benchmarks.grasp.__main__ import ExportCommand, main
    from benchmarks.grasp.files import export_observations

    ycb(["005_tomato_soup_can"])
    obs_dir = plugin_folder / "obs"
    export_observations(ExportCommand(out=obs_dir, objects=("005_tomato_soup_can",), trials=2, progress=False).export())
    (obs_dir / "completions").mkdir()
    np.save(obs_dir / "completions" / "000000.npy", np.full((4, 3), np.nan))
    np.save(obs_dir / "completions" / "000009.npy", np.zeros((4, 3)))
    argv = ["--model", "mine", "--completions", str(obs_dir), "--objects", "005_tomato_soup_can", "--trials", "2",
            "--no-record", "--no-progress", "--out", str(plugin_folder / "refused")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing 1: 000001.npy" in err and "not from this export 1: 000009.npy" in err
    assert "malformed 1: 000000.npy returned 4 points with NaN or inf" in err
    assert main([*argv[:4], "--seed", "1", *argv[4:]]) == 2  # exported with seed 0
    assert "other trial settings (differs in: seed)" in capsys.readouterr().err


PLANNER = '''
from sim.planning import make_planner


def make(gripper, **overrides):
    """The one-sided planner under another name, with fewer seeds (a planner of one's own)."""
    planner = make_planner("one-sided", gripper=gripper, **overrides)
    planner.name = "few-seeds"
    return planner


def broken(gripper, **overrides):
    return object()
'''


def test_planner_plugins_and_their_errors(plugin_folder):
    from sim.physics.gripper import GripperConfig
    from sim.planning import is_planner_name, make_planner, register_planner

    (plugin_folder / "my_planner.py").write_text(PLANNER)
    planner = make_planner("my_planner:make", gripper=GripperConfig(max_opening=0.1), pregrasp_distance=0.05)
    assert planner.name == "few-seeds" and planner.gripper.max_opening == 0.1
    with pytest.raises(ValueError, match="returned object, which has no plan"):
        make_planner("my_planner:broken")
    with pytest.raises(ValueError, match="module 'nowhere' does not import"):
        make_planner("nowhere:make")
    with pytest.raises(ValueError, match="unknown planner 'nothing'"):
        make_planner("nothing")
    register_planner("in-process", lambda gripper, **kw: make_planner("antipodal", gripper=gripper, **kw))
    assert is_planner_name("in-process") and make_planner("in-process").name == "antipodal"
    with pytest.raises(ValueError, match="built-in planner"):
        register_planner("antipodal", lambda gripper: None)


def test_a_gripper_file_is_validated_and_changes_the_run(plugin_folder, capsys):
    from benchmarks.grasp.__main__ import GraspCommand, gripper_from_file, main

    good = plugin_folder / "wide.json"
    good.write_text(json.dumps({"max_opening": 0.1, "palm_size": [0.2, 0.06, 0.04]}))
    assert gripper_from_file(good).max_opening == 0.1
    config = GraspCommand(model="partial", gripper=good, objects=("005_tomato_soup_can",), trials=1).benchmark_config()
    default = GraspCommand(model="partial", objects=("005_tomato_soup_can",), trials=1).benchmark_config()
    assert config.trial.gripper.max_opening == 0.1 and config.trial != default.trial  # part of the identity
    bad = plugin_folder / "bad.json"
    bad.write_text(json.dumps({"max_openning": 0.1}))
    with pytest.raises(ValueError, match="unknown gripper field.*max_openning"):
        gripper_from_file(bad)
    bad.write_text(json.dumps({"max_opening": 2.0}))
    with pytest.raises(ValueError, match=r"bad.json: max_opening must be in \[0.01, 0.3\]"):
        gripper_from_file(bad)
    assert main(["--model", "partial", "--gripper", str(bad), "--out", str(plugin_folder / "r")]) == 2
    assert "max_opening must be" in capsys.readouterr().err
    assert not (plugin_folder / "r").exists()


def test_a_planner_plugin_runs_in_the_benchmark_with_two_workers(plugin_folder, ycb):
    from benchmarks.grasp.__main__ import GraspCommand, run

    ycb(["005_tomato_soup_can"])
    (plugin_folder / "my_planner.py").write_text(PLANNER)
    config = GraspCommand(model="partial", planner=("my_planner:make",), objects=("005_tomato_soup_can",), trials=2,
                          workers=2, out=plugin_folder / "planner", record=False, progress=False).benchmark_config()
    summary = run(config)
    assert summary["conditions"] == ["partial/my_planner:make", "oracle/my_planner:make"]
    trials = json.loads((plugin_folder / "planner" / "trials.json").read_text())["trials"]
    assert all(t["conditions"]["oracle/my_planner:make"]["planner"] == "few-seeds" for t in trials)


def test_the_plugin_of_the_user_guide_loads_and_completes(tmp_path, monkeypatch):
    """docs/plugins.md's example, written to a folder outside the project, through the same door as any plugin."""
    import re
    import sys
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "plugins.md").read_text()
    code = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    (tmp_path / "my_method.py").write_text(code)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("my_method", None)
    try:
        plugin = load_plugin("my_method:make")
        assert plugin.version == "0.1"
        obs = probe_observation()
        out = check_completion(plugin.make({"keep_observed": "true"})(obs), "the guide's plugin")
        assert out.shape == (2 * len(obs.partial), 3)
        centre = obs.partial[:, :2].mean(axis=0)
        assert np.allclose(out[len(obs.partial):, :2] + obs.partial[:, :2], 2 * centre)
    finally:
        sys.modules.pop("my_method", None)

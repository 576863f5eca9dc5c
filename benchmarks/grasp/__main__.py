"""``python -m benchmarks.grasp``: does completing the partial cloud make grasps succeed more often?

    python -m benchmarks.grasp --model hgacnet [--protocol default|full|clean] [--objects KEY ...] [--trials N]
        [--seed S] [--planner antipodal|one-sided|completion-aware ...] [--checkpoint PATH]
        [--model-arg KEY=VALUE ...] [--model-version V] [--out DIR] [--workers W] [--threads T]
        [--device cpu|cuda|cuda:N]
        [--rerun PATH | --no-rerun] [--backend local|ray [--address ADDR]]
    python -m benchmarks.grasp replay OUT --trial OBJECT:INDEX [--rrd PATH | --spawn]
    python -m benchmarks.grasp replay OUT --round INDEX [--rrd PATH | --spawn]   (a --scene packed|pile run)
    python -m benchmarks.grasp export --out OBS [--protocol P] [--objects KEY ...] [--trials N] [--seed S]
    python -m benchmarks.grasp --model NAME --completions OBS ...   (completions computed elsewhere)

Each trial settles one YCB object in a seeded random pose and observes it once with the simulated RGB-D camera.
On that *same* observation, every cloud source (the partial cloud, the ``--model`` completion of it and the
ground-truth complete cloud, the oracle) is planned with every ``--planner`` (both by default: six conditions).
Each grasp is executed in MuJoCo from the same physics state (approach, close, lift 15 cm, hold, shake;
``sim.tasks.execution``). ``--model`` is a shipped completer (hgacnet, hgacnet-no-image, xmfnet), any
model config name with ``--checkpoint``, a completer plugin (``MODULE:ATTR`` or a registered name, with
``--model-arg KEY=VALUE``; docs/plugins.md), or ``partial`` / ``oracle`` alone.

Outputs in ``--out``: ``summary.md`` (the table printed at the end), ``summary.json``,
``trials.json`` / ``trials.csv`` (every trial), ``timings.csv``, ``headline.png``, ``success_per_object.png``,
``completion_vs_success.png`` and ``recording.rrd`` (open with ``rerun OUT/recording*.rrd``).
An interrupted run resumes in the same ``--out``; the same seed gives the same ``trials.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from benchmarks.grasp.clutter import ClutterBenchmark, replay_round
from benchmarks.grasp.clutter import main as clutter_main
from benchmarks.grasp.config import BenchmarkConfig, Condition
from benchmarks.grasp.files import Export, export_observations, manifest_trials
from benchmarks.grasp.plan import RunPlan, plan_run
from benchmarks.grasp.report import markdown, write_outputs
from benchmarks.grasp.runner import TrialJournal, TrialRunner, open_run, run_trials_in
from hgac.plugins import parse_model_args
from sim.assets import load_catalog, require_installed
from sim.physics.clutter import SCENE_KINDS
from sim.physics.gripper import GripperConfig
from sim.planning import is_planner_name
from sim.sensors.instances import VIEWS
from sim.tasks.clutter import ClutterConfig
from sim.tasks.protocols import PROTOCOLS, protocol_settings
from sim.tasks.trials import trial_config_from_dict, trial_occluders
from tooling.cli import (
    CLI_ERRORS,
    EXIT_RUNTIME,
    interrupt_exit_code,
    option,
    parsed_fields,
    raise_on_sigterm,
    report_error,
)
from tooling.cli import build_parser as build_config_parser
from tooling.files import read_json
from tooling.pool import BACKEND_FLAGS, BackendConfig


def conditions_for(model: str, planners: str | tuple[str, ...] | list[str]) -> tuple[Condition, ...]:
    """partial, ``model`` and oracle under each planner, planner by planner (every one on the same trials)."""
    sources = dict.fromkeys(["partial", model, "oracle"])
    planners = (planners,) if isinstance(planners, str) else tuple(dict.fromkeys(planners))
    return tuple(Condition(s, planner) for planner in planners for s in sources)


@dataclass(frozen=True)
class GraspCommand:
    """The command line of a benchmark run: a protocol by name and what to change in it (see
    :meth:`benchmark_config` for the :class:`BenchmarkConfig` it stands for)."""

    model: str = option("hgacnet", "completion model: a shipped one (hgacnet, hgacnet-no-image, xmfnet), a model "
                        "config name with --checkpoint, a completer plugin (MODULE:ATTR, or a name registered in the "
                        "hgac.completers entry points: docs/plugins.md), or partial / oracle alone")
    model_arg: tuple[str, ...] = option((), "KEY=VALUE pairs passed to a completer plugin's factory")
    model_version: str | None = option(None, "a completer plugin's version, recorded in the run's identity (default: "
                                       "its version attribute, else the SHA-256 of its module's source)")
    protocol: str = option("default", "full: 21 objects x 20 trials with occluders and depth noise; default: the "
                           "same settings, 2 trials per object (minutes); clean: 6 objects x 4 trials, clean views",
                           choices=PROTOCOLS)
    objects: tuple[str, ...] | None = option(None, "catalog keys (default: the protocol's)")
    trials: int | None = option(None, "trials per object (default: the protocol's)")
    seed: int = option(0, "seed of every trial: the same seed gives the same trials.json")
    planner: tuple[str, ...] = option(("antipodal", "one-sided"), "grasp planner(s): every cloud source runs with "
                                      "each on the same trials, so the headline can set the completion against the "
                                      "best partial-only pipeline (--planner antipodal for one); antipodal, "
                                      "one-sided, completion-aware, or a planner of your own (MODULE:ATTR or a name "
                                      "registered in the hgac.planners entry points: docs/plugins.md)")
    gripper: Path | None = option(None, "a JSON file of GripperConfig fields (metres, newtons) replacing the "
                                  "default gripper's; recorded in the run's identity")
    checkpoint: str | None = option(None, "checkpoint of --model (default: the shipped one)")
    completions_per_trial: int = option(1, "K: completions of each trial's view (the model on K variants of the "
                                        "partial cloud, or a plugin with K seeds), batched; the completion-aware "
                                        "planner scores each grasp by the fraction of them it stays valid under")
    completions: Path | None = option(None, "an export folder (`python -m benchmarks.grasp export`) holding a "
                                      "completion per trial in completions/<id>.npy, computed elsewhere; --model "
                                      "NAME names its column")
    out: Path | None = option(None, "output folder (default: runs/grasp/MODEL-PROTOCOL)")
    workers: int = option(1, "processes (one core each)")
    threads: int | None = option(None, "threads per worker running a trial's cloud sources side by side (default: "
                                 "the cores each worker has, cpu_count // workers; 1 on Ray); never changes a "
                                 "result")
    device: str = option("cpu", "where the completion model runs: cpu | cuda | cuda:N")
    rerun: Path | None = option(None, "recording path (default: OUT/recording.rrd)")
    record: bool = option(True, "write the Rerun recording")
    progress: bool = option(True, "show a progress bar")
    backend: BackendConfig = field(default_factory=BackendConfig)
    scene: str = option("single", "single: one object per trial (the protocols above); packed / pile: clutter "
                        "removal in rounds of --scene-objects objects (benchmarks.grasp.clutter, docs/benchmark.md)",
                        choices=("single", *SCENE_KINDS))
    scene_objects: int = option(5, "objects per clutter scene, drawn from --objects (default: the 21)")
    rounds: int = option(10, "clutter rounds (each a seeded scene every condition clears from the same start)")
    view: str = option("side", "clutter view: side (GIGA's one side view) or vgn (VGN's six views on a circle, each "
                       "object's cloud the union of its points in them)", choices=VIEWS)

    def __post_init__(self) -> None:
        if self.trials is not None and self.trials < 1:
            raise ValueError(f"--trials must be >= 1, got {self.trials}")
        unknown = [p for p in self.planner if not is_planner_name(p)]
        if unknown:
            raise ValueError(f"unknown planner {', '.join(unknown)}: antipodal, one-sided, completion-aware, "
                             "MODULE:ATTR or a name registered in the hgac.planners entry points")

    def clutter_config(self) -> ClutterBenchmark:
        """The clutter run (``--scene packed|pile``) this command stands for. ``KeyError`` for an unknown key; a
        ``ValueError`` for a flag of the single-object benchmark that clutter rounds do not have yet."""
        unsupported = [flag for flag, given in (
            ("--trials", self.trials is not None),
            ("--completions", self.completions is not None),
            ("--completions-per-trial", self.completions_per_trial != 1),
            ("--threads", self.threads is not None),
            ("--backend", self.backend != BackendConfig())) if given]
        if unsupported:
            raise ValueError(f"{', '.join(unsupported)}: not available with --scene {self.scene} (clutter rounds run "
                             "in local processes, --workers, one completion per object)")
        pool = tuple(e.key for e in load_catalog().resolve(self.objects)) if self.objects else ()
        extra = {"gripper": gripper_from_file(self.gripper)} if self.gripper is not None else {}
        task = ClutterConfig(scene=self.scene, n_objects=self.scene_objects, pool=pool, seed=self.seed,
                             view=self.view, **extra)
        out = self.out or Path("runs/grasp") / f"{self.model}-{self.scene}"
        return ClutterBenchmark(task=task, conditions=conditions_for(self.model, self.planner), rounds=self.rounds,
                                out=out,
                                checkpoint=self.checkpoint, device=self.device,
                                model_args=tuple(parse_model_args(self.model_arg).items()),
                                model_version=self.model_version, progress=self.progress, workers=self.workers,
                                rerun=(self.rerun or out / "recording.rrd") if self.record else None)

    def benchmark_config(self) -> BenchmarkConfig:
        """The run this command stands for: the protocol's objects, trials and trial settings, with the
        command's changes. ``KeyError`` for an unknown ``--objects`` key."""
        if self.view != "side":
            raise ValueError(f"--view {self.view} is a clutter view: add --scene packed or --scene pile")
        proto = protocol_settings(self.protocol)
        objects = (tuple(e.key for e in load_catalog().resolve(self.objects)) if self.objects
                   else tuple(proto["objects"]))
        out = self.out or Path("runs/grasp") / f"{self.model}-{self.protocol}"
        trial = replace(proto["trial"], seed=self.seed)
        if self.gripper is not None:
            trial = replace(trial, gripper=gripper_from_file(self.gripper))
        return BenchmarkConfig(conditions=conditions_for(self.model, self.planner), objects=objects,
                               trials_per_object=self.trials if self.trials is not None else proto["trials_per_object"],
                               trial=trial, checkpoint=self.checkpoint, out=out,
                               workers=self.workers, device=self.device,
                               rerun=(self.rerun or out / "recording.rrd") if self.record else None,
                               progress=self.progress, backend=self.backend, threads=self.threads,
                               model_args=tuple(parse_model_args(self.model_arg).items()),
                               model_version=self.model_version, completions=self.completions,
                               completions_per_trial=self.completions_per_trial)


def gripper_from_file(path: Path) -> GripperConfig:
    """The :class:`GripperConfig` of a JSON file of its fields (the others keep their defaults); unknown fields
    and impossible values are one ``ValueError`` naming the file."""
    doc = read_json(path, fix="it holds GripperConfig fields, e.g. {\"max_opening\": 0.1}")
    known = {f.name for f in fields(GripperConfig)}
    if unknown := sorted(set(doc) - known):
        raise ValueError(f"{path}: unknown gripper field(s) {', '.join(unknown)}; GripperConfig has "
                         f"{', '.join(sorted(known))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()}
    try:
        return GripperConfig(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class ExportCommand:
    """``python -m benchmarks.grasp export``: write every trial's observation (no ground truth) for a method that
    runs elsewhere; its completions then go in OUT/completions/<id>.npy (benchmarks/grasp/files.py)."""

    out: Path = option(None, "folder to write observations/ and manifest.json into", required=True)
    protocol: str = option("default", "the protocol whose trials to export", choices=PROTOCOLS)
    objects: tuple[str, ...] | None = option(None, "catalog keys (default: the protocol's)")
    trials: int | None = option(None, "trials per object (default: the protocol's)")
    seed: int = option(0, "seed of every trial (the run that reads the completions must use the same)")
    progress: bool = option(True, "show a progress bar")

    def export(self) -> Export:
        run = GraspCommand(model="partial", protocol=self.protocol, objects=self.objects, trials=self.trials,
                           seed=self.seed).benchmark_config()
        return Export(run.objects, run.trials_per_object, run.trial, self.out, self.progress)


@dataclass(frozen=True)
class ReplayCommand:
    """``python -m benchmarks.grasp replay``: re-simulate one trial (or, in a ``--scene packed|pile`` folder, one
    round) of a results folder and check its outcome."""

    out: Path = option(None, "results folder of a benchmark run", positional=True)
    trial: str | None = option(None, "OBJECT:INDEX, e.g. 025_mug:3 (single-object runs)")
    round: int | None = option(None, "INDEX of a clutter round (--scene packed|pile runs)")
    rrd: Path | None = option(None, "write the replay's recording here")
    spawn: bool = option(False, "log to a live Rerun viewer")


CLI_ALIASES = {"planner": ("--planners",), **BACKEND_FLAGS}


def build_parser() -> argparse.ArgumentParser:
    p = build_config_parser(GraspCommand, "python -m benchmarks.grasp", __doc__, aliases=CLI_ALIASES)
    p.add_argument("--no-rerun", dest="record", action="store_false", help="the same as --no-record")
    return p


def config_from_args(a: argparse.Namespace) -> BenchmarkConfig:
    """The run of a parsed command line (:func:`build_parser`)."""
    return GraspCommand(**parsed_fields(GraspCommand, a)).benchmark_config()


def run(config: BenchmarkConfig) -> dict:
    """Run (or resume) a benchmark and write its outputs; returns the summary."""
    plan = plan_run(config)  # bad input refused before run.json; the model resolved once, for every step below
    order = {t: n for n, t in enumerate(plan.trials)}
    # the lock first: a run refused by it writes nothing (no run.json, no recording part) in the folder; then the
    # identity (it hashes every asset and the checkpoint), computed once and read by the recording and the summary,
    # refuses another configuration before a recording is started
    with open_run(plan) as folder:
        with open_recorder(config, folder.identity) as recorder:
            def on_trial(record, trace):
                if recorder is not None:
                    recorder.log_trial(record, trace, order[(record["object"], record["trial"])])

            records = run_trials_in(folder, plan, on_trial=on_trial, record_motion=recorder is not None)
        return write_summary(config, records, folder.identity)  # still the folder's one writer


def open_recorder(config: BenchmarkConfig, identity: dict) -> AbstractContextManager:
    """The run's :class:`~benchmarks.grasp.recording.TrialRecorder` (closed by ``with``; quietly when the run
    fails, so its own error is the one reported), or a ``with`` of None without ``--rerun``."""
    if config.rerun is None:
        return nullcontext()
    from benchmarks.grasp.recording import TrialRecorder

    recorder = TrialRecorder(config.rerun, identity, config.trial.gripper)
    for part in recorder.repaired:
        print(f"note: {part} was cut short by an earlier run; rewritten as a valid file up to the cut", file=sys.stderr)
    return recorder


def write_summary(config: BenchmarkConfig, records: list[dict], identity: dict | None = None) -> dict:
    """:func:`write_outputs`, whose failure says that the trials are safe in the journal and how to get the summary
    back (a ``RuntimeError``: exit code 1)."""
    try:
        return write_outputs(config, records, identity)
    except Exception as exc:
        raise RuntimeError(
            f"all {len(records)} trials finished and are kept in {config.out / 'trials.jsonl'}, but writing the "
            f"summary failed ({type(exc).__name__}: {exc}); once the cause is fixed, the same command runs no "
            "trial again and rewrites the summary") from exc


def load_run_config(out: Path) -> BenchmarkConfig:
    """The configuration a results folder was written with (from its ``run.json``)."""
    path = Path(out) / "run.json"
    if not path.is_file():
        raise ValueError(f"{out} is not a grasp benchmark output folder (no run.json)")
    ident = json.loads(path.read_text())
    if "trial" not in ident and "task" in ident:
        raise ValueError(f"{out} holds clutter rounds (--scene packed|pile): replay one with --round INDEX")
    plugin = ident.get("plugin") or {}
    return BenchmarkConfig(conditions=tuple(Condition.parse(c) for c in ident["conditions"]), objects=(),
                           trials_per_object=1, trial=trial_config_from_dict(ident["trial"]),
                           checkpoint=ident.get("checkpoint"), out=Path(out), device=ident.get("device", "cpu"),
                           rerun=None, progress=False, model_args=tuple(plugin.get("args", {}).items()))


def replay(out: Path, trial_id: str, rrd: Path | None = None, spawn: bool = False) -> tuple[dict, dict]:
    """Re-simulate one trial of a results folder from its seed; returns (replayed, recorded) records.

    ``trial_id`` is ``OBJECT:INDEX`` (e.g. ``025_mug:3``). The replay is logged to ``rrd`` or a
    spawned viewer when asked.
    """
    key, sep, index = trial_id.rpartition(":")
    if not sep or not index.isdigit():
        raise ValueError(f"--trial is OBJECT:INDEX, e.g. 025_mug:3; got {trial_id!r}")
    config = load_run_config(out)
    recorded_sha = json.loads((Path(out) / "run.json").read_text()).get("checkpoint_sha256")
    plan = RunPlan.of(config)
    identity = plan.identity()
    if recorded_sha is not None and identity.get("checkpoint_sha256") != recorded_sha:
        raise ValueError(f"the checkpoint of {out} has changed since the run (SHA-256 differs): a replay "
                         "would not reproduce it")
    recorded = TrialJournal(Path(out) / "trials.jsonl").load().get((key, int(index)))
    if recorded is None:
        raise ValueError(f"{out} has no finished trial {key}:{index}")
    if recorded.get("status") != "ok":
        raise ValueError(f"trial {key}:{index} of {out} crashed in its setup ({recorded.get('error')}): "
                         "nothing to replay")
    runner = TrialRunner(plan)
    try:
        record, trace = runner.run(key, int(index), record_motion=rrd is not None or spawn)
    finally:
        runner.close()
    if rrd is not None or spawn:
        from benchmarks.grasp.recording import TrialRecorder

        recorder = TrialRecorder(rrd, identity, config.trial.gripper, spawn=spawn)
        recorder.log_trial(record, trace, 0)
        recorder.close()
    return record, recorded


def outcomes(record: dict) -> dict[str, tuple]:
    """The parts of a record a replay must reproduce exactly: per condition, success, mode, grasp and lift."""
    out = {}
    for label, c in record.get("conditions", {}).items():
        o = c.get("outcome", {})
        out[label] = (c.get("success"), c.get("failure_mode"), json.dumps(c.get("grasp"), sort_keys=True),
                      o.get("lift"), o.get("steps"))
    return out


def _replay_round(a: ReplayCommand) -> int:
    """``replay OUT --round INDEX``: re-simulate a clutter round; 0 when every condition's steps (objects, grasps,
    outcomes) are those recorded."""
    try:
        new, old = replay_round(a.out, a.round, a.rrd, a.spawn)
    except CLI_ERRORS as exc:
        return report_error(exc)
    for label, c in new["conditions"].items():
        was = old["conditions"].get(label, {})
        print(f"{label}: {c['successes']}/{c['attempts']} grasps, {c['removed']}/{c['objects']} removed, ends "
              f"{c['end']} (recorded: {was.get('successes')}/{was.get('attempts')}, {was.get('removed')}/"
              f"{was.get('objects')}, {was.get('end')})")
    same = new["conditions"] == old["conditions"]
    print("replay matches the recorded round" if same else "REPLAY DIFFERS from the recorded round")
    return 0 if same else EXIT_RUNTIME


def main(argv=None) -> int:

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "export":
        p = build_config_parser(ExportCommand, "python -m benchmarks.grasp export", ExportCommand.__doc__)
        a = ExportCommand(**parsed_fields(ExportCommand, p.parse_args(argv[1:])))
        try:
            export = a.export()
            require_installed(sorted({*export.objects, *(k for key in export.objects
                                                         for k in trial_occluders(export.trial, key))}))
            manifest = export_observations(export)
        except KeyError as exc:
            p.error(exc.args[0])
        except CLI_ERRORS as exc:
            return report_error(exc)
        except KeyboardInterrupt as exc:
            print(f"interrupted: the observations written are kept in {a.out}; the same command goes on",
                  file=sys.stderr)
            return interrupt_exit_code(exc)
        print(f"wrote {manifest.parent / 'observations'} ({len(manifest_trials(manifest.parent))} trials) and "
              f"{manifest}; put one completion per observation in {manifest.parent / 'completions'}/<id>.npy")
        return 0
    if argv and argv[0] == "replay":
        p = build_config_parser(ReplayCommand, "python -m benchmarks.grasp replay", ReplayCommand.__doc__)
        a = ReplayCommand(**parsed_fields(ReplayCommand, p.parse_args(argv[1:])))
        if (a.trial is None) == (a.round is None):
            p.error("name one trial (--trial OBJECT:INDEX) or one clutter round (--round INDEX)")
        if a.round is not None:
            return _replay_round(a)
        try:
            new, old = replay(a.out, a.trial, a.rrd, a.spawn)
        except CLI_ERRORS as exc:
            return report_error(exc)
        same = outcomes(new) == outcomes(old)
        for label, c in new["conditions"].items():
            print(f"{label}: {c['failure_mode']} (recorded: {old['conditions'][label]['failure_mode']})")
        print("replay matches the recorded outcome" if same else "REPLAY DIFFERS from the recorded outcome")
        return 0 if same else EXIT_RUNTIME
    p = build_parser()
    a = p.parse_args(argv)
    if a.scene != "single":  # clutter removal in rounds: its own runner and outputs
        try:
            clutter = GraspCommand(**parsed_fields(GraspCommand, a)).clutter_config()
        except KeyError as exc:
            p.error(exc.args[0])
        except CLI_ERRORS as exc:
            return report_error(exc)
        return clutter_main(clutter)
    try:
        config = config_from_args(a)
    except KeyError as exc:  # an unknown --objects key: the catalog's message lists the known ones
        p.error(exc.args[0])
    except CLI_ERRORS as exc:  # e.g. --threads 0, --address without --backend ray
        return report_error(exc)
    try:
        with raise_on_sigterm():
            summary = run(config)
    except CLI_ERRORS as exc:  # a refused resume, a read-only or full --out, a damaged asset
        return report_error(exc)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (raise_on_sigterm)
        print(f"interrupted: the finished trials are kept in {config.out}; run the same command again to go on",
              file=sys.stderr)
        return interrupt_exit_code(exc)
    print(markdown(summary))
    recording = ""
    if config.rerun is not None:  # a resumed run adds recording.1.rrd, ...: the parts open together
        parts = [config.rerun, *sorted(config.rerun.parent.glob(f"{config.rerun.stem}.[0-9]*{config.rerun.suffix}"))]
        recording = (f"; recording {config.rerun}" if len(parts) == 1 else
                     f"; recording in {len(parts)} parts (open together: rerun "
                     f"{config.rerun.parent / config.rerun.stem}*{config.rerun.suffix})")
    print(f"outputs in {config.out}{recording}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

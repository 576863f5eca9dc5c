"""``python -m benchmarks.grasp --scene packed|pile``: the grasp benchmark in clutter, clutter removal in rounds.

Each round is one seeded scene of ``--scene-objects`` objects (:mod:`sim.physics.clutter`) that every condition
(cloud source x planner) clears from the same saved start (:mod:`sim.tasks.clutter`). Outputs in ``--out``:

* ``rounds.jsonl`` (the journal: one line per finished round, every condition's record; a killed run resumes from
  it), ``run.json`` (what the results depend on: a resume with other settings is refused);
* ``rounds.json`` (every round, sorted, without timings: the same seed gives the same bytes);
* ``summary.json`` / ``summary.md``: per condition the grasp success rate (GSR = successes / attempts), the
  declutter rate (DR = objects removed / objects), VGN's lenient GSR beside ours, and for every pair of conditions
  the paired difference in GSR and DR with a bootstrap 95% interval over rounds (each replicate resamples rounds,
  the same ones for both conditions, and takes the ratio of sums); the attempts' outcomes (failure modes) and the
  median round time per condition and in all.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks.grasp.config import Condition
from benchmarks.grasp.sources import make_source
from benchmarks.grasp.stats import N_BOOTSTRAP, bootstrap_indices
from hgac.models.pretrained import model_checkpoint
from hgac.models.registry import shipped_model
from hgac.plugins import is_plugin_name, load_plugin
from sim.assets import asset_fingerprint, require_installed
from sim.physics.scene import SimulationError
from sim.planning import make_planner
from sim.sensors.render import one_rasteriser_thread_per_worker
from sim.tasks.clutter import ClutterConfig, ClutterTask, clutter_config_from_dict
from tooling.cli import CLI_ERRORS, interrupt_exit_code, raise_on_sigterm, report_error
from tooling.files import config_to_dict, read_json, sha256_file
from tooling.pool import local_map_unordered
from tooling.runfolder import Journal, RunFolder

TIMING_KEYS = ("seconds", "wall_s")
"""Keys of a round record that differ between identical runs (left out of ``rounds.json``)."""


@dataclass(frozen=True)
class ClutterBenchmark:
    """A clutter run: the rounds' settings (:class:`ClutterConfig`), the conditions and the rounds."""

    task: ClutterConfig
    conditions: tuple[Condition, ...]
    rounds: int = 10
    out: Path = Path("runs/grasp/clutter")
    checkpoint: str | None = None
    device: str = "cpu"
    model_args: tuple[tuple[str, str], ...] = ()
    model_version: str | None = None
    progress: bool = True
    workers: int = 1
    """Processes running rounds side by side (never changes a result)."""
    rerun: Path | None = None
    """Where to write the Rerun recording of every round (None: no recording)."""

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise ValueError(f"--rounds must be >= 1, got {self.rounds}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")

    @property
    def model(self) -> str | None:
        models = [c.source for c in self.conditions if c.source not in ("partial", "oracle")]
        return models[0] if models else None

    def identity(self) -> dict:
        """What determines the results (JSON-ready); ``rounds`` may grow on resume."""
        task = config_to_dict(self.task)
        if task.get("view") == "side":  # runs made before VGN's view existed keep their identity
            del task["view"]
        out = {"task": task, "conditions": [c.label for c in self.conditions], "device": self.device}
        if self.checkpoint is not None:
            out["checkpoint"] = self.checkpoint
        out["assets_sha256"] = {k: asset_fingerprint(k) for k in sorted(self.task.objects)}
        model = self.model
        if model is not None and is_plugin_name(model) and shipped_model(model) is None:
            out["plugin"] = load_plugin(model, self.model_version).identity(dict(self.model_args))
        elif model is not None:
            out["checkpoint_sha256"] = sha256_file(model_checkpoint(model, self.checkpoint, verify=False))
        return out


def _cloud_of(source) -> Callable:
    def cloud_of(setup):
        s = source(setup)
        return s.cloud, s.viewpoint
    return cloud_of


class RoundRunner:
    """Runs rounds of one clutter run in one process: the task (scene, renderer), the cloud sources and the
    planners are built once. What a round gives never depends on the process it runs in (seeded by its index;
    torch on one thread everywhere, as the single-object :class:`~benchmarks.grasp.runner.TrialRunner`)."""

    def __init__(self, config: ClutterBenchmark):
        self.config = config
        sources = dict.fromkeys(c.source for c in config.conditions)
        model = config.model
        if model is not None and not (is_plugin_name(model) and shipped_model(model) is None):
            import torch

            torch.set_num_threads(1)  # CPU reductions may round differently with another thread count
        self.sources = {s: make_source(s, config.checkpoint, config.device, config.model_args, config.model_version,
                                       config.task.seed) for s in sources}
        self.planners = {p: make_planner(p, gripper=config.task.gripper)
                         for p in dict.fromkeys(c.planner for c in config.conditions)}
        self.task = ClutterTask(config.task)

    def close(self) -> None:
        self.task.close()

    def run(self, r: int, record_trace: bool = False) -> tuple[dict, dict | None]:
        """Round ``r``: its record (JSON-ready) and, with ``record_trace``, what a recording of it needs (per
        condition label, its steps' :class:`StepTrace`)."""
        config, task = self.config, self.task
        t0 = time.perf_counter()
        start = task.initialize_episode(r)
        record = {"round": r, "scene": config.task.scene, "objects": list(start.objects),
                  "present": list(start.present), "object_draws": start.object_draws,
                  "poses": start.poses.tolist(), "conditions": {}}
        trace: dict | None = {} if record_trace else None
        for cond in config.conditions:
            steps: list[StepTrace] = []
            callback = None
            if trace is not None:
                trace[cond.label] = steps
                callback = _StepLog(task, steps)
            try:
                rec = task.run_round(cond.label, _cloud_of(self.sources[cond.source]), self.planners[cond.planner],
                                     callback=callback)
            except SimulationError as exc:
                rec = {"condition": cond.label, "steps": [], "attempts": 0, "successes": 0,
                       "lenient_successes": 0, "removed": 0, "objects": len(start.present),
                       "end": "physics_unstable", "error": str(exc)}
            record["conditions"][cond.label] = rec
        record["wall_s"] = time.perf_counter() - t0
        return record, trace


@dataclass
class StepTrace:
    """What a recording shows of one step of a round (kept out of the results): the view at half resolution, the
    objects' poses, every seen object's cloud of the condition's source and the grasp executed."""

    step: int
    rgb: np.ndarray
    """(H/2, W/2, 3) uint8."""
    depth: np.ndarray
    """(h/2, w/2) float32 metres (0: no reading)."""
    segmentation: np.ndarray
    """(h/2, w/2) uint8: the instance labels of :class:`~sim.sensors.instances.InstanceRenderer`."""
    K: np.ndarray
    """(3, 3) intrinsics of the half-resolution depth image."""
    T_world_camera: np.ndarray
    poses: np.ndarray
    """(N, 7) every object's position and quaternion wxyz (world), as the step starts."""
    present: tuple[int, ...]
    clouds: dict[int, np.ndarray]
    """Per seen object index, its cloud (M, 3) world metres, float32."""
    object_index: int | None
    grasp: dict | None
    """The grasp executed (:meth:`Grasp.to_dict`); None where no grasp was found."""


class _StepLog:
    """``run_round``'s callback: the step's frame, poses, clouds and grasp into ``steps``."""

    def __init__(self, task: ClutterTask, steps: list[StepTrace]):
        self.task, self.steps = task, steps

    def __call__(self, step, setups, clouds, object_index, grasp) -> None:
        frame, scene = self.task.frame, self.task.scene
        k = 2  # half resolution keeps the recording small; the clouds carry the detail
        K = frame.K_depth.copy()
        K[:2, :2] /= k
        K[:2, 2] = K[:2, 2] / k + 0.5 * (1 - 1 / k)
        self.steps.append(StepTrace(
            step, np.ascontiguousarray(frame.rgb[::k, ::k]), np.ascontiguousarray(frame.depth[::k, ::k]),
            np.clip(frame.instances[::k, ::k], 0, 255).astype(np.uint8), K, frame.T_world_camera.copy(),
            scene.object_poses(), tuple(scene.present()),
            {i: np.asarray(c, dtype=np.float32) for (i, _), (c, _) in zip(setups, clouds, strict=True)},
            None if grasp is None else int(object_index), None if grasp is None else grasp.to_dict()))


_RUNNER: RoundRunner | None = None


def _init_worker(config: ClutterBenchmark) -> None:
    global _RUNNER
    one_rasteriser_thread_per_worker()
    _RUNNER = RoundRunner(config)


def _run_one(args: tuple[int, bool]) -> tuple[dict, dict | None]:
    r, record_trace = args
    assert _RUNNER is not None
    return _RUNNER.run(r, record_trace)


def run_rounds(config: ClutterBenchmark, on_round: Callable[[dict, dict | None], None] | None = None,
               record_trace: bool = False) -> list[dict]:
    """Run every round not yet in the journal (``config.workers`` processes of the project's pool,
    :func:`tooling.pool.local_map_unordered`, each round journalled as it finishes); all round records, sorted by
    round. Refuses bad input (a pool too small, an object too large) before any round. ``on_round(record,
    trace)`` sees each finished round (``trace``: with ``record_trace``, per condition its :class:`StepTrace`
    list)."""
    config.task.check()
    require_installed(sorted(config.task.objects))
    with RunFolder(config.out, busy=f"another benchmark run is writing to {config.out}") as folder:
        folder.settle_identity("run.json", config.identity, what=f"the run in {config.out}",
                      fix="it names the run this folder holds: restore it, or use another --out",
                      refused=lambda _old, differ: ValueError(
                          f"{config.out} holds results of another configuration (differs in: {', '.join(differ)}); "
                          "use the same settings to resume, or another --out"))
        journal = folder.journal("rounds.jsonl", key=lambda r: int(r["round"]), kind="a round record")
        done = {k: r for k, r in journal.load().items()}
        todo = [r for r in range(config.rounds) if r not in done]
        bar = tqdm(total=config.rounds, initial=config.rounds - len(todo), desc="clutter rounds", unit="round",
                   disable=not config.progress)

        def consume(record: dict, trace: dict | None) -> None:
            journal.append(record)
            done[record["round"]] = record
            if on_round is not None:
                on_round(record, trace)
            bar.update()

        try:
            if config.workers <= 1 or len(todo) <= 1:
                runner = RoundRunner(config)
                try:
                    for r in todo:
                        consume(*runner.run(r, record_trace))
                finally:
                    runner.close()
            elif todo:
                for s in dict.fromkeys(c.source for c in config.conditions):  # a bad checkpoint fails here, once
                    make_source(s, config.checkpoint, config.device, config.model_args, config.model_version,
                                config.task.seed)
                try:
                    for record, trace in local_map_unordered(_run_one, [(r, record_trace) for r in todo],
                                                             config.workers, _init_worker, (config,),
                                                             what="clutter benchmark"):
                        consume(record, trace)
                except RuntimeError as exc:
                    raise RuntimeError(f"{exc} (finished rounds are in {journal.path})") from exc.__cause__
        finally:
            bar.close()
        records = [done[r] for r in sorted(done) if r < config.rounds]
        summary = summarize(config, records)
        folder.write_json("rounds.json", [strip_timings(r) for r in records], indent=1, sort_keys=True)
        folder.write_json("summary.json", summary, indent=1, sort_keys=True)
        with folder.atomic_write("summary.md", "w") as f:
            f.write(markdown(summary))
        return records


def strip_timings(obj):
    """``obj`` without the keys of :data:`TIMING_KEYS` at any depth."""
    if isinstance(obj, dict):
        return {k: strip_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [strip_timings(v) for v in obj]
    return obj


def _ratio_interval(num: np.ndarray, den: np.ndarray, idx: np.ndarray) -> list[float]:
    n, d = num[idx].sum(axis=1), den[idx].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(d > 0, n / np.maximum(d, 1), np.nan)
    r = r[np.isfinite(r)]
    return [float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))] if len(r) else [float("nan")] * 2


def summarize(config: ClutterBenchmark, records: list[dict]) -> dict:
    """GSR, DR and lenient GSR per condition with bootstrap intervals over rounds, and every pair's paired
    difference (seeded: the same rounds give the same intervals)."""
    labels = [c.label for c in config.conditions]
    n = len(records)
    idx = bootstrap_indices(["all"] * n, N_BOOTSTRAP, seed=0) if n >= 2 else None

    def arr(label: str, key: str) -> np.ndarray:
        return np.array([r["conditions"][label][key] for r in records], dtype=np.float64)

    per = {}
    for label in labels:
        att, suc, len_, rem, obj = (arr(label, k) for k in ("attempts", "successes", "lenient_successes", "removed",
                                                            "objects"))
        entry = {"rounds": n, "attempts": int(att.sum()), "successes": int(suc.sum()),
                 "removed": int(rem.sum()), "objects": int(obj.sum()),
                 "gsr": float(suc.sum() / att.sum()) if att.sum() else float("nan"),
                 "dr": float(rem.sum() / obj.sum()) if obj.sum() else float("nan"),
                 "lenient_gsr": float(len_.sum() / att.sum()) if att.sum() else float("nan"),
                 "ends": {e: sum(1 for r in records if r["conditions"][label]["end"] == e)
                          for e in sorted({r["conditions"][label]["end"] for r in records})},
                 "failure_modes": _count(s["outcome"] for r in records for s in r["conditions"][label]["steps"]
                                         if "success" in s)}
        walls = [r["conditions"][label]["wall_s"] for r in records if "wall_s" in r["conditions"][label]]
        entry["median_round_s"] = float(np.median(walls)) if walls else float("nan")
        if idx is not None:
            entry["gsr_ci95"] = _ratio_interval(suc, att, idx)
            entry["dr_ci95"] = _ratio_interval(rem, obj, idx)
            entry["lenient_gsr_ci95"] = _ratio_interval(len_, att, idx)
        per[label] = entry
    paired = []
    for a, b in combinations(labels, 2):
        diff = {"a": a, "b": b}
        for metric, (num, den) in (("gsr", ("successes", "attempts")), ("dr", ("removed", "objects"))):
            na, da, nb, db = arr(a, num), arr(a, den), arr(b, num), arr(b, den)
            diff[metric] = per[b][metric] - per[a][metric]
            if idx is not None:
                with np.errstate(invalid="ignore", divide="ignore"):
                    d = nb[idx].sum(1) / db[idx].sum(1) - na[idx].sum(1) / da[idx].sum(1)
                d = d[np.isfinite(d)]
                diff[f"{metric}_ci95"] = ([float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))] if len(d)
                                          else [float("nan")] * 2)
        paired.append(diff)
    walls = [r["wall_s"] for r in records if "wall_s" in r]
    return {"scene": config.task.scene, "scene_objects": config.task.n_objects, "rounds": n, "conditions": per,
            "paired": paired, "gap_closed": gsr_gaps(labels, per, records, idx),
            "median_round_s": float(np.median(walls)) if walls else float("nan"), "seed": config.task.seed}


def gsr_gaps(labels: list[str], per: dict, records: list[dict], idx: np.ndarray | None) -> list[dict]:
    """GSR gap closed by every completion condition, ``(c - p) / (o - p)``, against the partial cloud and the oracle
    under its own planner and against the best partial-only and oracle conditions (highest GSR), each with a
    bootstrap 95% interval over rounds (the same resampled rounds for the three; NaN when more than 2.5% of the
    replicates have no gap, as for the single-object gaps)."""
    def ratios(label: str) -> np.ndarray:
        suc = np.array([r["conditions"][label]["successes"] for r in records], dtype=np.float64)
        att = np.array([r["conditions"][label]["attempts"] for r in records], dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return suc[idx].sum(1) / att[idx].sum(1)

    partials = [lab for lab in labels if lab.startswith("partial/")]
    oracles = [lab for lab in labels if lab.startswith("oracle/")]
    if not partials or not oracles:
        return []
    best = (max(partials, key=lambda lab: np.nan_to_num(per[lab]["gsr"], nan=-1.0)),
            max(oracles, key=lambda lab: np.nan_to_num(per[lab]["gsr"], nan=-1.0)))
    out = []
    for lab in labels:
        source, planner = lab.split("/", 1)
        if source in ("partial", "oracle"):
            continue
        for against, (p, o) in (("same planner", (f"partial/{planner}", f"oracle/{planner}")), ("best", best)):
            if p not in per or o not in per:
                continue
            gp, gc, go = per[p]["gsr"], per[lab]["gsr"], per[o]["gsr"]
            entry = {"condition": lab, "against": against, "partial": p, "oracle": o,
                     "value": float((gc - gp) / (go - gp)) if go > gp else float("nan"),
                     "ci95": [float("nan")] * 2}
            if idx is not None:
                rp, rc, ro = ratios(p), ratios(lab), ratios(o)
                has_gap = np.isfinite(rp) & np.isfinite(rc) & np.isfinite(ro) & (ro > rp)
                if has_gap.mean() >= 0.975:
                    g = (rc[has_gap] - rp[has_gap]) / (ro[has_gap] - rp[has_gap])
                    entry["ci95"] = [float(np.percentile(g, 2.5)), float(np.percentile(g, 97.5))]
            out.append(entry)
    return out


def _count(values) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return dict(sorted(out.items()))


def _pct(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f}"


def _ci(ci) -> str:
    return "" if ci is None or not np.all(np.isfinite(ci)) else f" [{_pct(ci[0])}, {_pct(ci[1])}]"


def markdown(summary: dict) -> str:
    """The summary as the table ``summary.md`` holds (percent, 95% bootstrap intervals over rounds)."""
    lines = [f"# Clutter removal: {summary['scene']}, {summary['scene_objects']} objects, {summary['rounds']} rounds "
             f"(seed {summary['seed']})", "",
             "| condition | GSR % | DR % | VGN-lenient GSR % | attempts | removed / objects | round ends |",
             "|---|---|---|---|---|---|---|"]
    for label, c in summary["conditions"].items():
        ends = ", ".join(f"{k} {v}" for k, v in c["ends"].items())
        lines.append(f"| {label} | {_pct(c['gsr'])}{_ci(c.get('gsr_ci95'))} | {_pct(c['dr'])}{_ci(c.get('dr_ci95'))} "
                     f"| {_pct(c['lenient_gsr'])}{_ci(c.get('lenient_gsr_ci95'))} | {c['attempts']} | "
                     f"{c['removed']} / {c['objects']} | {ends} |")
    modes = sorted({m for c in summary["conditions"].values() for m in c["failure_modes"]})
    lines += ["", "Outcomes of the attempts, and each condition's median round (s):", "",
              "| condition | " + " | ".join(modes) + " | round s |", "|---|" + "---|" * (len(modes) + 1)]
    for label, c in summary["conditions"].items():
        lines.append(f"| {label} | " + " | ".join(str(c["failure_modes"].get(m, 0)) for m in modes)
                     + f" | {c['median_round_s']:.1f} |")
    lines += ["", "Paired differences (b - a, points, 95% bootstrap over rounds):", "",
              "| a | b | GSR | DR |", "|---|---|---|---|"]
    for d in summary["paired"]:
        lines.append(f"| {d['a']} | {d['b']} | {_pct(d['gsr'])}{_ci(d.get('gsr_ci95'))} | "
                     f"{_pct(d['dr'])}{_ci(d.get('dr_ci95'))} |")
    if summary.get("gap_closed"):
        lines += ["", "GSR gap closed, (c - partial) / (oracle - partial), 95% bootstrap over rounds (`n/a`: more "
                  "than 2.5% of the replicates have no gap):", "", "| condition | against | gap closed |",
                  "|---|---|---|"]
        for g in summary["gap_closed"]:
            lo, hi = g["ci95"]
            ci = f" [{lo:.2f}, {hi:.2f}]" if np.isfinite(lo) and np.isfinite(hi) else ""
            value = f"{g['value']:.2f}" if np.isfinite(g["value"]) else "n/a"
            lines.append(f"| {g['condition']} | {g['partial']} and {g['oracle']} | {value}{ci} |")
    lines += ["", f"Median round (every condition, the scene's making included): {summary['median_round_s']:.1f} s.",
              ""]
    return "\n".join(lines)


def load_clutter_config(out: Path) -> ClutterBenchmark:
    """The clutter run a results folder was written with (from its ``run.json``)."""
    path = Path(out) / "run.json"
    if not path.is_file():
        raise ValueError(f"{out} is not a grasp benchmark output folder (no run.json)")
    ident = read_json(path, fix="it names the run this folder holds: restore it")
    if "task" not in ident:
        raise ValueError(f"{out} holds single-object trials, not clutter rounds: replay one with --trial OBJECT:INDEX")
    plugin = ident.get("plugin") or {}
    return ClutterBenchmark(task=clutter_config_from_dict(ident["task"]),
                            conditions=tuple(Condition.parse(c) for c in ident["conditions"]), rounds=1, out=Path(out),
                            checkpoint=ident.get("checkpoint"), device=ident.get("device", "cpu"),
                            model_args=tuple(plugin.get("args", {}).items()), progress=False)


def replay_round(out: Path, index: int, rrd: Path | None = None, spawn: bool = False) -> tuple[dict, dict]:
    """Re-simulate round ``index`` of a clutter results folder from its seed; ``(replayed, recorded)`` records,
    timings left out. The replay is logged to ``rrd`` or a spawned viewer when asked."""
    config = load_clutter_config(out)
    recorded_ident = read_json(Path(out) / "run.json")
    for key in ("checkpoint_sha256", "plugin", "assets_sha256"):
        if key in recorded_ident and config.identity().get(key) != recorded_ident[key]:
            raise ValueError(f"the {key.replace('_sha256', '')} of {out} has changed since the run ({key} differs): "
                             "a replay would not reproduce it")
    recorded = Journal(Path(out) / "rounds.jsonl", key=lambda r: int(r["round"]), kind="a round record").load()
    if index not in recorded:
        raise ValueError(f"{out} has no finished round {index} (it has {len(recorded)})")
    record_trace = rrd is not None or spawn
    runner = RoundRunner(config)
    try:
        record, trace = runner.run(index, record_trace)
    finally:
        runner.close()
    if record_trace:
        from benchmarks.grasp.recording import RoundRecorder

        recorder = RoundRecorder(rrd, config.identity(), config.task.gripper, config.task.n_objects, spawn=spawn)
        recorder.log_round(record, trace)
        recorder.close()
    return strip_timings(record), strip_timings(recorded[index])


def main(config: ClutterBenchmark) -> int:
    """Run the clutter benchmark ``config``; print the summary. The exit status of the command."""
    recorder = None
    try:
        with raise_on_sigterm():
            if config.rerun is not None:
                from benchmarks.grasp.recording import RoundRecorder

                recorder = RoundRecorder(config.rerun, config.identity(), config.task.gripper, config.task.n_objects)
            run_rounds(config, on_round=None if recorder is None else recorder.log_round,
                       record_trace=recorder is not None)
            if recorder is not None:
                recorder.close()
                recorder = None
    except CLI_ERRORS as exc:
        return report_error(exc)
    except KeyboardInterrupt as exc:
        print(f"interrupted: the finished rounds are kept in {config.out}; run the same command again to go on",
              file=sys.stderr)
        return interrupt_exit_code(exc)
    finally:
        if recorder is not None:
            recorder.close(quiet=True)
    print((config.out / "summary.md").read_text())
    recording = f"; recording {recorder_path}" if (recorder_path := _recording_of(config)) else ""
    print(f"outputs in {config.out}{recording}")
    return 0


def _recording_of(config: ClutterBenchmark) -> str:
    if config.rerun is None:
        return ""
    parts = [config.rerun, *sorted(config.rerun.parent.glob(f"{config.rerun.stem}.[0-9]*{config.rerun.suffix}"))]
    parts = [p for p in parts if p.exists()]
    if len(parts) <= 1:
        return str(config.rerun)
    return (f"in {len(parts)} parts (open together: rerun "
            f"{config.rerun.parent / config.rerun.stem}*{config.rerun.suffix})")



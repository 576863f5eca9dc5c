"""Running grasp trials: sharded over processes, journaled for resume, one record per trial.

Every (object, trial) pair is independent and seeded (:mod:`sim.tasks.trials`). Finished trials are
appended to ``OUT/trials.jsonl`` (one JSON line each, flushed and fsynced): a run that is killed
resumes from it without redoing finished trials, and a line cut short by the crash is dropped.
A trial whose setup or condition raises is recorded as ``crashed`` (with the error) and the run
goes on; a resumed run retries crashed trials. The final ``OUT/trials.json`` is sorted and holds
no timings, so the same seed gives the same file; timings go to ``OUT/timings.csv``. One run at a
time per folder (``OUT/.lock``): the folder is a :class:`tooling.runfolder.RunFolder`.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks.grasp.config import BenchmarkConfig, Condition
from benchmarks.grasp.plan import RunPlan
from benchmarks.grasp.sources import plan_context
from sim.assets import AssetError, load_catalog
from sim.physics.scene import OccluderPlacement
from sim.planning import make_planner
from sim.planning.base import plan_options
from sim.planning.context import grasp_contacts
from sim.sensors.render import one_rasteriser_thread_per_worker
from sim.tasks.feasibility import grasp_feasibility
from tooling.pool import local_map_unordered, ray_map_shards, shards_of
from tooling.provenance import SIMULATOR
from tooling.runfolder import Journal, RunFolder

CRASHED = "crashed"


@dataclass
class TrialTrace:
    """What a recording of one trial needs beyond its record (kept out of the results)."""

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    partial: np.ndarray
    complete: np.ndarray
    clouds: dict[str, np.ndarray] = field(default_factory=dict)
    """Cloud of each source (world frame)."""
    motion: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """Per condition label: ``t`` (K,) s, ``hand_pos`` (K, 3), ``hand_quat_wxyz`` (K, 4), ``opening`` (K,),
    ``object_pos`` (K, 3), ``object_quat_wxyz`` (K, 4)."""
    occluder: OccluderPlacement | None = None
    """The occluder in the camera's view (parked before any grasp), None without one."""


class TrialRunner:
    """Runs trials of one run in one process: scenes, planners and models are built once, from its
    :class:`~benchmarks.grasp.plan.RunPlan` (a config is resolved into one, :meth:`RunPlan.of`)."""

    def __init__(self, plan: RunPlan | BenchmarkConfig):
        self.plan = plan = plan if isinstance(plan, RunPlan) else RunPlan.of(plan)
        self.config = config = plan.config
        # conditions of one cloud source run in order in one task (the cloud is made once); the tasks of a
        # trial run side by side, each on its own fork of the scene, the slowest (a completion) first
        sources = dict.fromkeys(c.source for c in config.conditions)
        groups: list[list[Condition]] = [[c for c in config.conditions if c.source == s] for s in sources]
        self.groups = sorted(groups, key=lambda g: g[0].source in ("partial", "oracle"))
        self.threads = min(config.resolved_threads(), len(self.groups))
        self._pool = None
        self._forks: list = []
        self._world = None
        if config.model is not None and not config.plugin and config.completions is None:  # an hgac checkpoint
            import torch

            # CPU reductions may round differently with another thread count: one thread in every process
            # (pool worker, single process, replay), so results never depend on --workers
            torch.set_num_threads(1)
        self.sources = {s: plan.cloud_source(s) for s in sources}
        self.task = plan.task
        """The task whose episodes are the trials (:mod:`sim.tasks.task`), as the Gymnasium environment's."""
        pregrasp = config.trial.execution.pregrasp_distance  # the planner sweeps what the executor travels
        self.planners = {p: make_planner(p, gripper=config.trial.gripper, pregrasp_distance=pregrasp)
                         for p in dict.fromkeys(c.planner for c in config.conditions)}

    def world(self, key: str):
        if self._world is None or self._world.key != key:
            self._close_world()
            self._world = self.task.build_world(key)
            if self.threads > 1:
                self._forks = [self._world.scene.fork() for _ in self.groups]
        return self._world

    def _close_world(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None
            self._forks = []

    def __enter__(self) -> TrialRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:  # no grasp may still step on a fork when the world goes
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._close_world()

    def run(self, key: str, index: int, record_motion: bool = False) -> tuple[dict, TrialTrace | None]:
        """One trial: its record (JSON-ready) and, with ``record_motion``, what a recording needs."""
        record = {"object": key, "split": load_catalog().get(key).split, "trial": int(index),
                  "seed": self.config.trial.seed, "status": "ok", "conditions": {}, "timings": {}}
        try:
            world = self.world(key)
            t0 = time.perf_counter()  # the trial's wall clock leaves out building the object's scene (once per object)
            setup = self.task.initialize_episode(world, index)
        except AssetError:  # a damaged asset cache is the run's failure, not the trial's: no trial can use it
            raise
        except Exception as exc:  # a trial that cannot be set up is recorded, the run goes on
            record.update(status=CRASHED, error=_error_text(exc))
            return record, None
        obs = setup.view.observation
        record.update(upright=setup.upright, occlusion_ratio=float(obs.occlusion_ratio),
                      occluder=setup.view.occluder_key,
                      partial_points=int(setup.partial_unique),
                      object_pose={"position": obs.T_world_object[:3, 3].tolist(),
                                   "rotation": obs.T_world_object[:3, :3].tolist()},
                      camera={"distance": setup.view.camera.distance, "azimuth_deg": setup.view.camera.azimuth_deg,
                              "elevation_deg": setup.view.camera.elevation_deg})

        t_feasible = time.perf_counter()  # from the true mesh at the settled pose: what no planner here sees
        asset = world.scene.target_asset
        record["feasibility"] = grasp_feasibility(asset.surface_vertices, asset.surface_faces, obs.T_world_object,
                                                  self.config.trial.gripper, seed=index).to_dict()
        record["timings"] = {"setup_s": setup.setup_seconds, "render_s": setup.render_seconds,
                             "settle_s": setup.settle_seconds, "feasibility_s": time.perf_counter() - t_feasible}
        trace = None
        if record_motion:
            trace = TrialTrace(obs.rgb, obs.depth, obs.segmentation, obs.K_depth, obs.T_world_camera,
                               setup.partial[: setup.partial_unique], setup.complete, occluder=setup.occluder)
        groups = [(group, self._forks[i] if self.threads > 1 else world.scene) for i, group in enumerate(self.groups)]
        if self.threads > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="condition")
            futures = [self._pool.submit(self._group, world, setup, group, scene, trace is not None)
                       for group, scene in groups]
            _, pending = wait(futures, return_when=FIRST_EXCEPTION)
            if pending:  # a group raised outside its conditions: stop the others before the scene is reused
                for f in pending:
                    f.cancel()
                wait(pending)
                raise next(f.exception() for f in futures if not f.cancelled() and f.exception() is not None)
            parts = [f.result() for f in futures]
        else:
            parts = [self._group(world, setup, group, scene, trace is not None) for group, scene in groups]
        clouds = {source: c for _, part_clouds in parts for source, c in part_clouds.items()}
        done = {label: result for part, _ in parts for label, result in part.items()}
        for cond in self.config.conditions:  # the config's order, however the tasks finished
            out, timings, motion = done[cond.label]
            record["conditions"][cond.label], record["timings"][cond.label] = out, timings
            if trace is not None:
                if cond.source in clouds and cond.source not in trace.clouds:
                    trace.clouds[cond.source] = clouds[cond.source].cloud.astype(np.float32)
                if motion is not None:
                    trace.motion[cond.label] = motion
        record["timings"]["wall_s"] = time.perf_counter() - t0
        return record, trace

    def _group(self, world, setup, group: list[Condition], scene, record_motion: bool) -> tuple[dict, dict]:
        """The conditions of one cloud source, in order, on ``scene`` (the world's or a fork of it): per label
        ``(result, timings, motion arrays or None)``, and the source's cloud (when it could be made)."""
        clouds: dict = {}
        return {c.label: self._condition(world, setup, c, clouds, record_motion, scene) for c in group}, clouds

    def _condition(self, world, setup, cond: Condition, clouds: dict, record_motion: bool, scene):
        timings: dict[str, float] = {}
        motion = None
        try:
            if cond.source not in clouds:
                clouds[cond.source] = self.sources[cond.source](setup)
                timings["cloud_s"] = clouds[cond.source].seconds
            src = clouds[cond.source]
            planner = self.planners[cond.planner]
            context = None
            if "context" in plan_options(planner):
                context = plan_context(setup, src, cond.source, self.config.trial.seed)
            log = _MotionLog(scene) if record_motion else None
            result = self.task.attempt(world, setup, cond.label, src.cloud, planner,
                                       callback=log, viewpoint=src.viewpoint, scene=scene, context=context)
            if log is not None:
                motion = log.arrays()
            contacts = None
            if result.grasp is not None:  # on the points the planner took contacts from
                observed = setup.partial[: setup.partial_unique].astype(np.float64)
                planned = getattr(planner, "planned_cloud", None)
                seen = src.cloud if planned is None else planned(src.cloud, context)
                contacts = grasp_contacts(result.grasp, seen, self.config.trial.gripper, observed)
        except Exception as exc:
            return {"source": cond.source, "planner": cond.planner, "success": False, "failure_mode": CRASHED,
                    "error": _error_text(exc)}, timings, None
        timings.update(plan_s=result.plan_seconds, execute_s=result.outcome.wall_time)
        out = result.to_dict()
        out["outcome"].pop("wall_time")
        out.pop("plan_seconds")  # timings live apart from results: the same seed gives the same results
        out.update(source=cond.source, success=bool(result.outcome.success),
                   failure_mode=result.outcome.failure_mode.value, cloud_metrics=src.metrics)
        if contacts is not None:
            out["contacts"] = contacts
        if src.alternatives:  # K > 1: how many completions the condition's planner was given (cost: cloud_s)
            out["completions"] = 1 + len(src.alternatives)
        if (result.rejections or {}).get("partial_only"):
            out["note"] = ("no completion for this condition: the planner planned on the observed partial cloud "
                           "alone")
        return out, timings, motion


class _MotionLog:
    """Execution callback that samples hand, finger and object poses (for recordings)."""

    def __init__(self, scene):
        self.scene = scene
        self.rows: list[np.ndarray] = []

    def __call__(self, t: float, phase: str) -> None:
        s = self.scene
        g = s.gripper
        d = s.data
        self.rows.append(np.concatenate([[t], d.xpos[g.hand_body], d.xquat[g.hand_body], [g.opening()],
                                         d.xpos[s.target_body], d.xquat[s.target_body]]))

    def arrays(self) -> dict[str, np.ndarray]:
        a = np.array(self.rows, dtype=np.float32).reshape(-1, 16)
        return {"t": a[:, 0], "hand_pos": a[:, 1:4], "hand_quat_wxyz": a[:, 4:8], "opening": a[:, 8],
                "object_pos": a[:, 9:12], "object_quat_wxyz": a[:, 12:16]}


def _error_text(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


# ---------------------------------------------------------------------------------------------- run folder
class TrialJournal(Journal):
    """``trials.jsonl``: one complete JSON record per trial and line, appended durably (:class:`tooling.runfolder.
    Journal`); :meth:`load` gives them by ``(object, trial)``."""

    def __init__(self, path: Path):
        super().__init__(path, key=lambda r: (str(r["object"]), int(r["trial"])),
                         kind="a trial record (no object and trial)",
                         next_step="the trials journalled before are kept; free some space and run the same command "
                         "again to resume")


def run_folder(out: Path) -> RunFolder:
    """The benchmark's output folder: ``with run_folder(out) as folder`` holds ``OUT/.lock`` (two runs cannot write
    one folder); :func:`open_run` also settles it."""
    return RunFolder(out, busy=f"another benchmark run is writing to {out}")


@contextmanager
def open_run(plan: RunPlan) -> Iterator[RunFolder]:
    """``with open_run(plan) as folder``: the run's :func:`run_folder`, locked (a run refused by the lock writes
    nothing) and settled: ``OUT/run.json`` names what the results depend on (``plan.identity()``, computed here once
    per run and kept as ``folder.identity``, which the recording and the summary read); another config cannot
    resume into the folder.

    ``run.json`` also records the environment that started the run (``environment``: library versions, CPU
    capability); resuming elsewhere is allowed with a warning, since trials of two machines agree only where
    docs/portability.md says they are bitwise equal, but never under another simulator version, whose
    releases change outcomes.
    """
    out = plan.config.out

    def refused(_old: dict, differ: list[str]) -> ValueError:
        return ValueError(f"{out} holds results of another configuration (differs in: {', '.join(differ)}); use the "
                          "same settings to resume, or another --out")

    with run_folder(out) as folder:
        folder.settle_identity("run.json", plan.identity, what=f"the run in {out}", refused=refused,
                      fix="it names the run this folder holds: restore it, or use another --out",
                      same_environment=(SIMULATOR,))
        yield folder


# ---------------------------------------------------------------------------------------------- pool
_RUNNER: TrialRunner | None = None


def _init_worker(plan: RunPlan) -> None:
    global _RUNNER
    one_rasteriser_thread_per_worker()
    _RUNNER = TrialRunner(plan)


def _run_one(args: tuple[str, int, bool]) -> tuple[dict, TrialTrace | None]:
    key, index, record_motion = args
    assert _RUNNER is not None
    return _RUNNER.run(key, index, record_motion)


def _run_shard(context: tuple[RunPlan, bool], shard: list[tuple[str, int]]
               ) -> list[tuple[dict, TrialTrace | None]]:
    """Ray task: the records (and traces) of one shard of trials of one object. The runner (scenes,
    planners, model) is kept between tasks that the same worker process runs for the same config."""
    global _RUNNER
    plan, record_motion = context
    if _RUNNER is None or _RUNNER.config != plan.config:
        if _RUNNER is not None:
            _RUNNER.close()

        one_rasteriser_thread_per_worker()
        _RUNNER = TrialRunner(plan)
    return [_RUNNER.run(key, index, record_motion) for key, index in shard]


def is_finished(record: dict) -> bool:
    """A record that needs no rerun: crashed setups and conditions are retried by a resumed run."""
    return record.get("status") == "ok" and all(c.get("failure_mode") != CRASHED
                                                for c in record.get("conditions", {}).values())


def run_trials(config: BenchmarkConfig | RunPlan,
               on_trial: Callable[[dict, TrialTrace | None], None] | None = None,
               record_motion: bool = False) -> list[dict]:
    """Run every trial of ``config`` (or of a resolved plan) not yet finished in its journal; returns all records,
    sorted by (object, trial).

    With ``workers > 1`` trials run in a process pool one per task, and each is journaled as soon as it
    finishes; a worker that dies stops the run with an error (the journal keeps what finished). With the
    Ray backend, (object, trial-range) shards run as Ray tasks; a task whose worker dies is rerun, and a
    shard's records are journaled when the shard comes back (:mod:`tooling.pool`).
    """
    plan = config if isinstance(config, RunPlan) else RunPlan.of(config)
    with open_run(plan) as folder:
        return run_trials_in(folder, plan, on_trial, record_motion)


def run_trials_in(folder: RunFolder, plan: RunPlan,
                  on_trial: Callable[[dict, TrialTrace | None], None] | None = None,
                  record_motion: bool = False) -> list[dict]:
    """:func:`run_trials` in ``folder`` (:func:`open_run`: locked and settled by the caller)."""
    if folder.identity is None:
        raise RuntimeError(f"{folder.path}: settle the run's identity before running trials")
    config, wanted = plan.config, list(plan.trials)
    journal = TrialJournal(folder.path / "trials.jsonl")
    done = {k: r for k, r in journal.load().items() if is_finished(r)}
    todo = [t for t in wanted if t not in done]
    bar = tqdm(total=len(wanted), initial=len(wanted) - len(todo), desc="grasp trials", unit="trial",
               disable=not config.progress)

    def consume(record: dict, trace: TrialTrace | None) -> None:
        journal.append(record)
        done[(record["object"], record["trial"])] = record
        if on_trial is not None:
            on_trial(record, trace)
        bar.update()

    on_ray = config.backend.name == "ray" and bool(todo)
    in_process = not on_ray and (config.workers <= 1 or len(todo) <= 1)
    try:
        # the runner is built here even when workers run the trials: a model that does not build fails in this
        # process, not as workers that keep dying
        with TrialRunner(plan) as runner:
            if in_process:
                for k, i in todo:
                    consume(*runner.run(k, i, record_motion))
        del runner  # with workers, its model is not kept in this process through the run
        if on_ray:
            shards = shards_of(todo, lambda t: t[0], config.backend.shard_size)
            for _, results in ray_map_shards(_run_shard, (plan, record_motion), shards, config.backend,
                                             config.workers):
                for record, trace in results:
                    consume(record, trace)
        elif not in_process:
            jobs = [(k, i, record_motion) for k, i in todo]
            try:
                for record, trace in local_map_unordered(_run_one, jobs, config.workers, _init_worker, (plan,),
                                                         what="benchmark"):
                    consume(record, trace)
            except RuntimeError as exc:
                raise RuntimeError(f"{exc} (finished trials are in {journal.path})") from exc.__cause__
    finally:  # an error line starts on a line of its own, not after the bar
        bar.close()
    return [done[t] for t in wanted]

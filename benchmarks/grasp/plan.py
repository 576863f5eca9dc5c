"""A benchmark run resolved once, before anything is written: :class:`RunPlan`.

:func:`plan_run` reads a :class:`~benchmarks.grasp.config.BenchmarkConfig` once and refuses bad input before
``OUT/run.json`` pins the folder, in this order: objects not installed, a damaged asset cache, an unreachable
``--backend ray --address``, then the completion model (``--completions`` files that are missing, extra or
malformed; a completer plugin that does not import, whose factory raises or whose output is no cloud; ``--device
cuda`` without CUDA, a checkpoint that is missing or holds another model), then a read-only ``--rerun`` folder.
What it resolved on the way is the plan: the trials, the assets they are made of, the task they are episodes of,
and the completion model as the trials use it (the checkpoint's path, the loaded plugin or the completion files
read), so that nothing below asks the config again: the identity (:meth:`RunPlan.identity`), the cloud sources
(:meth:`RunPlan.cloud_source`) and the runner (:mod:`benchmarks.grasp.runner`) take them from the plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from benchmarks.grasp.config import BenchmarkConfig
from benchmarks.grasp.files import CompletionFiles, FileSource
from benchmarks.grasp.sources import CompletionSource, OracleSource, PartialSource, PluginSource
from hgac.models.pretrained import check_model_checkpoint, model_checkpoint
from hgac.plugins import Plugin, load_plugin, probe_plugin
from sim.assets import asset_fingerprint, require_installed, verify_installed
from sim.tasks.task import Task, grasp_task
from sim.tasks.trials import trial_occluders
from tooling.files import check_writable, config_to_dict, sha256_file
from tooling.pool import preflight as check_backend

__all__ = ["RunPlan", "plan_run", "run_identity", "wanted_trials"]


def wanted_trials(config: BenchmarkConfig) -> list[tuple[str, int]]:
    """Every (object, trial index) of the run, in order."""
    return [(k, i) for k in config.objects for i in range(config.trials_per_object)]


@dataclass(frozen=True, eq=False)
class RunPlan:
    """What a run needs, resolved from its config once (:func:`plan_run`, or :meth:`of` without its checks).

    Picklable: the pool's workers get the plan (a plugin travels as its spec and is loaded again there)."""

    config: BenchmarkConfig
    trials: tuple[tuple[str, int], ...]
    """Every (object, trial index), in order."""
    assets: tuple[str, ...]
    """The objects and the occluders of their scenes, sorted: what the trials are made of."""
    task: Task
    """The task whose episodes the trials are (:func:`sim.tasks.task.grasp_task` of the trial settings)."""
    checkpoint: Path | None = None
    """The hgac model's checkpoint (``--checkpoint`` or the shipped one); None without one (a plugin, files)."""
    plugin: Plugin | None = None
    """The completer plugin, loaded (``--model MODULE:ATTR`` or a registered name)."""
    files: CompletionFiles | None = None
    """The completion files of ``--completions``, read and checked."""

    @classmethod
    def of(cls, config: BenchmarkConfig) -> RunPlan:
        """The plan of ``config`` without :func:`plan_run`'s checks (a replay, a library caller); a checkpoint
        that cannot be resolved is still a ``ValueError`` saying what to pass."""
        trials = tuple(wanted_trials(config))
        checkpoint = plugin = files = None
        if config.completions is not None:
            files = CompletionFiles(config.completions, config.trial, list(trials))
        elif config.plugin:
            plugin = load_plugin(config.model, config.model_version)
        elif config.model is not None:
            checkpoint = model_checkpoint(config.model, config.checkpoint, verify=False)
        return cls(config, trials, scene_assets(config), grasp_task(config.trial), checkpoint, plugin, files)

    def identity(self) -> dict:
        """What determines the results (JSON-ready), ``OUT/run.json``'s settings: the resume check compares it."""
        model = None
        if self.files is not None:  # other completion files must not resume into old results
            model = {"completions_sha256": self.files.fingerprint()}
        elif self.plugin is not None:  # a changed plugin (version, source, arguments) must not resume here
            model = {"plugin": self.plugin.identity(dict(self.config.model_args))}
        elif self.config.model is not None:  # a retrained shipped model must not resume into old results
            model = {"checkpoint_sha256": sha256_file(self.checkpoint)}
        return run_identity(self.config, {k: asset_fingerprint(k) for k in self.assets}, model or {})

    def cloud_source(self, name: str):
        """The cloud source of condition source ``name`` (:mod:`benchmarks.grasp.sources`), built from what the
        plan resolved."""
        c = self.config
        if name == "partial":
            return PartialSource()
        if name == "oracle":
            return OracleSource()
        if name != c.model:
            raise ValueError(f"{name} is not a cloud source of this run (partial, oracle, {c.model})")
        if self.files is not None:
            return FileSource(name, self.files)
        if self.plugin is not None:
            return PluginSource(name, self.plugin, dict(c.model_args), c.trial.seed, c.completions_per_trial)
        return CompletionSource(name, self.checkpoint, c.device, c.completions_per_trial, c.trial.seed)


def run_identity(config: BenchmarkConfig, assets_sha256: dict[str, str], model: dict) -> dict:
    """The identity of a run: ``config``'s fields that change results, its conditions, the installed objects'
    hashes (``assets_sha256``; other assets cannot resume here) and what identifies its model (``model``:
    ``checkpoint_sha256``, ``plugin`` or ``completions_sha256``)."""
    skip = (*config.RUN_FIELDS, "conditions", "model_args", "model_version", "completions")
    if config.completions_per_trial == 1:  # runs written before K existed keep their identity
        skip = (*skip, "completions_per_trial")
    out = config_to_dict(config, skip)
    out["conditions"] = [c.label for c in config.conditions]
    out["assets_sha256"] = assets_sha256
    out.update(model)
    return out


def scene_assets(config: BenchmarkConfig) -> tuple[str, ...]:
    """The objects of ``config`` and the occluders of their scenes, sorted."""
    return tuple(sorted({*config.objects, *(k for key in config.objects for k in trial_occluders(config.trial, key))}))


def plan_run(config: BenchmarkConfig) -> RunPlan:
    """Check ``config`` against the machine and resolve it into its :class:`RunPlan`, before anything is written
    (the refusals and their order: the module docstring). Raises ``ValueError`` (``AssetError`` for the assets)."""
    trials = tuple(wanted_trials(config))
    model = config.model if config.completions is None else None
    checkpoint = plugin = files = None
    assets = scene_assets(config)
    task = grasp_task(config.trial)
    require_installed(assets)
    for key in assets:  # a truncated or edited cache file: one error naming it, before any trial (AssetError)
        verify_installed(key)
    check_backend(config.backend)  # before run.json: a wrong --address leaves nothing behind
    if config.completions is not None:  # missing, extra or malformed files: listed before any trial
        files = CompletionFiles(config.completions, config.trial, list(trials))
    elif config.plugin:  # a module that does not import, a factory that raises, a bad output: before any trial
        plugin = probe_plugin(load_plugin(model, config.model_version), dict(config.model_args))
    elif model is not None:  # --device cuda without CUDA, a missing or mislabelled checkpoint: before run.json
        from hgac.completer import resolve_device

        resolve_device(config.device)
        checkpoint = check_model_checkpoint(model, config.checkpoint)
    if config.rerun is not None:  # a read-only --rerun folder is bad input, found before any trial runs
        check_writable(config.rerun.parent)
    return RunPlan(config, trials, assets, task, checkpoint, plugin, files)

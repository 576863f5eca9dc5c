"""Typed configuration of a grasp benchmark run (the named protocols it runs are :mod:`sim.tasks.protocols`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from hgac.models.registry import shipped_model
from hgac.plugins import is_plugin_name
from sim.tasks.trials import TrialConfig
from tooling.pool import BackendConfig


@dataclass(frozen=True)
class Condition:
    """One way of grasping a trial: a cloud source and a planner."""

    source: str
    """``partial``, ``oracle`` or a completion model name."""
    planner: str

    @property
    def label(self) -> str:
        return f"{self.source}/{self.planner}"

    @classmethod
    def parse(cls, text: str) -> Condition:
        source, sep, planner = text.partition("/")
        if not sep or not source or not planner:
            raise ValueError(f"a condition is SOURCE/PLANNER, e.g. oracle/antipodal; got {text!r}")
        return cls(source, planner)


@dataclass(frozen=True)
class BenchmarkConfig:
    """A benchmark run. Fields in ``RUN_FIELDS`` do not change results; every other field does, and
    resuming into an output folder written with other values is refused (the identity of a run is its plan's,
    :meth:`benchmarks.grasp.plan.RunPlan.identity`: it needs the checkpoint, plugin or files resolved)."""

    conditions: tuple[Condition, ...]
    objects: tuple[str, ...]
    trials_per_object: int
    trial: TrialConfig = field(default_factory=TrialConfig)
    checkpoint: str | None = None
    """Checkpoint of the completion model (None: the shipped one of its name)."""
    out: Path = Path("runs/grasp")
    workers: int = 1
    device: str = "cpu"
    rerun: Path | None = None
    """Where to write the Rerun recording of every trial (None: no recording)."""
    progress: bool = True
    backend: BackendConfig = field(default_factory=BackendConfig)
    """Where trials run (local processes or Ray tasks); never changes a result."""
    threads: int | None = None
    """Threads per worker that run a trial's cloud sources side by side (each source's conditions on its own
    copy of the physics state; MuJoCo, torch and most of the planner release the GIL). None: the cores this
    worker has to itself, the cores this process may run on // ``workers`` (1 on the Ray backend, whose tasks
    ask for one CPU).
    Never changes a result."""

    model_args: tuple[tuple[str, str], ...] = ()
    """``(KEY, VALUE)`` pairs for a completer plugin's factory (``--model-arg KEY=VALUE``)."""
    model_version: str | None = None
    """A completer plugin's version, where it does not set one (``--model-version``)."""
    completions: Path | None = None
    """An export folder holding the completions of the model's condition (``--completions``,
    :mod:`benchmarks.grasp.files`); ``model`` is then only the column's name."""

    completions_per_trial: int = 1
    """K: completions of each trial's view (``--completions-per-trial``, :mod:`benchmarks.grasp.sources`); the first is
    the one every planner plans on, the others go to the completion-aware planner's robustness term."""

    RUN_FIELDS = ("out", "workers", "rerun", "progress", "objects", "trials_per_object", "backend", "threads")
    """Fields that never change a trial's result (``device`` does: CUDA kernels round differently)."""

    def __post_init__(self) -> None:
        if self.trials_per_object < 1:
            raise ValueError(f"trials per object must be >= 1, got {self.trials_per_object}")
        if not self.conditions:
            raise ValueError("no conditions to run")
        labels = [c.label for c in self.conditions]
        if len(set(labels)) != len(labels):
            raise ValueError(f"conditions repeat: {labels}")
        models = {c.source for c in self.conditions} - {"partial", "oracle"}
        if len(models) > 1:
            raise ValueError(f"one completion model per run, got {sorted(models)}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.completions_per_trial < 1:
            raise ValueError(f"--completions-per-trial must be >= 1, got {self.completions_per_trial}")
        if self.completions_per_trial > 1 and (self.model is None or self.completions is not None):
            raise ValueError("--completions-per-trial K > 1 needs a completion model (--model NAME or a plugin), not "
                             "--completions files (one completion per trial)")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 (or None for one per free core), got {self.threads}")
        if (self.model_args or self.model_version) and not self.plugin:
            raise ValueError("--model-arg and --model-version are for a completer plugin (--model MODULE:ATTR or a "
                             f"registered name), not {self.model or 'a run without a model'}")
        if self.completions is not None and (self.model is None or shipped_model(self.model) is not None
                                             or self.checkpoint is not None):
            raise ValueError("--completions names its column with --model NAME: your method's name (not a shipped "
                             "model's), and no --checkpoint")
        if self.plugin and self.checkpoint is not None:
            raise ValueError(f"--checkpoint is for hgac's own models; the plugin {self.model} loads its own weights "
                             "(pass their path with --model-arg)")

    def resolved_threads(self) -> int:
        """Threads per worker for a trial's conditions (``threads``, or its default)."""
        if self.threads is not None:
            return self.threads
        if self.backend.name == "ray":
            return 1
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return max(1, cores // max(1, self.workers))

    @property
    def model(self) -> str | None:
        models = [c.source for c in self.conditions if c.source not in ("partial", "oracle")]
        return models[0] if models else None

    @property
    def plugin(self) -> bool:
        """Whether the completion model is a completer plugin (:mod:`hgac.plugins`), not an hgac checkpoint."""
        return (self.model is not None and self.completions is None and is_plugin_name(self.model)
                and shipped_model(self.model) is None)

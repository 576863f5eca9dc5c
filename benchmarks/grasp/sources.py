"""Where the cloud a planner sees comes from: the partial observation, a completion model (one of hgac's
checkpoints, or any method through a completer plugin, :mod:`hgac.plugins`), or the ground truth (the oracle).
Every source returns world-frame metres.

A completion is scored against the ground-truth cloud (``hgac.metrics.completion_metrics``), so
each trial records how good the cloud was next to whether the grasp held.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hgac.models.pretrained import model_checkpoint
from hgac.models.registry import shipped_model
from hgac.plugins import Plugin, check_completion, is_plugin_name, load_plugin
from sim.completers.observation import observation_from_trial
from sim.planning.context import PlanContext
from sim.sensors.observe import resample_to
from sim.tasks.trials import TrialSetup

BASELINE_SOURCES = ("partial", "oracle")

# ``--model`` names the shipped model it stands for through the model registry (hgac.models.registry.shipped_model):
# the benchmark's columns say ``hgacnet``, the weights are those of the CPU-sized config ``hgacnet-cpu``. The
# shipped models are the CPU-sized configs, trained on this project's own data; the paper-sized configs need a
# GPU to train (docs/training.md) and are passed with ``--checkpoint``.


@dataclass
class SourceCloud:
    cloud: np.ndarray
    """(N, 3) float64 world frame, metres."""
    viewpoint: np.ndarray | None
    """Camera position for single-view clouds (orients their normals); None for complete clouds."""
    seconds: float = 0.0
    metrics: dict[str, float] = field(default_factory=dict)
    """Completion metrics against the ground truth (hgac.metrics keys), empty for the baselines."""
    is_observation: bool = False
    """Whether ``cloud`` is the observed partial cloud itself (nothing predicted)."""
    alternatives: tuple[np.ndarray, ...] = ()
    """Further completions of the same view (``--completions-per-trial K``: K - 1 of them, world frame, metres), for
    a planner that scores grasps over them (the completion-aware planner); ``cloud`` is the first."""


def plan_context(setup: TrialSetup, source: SourceCloud, name: str, seed: int) -> PlanContext:
    """What a planner that tells observed from predicted points gets beside ``source.cloud``: the trial's distinct
    observed points and its camera view (depth frame, intrinsics, pose, table height), as a completer sees them
    (:func:`sim.completers.observation.observation_from_trial`, with the trial's completer seed)."""
    return PlanContext(observed=setup.partial[: setup.partial_unique].astype(np.float64),
                       observation=observation_from_trial(setup, trial_seed(seed, setup)),
                       cloud_is_observed=source.is_observation, source=name, alternatives=source.alternatives)


class PartialSource:
    """The observed partial cloud (its distinct points)."""

    name = "partial"

    def __call__(self, setup: TrialSetup) -> SourceCloud:
        return SourceCloud(setup.partial[: setup.partial_unique].astype(np.float64), setup.camera_position,
                           is_observation=True)


class OracleSource:
    """The ground-truth complete cloud sampled on the mesh at the settled pose."""

    name = "oracle"

    def __call__(self, setup: TrialSetup) -> SourceCloud:
        return SourceCloud(setup.complete.astype(np.float64), None)


DROPOUT = 0.2
"""Fraction of the distinct partial points each further variant of a trial's view drops
(``--completions-per-trial``)."""


def variant_seed(seed: int, setup: TrialSetup, k: int) -> int:
    """The seed of variant ``k`` of a trial's view (k = 0: the trial's own, :func:`trial_seed`)."""
    if k == 0:
        return trial_seed(seed, setup)
    return int(np.random.SeedSequence([seed, setup.class_index, setup.index, k]).generate_state(1)[0])


def partial_variants(setup: TrialSetup, k: int, seed: int) -> list[np.ndarray]:
    """``k`` partial clouds (n_points, 3) float32 of one view: the observed one, then ``k - 1`` test-time variants,
    each dropping a seeded :data:`DROPOUT` of the distinct points and padded back to n_points by the dataset's rule
    (:func:`sim.sensors.observe.resample_to`)."""
    out = [setup.partial.astype(np.float32)]
    distinct = setup.partial[: setup.partial_unique].astype(np.float64)
    for v in range(1, k):
        rng = np.random.default_rng(variant_seed(seed, setup, v))
        kept = distinct[rng.random(len(distinct)) >= DROPOUT]
        kept = kept if len(kept) else distinct
        out.append(resample_to(kept, len(setup.partial), rng).astype(np.float32))
    return out


class CompletionSource:
    """A trained completion model (``hgac.Completer``) run on the partial cloud and the RGB crop; with ``k > 1``
    also on ``k - 1`` variants of the partial cloud (:func:`partial_variants`), batched with the crop encoded
    once, as alternatives."""

    def __init__(self, name: str, checkpoint: str | Path, device: str = "cpu", k: int = 1, seed: int = 0):
        from hgac.completer import Completer

        self.name = name
        self.checkpoint = Path(checkpoint)
        self.completer = Completer.from_checkpoint(self.checkpoint, device=device)
        self.k, self.seed = k, seed

    def __call__(self, setup: TrialSetup) -> SourceCloud:
        from hgac.metrics import completion_metrics

        t0 = time.perf_counter()
        what = f"completion model {self.name}"
        if self.k == 1:
            clouds = [check_completion(self.completer(setup.partial.astype(np.float32), setup.rgb_crop), what)]
        else:  # K variants of one view: the crop is encoded once and shared (hgac.Completer.complete_views)
            out = self.completer.complete_views(partial_variants(setup, self.k, self.seed), setup.rgb_crop)
            clouds = [check_completion(c, what) for c in out]
        seconds = time.perf_counter() - t0
        cloud = clouds[0]
        metrics = {k: float(v[0]) for k, v in completion_metrics(cloud, setup.complete.astype(np.float64)).items()}
        return SourceCloud(cloud, None, seconds, metrics, alternatives=tuple(clouds[1:]))


def trial_seed(seed: int, setup: TrialSetup) -> int:
    """A completer's seed for one trial: from the run's seed and the trial's place (never the object's name)."""
    return int(np.random.SeedSequence([seed, setup.class_index, setup.index]).generate_state(1)[0])


class PluginSource:
    """A completer plugin (:mod:`hgac.plugins`), made once per worker process from its factory and the
    ``--model-arg`` pairs, run on each trial's observation. A completer that raises, or returns anything but finite
    (M, 3) points, fails that trial's condition (``crashed``, with the error); there is no fallback. With ``k > 1`` it
    also runs on the same observation with ``k - 1`` further seeds (:func:`variant_seed`): its own samples."""

    def __init__(self, name: str, plugin: Plugin, args: dict[str, str], seed: int = 0, k: int = 1):
        self.name = name
        self.seed = seed
        self.k = k
        self.completer = plugin.make(args)

    def __call__(self, setup: TrialSetup) -> SourceCloud:
        from hgac.metrics import completion_metrics

        t0 = time.perf_counter()
        clouds = [check_completion(self.completer(observation_from_trial(setup, variant_seed(self.seed, setup, v))),
                                   f"completer plugin {self.name}") for v in range(self.k)]
        seconds = time.perf_counter() - t0
        cloud = clouds[0]
        metrics = {k: float(v[0]) for k, v in completion_metrics(cloud, setup.complete.astype(np.float64)).items()}
        return SourceCloud(cloud, None, seconds, metrics, alternatives=tuple(clouds[1:]))


def make_source(name: str, checkpoint: str | Path | None = None, device: str = "cpu",
                model_args: tuple[tuple[str, str], ...] = (), model_version: str | None = None, seed: int = 0,
                k: int = 1):
    """The cloud source called ``name``: ``partial``, ``oracle``, a completer plugin (``MODULE:ATTR`` or a registered
    name, built with ``model_args``) or an hgac completion model (its ``checkpoint``, or the shipped one); ``k``
    completions per trial (the first planned on, the others as alternatives). Completions from files:
    :class:`benchmarks.grasp.files.FileSource`."""
    if name == "partial":
        return PartialSource()
    if name == "oracle":
        return OracleSource()
    if is_plugin_name(name) and shipped_model(name) is None:
        return PluginSource(name, load_plugin(name, model_version), dict(model_args), seed, k)
    return CompletionSource(name, model_checkpoint(name, checkpoint, verify=False), device, k, seed)

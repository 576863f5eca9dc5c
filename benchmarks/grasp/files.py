"""The file workflow, for a completion method that lives in another environment (its own torch, its own CUDA).

    python -m benchmarks.grasp export --protocol default [--objects KEY ...] [--trials N] [--seed S] --out OBS
    # ... the method reads OBS/observations/*.npz and writes OBS/completions/<id>.npy ...
    python -m benchmarks.grasp --model my_method --completions OBS

``export`` runs every trial's setup (drop, settle, observe: the same seeded trials the benchmark runs) and writes
what the camera saw, one file per trial, and a manifest; no ground truth, no object identity or pose in the files
a method reads. ``--completions OBS`` then grasps on one completion file per trial, named after the observation.

Layout of ``OBS`` (``format: hgac-grasp-observations``, version 1):

* ``observations/<id>.npz``, ``id`` = ``000000``, ``000001``, ... in the manifest's order: the fields of
  :class:`hgac.observation.CompletionObservation` under their names (``partial`` (N, 3) float64 world metres,
  ``rgb_crop``, ``K_crop``, ``depth`` float32 metres, ``K_depth``, ``T_world_camera``, ``table_height``, ``seed``,
  ``rgb``, ``K_rgb``); :func:`load_observation` reads one back as that type.
* ``manifest.json``: the format, the trial settings the observations were made with (``trial``: seed, view,
  noise, ...), and ``trials``: ``[{"id", "object", "trial"}]``, the benchmark's key from ids to trials. A method
  reads ``observations/`` only.
* ``completions/<id>.npy``: written by the method: one ``(M, 3)`` float array (any M >= 1) per observation,
  world frame, metres.

Every file is written atomically; an interrupted export resumes (files already written are kept).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks.grasp.sources import SourceCloud, trial_seed
from hgac.observation import CompletionObservation
from hgac.plugins import check_completion
from sim.completers.observation import observation_from_trial
from sim.tasks.task import grasp_task
from tooling.files import atomic_path, config_to_dict, read_json, sha256_file_cached, sha256_parts, write_json_atomic
from tooling.provenance import environment

FORMAT = "hgac-grasp-observations"
FORMAT_VERSION = 1
OBSERVATION_FIELDS = ("partial", "rgb_crop", "K_crop", "depth", "K_depth", "T_world_camera", "table_height", "seed",
                      "rgb", "K_rgb")


def trial_id(n: int) -> str:
    """The file stem of the ``n``-th trial of an export (manifest order)."""
    return f"{n:06d}"


def save_observation(path: Path, obs: CompletionObservation) -> None:
    """Write ``obs`` as an ``.npz`` of its fields (atomically)."""
    arrays = {k: getattr(obs, k) for k in OBSERVATION_FIELDS if getattr(obs, k) is not None}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def load_observation(path: str | Path) -> CompletionObservation:
    """The observation in one ``observations/<id>.npz`` file (validated as :class:`CompletionObservation` is)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"cannot read observation {path}: {exc}") from None
    missing = [k for k in OBSERVATION_FIELDS if k not in data and k not in ("rgb", "K_rgb")]
    if missing:
        raise ValueError(f"observation {path} lacks {', '.join(missing)}")
    data["table_height"], data["seed"] = float(data["table_height"]), int(data["seed"])
    return CompletionObservation(**data)


@dataclass(frozen=True)
class Export:
    """What ``export`` writes: the trials (objects x trials per object) of ``trial`` settings into ``out``."""

    objects: tuple[str, ...]
    trials_per_object: int
    trial: object
    """:class:`sim.tasks.trials.TrialConfig` of the trials."""
    out: Path
    progress: bool = True


def export_observations(export: Export) -> Path:
    """Run every trial's setup and write its observation and the manifest; returns the manifest's path."""
    trials = [{"id": trial_id(n), "object": key, "trial": i}
              for n, (key, i) in enumerate((k, i) for k in export.objects for i in range(export.trials_per_object))]
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "trial": config_to_dict(export.trial),
                "trials": trials, "completions": "completions/<id>.npy: (M, 3) float, world frame, metres"}
    manifest_path = export.out / "manifest.json"
    if manifest_path.is_file():  # resuming: the same trials only
        old = read_json(manifest_path, fix="it names the trials of this export: restore it, or use another --out")
        if {k: old.get(k) for k in ("format", "trial", "trials")} != {k: manifest[k] for k in ("format", "trial",
                                                                                               "trials")}:
            raise ValueError(f"{export.out} holds an export of other trials; use another --out")
    else:
        write_json_atomic(manifest_path, {**manifest, "created_with": environment()})
    obs_dir = export.out / "observations"
    todo = [t for t in trials if not (obs_dir / f"{t['id']}.npz").is_file()]
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc="export", unit="trial",
               disable=not export.progress)
    task, world = grasp_task(export.trial), None
    try:
        for t in todo:
            if world is None or world.key != t["object"]:
                if world is not None:
                    world.close()
                world = task.build_world(t["object"])
            setup = task.initialize_episode(world, t["trial"])
            save_observation(obs_dir / f"{t['id']}.npz",
                             observation_from_trial(setup, trial_seed(export.trial.seed, setup)))
            bar.update()
    finally:
        bar.close()
        if world is not None:
            world.close()
    return manifest_path


class CompletionFiles:
    """The completions a method wrote for an export (``OBS/completions/<id>.npy``), checked before any trial."""

    def __init__(self, folder: str | Path, trial_config, wanted: list[tuple[str, int]]):
        self.folder = Path(folder)
        manifest_path = self.folder / "manifest.json"
        if not manifest_path.is_file():
            raise ValueError(f"--completions {self.folder}: no manifest.json (make the folder with "
                             "`python -m benchmarks.grasp export ... --out DIR`)")
        manifest = read_json(manifest_path, fix="it names the trials of this export: restore it")
        if manifest.get("format") != FORMAT:
            raise ValueError(f"{manifest_path} is not an observation export (format {manifest.get('format')!r})")
        if manifest.get("trial") != config_to_dict(trial_config):
            differ = sorted(k for k in config_to_dict(trial_config)
                            if manifest["trial"].get(k) != config_to_dict(trial_config).get(k))
            raise ValueError(f"--completions {self.folder} was exported with other trial settings (differs in: "
                             f"{', '.join(differ)}); export with this run's --protocol and --seed")
        self.ids = {(t["object"], int(t["trial"])): t["id"] for t in manifest["trials"]}
        absent = [f"{k}:{i}" for k, i in wanted if (k, i) not in self.ids]
        if absent:
            raise ValueError(f"--completions {self.folder} has no observation of trials {_listing(absent)}")
        folder = self.folder / "completions"
        present = {p.stem for p in folder.glob("*.npy")} if folder.is_dir() else set()
        need = {self.ids[t] for t in wanted}
        missing, extra = sorted(need - present), sorted(present - set(self.ids.values()))
        bad = []
        for stem in sorted(need & present):
            try:
                check_completion(np.load(folder / f"{stem}.npy", allow_pickle=False), f"{stem}.npy")
            except ValueError as exc:
                bad.append(str(exc))
        problems = [f"missing {len(missing)}: {_listing([f'{m}.npy' for m in missing])}" if missing else "",
                    f"not from this export {len(extra)}: {_listing([f'{e}.npy' for e in extra])}" if extra else "",
                    f"malformed {len(bad)}: {_listing(bad)}" if bad else ""]
        problems = [p for p in problems if p]
        if problems:
            raise ValueError(f"{folder}: completion files {'; '.join(problems)} (one (M, 3) float .npy per "
                             "observation, named after it)")

    def fingerprint(self) -> str:
        """:func:`completions_fingerprint` of the folder (the run's identity records it)."""
        return completions_fingerprint(self.folder)

    def load(self, key: str, index: int) -> np.ndarray:
        stem = self.ids[(key, index)]
        return check_completion(np.load(self.folder / "completions" / f"{stem}.npy", allow_pickle=False),
                                f"{self.folder / 'completions' / stem}.npy")


def completions_fingerprint(folder: str | Path) -> str:
    """SHA-256 over every ``completions/<id>.npy`` file's name and bytes: other completions cannot resume here."""
    files = sorted((Path(folder) / "completions").glob("*.npy"))
    return sha256_parts(*(f"{f.name}:{sha256_file_cached(f)}" for f in files))


class FileSource:
    """Completions read from an export's ``completions/`` folder (:class:`CompletionFiles`), one per trial."""

    def __init__(self, name: str, files: CompletionFiles):
        self.name, self.files = name, files

    def __call__(self, setup):
        from hgac.metrics import completion_metrics

        cloud = self.files.load(setup.key, setup.index)
        metrics = {k: float(v[0]) for k, v in completion_metrics(cloud, setup.complete.astype(np.float64)).items()}
        return SourceCloud(cloud, None, 0.0, metrics)


def _listing(items: list[str], n: int = 5) -> str:
    return ", ".join(items[:n]) + (f" and {len(items) - n} more" if len(items) > n else "")


def manifest_trials(folder: str | Path) -> list[dict]:
    """The ``trials`` of an export's manifest (id, object, trial)."""
    return json.loads((Path(folder) / "manifest.json").read_text())["trials"]

"""The training loop: one model's run with exact resume (:class:`_Run`), :func:`train` for one model or one per
object, validation, metrics and RNG state. ``docs/training.md`` describes what a step does."""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from hgac.augment import yaw_augment
from hgac.data import ShapeNetViPCDataset, YCBCompleteDataset, open_dataset
from hgac.distributed import DistContext, global_batch_losses, init_distributed, shard, shard_sizes, wrap_model
from hgac.features import CachedImageFeatures
from hgac.losses import total_loss
from hgac.metrics import completion_metrics
from hgac.models import HGACNetConfig, create_model, model_config_for, resample_partial
from hgac.models.checkpoint import CheckpointError, read_checkpoint, restore_model_state, save_checkpoint
from hgac.normalize import partial_frame
from hgac.ops import chamfer_distance
from hgac.precision import autocast, outputs_to_float32
from hgac.train.config import TRAJECTORY_DEFAULTS, TRAJECTORY_FIELDS, RunSummary, TrainConfig
from hgac.train.geometry import BatchGeometry, GeometryCache
from tooling.files import atomic_write
from tooling.provenance import warn_if_different
from tooling.runfolder import RunFolder

METRICS = "metrics.jsonl"
LAST, BEST = "last.pt", "best.pt"


# ---------------------------------------------------------------------------------------------- helpers
def data_fingerprint(dataset: YCBCompleteDataset | ShapeNetViPCDataset) -> str:
    """What a resumed run must have been trained on: for a generated dataset, sha256 of its ``dataset.json`` and
    the sorted relative paths of the dataset's files; for ShapeNet-ViPC, of its list files and sampling settings
    (``fingerprint()`` of each reader)."""
    return dataset.fingerprint()


def _derive_seed(*values: int) -> int:
    return int(np.random.SeedSequence([int(v) for v in values]).generate_state(1)[0])


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, min_last: int = 1) -> list[list[int]]:
    """The batches (sample indices) of one epoch: a permutation drawn from ``(seed, epoch)`` only, cut into
    ``batch_size`` pieces; a last piece with fewer than ``min_last`` samples is dropped."""
    g = torch.Generator().manual_seed(_derive_seed(seed, 1, epoch))
    perm = torch.randperm(n, generator=g).tolist()
    batches = [perm[i:i + batch_size] for i in range(0, n, batch_size)]
    if batches and len(batches[-1]) < min_last:
        batches.pop()
    return batches


def _worker_init(worker_id: int) -> None:  # DataLoader seeds torch per worker from its generator
    s = torch.initial_seed() % 2**32
    np.random.seed(s)  # noqa: NPY002 - the legacy global RNG is what third-party code draws from
    random.seed(s)


def _loader(dataset: Dataset, batches: list[list[int]], seed_tag: tuple[int, ...], num_workers: int,
            pin_memory: bool = False) -> DataLoader:
    g = torch.Generator().manual_seed(_derive_seed(*seed_tag))  # a CPU generator: the sampler runs on the CPU
    return DataLoader(dataset, batch_sampler=batches, num_workers=num_workers, worker_init_fn=_worker_init,
                      generator=g, persistent_workers=False, pin_memory=pin_memory)


def _fit_points(partial: Tensor, n: int) -> Tensor:
    """Resample each cloud to the model's ``num_points`` (FPS if more, duplicates if fewer) when it differs."""
    if partial.shape[1] == n:
        return partial
    return torch.stack([resample_partial(p, n) for p in partial])


def _network_partial(model: nn.Module, batch: dict, device: torch.device) -> tuple[Tensor, Any]:
    """The batch's partial clouds as the model receives them (resampled to its ``num_points``, in the network
    frame) and that frame (similarity)."""
    partial = _fit_points(batch["partial"].to(device, non_blocking=True), model.config.num_points)
    # the dataset pads sparse views with duplicates after the distinct points: keep them out of the frame
    n_valid = batch["partial_unique"].to(device, non_blocking=True).clamp(max=partial.shape[1])
    frame = partial_frame(partial, n_valid)
    return frame.apply(partial), frame


def _network_clouds(model: nn.Module, batch: dict, device: torch.device) -> tuple[Tensor, Tensor]:
    """The batch's partial clouds and ground truths in the network frame, as :func:`_forward` computes them."""
    p, frame = _network_partial(model, batch, device)
    return p, frame.apply(batch["complete"].to(device, non_blocking=True))


def _forward(model: nn.Module, batch: dict, device: torch.device, cached: bool, net: nn.Module | None = None,
             precision: str = "fp32", geometry: GeometryCache | dict[str, Tensor] | None = None
             ) -> tuple[dict, Tensor, Any]:
    """Model outputs (float32), the ground truth in the network frame, and the frame (similarity) of the batch.

    ``net``: what to call for the forward pass (the DDP wrapper of ``model`` in training; ``model`` when None).
    ``precision``: ``bf16`` runs only the network under autocast; the frame and its application stay float32.
    ``geometry``: the input geometry to pass (``model.input_geometry``'s keywords, or a :class:`BatchGeometry`
    whose loss terms join the outputs), or a :class:`GeometryCache` to take it from (None: the model computes it).
    """
    net = model if net is None else net
    p, frame = _network_partial(model, batch, device)
    gt = frame.apply(batch["complete"].to(device, non_blocking=True))
    if isinstance(geometry, GeometryCache):
        geometry = geometry.for_batch(batch["path"], lambda: (p, gt), device)
    extra, loss_terms = (geometry.model, geometry.loss) if isinstance(geometry, BatchGeometry) else (geometry or {}, {})
    with autocast(device, precision):
        if model.image_encoder is None:
            out = net(p, **extra)
        elif cached:
            out = net(p, image_tokens=tuple(t.to(device, non_blocking=True) for t in batch["image_tokens"]), **extra)
        else:
            out = net(p, rgb=batch["rgb"].to(device, non_blocking=True), **extra)
    out = out if precision == "fp32" else outputs_to_float32(out)
    return {**out, **loss_terms}, gt, frame


@torch.no_grad()
def _evaluate_sums(model: nn.Module, dataset: Dataset, batch_size: int, device: torch.device, cached: bool,
                   indices: Sequence[int], precision: str, geometry: GeometryCache | None = None
                   ) -> tuple[float, float, float, int]:
    """(sum of ``L_CD2`` in the network frame, its sum in mm^2, the sum of F-Score@5 mm (metres, Euclidean), number
    of samples) over ``indices`` of ``dataset`` (``geometry``: a cache of the samples' input geometry, or None)."""
    was_training = model.training
    model.eval()
    total, total_mm2, total_f5, n = 0.0, 0.0, 0.0, 0
    indices = list(indices)
    loader = _loader(dataset, [indices[i:i + batch_size] for i in range(0, len(indices), batch_size)], (0, 2), 0,
                     pin_memory=device.type == "cuda")
    for batch in loader:
        out, gt, frame = _forward(model, batch, device, cached, precision=precision, geometry=geometry)
        cd = chamfer_distance(out["completion"], gt, reduction="none")
        total += float(cd.sum())
        total_mm2 += float((cd * frame.scale.reshape(-1) ** 2).sum()) * 1e6
        gt_m = batch["complete"].to(device)
        total_f5 += float(completion_metrics(frame.invert(out["completion"]), gt_m)["fscore@5mm"].sum())
        n += cd.shape[0]
    model.train(was_training)
    return total, total_mm2, total_f5, n


@torch.no_grad()
def evaluate(model: nn.Module, dataset: Dataset, batch_size: int = 32, device: str | torch.device = "cpu",
             cached: bool = False, *, indices: Sequence[int] | None = None,
             precision: str = "fp32", geometry: GeometryCache | None = None) -> dict[str, float]:
    """Mean ``L_CD2`` over a dataset (or its samples ``indices``), in the network frame (``cd``, unitless: the
    partial cloud's unit ball), in mm^2 after mapping back to metres (``cd_mm2``), F-Score@5 mm in metres
    (``fscore@5mm``, :func:`hgac.metrics.completion_metrics`, as ``hgac.evaluate`` reports it); ``n`` samples.
    ``geometry``: a :class:`~hgac.train.geometry.GeometryCache` of ``model`` to serve the input geometry from."""
    idx = range(len(dataset)) if indices is None else indices
    sums = _evaluate_sums(model, dataset, batch_size, torch.device(device), cached, idx, precision, geometry)
    return _means(*sums)


def _means(total: float, total_mm2: float, total_f5: float, n: float) -> dict[str, float]:
    n = round(n)
    return {"cd": total / max(n, 1), "cd_mm2": total_mm2 / max(n, 1), "fscore@5mm": total_f5 / max(n, 1), "n": n}


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Records of a ``metrics.jsonl`` (an unreadable last line, from a killed run, is skipped)."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _write_metrics(path: Path, records: list[dict[str, Any]]) -> None:
    with atomic_write(path, "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in records)


def _diff(a: dict[str, Any], b: dict[str, Any], keys: Sequence[str] | None = None) -> list[str]:
    keys = sorted(set(a) | set(b)) if keys is None else keys
    return [f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def capture_rng_state() -> dict[str, Any]:
    """The global RNG states: torch CPU, CUDA (all devices, when CUDA is initialised), numpy, python ``random``."""
    state: dict[str, Any] = {"torch": torch.random.get_rng_state(), "numpy": np.random.get_state(),  # noqa: NPY002
                             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state` (a CUDA state is restored only where CUDA is available)."""
    torch.random.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])  # noqa: NPY002 - the legacy global RNG is the state to restore
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------------------------- one run
class _Run:
    """One model's training: state, checkpoints, metrics (in one process, or as one rank of a torchrun job:
    ``ctx``, see :mod:`hgac.distributed`)."""

    def __init__(self, cfg: TrainConfig, objects: Sequence[str] | None, out: Path, name: str,
                 on_checkpoint: Callable[[Path, dict[str, Any]], None] | None, ctx: DistContext | None = None):
        self.cfg, self.out, self.name, self.on_checkpoint, self.ctx = cfg, out, name, on_checkpoint, ctx
        self.rank, self.world_size = (ctx.rank, ctx.world_size) if ctx is not None else (0, 1)
        self.is_main = self.rank == 0
        if ctx is not None:
            self.device = ctx.device  # cuda:LOCAL_RANK or cpu
        else:
            self.device = torch.device(cfg.device)
            if self.device.type == "cuda" and not torch.cuda.is_available():
                raise ValueError("--device cuda: CUDA is not available here")
        self.model_config = model_config_for(cfg.config, cfg.model_overrides, cfg.image_weights)
        # the test split's random ShapeNet-ViPC image views are drawn from seed 0, as hgac.evaluate draws them
        self.train_set = open_dataset(cfg.data, cfg.dataset, split="train", objects=objects,
                                      object_split=cfg.object_split, frame=cfg.frame, seed=cfg.seed,
                                      split_rule=cfg.split_rule)
        self.val_set = open_dataset(cfg.data, cfg.dataset, split="test", objects=objects,
                                    object_split=cfg.object_split, frame=cfg.frame, seed=0, split_rule=cfg.split_rule)
        if self.train_set.kind == "shapenet-vipc":
            if cfg.yaw_augmentation:
                raise ValueError("--yaw-augmentation turns the clouds about the z axis of the YCB world frame; "
                                 "ShapeNet-ViPC has no such frame (its image views already vary the pose)")
            if cfg.image_features is not None:
                raise ValueError("--image-features: a feature cache holds one image per sample, while "
                                 "ShapeNet-ViPC draws a new image view every epoch")
        if len(self.train_set) == 0:
            raise ValueError(f"no training samples for {name} in {cfg.data}")
        # every sample read before step 1: a damaged one is named now, not an epoch later at its first use
        show = cfg.progress and self.rank == 0
        self.train_set.check(progress=show)
        self.val_set.check(progress=show)
        self.data_fingerprint = data_fingerprint(self.train_set)
        self.cached = cfg.image_features is not None
        # the seed fixes every initial weight (a random frozen Swin's too, CPU-independently)
        self.model = create_model(self.model_config, seed=cfg.seed).to(self.device)
        train_data: Dataset = self.train_set
        val_data: Dataset = self.val_set
        if self.cached:
            enc = self.model.image_encoder
            if enc is None:
                raise ValueError(f"--image-features: config {cfg.config!r} has no image branch")
            if not enc.cacheable:
                raise ValueError(f"--image-features: the image encoder of {cfg.config!r} is trainable (EGIINet's "
                                 "patch embedding, or image_fallback='trainable-small'), its tokens cannot be cached")
            fp = enc.fingerprint()
            train_data = CachedImageFeatures(self.train_set, cfg.image_features, fp)
            val_data = CachedImageFeatures(self.val_set, cfg.image_features, fp) if len(self.val_set) else self.val_set
        self.train_data, self.val_data = train_data, val_data
        self.min_last = 2 if self.model_config.closs_active else 1
        if self.model_config.closs_active and min(cfg.batch_size, len(self.train_set)) < 2:
            raise ValueError(f"C-Loss needs batches of at least 2 samples; batch_size {cfg.batch_size}, "
                             f"{len(self.train_set)} training samples")
        self.steps_per_epoch = len(epoch_batches(len(self.train_set), cfg.batch_size, cfg.seed, 0, self.min_last))
        self.total_steps = self.steps_per_epoch * cfg.epochs
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        milestones = (sorted({max(1, round(m * self.total_steps)) for m in cfg.lr_milestones})
                      if cfg.lr_schedule == "step" else [])
        self.milestones = milestones
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(self.optimizer, milestones=milestones,
                                                              gamma=cfg.lr_gamma)
        self.epoch, self.batch_in_epoch, self.step = 0, 0, 0
        self.best_val_cd: float | None = None
        self.best_epoch: int | None = None
        self.val_cd: float | None = None
        self.last_loss: float | None = None
        self.trajectory = {k: cfg.to_dict()[k] for k in TRAJECTORY_FIELDS}
        self.trajectory["cached_image_features"] = self.cached
        self.net: nn.Module = self.model  # what the training forward pass calls: the DDP wrapper under torchrun
        # each sample's FPS, first kNN graph and the loss's copied-point neighbours, kept from its first use
        self.geometry = GeometryCache(self.model) if cfg.geometry_cache else None

    # ------------------------------------------------------------------ checkpoints
    def _training_state(self, full: bool) -> dict[str, Any]:
        state = {"frame": self.cfg.frame, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch, "step": self.step,
                 "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
                 "data_fingerprint": self.data_fingerprint, "objects": list(self.train_set.objects),
                 "train_config": self.cfg.to_dict(), "trajectory": self.trajectory, "val_cd": self.val_cd,
                 "best_val_cd": self.best_val_cd, "best_epoch": self.best_epoch, "model_seed": self.cfg.seed,
                 "world_size": self.world_size}
        if full:
            state.update(optimizer=self.optimizer.state_dict(), scheduler=self.scheduler.state_dict(),
                         rng=capture_rng_state(), last_loss=self.last_loss)
        return state

    def _save(self, name: str, full: bool = True) -> Path:
        """Write ``OUT/name``. Under torchrun every rank calls this at the same point: rank 0 writes the file (the
        unwrapped module's weights, every rank's RNG states) and the others wait for it at a barrier."""
        path = self.out / name
        rng_ranks = self.ctx.gather_objects(capture_rng_state()) if full and self.ctx is not None else None
        if self.is_main:
            training = self._training_state(full)
            if rng_ranks is not None:
                training["rng_ranks"] = rng_ranks
            save_checkpoint(path, self.model, self.model_config.to_dict(), self.cfg.config, training=training)
        if self.ctx is not None:
            self.ctx.barrier()
        if self.is_main and name == LAST and self.on_checkpoint is not None:
            self.on_checkpoint(path, {"step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch})
        return path

    def _seed(self, *extra: int) -> None:
        """Seed the global RNGs: one process (and rank 0) from ``seed`` alone, rank ``r > 0`` from
        ``(seed, r, *extra)`` so that the ranks draw different numbers."""
        s = self.cfg.seed if self.rank == 0 and not extra else _derive_seed(self.cfg.seed, 5, self.rank, *extra)
        random.seed(s)
        np.random.seed(s % 2**32)  # noqa: NPY002 - the global RNG, saved in checkpoints
        torch.manual_seed(s)

    def resume(self, path: Path) -> bool:
        """Restore the checkpoint ``path`` (``OUT/last.pt``, found by :meth:`RunFolder.resume`): the check that it was
        trained with this model config, data and trajectory settings, then its state. It stays here, not in the
        torch-free :class:`~tooling.runfolder.RunFolder`: the identity it checks is inside the checkpoint (a torch
        file), and the model config and data fingerprint it compares exist only once the run is built."""
        payload = read_checkpoint(path, map_location="cpu")
        training = payload.get("training") or {}
        want = self.model_config.to_dict()
        problems = []
        if payload.get("model_name") != self.cfg.config:
            problems.append(f"model config name: checkpoint {payload.get('model_name')!r} vs now {self.cfg.config!r}")
        saved = payload.get("model_config") or {}
        try:  # a field added since the checkpoint was written (e.g. EGIINet's) takes its default, as in load_model
            saved = HGACNetConfig.from_dict(saved).to_dict()
        except (ValueError, TypeError):
            pass  # compared as it is: the differences are then listed
        problems += _diff(saved, want)
        if problems:
            raise CheckpointError(f"--resume: {path} was trained with another model config: " + "; ".join(problems[:8]))
        if training.get("data_fingerprint") != self.data_fingerprint:
            raise CheckpointError(f"--resume: {path} was trained on other data (data fingerprint "
                                  f"{str(training.get('data_fingerprint'))[:16]}... vs {self.data_fingerprint[:16]}... "
                                  f"for {self.cfg.data}, objects {list(self.train_set.objects)}; checkpoint objects "
                                  f"{training.get('objects')})")
        diffs = _diff({**TRAJECTORY_DEFAULTS, **(training.get("trajectory") or {})}, self.trajectory,
                      list(self.trajectory))
        if diffs:
            raise CheckpointError(f"--resume: {path} was trained with other settings, so it cannot continue exactly: "
                                  + "; ".join(diffs) + " (use another --out to start a new run)")
        if "optimizer" not in training:
            raise CheckpointError(f"--resume: {path} holds no optimizer state (a weights-only checkpoint)")
        # another machine or library version continues the run, but not bit for bit (docs/portability.md)
        warn_if_different(f"--resume: {path}", payload.get("environment"))
        restore_model_state(self.model, payload, path)
        self.optimizer.load_state_dict(training["optimizer"])
        self.scheduler.load_state_dict(training["scheduler"])
        self.epoch, self.batch_in_epoch, self.step = training["epoch"], training["batch_in_epoch"], training["step"]
        rng_ranks = training.get("rng_ranks")
        if rng_ranks is not None and len(rng_ranks) == self.world_size:
            restore_rng_state(rng_ranks[self.rank])
        elif self.rank == 0:  # a single-process checkpoint, or one of another number of processes
            restore_rng_state(training["rng"])
        else:
            self._seed(self.step)
        self.best_val_cd, self.best_epoch = training.get("best_val_cd"), training.get("best_epoch")
        self.val_cd, self.last_loss = training.get("val_cd"), training.get("last_loss")
        # metrics written after the checkpoint (by the run that was killed) are dropped: they will be redone
        if self.is_main:
            records = read_metrics(self.out / METRICS)
            kept = [r for r in records if (r.get("kind") == "train" and r.get("step", 0) <= self.step)
                    or (r.get("kind") == "val" and r.get("epoch", 0) < self.epoch)]
            _write_metrics(self.out / METRICS, kept)
        return True

    # ------------------------------------------------------------------ loop
    def _log(self, record: dict[str, Any]) -> None:
        if not self.is_main:
            return
        with open(self.out / METRICS, "a") as fh:
            fh.write(json.dumps(record) + "\n")

    def _validate(self) -> None:
        if len(self.val_set) == 0:
            self.val_cd = None
            return
        if self.ctx is None:
            m = evaluate(self.model, self.val_data, self.cfg.batch_size, self.device, self.cached,
                         precision=self.cfg.precision, geometry=self.geometry)
        else:  # each rank a contiguous slice of the test split; the sums are reduced: the single-process means
            sizes = shard_sizes(len(self.val_data), self.world_size)
            start = sum(sizes[:self.rank])
            sums = _evaluate_sums(self.model, self.val_data, self.cfg.batch_size, self.device, self.cached,
                                  range(start, start + sizes[self.rank]), self.cfg.precision, self.geometry)
            m = _means(*self.ctx.all_reduce_sum(sums))
        self.val_cd = m["cd"]
        self._log({"kind": "val", "epoch": self.epoch, "step": self.step, **m})
        if self.best_val_cd is None or m["cd"] < self.best_val_cd:
            self.best_val_cd, self.best_epoch = m["cd"], self.epoch

    def _end_epoch(self) -> None:
        # the epoch's weights are kept before validation reads the test split: a failure there resumes from here
        # (batch_in_epoch = all batches, so the resumed run validates this epoch, as a straight run does)
        self._save(LAST)
        self._validate()
        improved = self.best_epoch == self.epoch and self.val_cd is not None
        self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        if improved:  # before last.pt: a run killed in between redoes this epoch and rewrites best.pt
            self._save(BEST, full=False)
        self._save(LAST)

    def run(self) -> RunSummary:
        """Train to the end (or ``max_steps``) in the :class:`~tooling.runfolder.RunFolder` ``OUT``, holding its lock: a
        second run into the same folder is refused instead of overwriting its checkpoints. (Under torchrun the ranks
        share the folder and do not lock it.)"""
        busy = f"another hgac.train run is writing to {self.out}: wait for it, or choose another --out"
        with RunFolder(self.out, busy=busy, lock=self.ctx is None) as folder:
            return self._run(folder)

    def _run(self, folder: RunFolder) -> RunSummary:
        cfg = self.cfg
        resumed = folder.resume(LAST, allowed=cfg.resume, check=self.resume, refuse=lambda _path: CheckpointError(
            f"{self.out} already holds a run ({LAST}): pass --resume to continue it, or choose another --out"))
        if not resumed:
            self._seed()
            if self.is_main:
                _write_metrics(self.out / METRICS, [])
        if self.is_main:
            with folder.atomic_write("train_config.json", "w") as fh:
                fh.write(json.dumps(cfg.to_dict(), indent=1) + "\n")
        if self.ctx is not None:  # after the resume: every rank holds the same weights already
            self.net = wrap_model(self.model, self.ctx)
        self.net.train()
        pin = self.device.type == "cuda"
        stop = cfg.max_steps is not None and self.step >= cfg.max_steps
        while self.epoch < cfg.epochs and not stop:
            if hasattr(self.train_set, "set_epoch"):  # ShapeNet-ViPC: this epoch's image views, from (seed, epoch)
                self.train_set.set_epoch(self.epoch)
            batches = epoch_batches(len(self.train_set), cfg.batch_size, cfg.seed, self.epoch, self.min_last)
            todo = batches[self.batch_in_epoch:]
            tag = (cfg.seed, 3, self.epoch, self.batch_in_epoch) + ((self.rank,) if self.rank else ())
            if self.ctx is None:
                local, sizes = todo, [None] * len(todo)
            else:  # this rank's contiguous slice of every global batch
                local = [shard(b, self.rank, self.world_size)[0] for b in todo]
                sizes = [shard_sizes(len(b), self.world_size) for b in todo]
            loader = _loader(self.train_data, local, tag, cfg.num_workers, pin_memory=pin)
            bar = tqdm(total=len(batches), initial=self.batch_in_epoch, disable=not (cfg.progress and self.is_main),
                       leave=False, desc=f"{self.name} epoch {self.epoch + 1}/{cfg.epochs}", dynamic_ncols=True)
            for batch, batch_sizes in zip(loader, sizes, strict=True):
                lr = self.optimizer.param_groups[0]["lr"]
                # FPS and kNN of the unturned clouds, cached or not: a turn keeps every distance, and the turned
                # float32 clouds' own indices would differ only where the rounding of the turn flips a near-tie
                geometry = None
                if self.geometry is not None:
                    geometry = self.geometry.for_batch(
                        batch["path"], lambda b=batch: _network_clouds(self.model, b, self.device), self.device)
                elif cfg.yaw_augmentation:
                    geometry = self.model.input_geometry(_network_partial(self.model, batch, self.device)[0])
                if cfg.yaw_augmentation:
                    batch = yaw_augment(batch, cfg.seed, self.epoch)
                out, gt, _ = _forward(self.model, batch, self.device, self.cached, self.net, cfg.precision, geometry)
                if self.ctx is None:
                    losses = total_loss(out, gt, self.model_config)
                    loss = losses["loss"]
                    values = {k: float(v.detach()) for k, v in losses.items()}
                else:  # the global batch's loss; every rank gets the same values
                    loss, values = global_batch_losses(out, gt, self.model_config, self.ctx, batch_sizes)
                if not math.isfinite(values["loss"]):
                    raise FloatingPointError(f"{self.name}: loss is {values['loss']} at step {self.step + 1} "
                                             f"(lr {lr:g}): training diverged; lower --lr")
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                self.scheduler.step()
                self.step += 1
                self.batch_in_epoch += 1
                self.last_loss = values["loss"]
                record = {"kind": "train", "epoch": self.epoch, "step": self.step, "lr": lr, **values}
                self._log(record)
                bar.update(1)
                bar.set_postfix(loss=f"{record['loss']:.4g}", cd=f"{record['cd']:.4g}")
                stop = cfg.max_steps is not None and self.step >= cfg.max_steps
                at_end = self.batch_in_epoch >= len(batches)
                if not at_end and (stop or (cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0)):
                    self._save(LAST)
                if stop:
                    break
            bar.close()
            if self.batch_in_epoch >= len(batches):
                self._end_epoch()
        return RunSummary(self.name, self.out, self.step, self.epoch, self.last_loss, self.val_cd, self.best_val_cd,
                          self.best_epoch)


def train(cfg: TrainConfig, *, on_checkpoint: Callable[[Path, dict[str, Any]], None] | None = None,
          ) -> list[RunSummary]:
    """Run the training ``cfg`` describes: one model on the selected objects, or one per object (``per_object``).

    Under torchrun (``WORLD_SIZE > 1``) this process is one rank of a data-parallel run (:mod:`hgac.distributed`):
    it joins the process group on the first call (or uses the default group when one is initialised already) and
    stays in it until it exits; every rank returns the same summaries.
    ``on_checkpoint(path, {"step", "epoch", "batch_in_epoch"})`` is called after every ``last.pt`` write (on
    rank 0 only).
    Returns one :class:`RunSummary` per model.
    """
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    ctx = init_distributed(cfg.device)  # None unless started by torchrun with several processes
    if cfg.per_object:
        keys = open_dataset(cfg.data, cfg.dataset, split="all", objects=cfg.objects or None,
                            object_split=cfg.object_split, split_rule=cfg.split_rule).objects
        return [_Run(cfg, [k], cfg.out / k, k, on_checkpoint, ctx).run() for k in keys]
    return [_Run(cfg, list(cfg.objects) or None, cfg.out, "all", on_checkpoint, ctx).run()]

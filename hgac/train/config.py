"""The settings of a training run (:class:`TrainConfig`, from which the ``python -m hgac.train`` command line is
generated) and the fields that fix its optimisation trajectory."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hgac.data import DATASETS
from hgac.data.ycb_complete import OBJECT_SPLITS, SPLIT_RULES
from hgac.precision import PRECISIONS
from tooling.cli import build_parser as build_config_parser
from tooling.cli import option, parsed_fields
from tooling.files import config_to_dict

DESCRIPTION = ("Training of HGACNet (and its ablations / baselines) on a YCB-Complete-style dataset or on "
               "ShapeNet-ViPC.")
LR_SCHEDULES = ("step", "constant")
PAPER_MILESTONES = (0.125, 0.2, 0.3, 0.5)  # the paper's epochs 50, 80, 120, 200 of ~400
METRICS = "metrics.jsonl"
LAST, BEST = "last.pt", "best.pt"

#: named training recipes: the TrainConfig fields each sets (``--recipe NAME``: these become the defaults, and any
#: flag given on the command line still wins)
RECIPES: dict[str, dict[str, Any]] = {
    # the paper's ShapeNet-ViPC protocol: class-specific models (one per category), Adam, batch 32, ~400 epochs,
    # x0.1 at epochs 50/80/120/200; lr 1e-3 as both references (the paper prints 0.1, docs/training.md); the
    # references' view frame; the paper-sized model; the categories: the protocol's 8 (the reader's default)
    "shapenet-vipc": dict(dataset="shapenet-vipc", config="hgacnet", per_object=True, epochs=400, batch_size=32,
                          lr=1e-3, lr_schedule="step", lr_milestones=PAPER_MILESTONES, lr_gamma=0.1, weight_decay=0.0,
                          frame="camera"),
}


@dataclass
class TrainConfig:
    """Every setting of a training run (the CLI of ``python -m hgac.train`` maps 1:1 to these fields)."""

    data: Path = option(None, "dataset folder: made by `python -m sim.generate` (holds dataset.json), or "
                              "ShapeNet-ViPC's (holds ShapeNetViPC-Partial, -GT, -View and the list files)",
                        required=True)
    dataset: str = option("auto", "what --data holds: 'ycb-complete', 'shapenet-vipc', or 'auto' (told apart by "
                                  "the layout)", choices=DATASETS)
    recipe: str | None = option(None, "named recipe whose settings become the defaults (flags given still win): "
                                      + ", ".join(RECIPES), choices=tuple(RECIPES))
    config: str = option("hgacnet-cpu", "named model config (hgac.models.list_models())")
    model_overrides: dict[str, Any] = option({}, "JSON object of HGACNetConfig fields to change, e.g. "
                                               "'{\"decoder_branches\": 2}'")
    objects: tuple[str, ...] = option((), "catalog keys (ShapeNet-ViPC: category names) to train on (none: every "
                                          "object of the dataset; ShapeNet-ViPC: its 8 protocol categories)")
    object_split: str | None = option(None, "keep only the paper's 'known' or 'unknown' objects",
                                    choices=OBJECT_SPLITS)
    split_rule: str | None = option(None, "which of the dataset's train/test rules to train and validate on: "
                                          "'index' (every 5th sample: a single-sample dataset's), 'frame' (20% of "
                                          "an object's frames at random) or 'sequence' (20% of its sequences "
                                          "whole; both of a sequence dataset); default: the dataset's first",
                                    choices=SPLIT_RULES)
    frame: str = option("world", "frame the clouds are given to the model in: the dataset's z-up 'world' or the "
                                "OpenCV 'camera' frame (partial_frame removes translation and scale, not rotation)",
                      choices=("world", "camera"))
    yaw_augmentation: bool = option(False, "turn each training sample's clouds by a random angle about the world's "
                                         "vertical axis, a new angle every epoch (needs --frame world; the image "
                                         "stays valid, see hgac.augment)")
    per_object: bool = option(False, "train one model per object (ShapeNet-ViPC: per category; class-specific, as "
                                     "the paper) into OUT/<key>/")
    epochs: int = option(20, "epochs (the paper's YCB-Complete protocol: 20)")
    batch_size: int = option(32, "batch size (paper: 32)")
    lr: float = option(1e-3, "initial Adam learning rate (references: 1e-3; the paper prints 0.1)")
    lr_schedule: str = option("step", "'step': x lr_gamma at each milestone; 'constant'", choices=LR_SCHEDULES)
    lr_milestones: tuple[float, ...] = option(PAPER_MILESTONES, "step-decay milestones as fractions of all "
                                                              "training steps (0.125 0.2 0.3 0.5: the paper's epochs "
                                                              "50/80/120/200 of 400)")
    lr_gamma: float = option(0.1, "step-decay factor")
    weight_decay: float = option(0.0, "Adam weight decay")
    seed: int = option(0, "seed of the model init (and of a random frozen image encoder), batch order, RNGs")
    out: Path = option(Path("runs/train"), "output folder: last.pt, best.pt, metrics.jsonl (OUT/<key>/ per object)")
    resume: bool = option(False, "continue from OUT/last.pt exactly (refused for another config / data / schedule)")
    checkpoint_every: int = option(0, "also write last.pt every N optimizer steps (0: only at epoch ends)")
    image_features: Path | None = option(None, "feature cache of `python -m hgac.features` (the Swin never runs)")
    image_weights: Path | None = option(None, "image-encoder weights file (sets the config's image_weights_path)")
    device: str = option("cpu", "torch device (under torchrun: cuda:LOCAL_RANK for each process)",
                       choices=("cpu", "cuda"))
    precision: str = option("fp32", "forward-pass precision: 'fp32', or 'bf16' (bfloat16 autocast; weights, optimizer "
                                  "and losses stay float32)", choices=PRECISIONS)
    num_threads: int | None = option(None, "torch.set_num_threads (1 is fastest on a busy 2-core machine)",
                                     flag=("--threads", "--num-threads"))  # the second: recorded train commands
    num_workers: int = option(0, "DataLoader worker processes")
    max_steps: int | None = option(None, "stop after this many optimizer steps in all (checkpoint kept; the lr "
                                       "schedule still spans all epochs, so a resumed run continues exactly)")
    geometry_cache: bool = option(True, "compute each partial cloud's FPS and first kNN graph once and reuse them "
                                  "every epoch (same outputs; --no-geometry-cache recomputes them every step)")
    progress: bool = option(True, "tqdm progress bar")

    def __post_init__(self) -> None:
        self.data = Path(self.data) if self.data is not None else None
        self.out = Path(self.out)
        self.image_features = Path(self.image_features) if self.image_features is not None else None
        self.image_weights = Path(self.image_weights) if self.image_weights is not None else None
        self.objects = tuple(self.objects)
        self.lr_milestones = tuple(float(m) for m in self.lr_milestones)
        self.model_overrides = dict(self.model_overrides)

        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"TrainConfig: {msg}")

        need(self.data is not None, "data (the dataset folder) is required")
        need(self.dataset in DATASETS, f"dataset must be one of {DATASETS}, got {self.dataset!r}")
        need(self.recipe is None or self.recipe in RECIPES,
             f"recipe must be one of {', '.join(RECIPES)} or None, got {self.recipe!r}")
        need(self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}")
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(self.lr > 0 and math.isfinite(self.lr), f"lr must be > 0, got {self.lr}")
        need(self.lr_schedule in LR_SCHEDULES, f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        need(all(0 < m <= 1 for m in self.lr_milestones) and list(self.lr_milestones) == sorted(self.lr_milestones),
             f"lr_milestones must be increasing fractions in (0, 1], got {self.lr_milestones}")
        need(0 < self.lr_gamma <= 1, f"lr_gamma must be in (0, 1], got {self.lr_gamma}")
        need(self.weight_decay >= 0, f"weight_decay must be >= 0, got {self.weight_decay}")
        need(self.checkpoint_every >= 0, f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        need(self.max_steps is None or self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")
        need(self.num_workers >= 0, f"num_workers must be >= 0, got {self.num_workers}")
        need(self.num_threads is None or self.num_threads >= 1, f"num_threads must be >= 1, got {self.num_threads}")
        need(self.object_split in (None, *OBJECT_SPLITS), f"object_split must be one of {OBJECT_SPLITS} or None")
        need(self.split_rule in (None, *SPLIT_RULES), f"split_rule must be one of {SPLIT_RULES} or None")
        need(self.frame in ("world", "camera"), f"frame must be 'world' or 'camera', got {self.frame!r}")
        need(not self.yaw_augmentation or self.frame == "world",
             "yaw_augmentation turns the clouds about the world's vertical axis: it needs frame 'world'")
        need(self.precision in PRECISIONS, f"precision must be one of {PRECISIONS}, got {self.precision!r}")

    @classmethod
    def from_recipe(cls, recipe: str, **fields: Any) -> TrainConfig:
        """The config of a named recipe (:data:`RECIPES`), with ``fields`` changed."""
        if recipe not in RECIPES:
            raise ValueError(f"TrainConfig: recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
        return cls(**{**RECIPES[recipe], "recipe": recipe, **fields})

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict (paths as strings, tuples as lists)."""
        return config_to_dict(self)


# settings that determine the optimisation trajectory: a resumed run must have the same ones
# (not the number of processes: N processes follow the single-process trajectory, so a resume may change it)
TRAJECTORY_FIELDS = ("frame", "epochs", "batch_size", "lr", "lr_schedule", "lr_milestones", "lr_gamma", "weight_decay",
                     "seed", "precision", "yaw_augmentation")
# what a checkpoint written before a field existed ran with
TRAJECTORY_DEFAULTS = {"precision": "fp32", "yaw_augmentation": False}


@dataclass
class RunSummary:
    """What one training run (one model) ended with."""

    name: str
    out: Path
    step: int
    epochs_done: int
    last_loss: float | None
    val_cd: float | None
    best_val_cd: float | None
    best_epoch: int | None


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of :class:`TrainConfig` (one ``--flag-name`` per field, :mod:`tooling.cli`)."""
    return build_config_parser(TrainConfig, "python -m hgac.train", DESCRIPTION)


def config_from_args(argv: Sequence[str] | None = None) -> TrainConfig:
    """The config of a command line; with ``--recipe NAME``, the recipe's settings are the defaults of the other
    flags (a flag given still wins)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--recipe")
    recipe = pre.parse_known_args(argv)[0].recipe
    parser = build_parser()
    if recipe in RECIPES:  # another name is refused by the full parser (its choices)
        parser.set_defaults(**{k: list(v) if isinstance(v, tuple) else v for k, v in RECIPES[recipe].items()})
    return TrainConfig(**parsed_fields(TrainConfig, parser.parse_args(argv)))

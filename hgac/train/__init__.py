"""Training of HGACNet (and its ablations / baselines) on a YCB-Complete-style dataset.

    python -m hgac.train --data DIR --config hgacnet-cpu [--per-object] [--epochs 20] [--out runs/x] [--resume]

Everything the command does is set by :class:`TrainConfig`; the CLI is generated from its fields (one flag per
field, ``--lr-milestones`` for ``lr_milestones`` and so on). See ``docs/training.md``.

* Loss: :func:`hgac.losses.total_loss` (0.8 L_CD2 + 0.2 C-Loss), computed in the network frame:
  :func:`hgac.normalize.partial_frame` of the partial cloud, the ground truth mapped by the same similarity.
* Adam; lr 1e-3 by default, decayed x ``lr_gamma`` at ``lr_milestones`` (fractions of the total number of steps:
  0.125, 0.2, 0.3, 0.5 are the paper's epochs 50, 80, 120, 200 of 400), stepped per optimizer step.
* Batches: a permutation of the training split per epoch drawn from ``(seed, epoch)`` alone; the last partial
  batch is kept unless it has a single sample while C-Loss is active (InfoNCE needs two).
* Validation on the test split after every epoch: Chamfer ``L_CD2`` in the network frame (and in mm^2 after
  mapping back to metres), in ``OUT/metrics.jsonl`` with one record per training step.
* Checkpoints (:mod:`hgac.models.checkpoint`): ``OUT/last.pt`` after every epoch and every ``checkpoint_every`` steps,
  with the optimizer, scheduler, RNG states and the position in the epoch, so ``--resume`` continues exactly;
  ``OUT/best.pt`` (lowest validation CD, weights only). The frozen image encoder is left out of both when it can
  be rebuilt (from the seed or the weights file).
* Several processes: ``torchrun --nproc-per-node N -m hgac.train ...`` trains with DistributedDataParallel
  (gloo on CPU, nccl on CUDA, one GPU per process); ``--batch-size`` stays the GLOBAL batch and the run gives
  the single-process loss curve, validations and checkpoints up to float rounding (:mod:`hgac.distributed`).
* ``--precision bf16``: the forward passes (training and validation) under bfloat16 autocast; weights, Adam
  state, losses and the network-frame maps stay float32 (:mod:`hgac.precision`).
"""

from hgac.train.command import cli, main
from hgac.train.config import (
    LR_SCHEDULES,
    PAPER_MILESTONES,
    TRAJECTORY_FIELDS,
    RunSummary,
    TrainConfig,
    build_parser,
    config_from_args,
)
from hgac.train.loop import (
    capture_rng_state,
    data_fingerprint,
    epoch_batches,
    evaluate,
    read_metrics,
    restore_rng_state,
    train,
)

__all__ = [
    "LR_SCHEDULES",
    "PAPER_MILESTONES",
    "TRAJECTORY_FIELDS",
    "RunSummary",
    "TrainConfig",
    "build_parser",
    "capture_rng_state",
    "cli",
    "config_from_args",
    "data_fingerprint",
    "epoch_batches",
    "evaluate",
    "main",
    "read_metrics",
    "restore_rng_state",
    "train",
]

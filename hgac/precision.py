"""Numeric precision of the models' forward pass: ``fp32`` or ``bf16`` (``torch.autocast``).

``bf16`` runs the network under ``torch.autocast(device_type, dtype=torch.bfloat16)`` (``cpu`` or ``cuda``):
matrix products, linear layers and attention in bfloat16 (8 significant bits, relative rounding ~4e-3),
everything else as autocast decides. The weights stay float32 (an fp32 checkpoint serves both precisions) and
what is computed outside the network stays float32 or float64:

* the network frame and its inverse (:func:`hgac.normalize.partial_frame`, ``Similarity.invert``): computed
  before / after the forward pass, in the caller's dtype (the Completer uses float64);
* the losses and metrics (Chamfer, C-Loss, F-Score): the model outputs are cast to float32 with
  :func:`outputs_to_float32` and the losses are computed outside the autocast region;
* the nearest-neighbour searches of :mod:`hgac.ops` inside the network search in at least float32 with
  autocast disabled (the squared distance of each found pair is then recomputed in the input's dtype).
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["PRECISIONS", "autocast", "check_precision", "outputs_to_float32"]

PRECISIONS = ("fp32", "bf16")


def check_precision(precision: object) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else ``ValueError``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return str(precision)


def autocast(device: torch.device | str, precision: str) -> contextlib.AbstractContextManager[Any]:
    """The context to run a forward pass in: bfloat16 autocast on ``device``'s type for ``bf16``, nothing for
    ``fp32``."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


def outputs_to_float32(outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """A model's output dict with every floating tensor in float32 (integer tensors, e.g. indices, unchanged)."""
    return {k: v.float() if isinstance(v, Tensor) and v.is_floating_point() else v for k, v in outputs.items()}

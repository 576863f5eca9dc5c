"""CPU-independent random weights for the frozen random image encoder.

Why this exists: torch's CPU random kernels (``normal_``, ``trunc_normal_``'s ``erfinv``) are vectorised per
instruction set, so ``torch.manual_seed(S)`` followed by building a Swin gives other weights under AVX-512,
AVX2 and the scalar ``default`` kernels (``ATEN_CPU_CAPABILITY``). A frozen random encoder that a checkpoint
rebuilds from its seed must give the same weights on every machine, every thread count and every numpy /
torch version, so its values come from this module instead: integer arithmetic and IEEE-754 operations that
are exactly rounded (no transcendental functions, no reductions), nothing else.

The generator (version ``"splitmix64-uniform-v1"``), fully specified here so it can be reimplemented:

* the key of a tensor is the first 8 bytes (little endian) of ``sha256(f"{VERSION}|{seed}|{name}")``, where
  ``name`` is the tensor's state-dict key in the backbone; tensors are independent of each other and of the
  order in which modules are built;
* element ``i`` (row-major) is ``z = splitmix64(key + (i + 1) * 0x9E3779B97F4A7C15 mod 2**64)``, then
  ``u = (z >> 11) * 2**-53`` (exact, in ``[0, 1)``), then ``float32((2 u - 1) * bound)`` (one rounding of a
  float64 product, then one rounding to float32);
* ``bound`` by tensor, matching the standard deviation of timm's / torch's own initialisation with a uniform
  distribution: ``nn.Linear`` weight and Swin's ``relative_position_bias_table``: ``0.02 * sqrt(3)`` (timm's
  ``trunc_normal_(std=0.02)`` has std ~0.0176, close enough for random features); ``nn.Conv2d`` weight and bias:
  ``1 / sqrt(fan_in)`` (exactly torch's default ``kaiming_uniform_(a=sqrt(5))`` range). ``nn.Linear`` biases are
  zero and ``nn.LayerNorm`` is ``(1, 0)``, as timm initialises them. Buffers (Swin's relative position index and
  attention masks) are left as built: they are computed from integers.

A parameter of any other kind raises ``ValueError``: a new timm release that adds a randomly initialised tensor
must be handled here, not silently drawn from torch's CPU-dependent kernels.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import torch
from torch import nn

__all__ = ["PORTABLE_INIT_VERSION", "portable_uniform", "reset_portable"]

PORTABLE_INIT_VERSION = "splitmix64-uniform-v1"
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_LINEAR_BOUND = 0.02 * math.sqrt(3.0)


def _key(seed: int, name: str) -> np.uint64:
    digest = hashlib.sha256(f"{PORTABLE_INIT_VERSION}|{int(seed)}|{name}".encode()).digest()
    return np.uint64(int.from_bytes(digest[:8], "little"))


def portable_uniform(seed: int, name: str, shape: tuple[int, ...], bound: float) -> np.ndarray:
    """``float32`` array of ``shape``, uniform in ``[-bound, bound)``, a pure function of (seed, name, shape, bound).

    Bitwise equal on every CPU, OS and numpy version (see the module docstring for the exact recipe).
    """
    n = math.prod(shape)
    with np.errstate(over="ignore"):  # uint64 arithmetic is modulo 2**64 by design
        z = _key(seed, name) + np.arange(1, n + 1, dtype=np.uint64) * _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        z ^= z >> np.uint64(31)
    u = (z >> np.uint64(11)).astype(np.float64) * (2.0 ** -53)
    return ((2.0 * u - 1.0) * float(bound)).astype(np.float32).reshape(shape)


@torch.no_grad()
def reset_portable(module: nn.Module, seed: int) -> None:
    """Overwrite every parameter of ``module`` with the portable initialisation of ``seed`` (module docstring).

    Raises ``ValueError`` naming any parameter this recipe does not know how to initialise.
    """
    owner = {f"{mname}.{pname}" if mname else pname: (sub, pname)
             for mname, sub in module.named_modules() for pname, _ in sub.named_parameters(recurse=False)}
    unknown = []
    for name, param in module.named_parameters():
        sub, pname = owner[name]
        if isinstance(sub, nn.LayerNorm):
            param.fill_(1.0 if pname == "weight" else 0.0)
            continue
        if isinstance(sub, nn.Linear):
            bound = _LINEAR_BOUND if pname == "weight" else 0.0
        elif isinstance(sub, nn.Conv2d):
            bound = 1.0 / math.sqrt(sub.weight[0].numel())
        elif pname == "relative_position_bias_table":
            bound = _LINEAR_BOUND
        else:
            unknown.append(f"{name} ({type(sub).__name__})")
            continue
        if bound == 0.0:
            param.zero_()
        else:
            values = portable_uniform(seed, name, tuple(param.shape), bound)
            param.copy_(torch.from_numpy(values).to(param.dtype))
    if unknown:
        raise ValueError(f"portable initialisation ({PORTABLE_INIT_VERSION}) does not know how to initialise "
                         f"{', '.join(unknown[:5])}{' ...' if len(unknown) > 5 else ''}: add a rule to "
                         "hgac.models.portable_init")

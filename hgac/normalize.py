"""Normalisation of clouds into the network's frame, and the reference metric convention.

Two different things, kept apart on purpose:

* **Network frame** (:func:`partial_frame`): at inference time there is no complete cloud, so
  inputs are normalised by statistics of the *partial* cloud alone: centred on its centroid and
  divided by its largest distance from that centroid. Training applies the same rule (to the
  partial and, with the same centre and scale, to the ground truth), and a completion is mapped
  back to metres with :meth:`Similarity.invert`. The complete object generally extends beyond the
  unit ball in this frame (the unseen side), which the network learns.
* **Metric frame** (:func:`reference_frame`): the reference codes (XMFNet, EGIInet) report
  Chamfer distance and F-Score on clouds centred on the *complete* cloud's centroid and scaled
  so that it fits the unit ball. Evaluation maps prediction and ground truth into that frame
  before computing "CD x 10^-3" and "F-Score@0.001".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: smallest largest-distance-from-the-centroid a cloud may have (its units: metres): 1 um, far below any object
#: and still ~100 float32 steps of a coordinate of 1 m, so the normalised cloud keeps its shape
MIN_EXTENT = 1e-6


@dataclass(frozen=True)
class Similarity:
    """Per-cloud translation + isotropic scale: ``normalised = (points - center) / scale``.

    ``center`` is ``[B, 1, 3]`` and ``scale`` ``[B, 1, 1]``, in the units of the input (metres).
    """

    center: Tensor
    scale: Tensor

    def apply(self, points: Tensor) -> Tensor:
        return (points - self.center) / self.scale

    def invert(self, points: Tensor) -> Tensor:
        return points * self.scale + self.center

    def to(self, device: torch.device | str) -> Similarity:
        return Similarity(self.center.to(device), self.scale.to(device))


def _frame(points: Tensor, name: str, n_valid: Tensor | None = None) -> Similarity:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [B, N, 3], got {tuple(points.shape)}")
    if points.shape[1] == 0:
        raise ValueError(f"{name} is empty (N = 0)")
    if not bool(torch.isfinite(points).all()):
        raise ValueError(f"{name} contains NaN or inf")
    if n_valid is None:
        center = points.mean(dim=1, keepdim=True)
        scale = (points - center).norm(dim=-1).amax(dim=1)
    else:
        n_valid = torch.as_tensor(n_valid, device=points.device).reshape(-1)
        if n_valid.shape[0] != points.shape[0] or bool((n_valid < 1).any()) or bool((n_valid > points.shape[1]).any()):
            raise ValueError(f"n_valid must hold one count in [1, {points.shape[1]}] per cloud, got {n_valid.tolist()}")
        mask = (torch.arange(points.shape[1], device=points.device)[None, :] < n_valid[:, None]).to(points.dtype)
        center = (points * mask[..., None]).sum(dim=1, keepdim=True) / mask.sum(dim=1)[:, None, None]
        scale = ((points - center).norm(dim=-1) * mask).amax(dim=1)
    tiny = scale < MIN_EXTENT
    if bool(tiny.any()):
        which = torch.nonzero(tiny).reshape(-1).tolist()
        raise ValueError(f"{name} cloud(s) {which[:8]} span less than {MIN_EXTENT:g} (largest distance from the "
                         f"centroid: {float(scale[tiny].max()):.3g}): the points (nearly) coincide, so there is no "
                         "scale to normalise by; clouds are in metres")
    return Similarity(center, scale[:, None, None])


def partial_frame(partial: Tensor, n_valid: Tensor | None = None) -> Similarity:
    """The network frame of a batch of partial clouds ``[B, N, 3]`` (see the module docstring).

    ``n_valid`` ([B] counts) restricts the statistics to each cloud's first ``n_valid`` points: a
    cloud padded to N with duplicates (the dataset's rule, ``partial_unique``, and
    :func:`hgac.models.resample_partial` both append them) is then normalised by its distinct
    points only, so the padding draw does not move the frame.
    """
    return _frame(partial, "partial", n_valid)


def reference_frame(complete: Tensor) -> Similarity:
    """The reference codes' metric frame: the complete cloud ``[B, M, 3]`` centred and in the unit ball."""
    return _frame(complete, "complete")

"""Per-sample cache of the input geometry a model computes from the partial cloud alone.

A training sample's partial cloud is the same every epoch, and so is what the model derives from it without its
weights (:meth:`~hgac.models.hgacnet.CompletionModel.input_geometry`: the decoder's farthest point sample, and for
HGACNet the kNN graph of the first graph descriptor). :class:`GeometryCache` computes it the first time a sample is
seen and serves it afterwards, so a training step skips FPS and one kNN search (``hgac.train --geometry-cache``,
the default; ``docs/PERFORMANCE.md`` has what it saves). Given back to ``forward``, the stored indices give the
outputs of a plain call bit for bit: they were computed from the same network-frame cloud by the same functions.

The Chamfer loss's nearest neighbours between the copied input points (``partial[fps_index]``, appended to every
completion) and the ground truth are fixed per sample too: each copied point's nearest ground-truth point and each
ground-truth point's nearest copied point (:data:`hgac.losses.KEPT_TERMS`). With them the loss needs only the
predicted points' nearest neighbours (:func:`hgac.losses.chamfer_loss`), which the default ``cd_target="both"``
searches anyway; the distances are still computed from the current clouds.

The cache lives in the training process (keyed by the item's ``path``) and is filled before augmentation. It holds
indices only, as ``int16`` (clouds of at most 32 768 points): 2 x (2048 x 16 + 1024 + 1024 + 2048) bytes = 74 KB per
sample for ``hgacnet-cpu``, 180 MB for 2400 samples. It needs no file and so cannot be stale: it is built from the
very data it serves, for one model config, and dropped with the process (a resumed run recomputes it).

Yaw augmentation (``hgac.augment``) turns the clouds about the vertical axis, which preserves every distance, so in
exact arithmetic the FPS and kNN indices of a turned cloud are those of the unturned one. In float32 the turn moves
each coordinate by rounding, which is enough to flip near-ties (the depth clouds' pixel grid has many: on 30 samples
of ``data/ycb-sim-v1-depth`` turned by 3 angles each, the FPS differed somewhere in 81 of 90 turned clouds and the kNN
sets in 1.3% of the points). The trainer therefore gives the model the geometry of the UNTURNED cloud, with or
without this cache: the FPS of the unturned cloud breaks exact ties by its documented rule, the turn's rounding by
chance. The cache then changes nothing but the time. Its loss neighbours are the unturned clouds' too, while the
distances are measured on the turned clouds. A scaling or jitter augmentation would change the distances and so the
geometry; none exists (it would have to bypass the cache).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from hgac.losses import KEPT_TERMS
from hgac.ops import gather_points, nearest_neighbor

__all__ = ["BatchGeometry", "GeometryCache"]

_INT16_MAX_POINTS = 2**15


class BatchGeometry(NamedTuple):
    """A batch's cached geometry: the model's keywords (``fps_index``, ``knn_index``) and the loss's
    (:data:`hgac.losses.KEPT_TERMS`: ``[B, n_fps]`` and ``[B, M]``), int64 indices on the batch's device."""

    model: dict[str, Tensor]
    loss: dict[str, Tensor]


class GeometryCache:
    """Input geometry of each sample, computed once by ``model.input_geometry`` and served per batch, with the
    Chamfer loss's nearest neighbours between the copied input points and the ground truth
    (:data:`hgac.losses.KEPT_TERMS`).

    Args:
        model: the (unwrapped) completion model; its ``input_geometry`` says what to keep. Its completion must be
            its predicted points followed by ``partial[fps_index]`` (the decoder all the project's models share).
    """

    def __init__(self, model: nn.Module) -> None:
        if not callable(getattr(model, "input_geometry", None)):
            raise ValueError(f"{type(model).__name__} has no input_geometry(partial): nothing to cache")
        self.model = model
        self.entries: dict[str, dict[str, Tensor]] = {}
        self.computed = 0  # samples whose geometry was computed (the others were served from the cache)

    def __len__(self) -> int:
        return len(self.entries)

    def _compute(self, partial: Tensor, gt: Tensor) -> dict[str, Tensor]:
        """The geometry of ``[b, N, 3]`` clouds and ground truths ``[b, M, 3]`` (network frame)."""
        geometry = self.model.input_geometry(partial)
        small = partial.shape[1] <= _INT16_MAX_POINTS
        out = {k: v.to("cpu", torch.int16 if small else torch.int32) for k, v in geometry.items()}
        with torch.no_grad():
            kept = gather_points(partial.detach(), geometry["fps_index"])
            gt = gt.detach().to(kept.dtype)
            small = small and gt.shape[1] <= _INT16_MAX_POINTS
            for name, (query, ref) in zip(KEPT_TERMS, ((kept, gt), (gt, kept)), strict=True):
                out[name] = nearest_neighbor(query, ref)[1].to("cpu", torch.int16 if small else torch.int32)
        return out

    def for_batch(self, paths: Sequence[str], network_clouds: Callable[[], tuple[Tensor, Tensor]],
                  device: torch.device) -> BatchGeometry:
        """The batch's geometry, in batch order.

        ``paths``: the items' ``path`` (a sample's key); ``network_clouds()``: the batch's partial clouds and ground
        truths in the network frame, exactly as the model and the loss receive them, called only when some sample
        is not cached yet.
        """
        if isinstance(paths, str) or not all(isinstance(p, str) for p in paths):
            raise ValueError("GeometryCache needs the batch's item paths (a list of str, the dataset's 'path' key)")
        missing = [i for i, p in enumerate(paths) if p not in self.entries]
        if missing:
            partial, gt = network_clouds()
            if partial.shape[0] != len(paths) or gt.shape[0] != len(paths):
                raise ValueError(f"network_clouds() gave {partial.shape[0]} clouds and {gt.shape[0]} ground truths "
                                 f"for a batch of {len(paths)} paths")
            computed = self._compute(partial[missing], gt[missing])
            for j, i in enumerate(missing):
                self.entries[paths[i]] = {k: v[j].clone() for k, v in computed.items()}
            self.computed += len(missing)
        names = self.entries[paths[0]].keys()
        stacked = {k: torch.stack([self.entries[p][k] for p in paths]).to(device=device, dtype=torch.long)
                   for k in names}
        return BatchGeometry({k: v for k, v in stacked.items() if k not in KEPT_TERMS},
                             {k: v for k, v in stacked.items() if k in KEPT_TERMS})

"""Per-sample cache of the input geometry a model computes from the partial cloud alone.

A training sample's partial cloud is the same every epoch, and so is what the model derives from it without its
weights (:meth:`~hgac.models.hgacnet.CompletionModel.input_geometry`: the decoder's farthest point sample, and for
HGACNet the kNN graph of the first graph descriptor). :class:`GeometryCache` computes it the first time a sample is
seen and serves it afterwards, so a training step skips FPS and one kNN search (``hgac.train --geometry-cache``,
the default; ``docs/PERFORMANCE.md`` has what it saves). Given back to ``forward``, the stored indices give the
outputs of a plain call bit for bit: they were computed from the same network-frame cloud by the same functions.

The cache lives in the training process (keyed by the item's ``path``), is filled before augmentation, and holds
indices only: ``int16`` when the cloud has at most 32 768 points (2048 x (16 + 0.5) x 2 bytes = 66 KB per sample
for ``hgacnet-cpu``: 160 MB for 2400 samples). It needs no file and so cannot be stale: it is built from the very
data it serves, for one model config, and dropped with the process (a resumed run recomputes it).

Yaw augmentation (``hgac.augment``) turns the clouds about the vertical axis, which preserves every distance, so in
exact arithmetic the FPS and kNN indices of a turned cloud are those of the unturned one. In float32 the turn moves
each coordinate by rounding, which is enough to flip near-ties (the depth clouds' pixel grid has many: on 30 samples
of ``data/ycb-sim-v1-depth`` turned by 3 angles each, the FPS differed somewhere in 81 of 90 turned clouds and the kNN
sets in 1.3% of the points). The trainer therefore gives the model the geometry of the UNTURNED cloud, with or
without this cache (the FPS of the unturned cloud breaks exact ties by its documented rule, the turn's rounding by
chance), so the cache changes nothing but the time. A scaling or jitter augmentation would change the distances and
so the geometry; none exists (it would have to bypass the cache).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

__all__ = ["GeometryCache"]

_INT16_MAX_POINTS = 2**15


class GeometryCache:
    """Input geometry of each sample, computed once by ``model.input_geometry`` and served per batch.

    Args:
        model: the (unwrapped) completion model; its ``input_geometry`` says what to keep.
    """

    def __init__(self, model: nn.Module) -> None:
        if not callable(getattr(model, "input_geometry", None)):
            raise ValueError(f"{type(model).__name__} has no input_geometry(partial): nothing to cache")
        self.model = model
        self.entries: dict[str, dict[str, Tensor]] = {}
        self.computed = 0  # samples whose geometry was computed (the others were served from the cache)

    def __len__(self) -> int:
        return len(self.entries)

    def for_batch(self, paths: Sequence[str], network_partial: Callable[[], Tensor],
                  device: torch.device) -> dict[str, Tensor]:
        """The batch's geometry, ``{name: [B, ...] int64 on device}``, in batch order.

        ``paths``: the items' ``path`` (a sample's key); ``network_partial()``: the batch's partial clouds in the
        network frame, exactly as the model receives them, called only when some sample is not cached yet.
        """
        if isinstance(paths, str) or not all(isinstance(p, str) for p in paths):
            raise ValueError("GeometryCache needs the batch's item paths (a list of str, the dataset's 'path' key)")
        missing = [i for i, p in enumerate(paths) if p not in self.entries]
        if missing:
            partial = network_partial()
            if partial.shape[0] != len(paths):
                raise ValueError(f"network_partial() gave {partial.shape[0]} clouds for a batch of {len(paths)} paths")
            geometry = self.model.input_geometry(partial[missing])
            small = partial.shape[1] <= _INT16_MAX_POINTS
            for j, i in enumerate(missing):
                self.entries[paths[i]] = {k: v[j].to("cpu", torch.int16 if small else torch.int32).clone()
                                          for k, v in geometry.items()}
            self.computed += len(missing)
        names = self.entries[paths[0]].keys()
        return {k: torch.stack([self.entries[p][k] for p in paths]).to(device=device, dtype=torch.long)
                for k in names}

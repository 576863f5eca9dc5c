"""XMFNet-style attention decoder: fused tokens -> predicted points, completed by FPS points of the input.

Each of the ``branches`` branches reads all tokens ``[B, T, C]``:

* a per-token MLP ``C -> 512 -> 512 -> 512 -> 64`` (paper scale; LayerNorm + ReLU after each hidden layer,
  the last layer linear) gives token features ``H`` ``[B, T, 64]``;
* a stack of 1x1 1-D convolutions on ``H`` (written as per-token ``Linear`` layers, which is the same
  operation) gives ``P`` attention logits per token, softmax over the TOKEN axis -> ``A`` ``[B, T, P]``
  (computed from the mapped features, as XMFNet's AXform does);
* each map's weighted sum of token features ``A^T H`` ``[B, P, 64]`` is mapped linearly to xyz ``[B, P, 3]``.

The branches' points are concatenated (``branches * P`` predicted points, 1024 at paper scale) and the FPS
subsample of the partial input (1024 points, ``hgac.ops.farthest_point_sample``) is appended: exactly
``branches * P + n_fps`` output points (2048), no resampling afterwards.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from hgac.ops import farthest_point_sample, gather_points

__all__ = ["AttentionDecoder", "DecoderBranch", "DecoderOutput", "TokenMLP"]


class TokenMLP(nn.Module):
    """Per-token MLP ``[B, T, in_dim] -> [B, T, dims[-1]]``: (Linear -> LayerNorm -> ReLU) per hidden width, then
    a final Linear."""

    def __init__(self, in_dim: int, dims: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for d in dims[:-1]:
            layers += [nn.Linear(in_dim, d), nn.LayerNorm(d), nn.ReLU()]
            in_dim = d
        layers.append(nn.Linear(in_dim, dims[-1]))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class DecoderBranch(nn.Module):
    """One branch: ``[B, T, C]`` tokens -> ``[B, P, 3]`` points (see the module docstring).

    Args:
        in_dim: token width ``C``; mlp_dims: per-token MLP widths; attn_dim: hidden width of the attention-map
        stack; n_points: ``P`` attention maps = points.
    """

    def __init__(self, in_dim: int, mlp_dims: tuple[int, ...], attn_dim: int, n_points: int) -> None:
        super().__init__()
        self.mlp = TokenMLP(in_dim, mlp_dims)
        self.attention = nn.Sequential(nn.Linear(mlp_dims[-1], attn_dim), nn.LayerNorm(attn_dim), nn.ReLU(),
                                       nn.Linear(attn_dim, n_points))
        self.to_xyz = nn.Linear(mlp_dims[-1], 3)

    def attention_maps(self, h: Tensor) -> Tensor:
        """Mapped token features ``[B, T, F] -> [B, T, P]``, each map (column) sums to 1 over the tokens."""
        return self.attention(h).softmax(dim=1)

    def forward(self, tokens: Tensor) -> Tensor:
        h = self.mlp(tokens)  # [B, T, F]
        a = self.attention_maps(h)  # [B, T, P]
        return self.to_xyz(a.transpose(1, 2) @ h)  # [B, P, 3]


class DecoderOutput(NamedTuple):
    """Result of :class:`AttentionDecoder`."""

    completion: Tensor  # [B, branches * P + n_fps, 3]: predicted points, then partial[fps_index]
    coarse: Tensor  # [B, branches * P, 3] predicted points
    fps_index: Tensor  # [B, n_fps] int64 indices into the partial input


class AttentionDecoder(nn.Module):
    """XMFNet-style decoder with ``branches`` :class:`DecoderBranch` es and the FPS skip of the input.

    Args:
        in_dim: token width; branches: number of branches; points_per_branch: ``P``; mlp_dims, attn_dim: branch
        sizes; n_fps: points of the partial input appended (FPS).
    """

    def __init__(self, in_dim: int, branches: int, points_per_branch: int, mlp_dims: tuple[int, ...],
                 attn_dim: int, n_fps: int) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            DecoderBranch(in_dim, mlp_dims, attn_dim, points_per_branch) for _ in range(branches))
        self.n_fps = n_fps

    def forward(self, tokens: Tensor, partial: Tensor, fps_index: Tensor | None = None) -> DecoderOutput:
        """``tokens`` ``[B, T, C]``, ``partial`` ``[B, N, 3]`` (``N >= n_fps``) -> :class:`DecoderOutput`.

        ``fps_index`` ``[B, n_fps]`` (optional, checked by the caller): the FPS subsample's indices when the caller
        knows them already, instead of running FPS again (see :meth:`~hgac.models.hgacnet.HGACNet.forward`)."""
        coarse = torch.cat([branch(tokens) for branch in self.branches], dim=1)
        if fps_index is None:
            fps_index = farthest_point_sample(partial, self.n_fps)
        kept = gather_points(partial, fps_index)
        # under bf16 autocast the predicted points are bf16: the copied input points keep their precision
        dtype = torch.promote_types(coarse.dtype, kept.dtype)
        return DecoderOutput(torch.cat([coarse.to(dtype), kept.to(dtype)], dim=1), coarse, fps_index)

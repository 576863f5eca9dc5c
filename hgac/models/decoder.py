"""XMFNet-style attention decoder: fused tokens -> predicted points, completed by FPS points of the input.

Each of the ``branches`` branches reads all tokens ``[B, T, C]``:

* a per-token MLP ``C -> 512 -> 512 -> 512 -> 64`` (paper scale; LayerNorm + ReLU after each hidden layer,
  the last layer linear) gives token features ``H`` ``[B, T, 64]``;
* a stack of 1x1 1-D convolutions on ``H`` (written as per-token ``Linear`` layers, which is the same
  operation) gives ``P`` attention logits per token, softmax over the TOKEN axis -> ``A`` ``[B, T, P]``
  (computed from the mapped features, as XMFNet's AXform does);
* each map's weighted sum of token features ``A^T H`` ``[B, P, 64]`` is mapped linearly to xyz ``[B, P, 3]``.

Every predicted point is thus a convex combination of ``T`` per-token points (the linear map of each ``h_t``):
sharp maps put many points on the same few places. With ``offset_dim > 0`` each of the ``P`` points also has a
learned code ``[code_dim]``, and an MLP ``[A^T H, code] -> offset_dim -> offset_dim -> 3`` adds a per-point offset
that can spread points sharing one token apart (a folding step; not in XMFNet). Its last layer starts at zero, so
the decoder starts as the plain one.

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
        stack; n_points: ``P`` attention maps = points; offset_dim: hidden width of the per-point offset MLP (0:
        none); code_dim: width of the learned per-point code it reads.
    """

    def __init__(self, in_dim: int, mlp_dims: tuple[int, ...], attn_dim: int, n_points: int,
                 offset_dim: int = 0, code_dim: int = 16) -> None:
        super().__init__()
        self.mlp = TokenMLP(in_dim, mlp_dims)
        self.attention = nn.Sequential(nn.Linear(mlp_dims[-1], attn_dim), nn.LayerNorm(attn_dim), nn.ReLU(),
                                       nn.Linear(attn_dim, n_points))
        self.to_xyz = nn.Linear(mlp_dims[-1], 3)
        self.point_codes: nn.Parameter | None = None
        self.offset: TokenMLP | None = None
        if offset_dim > 0:
            self.point_codes = nn.Parameter(torch.randn(n_points, code_dim))
            self.offset = TokenMLP(mlp_dims[-1] + code_dim, (offset_dim, offset_dim, 3))
            last = self.offset.net[-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def attention_maps(self, h: Tensor) -> Tensor:
        """Mapped token features ``[B, T, F] -> [B, T, P]``, each map (column) sums to 1 over the tokens."""
        return self.attention(h).softmax(dim=1)

    def forward(self, tokens: Tensor) -> Tensor:
        h = self.mlp(tokens)  # [B, T, F]
        a = self.attention_maps(h)  # [B, T, P]
        pooled = a.transpose(1, 2) @ h  # [B, P, F]
        xyz = self.to_xyz(pooled)  # [B, P, 3]
        if self.offset is None:
            return xyz
        codes = self.point_codes.to(pooled.dtype).expand(pooled.shape[0], -1, -1)
        return xyz + self.offset(torch.cat([pooled, codes], dim=-1))


class DecoderOutput(NamedTuple):
    """Result of :class:`AttentionDecoder`."""

    completion: Tensor  # [B, branches * P + n_fps, 3]: predicted points, then partial[fps_index]
    coarse: Tensor  # [B, branches * P, 3] predicted points
    fps_index: Tensor  # [B, n_fps] int64 indices into the partial input


class AttentionDecoder(nn.Module):
    """XMFNet-style decoder with ``branches`` :class:`DecoderBranch` es and the FPS skip of the input.

    Args:
        in_dim: token width; branches: number of branches; points_per_branch: ``P``; mlp_dims, attn_dim: branch
        sizes; n_fps: points of the partial input appended (FPS); offset_dim, code_dim: the per-point offsets
        (:class:`DecoderBranch`, 0: none).
    """

    def __init__(self, in_dim: int, branches: int, points_per_branch: int, mlp_dims: tuple[int, ...],
                 attn_dim: int, n_fps: int, offset_dim: int = 0, code_dim: int = 16) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            DecoderBranch(in_dim, mlp_dims, attn_dim, points_per_branch, offset_dim, code_dim)
            for _ in range(branches))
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

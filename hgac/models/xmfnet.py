"""XMFNet-style baseline (Aiello et al., NeurIPS 2022), built from HGACNet's blocks where the two share them.

Differences from HGACNet, which are what the baseline is for:

* point encoder :class:`PlainPointEncoder`: the same SharedMLP and two GraphDescriptors, but at the full
  resolution and without the GAD hierarchy; the ``xmf_points`` (128) tokens sit at FPS centroids and take the
  max of the features of their ``k`` nearest input points (no learned point selection, no local/global sets);
* fusion :class:`XMFFusion`: XMFNet's stacked blocks of (cross-attention point -> image, self-attention over
  points), ``xmf_layers`` of them, instead of MSCF; no C-Loss.

Shared: :class:`~hgac.models.image_encoder.SwinImageEncoder` (XMFNet itself uses a ResNet-18; the same frozen
Swin keeps the comparison about the point branch and the fusion), the attention layers of MSCF and the
:class:`~hgac.models.decoder.AttentionDecoder`, and the input rules of :class:`~hgac.models.hgacnet.CompletionModel`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from hgac.ops import farthest_point_sample, gather_points, knn

from .config import HGACNetConfig
from .decoder import AttentionDecoder
from .hga_encoder import FeatureProjection, GraphDescriptor, SharedMLP
from .hgacnet import CompletionModel, ImageTokens
from .image_encoder import SwinImageEncoder
from .mscf import CrossAttention, LatentProjection, SelfAttention

__all__ = ["PlainPointEncoder", "XMFFusion", "XMFNet"]


class PlainPointEncoder(nn.Module):
    """``xyz [B, N, 3]`` -> ``(features [B, M, global_dim], centres [B, M, 3])``, ``M = config.xmf_points``.

    SharedMLP -> GraphDescriptor -> GraphDescriptor on one static xyz kNN graph at all ``N`` points; then FPS
    centroids, each taking the channel-wise max over its ``k`` nearest input points; then a projection.
    """

    def __init__(self, config: HGACNetConfig) -> None:
        super().__init__()
        c = config
        g, s = c.norm_groups, c.leaky_slope
        d0, (d1, d2, _) = c.shared_mlp_dims[-1], c.gd_dims
        self.k, self.n_tokens = c.k, c.xmf_points
        self.shared_mlp = SharedMLP(3, c.shared_mlp_dims, g, s)
        self.gd1 = GraphDescriptor(d0, d1, c.k, g, s)
        self.gd2 = GraphDescriptor(d1, d2, c.k, g, s)
        self.proj = FeatureProjection(d2, c.global_dim, g, s)
        self.out_dim = c.global_dim

    def forward(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        h, idx = self.gd1(xyz, self.shared_mlp(xyz))
        h, _ = self.gd2(xyz, h, idx)
        centres = gather_points(xyz, farthest_point_sample(xyz, self.n_tokens))
        with torch.no_grad():
            _, group = knn(centres.detach(), xyz.detach(), self.k)  # [B, M, k]
        return self.proj(gather_points(h, group).amax(dim=2)), centres


class XMFFusion(nn.Module):
    """XMFNet-style fusion: project, then ``layers`` x (CrossAttention points -> image, SelfAttention points).

    ``[B, M, point_dim]`` point tokens and per-stage image tokens -> ``[B, M, latent_dim]``. Without image
    (``image_dims=None``) only the self-attention layers remain.
    """

    def __init__(self, config: HGACNetConfig, point_dim: int, image_dims: Sequence[int] | None) -> None:
        super().__init__()
        d, h, r, p = config.latent_dim, config.num_heads, config.ffn_ratio, config.attn_dropout
        self.psi_points = LatentProjection(point_dim, d)
        self.psi_image = nn.ModuleList(LatentProjection(c, d) for c in image_dims) if image_dims else None
        self.cross = nn.ModuleList(CrossAttention(d, h, r, p) for _ in range(config.xmf_layers)) \
            if image_dims else None
        self.self_attn = nn.ModuleList(SelfAttention(d, h, r, p) for _ in range(config.xmf_layers))
        self.out_dim = d

    def forward(self, points: Tensor, image_tokens: Sequence[Tensor] | None) -> Tensor:
        x = self.psi_points(points)
        img = None
        if self.psi_image is not None:
            img = torch.cat([psi(t) for psi, t in zip(self.psi_image, image_tokens, strict=True)], dim=1)
        for i, sa in enumerate(self.self_attn):
            if self.cross is not None:
                x = self.cross[i](x, img)
            x = sa(x)
        return x


class XMFNet(CompletionModel):
    """XMFNet-style baseline: same inputs, checks and outputs (``completion``, ``coarse``, ``fps_index``) as
    :class:`~hgac.models.hgacnet.HGACNet`, no C-Loss embeddings. Needs ``config.arch == "xmfnet"``."""

    def __init__(self, config: HGACNetConfig) -> None:
        super().__init__()
        if config.arch != "xmfnet":
            raise ValueError(f"XMFNet needs a config with arch='xmfnet', got {config.arch!r}")
        self.config = config
        self.point_encoder = PlainPointEncoder(config)
        self.image_encoder = SwinImageEncoder.from_config(config) if config.use_image else None
        image_dims = self.image_encoder.token_dims if self.image_encoder is not None else None
        self.fusion = XMFFusion(config, self.point_encoder.out_dim, image_dims)
        self.decoder = AttentionDecoder(self.fusion.out_dim, config.decoder_branches, config.decoder_points,
                                        config.decoder_mlp_dims, config.decoder_attn_dim, config.num_fps_points)

    def forward(self, partial: Tensor, rgb: Tensor | None = None,
                image_tokens: ImageTokens | None = None) -> dict[str, Tensor]:
        partial = self.check_partial(partial)
        tokens = self.image_tokens_for(partial.shape[0], rgb, image_tokens)
        feats, centres = self.point_encoder(partial)
        dec = self.decoder(self.fusion(feats, tokens), partial)
        return {"completion": dec.completion, "coarse": dec.coarse, "fps_index": dec.fps_index,
                "global_xyz": centres}

"""The model's code paths before its CPU-latency rewrite, patched in by :func:`legacy_paths`.

Verbatim copies, kept for ``python -m benchmarks.model_speed --compare-legacy`` (the two timed side by side) and
for ``tests/golden/make_golden.py``, which records what they return as the model tests' reference. They use the
same parameters (state-dict keys unchanged), so one model runs both ways. Not installed with the package.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor


class _LegacyNeighbourMax(torch.autograd.Function):
    """``out[b, m, c] = max_j x[b, idx[b, m, j], c]``; saves only the arg-max rows ``[B, M, C]`` for backward."""

    @staticmethod
    def forward(ctx, x: Tensor, idx: Tensor) -> Tensor:  # type: ignore[override]
        from hgac.models.hga_encoder import gather_neighbours

        out, arg = gather_neighbours(x, idx).max(dim=2)
        ctx.save_for_backward(idx.gather(2, arg))  # source row of each maximum
        ctx.n = x.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        (src,) = ctx.saved_tensors
        b, _, c = grad.shape
        return grad.new_zeros(b, ctx.n, c).scatter_add_(1, src, grad), None


def _legacy_knn_graph(xyz: Tensor, k: int) -> Tensor:
    from hgac.ops import knn

    with torch.no_grad():
        _, idx = knn(xyz.detach(), xyz.detach(), k)
    return idx


def _legacy_group_stats(self, a: Tensor, nb: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    from hgac.models.hga_encoder import gather_neighbours

    bsz, n, c = a.shape
    k = idx.shape[-1]
    shift_a, shift_n = a.detach().mean(1, keepdim=True), nb.detach().mean(1, keepdim=True)  # for precision
    a0, n0 = a - shift_a, nb - shift_n
    deg = torch.zeros(bsz, n, dtype=a.dtype, device=a.device)
    deg.scatter_add_(1, idx.reshape(bsz, -1), torch.ones(1, dtype=a.dtype, device=a.device).expand(bsz, n * k))
    deg = deg.unsqueeze(-1)  # in-degree of every point in the kNN graph
    s = gather_neighbours(n0, idx).sum(2)  # S_i
    count = n * k
    m1 = (k * a0.sum(1) + (deg * n0).sum(1)) / count  # [B, C] per-channel mean of the shifted responses
    m2 = (k * a0.square().sum(1) + 2.0 * (a0 * s).sum(1) + (deg * n0.square()).sum(1)) / count
    var_c = (m2 - m1.square()).clamp_min(0.0)
    mean_c = m1 + (shift_a + shift_n).squeeze(1)
    g = self.norm.num_groups
    mean_c, var_c = mean_c.view(bsz, g, -1), var_c.view(bsz, g, -1)
    mu = mean_c.mean(-1)
    var = (var_c + (mean_c - mu.unsqueeze(-1)).square()).mean(-1)
    return mu, var


def _legacy_gd_forward(self, xyz: Tensor, feats: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
    if idx is None:
        idx = _legacy_knn_graph(xyz, self.k)
    a, nb = self.edge_terms(xyz, feats)
    mu, var = _legacy_group_stats(self, a, nb, idx)
    per_group = self.out_dim // self.norm.num_groups
    rstd = (var + self.norm.eps).rsqrt().repeat_interleave(per_group, dim=1)  # [B, C]
    mu = mu.repeat_interleave(per_group, dim=1)
    scale = self.norm.weight * rstd
    shift = self.norm.bias - mu * scale
    sign = torch.where(self.norm.weight.detach() < 0, -1.0, 1.0).to(a.dtype)  # max where gamma >= 0, else min
    extreme = sign * _LegacyNeighbourMax.apply(nb * sign, idx)
    out = F.leaky_relu(scale.unsqueeze(1) * (a + extreme) + shift.unsqueeze(1), self.slope)
    return out, idx


def _legacy_mscf_forward(self, global_feats, local_feats, image_tokens, global_index):
    from hgac.models.mscf import MSCFOutput

    g = self.psi_global(global_feats)
    l = self.psi_local(local_feats) if self.psi_local is not None else None
    img = None
    if self.psi_image is not None:
        if image_tokens is None or len(image_tokens) != len(self.psi_image):
            raise ValueError(f"MSCF needs {len(self.psi_image)} image token set(s)")
        img = torch.cat([psi(t) for psi, t in zip(self.psi_image, image_tokens, strict=True)], dim=1)
    sets: dict[str, tuple[Tensor, str]] = {}  # name -> (tensor, scale: g | l | I)
    if self.use_attention:
        sets["gg"] = (self.attn_global_global(g), "g")
        if l is not None:
            sets["gl"] = (self.attn_global_local(g, l), "g")
            sets["ll"] = (self.attn_local_local(l), "l")
        if img is not None:
            sets["Ig"] = (self.attn_image_global(g, img), "g")
            if l is not None:
                sets["Il"] = (self.attn_image_local(l, img), "l")
    else:
        sets["g"] = (g, "g")
        if l is not None:
            sets["l"] = (l, "l")
        if img is not None:
            sets["I"] = (img, "I")
    ordered = [sets[n] for n in self.set_names]
    if self.layout == "tokens":
        fused = torch.cat([t for t, _ in ordered], dim=1)
    else:
        n_global = g.shape[1]
        index = global_index.unsqueeze(-1).expand(-1, -1, self.latent_dim)
        cols = []
        for t, scale in ordered:
            if scale == "l":
                t = t.gather(1, index)  # the global points' own rows of the local set
            elif scale == "I":
                t = t.mean(dim=1, keepdim=True).expand(-1, n_global, -1)
            cols.append(t)
        fused = torch.cat(cols, dim=-1)
    return MSCFOutput(fused, g, img)


def _legacy_attention_forward(self, query: Tensor, context: Tensor | None = None) -> Tensor:
    q = self.norm_q(query)
    if self.cross:
        if context is None:
            raise ValueError("CrossAttention needs a context set")
        kv = self.norm_context(context)
    else:
        kv = q
    x = query + self.attn(q, kv, kv, need_weights=False)[0]
    return x + self.ffn(self.norm_ffn(x))


def _legacy_self_attention_forward(self, query: Tensor, context: Tensor | None = None) -> Tensor:
    return _legacy_attention_forward(self, query)


def _legacy_gad_score(self, feats: Tensor, idx: Tensor) -> Tensor:
    from hgac.models.hga_encoder import gather_neighbours

    w = self.score_conv.weight.flatten()  # [2C]: w_d on (f_j - f_i), w_c on f_i
    w_d, w_c = w[: self.in_dim], w[self.in_dim :]
    u = feats @ w_d  # [B, N]
    v = feats @ (w_c - w_d) + self.score_conv.bias
    return v + gather_neighbours(u.unsqueeze(-1), idx).squeeze(-1).amax(dim=-1)


def _legacy_window_attention(forward):
    """timm's Swin window attention on its default (unfused) path, whatever ``fused_attn`` the encoder set."""

    def legacy_forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        fused, self.fused_attn = self.fused_attn, False
        try:
            return forward(self, x, mask)
        finally:
            self.fused_attn = fused

    return legacy_forward


def _legacy_decoder_forward(self, tokens: Tensor, partial: Tensor, fps_index: Tensor | None = None):
    from hgac.models.decoder import DecoderOutput
    from hgac.ops import farthest_point_sample, gather_points

    coarse = torch.cat([branch(tokens) for branch in self.branches], dim=1)
    fps_index = farthest_point_sample(partial, self.n_fps)  # the old decoder always ran FPS
    kept = gather_points(partial, fps_index).to(coarse.dtype)
    return DecoderOutput(torch.cat([coarse, kept], dim=1), coarse, fps_index)


def _legacy_patches() -> list[tuple[object, str, object]]:
    from timm.models.swin_transformer import WindowAttention

    from hgac.models.decoder import AttentionDecoder
    from hgac.models.hga_encoder import GraphAttentionDownsampling, GraphDescriptor
    from hgac.models.mscf import MSCF, AttentionLayer, SelfAttention

    return [(AttentionDecoder, "forward", _legacy_decoder_forward),
            (GraphDescriptor, "forward", _legacy_gd_forward), (MSCF, "forward", _legacy_mscf_forward),
            (AttentionLayer, "forward", _legacy_attention_forward),
            (SelfAttention, "forward", _legacy_self_attention_forward),
            (GraphAttentionDownsampling, "score", _legacy_gad_score),
            (WindowAttention, "forward", _legacy_window_attention(WindowAttention.forward))]


@contextlib.contextmanager
def legacy_paths() -> Iterator[None]:
    """Run the models with the pre-optimisation code paths inside the ``with`` block (class-level patches, so
    every model instance is affected; not thread-safe). Same parameters, same outputs to float tolerance."""
    patches = _legacy_patches()
    saved = [(owner, name, owner.__dict__[name]) for owner, name, _ in patches]
    try:
        for owner, name, fn in patches:
            setattr(owner, name, fn)
        yield
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)

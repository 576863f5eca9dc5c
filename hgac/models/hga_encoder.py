"""Hierarchical Graph Attention (HGA) encoder of HGACNet (paper Sec. "Point Cloud Encoding with HGA", Fig. 3).

Pipeline (paper-scale sizes; all tensors channel-last ``[B, N, C]``)::

    xyz [B, 2048, 3] --SharedMLP--> F_p [B, 2048, 64]
      --GraphDescriptor(K_1)--> [B, 2048, 128] --GAD--> 512 points --PositionalEncoding--> [B, 512, 128]
      --GraphDescriptor-->      [B, 512, 256]  ------------------------------------------> Proj_l -> F_l (512)
                                               --GAD--> 128 points --PositionalEncoding--> [B, 128, 256]
      --GraphDescriptor-->      [B, 128, 512]  ------------------------------------------> Proj_g -> F_g (128)

The 128 global points are a subset of the 512 local points (GAD keeps points, it does not create them); the
encoder returns the indices of the 128 in the 512 so later modules can line the two sets up.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hgac.ops import gather_points, knn_indices

from .config import GAD_GATES, GAD_SCORES, HGACNetConfig

__all__ = [
    "FeatureProjection",
    "GADOutput",
    "GraphAttentionDownsampling",
    "GraphDescriptor",
    "GroupNormLast",
    "HGAEncoder",
    "HGAEncoderOutput",
    "PositionalEncoding",
    "SharedMLP",
    "gather_neighbours",
    "knn_graph",
    "neighbour_max",
    "neighbour_sum_max",
]


class GroupNormLast(nn.GroupNorm):
    """``nn.GroupNorm`` for channel-last tensors ``[B, *, C]`` (statistics over the channel group and all of ``*``)."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.movedim(-1, 1)).movedim(1, -1)


def knn_graph(xyz: Tensor, k: int) -> Tensor:
    """Indices ``[B, N, k]`` of the ``k`` nearest neighbours of every point of ``xyz`` ``[B, N, 3]`` among the same
    cloud; each point is its own first neighbour (``hgac.ops.knn`` convention). No gradient.

    Only the neighbour set matters to its users (sums and maxima over the neighbours), so the indices come from
    :func:`hgac.ops.knn_indices`, without ``knn``'s exact-distance recomputation and re-sort."""
    with torch.no_grad():
        pts = xyz.detach()
        return knn_indices(pts, pts, k, check_finite=False)


class SharedMLP(nn.Module):
    """Per-point MLP ``[B, N, in_dim] -> [B, N, dims[-1]]``: (Linear -> GroupNorm -> LeakyReLU) per width."""

    def __init__(self, in_dim: int, dims: tuple[int, ...], groups: int = 8, slope: float = 0.2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for d in dims:
            layers += [nn.Linear(in_dim, d), GroupNormLast(groups, d), nn.LeakyReLU(slope)]
            in_dim = d
        self.net = nn.Sequential(*layers)
        self.out_dim = in_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def _flat_rows(idx: Tensor, n: int) -> Tensor:
    """Batched row indices ``[B, ...]`` into ``[B, n, C]`` -> flat indices into the ``[B * n, C]`` view."""
    offset = torch.arange(idx.shape[0], device=idx.device).view(-1, *([1] * (idx.ndim - 1))) * n
    return (idx + offset).reshape(-1)


def gather_neighbours(x: Tensor, idx: Tensor) -> Tensor:
    """``x`` ``[B, N, C]``, ``idx`` ``[B, M, k]`` -> ``[B, M, k, C]`` (``out[b, m, j] = x[b, idx[b, m, j]]``).

    Same result as :func:`hgac.ops.gather_points`; an ``index_select`` on the flattened rows, ~2x faster on CPU
    for these sizes."""
    b, n, c = x.shape
    return x.reshape(b * n, c).index_select(0, _flat_rows(idx, n)).view(*idx.shape, c)


_GATHER_BLOCK_ELEMS = 2**18  # elements of one gathered block of neighbour rows (1 MiB of float32)


class _NeighbourSumMax(torch.autograd.Function):
    """``(sum_j x[b, idx[b, m, j]], max_j x[b, idx[b, m, j]])``, both ``[B, M, C]``, from ONE gather.

    Saves only ``x``, ``idx`` and the maxima for backward (not the ``[B, M, k, C]`` gathered tensor, which the
    backward gathers again). ``amax`` rather than ``max(dim)``: the arg-max indices cost ~7x the reduction on CPU,
    and the backward finds the maximal rows by comparison instead. The forward gathers blocks of rows into one
    reused ~1 MiB buffer (cache-resident) instead of materialising all ``M k`` rows: ~2x faster at 2048 points.
    """

    @staticmethod
    def forward(ctx, x: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        b, n, c = x.shape
        k = idx.shape[-1]
        rows = b * idx.shape[1]
        flat = _flat_rows(idx, n).view(rows, k)
        src = x.reshape(b * n, c)
        total, top = x.new_empty(rows, c), x.new_empty(rows, c)
        block = max(1, _GATHER_BLOCK_ELEMS // (k * c))
        buf = x.new_empty(min(block, rows) * k, c)
        for i in range(0, rows, block):
            sel = flat[i : i + block].reshape(-1)
            nbrs = torch.index_select(src, 0, sel, out=buf[: sel.numel()]).view(-1, k, c)
            torch.sum(nbrs, dim=1, out=total[i : i + block])
            torch.amax(nbrs, dim=1, out=top[i : i + block])
        total, top = total.view(b, -1, c), top.view(b, -1, c)
        ctx.save_for_backward(x, idx, top)
        return total, top

    @staticmethod
    def backward(ctx, grad_sum: Tensor | None, grad_max: Tensor | None) -> tuple[Tensor | None, None]:  # type: ignore[override]
        x, idx, top = ctx.saved_tensors
        if grad_sum is None and grad_max is None:
            return None, None
        b, n, c = x.shape
        k = idx.shape[-1]
        rows = b * idx.shape[1]
        flat = _flat_rows(idx, n).view(rows, k)
        src = x.reshape(b * n, c)
        top = top.reshape(rows, c)
        g_sum = grad_sum.reshape(rows, c) if grad_sum is not None else None
        g_max = grad_max.reshape(rows, c) if grad_max is not None else None
        out = x.new_zeros(b * n, c)
        block = max(1, _GATHER_BLOCK_ELEMS // (k * c))
        buf = x.new_empty(min(block, rows) * k, c)
        for i in range(0, rows, block):  # same blocks as the forward: the gathered rows stay cache-resident
            sel = flat[i : i + block].reshape(-1)
            if g_max is not None:  # to the maximal neighbour, split evenly among exact ties (as torch.amax does)
                nbrs = torch.index_select(src, 0, sel, out=buf[: sel.numel()]).view(-1, k, c)
                hit = nbrs == top[i : i + block].unsqueeze(1)
                share = g_max[i : i + block] / hit.sum(dim=1)
                grad = torch.mul(hit, share.unsqueeze(1), out=nbrs)  # reuses the block buffer
                if g_sum is not None:
                    grad += g_sum[i : i + block].unsqueeze(1)
            else:
                grad = g_sum[i : i + block].unsqueeze(1).expand(-1, k, c)
            out.index_add_(0, sel, grad.reshape(-1, c))
        return out.view(b, n, c), None


def neighbour_sum_max(x: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
    """Channel-wise sum and max of ``x`` ``[B, N, C]`` over the neighbours ``idx`` ``[B, M, k]`` -> two ``[B, M, C]``.

    Differentiable w.r.t. ``x``: the sum's gradient goes to every neighbour row, the max's to the maximal row
    (split evenly among rows tied exactly at the maximum). The ``[B, M, k, C]`` gathered tensor lives only inside
    the forward (and again inside the backward)."""
    return _NeighbourSumMax.apply(x, idx)


def neighbour_max(x: Tensor, idx: Tensor) -> Tensor:
    """Channel-wise max of ``x`` ``[B, N, C]`` over the neighbours ``idx`` ``[B, M, k]`` -> ``[B, M, C]``
    (the max half of :func:`neighbour_sum_max`)."""
    return neighbour_sum_max(x, idx)[1]


class GraphDescriptor(nn.Module):
    """Graph Descriptor (GD): kNN graph, edge features, Conv2d(1x1) -> GroupNorm -> LeakyReLU -> max over neighbours.

    For every point ``i`` and each of its ``k`` nearest neighbours ``j`` (by xyz; ``i`` itself included) the edge
    feature is ``e_ij = phi(p_i - p_j, f_i, f_j)`` with ``phi`` = concatenation followed by the 1x1 convolution
    ``edge_conv`` (``3 + 2 C_in -> C_out``); then GroupNorm ``norm`` over ``[C_out, N, k]`` (statistics per sample
    and channel group over all edges), LeakyReLU and the max over ``j``.

    Computed exactly but without materialising the ``[B, N, k, C_out]`` edge responses for autograd:

    * the convolution is linear: ``h_ij = a_i + n_j`` with ``a = W_p p + W_c f + b`` and ``n = W_n f - W_p p``;
    * the GroupNorm statistics of ``h`` follow from per-point sums (``sum_j h_ij = k a_i + S_i`` with
      ``S_i = sum_{j in N(i)} n_j``, the in-degrees of the points, and the matching second moments);
    * GroupNorm (per channel an affine map with scale ``gamma_c / sigma_g``) and LeakyReLU are monotone, so the
      max over ``j`` of the activated responses is the activation of ``a_i + max_j n_j`` (``min_j`` where
      ``gamma_c < 0``); :func:`neighbour_sum_max` gives that extreme and ``S_i`` from one gather.

    ``tests/test_model.py`` checks values and gradients against the brute-force pipeline on explicit edges.

    Args:
        in_dim: ``C_in``; out_dim: ``C_out``; k: ``K_1`` neighbours; groups / slope: GroupNorm groups, LeakyReLU
        slope.
    """

    def __init__(self, in_dim: int, out_dim: int, k: int, groups: int = 8, slope: float = 0.2) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.k, self.slope = in_dim, out_dim, k, slope
        self.edge_conv = nn.Conv2d(3 + 2 * in_dim, out_dim, kernel_size=1)  # phi's learnable part
        self.norm = nn.GroupNorm(groups, out_dim)  # holds gamma / beta / eps; applied analytically

    def edge_terms(self, xyz: Tensor, feats: Tensor) -> tuple[Tensor, Tensor]:
        """``(a, n)``, both ``[B, N, C_out]``, with ``edge_conv(e_ij) = a_i + n_j``."""
        w = self.edge_conv.weight.flatten(1)  # [C_out, 3 + 2 C_in]
        w_p, w_c, w_n = w[:, :3], w[:, 3 : 3 + self.in_dim], w[:, 3 + self.in_dim :]
        pos = xyz @ w_p.t()
        return pos + feats @ w_c.t() + self.edge_conv.bias, feats @ w_n.t() - pos

    def _group_stats(self, a0: Tensor, n0: Tensor, s: Tensor, idx: Tensor, shift: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and variance ``[B, G]`` of the edge responses ``a_i + n_j`` over all ``N k`` edges and the group.

        ``a0 = a - shift_a`` and ``n0 = n - shift_n`` are the terms shifted by their (detached) means, for
        precision; ``s`` ``[B, N, C]`` is ``S_i = sum_{j in N(i)} n0_j``; ``shift = shift_a + shift_n``."""
        bsz, n, _ = a0.shape
        k = idx.shape[-1]
        deg = torch.zeros(bsz, n, dtype=a0.dtype, device=a0.device)
        deg.scatter_add_(1, idx.reshape(bsz, -1), torch.ones(1, dtype=a0.dtype, device=a0.device).expand(bsz, n * k))
        deg = deg.unsqueeze(-1)  # in-degree of every point in the kNN graph
        count = n * k
        m1 = (k * a0.sum(1) + (deg * n0).sum(1)) / count  # [B, C] per-channel mean of the shifted responses
        m2 = (k * a0.square().sum(1) + 2.0 * (a0 * s).sum(1) + (deg * n0.square()).sum(1)) / count
        var_c = (m2 - m1.square()).clamp_min(0.0)
        mean_c = m1 + shift.squeeze(1)
        g = self.norm.num_groups
        mean_c, var_c = mean_c.view(bsz, g, -1), var_c.view(bsz, g, -1)
        mu = mean_c.mean(-1)
        var = (var_c + (mean_c - mu.unsqueeze(-1)).square()).mean(-1)
        return mu, var

    def forward(self, xyz: Tensor, feats: Tensor, idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Args: ``xyz`` ``[B, N, 3]``, ``feats`` ``[B, N, C_in]``, optional precomputed ``idx`` ``[B, N, k]``.

        Returns: ``(out [B, N, C_out], idx [B, N, k])``; ``idx`` is the kNN graph used (reused by GAD).
        """
        if idx is None:
            idx = knn_graph(xyz, self.k)
        a, nb = self.edge_terms(xyz, feats)
        shift_a, shift_n = a.detach().mean(1, keepdim=True), nb.detach().mean(1, keepdim=True)  # for precision
        a0, n0 = a - shift_a, nb - shift_n
        # one gather gives both S_i = sum_j n0_j (statistics) and the extreme n_j (max where gamma >= 0, else min):
        # on sign * n0 (sign = +-1 per channel, exact) the sum is sign * S and the max is sign * extreme(n0)
        sign = torch.where(self.norm.weight.detach() < 0, -1.0, 1.0).to(a.dtype)
        s_signed, top_signed = neighbour_sum_max(n0 * sign, idx)
        mu, var = self._group_stats(a0, n0, s_signed * sign, idx, shift_a + shift_n)
        per_group = self.out_dim // self.norm.num_groups
        rstd = (var + self.norm.eps).rsqrt().repeat_interleave(per_group, dim=1)  # [B, C]
        mu = mu.repeat_interleave(per_group, dim=1)
        scale = self.norm.weight * rstd
        shift = self.norm.bias - mu * scale
        extreme = top_signed * sign + shift_n  # max_j n_j (gamma >= 0) or min_j n_j (gamma < 0)
        out = F.leaky_relu(scale.unsqueeze(1) * (a + extreme) + shift.unsqueeze(1), self.slope)
        return out, idx


class GADOutput(NamedTuple):
    """Result of :class:`GraphAttentionDownsampling` (``M`` kept of ``N`` points)."""

    xyz: Tensor  # [B, M, 3] kept points
    features: Tensor  # [B, M, C] kept features times tanh(score)
    indices: Tensor  # [B, M] int64 indices of the kept points in the input, by descending score
    scores: Tensor  # [B, N] scores of all input points


class GraphAttentionDownsampling(nn.Module):
    """Graph Attention Downsampling (GAD): learned score per point, keep the ``n_keep`` top-scoring points.

    ``score="edge"`` (default, XMFNet's EdgePooling): ``w_i = max_j score_conv([f_j - f_i, f_i])`` over the ``k``
    graph neighbours ``j`` of ``i``, ``score_conv`` a 1x1 convolution ``2 C -> 1``. Being linear it is evaluated
    as ``v . f_i + b + max_j u . f_j`` (``u`` / ``v`` = the two weight halves recombined).
    ``score="point"`` (the paper's ``w_i = psi(f_i)``): a linear ``C -> 1`` of the point's own feature.
    The kept features are multiplied by a gate of their score so the scoring function receives gradient through
    the selection: ``tanh(w_i)`` (default, XMFNet's; a negative score flips the feature's sign) or
    ``sigmoid(w_i)`` (in (0, 1): never flips it).

    Args:
        in_dim: ``C``; n_keep: ``M`` points kept; score: ``"edge"`` or ``"point"``; gate: ``"tanh"`` or
        ``"sigmoid"``.
    """

    def __init__(self, in_dim: int, n_keep: int, score: str = "edge", gate: str = "tanh") -> None:
        super().__init__()
        if score not in GAD_SCORES:
            raise ValueError(f"GAD score must be one of {GAD_SCORES}, got {score!r}")
        if gate not in GAD_GATES:
            raise ValueError(f"GAD gate must be one of {GAD_GATES}, got {gate!r}")
        self.in_dim, self.n_keep, self.score_kind, self.gate_kind = in_dim, n_keep, score, gate
        if score == "edge":
            self.score_conv = nn.Conv2d(2 * in_dim, 1, kernel_size=1)
        else:
            self.score_linear = nn.Linear(in_dim, 1)

    def score(self, feats: Tensor, idx: Tensor) -> Tensor:
        """``[B, N, C]`` features and ``[B, N, k]`` graph -> ``[B, N]`` scores."""
        if self.score_kind == "point":
            return self.score_linear(feats).squeeze(-1)
        w = self.score_conv.weight.flatten()  # [2C]: w_d on (f_j - f_i), w_c on f_i
        w_d, w_c = w[: self.in_dim], w[self.in_dim :]
        u = feats @ w_d  # [B, N]
        v = feats @ (w_c - w_d) + self.score_conv.bias
        return v + u.gather(1, idx.reshape(idx.shape[0], -1)).view_as(idx).amax(dim=-1)

    def forward(self, xyz: Tensor, feats: Tensor, idx: Tensor) -> GADOutput:
        """Args: ``xyz`` ``[B, N, 3]``, ``feats`` ``[B, N, C]``, kNN graph ``idx`` ``[B, N, k]``."""
        if self.n_keep > feats.shape[1]:
            raise ValueError(f"GAD cannot keep {self.n_keep} of {feats.shape[1]} points")
        scores = self.score(feats, idx)
        keep = scores.topk(self.n_keep, dim=1, sorted=True).indices  # [B, M]
        kept_scores = scores.gather(1, keep)
        gate = (torch.sigmoid(kept_scores) if self.gate_kind == "sigmoid" else torch.tanh(kept_scores)).unsqueeze(-1)
        return GADOutput(gather_points(xyz, keep), gather_points(feats, keep) * gate, keep, scores)


class PositionalEncoding(nn.Module):
    """``F'_ds = MLP(F_ds (+) gamma(P_ds))`` with ``gamma(p) = [p, sin(2^f pi p), cos(2^f pi p)]_{f < F}``.

    ``[B, M, in_dim]`` features and ``[B, M, 3]`` xyz -> ``[B, M, out_dim]``. MLP: Linear -> GroupNorm ->
    LeakyReLU -> Linear. Frequencies suit clouds normalised to the unit ball.
    """

    def __init__(self, in_dim: int, out_dim: int, n_freq: int = 6, groups: int = 8, slope: float = 0.2) -> None:
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(n_freq, dtype=torch.float32), persistent=False)
        self.gamma_dim = 3 + 6 * n_freq
        self.mlp = nn.Sequential(
            nn.Linear(in_dim + self.gamma_dim, out_dim), GroupNormLast(groups, out_dim), nn.LeakyReLU(slope),
            nn.Linear(out_dim, out_dim),
        )

    def gamma(self, xyz: Tensor) -> Tensor:
        """``[B, M, 3] -> [B, M, 3 + 6 F]`` sinusoidal encoding."""
        ang = (xyz.unsqueeze(-1) * self.freqs.to(xyz.dtype)).flatten(-2)  # [B, M, 3F]
        return torch.cat([xyz, ang.sin(), ang.cos()], dim=-1)

    def forward(self, feats: Tensor, xyz: Tensor) -> Tensor:
        return self.mlp(torch.cat([feats, self.gamma(xyz)], dim=-1))


class FeatureProjection(nn.Module):
    """Independent projection of one hierarchy level: Linear -> GroupNorm -> LeakyReLU, ``[B, M, C] -> [B, M, D]``."""

    def __init__(self, in_dim: int, out_dim: int, groups: int = 8, slope: float = 0.2) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, out_dim), GroupNormLast(groups, out_dim), nn.LeakyReLU(slope))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class HGAEncoderOutput(NamedTuple):
    """Point-cloud features of :class:`HGAEncoder` (paper scale: ``N_l = 512``, ``N_g = 128``)."""

    local_features: Tensor | None  # F_l [B, N_l, D_l]; None when use_local=False
    local_xyz: Tensor  # [B, N_l, 3]
    global_features: Tensor  # F_g [B, N_g, D_g]
    global_xyz: Tensor  # [B, N_g, 3]
    global_index: Tensor  # [B, N_g] int64: global point m is local point global_index[:, m]
    scores: tuple[Tensor, Tensor]  # GAD scores [B, N_p] and [B, N_l]


class HGAEncoder(nn.Module):
    """HGA encoder: SharedMLP, then (GD -> GAD -> PositionalEncoding) twice and a last GD at the global level.

    ``use_local=False`` (ablation "w/o local feature") drops the local projection ``local_proj``: the 512-point
    level is still computed because the global level is selected from it, but no local feature set leaves
    the encoder.
    """

    def __init__(self, config: HGACNetConfig) -> None:
        super().__init__()
        c = config
        g, s = c.norm_groups, c.leaky_slope
        d0, (d1, d2, d3) = c.shared_mlp_dims[-1], c.gd_dims
        n_local, n_global = c.gad_points
        self.shared_mlp = SharedMLP(3, c.shared_mlp_dims, g, s)
        self.gd1 = GraphDescriptor(d0, d1, c.k, g, s)
        self.gad1 = GraphAttentionDownsampling(d1, n_local, c.gad_score, c.gad_gate)
        self.pe1 = PositionalEncoding(d1, d1, c.pe_frequencies, g, s)
        self.gd2 = GraphDescriptor(d1, d2, c.k, g, s)
        self.gad2 = GraphAttentionDownsampling(d2, n_global, c.gad_score, c.gad_gate)
        self.pe2 = PositionalEncoding(d2, d2, c.pe_frequencies, g, s)
        self.gd3 = GraphDescriptor(d2, d3, c.k, g, s)
        self.local_proj = FeatureProjection(d2, c.local_dim, g, s) if c.use_local else None
        self.global_proj = FeatureProjection(d3, c.global_dim, g, s)
        self.local_dim = c.local_dim if c.use_local else None
        self.global_dim = c.global_dim

    def forward(self, xyz: Tensor, knn_index: Tensor | None = None) -> HGAEncoderOutput:
        """``xyz`` ``[B, N_p, 3]`` (checked by the caller) -> :class:`HGAEncoderOutput`.

        ``knn_index``: optional ``[B, N_p, k]`` :func:`knn_graph` of ``xyz`` (checked by the caller), the first graph
        descriptor's graph when the caller has it already; the later graphs are over the points GAD keeps."""
        f = self.shared_mlp(xyz)
        h1, idx1 = self.gd1(xyz, f, knn_index)
        ds1 = self.gad1(xyz, h1, idx1)
        f1 = self.pe1(ds1.features, ds1.xyz)
        h2, idx2 = self.gd2(ds1.xyz, f1)
        ds2 = self.gad2(ds1.xyz, h2, idx2)
        f2 = self.pe2(ds2.features, ds2.xyz)
        h3, _ = self.gd3(ds2.xyz, f2)
        local = self.local_proj(h2) if self.local_proj is not None else None
        return HGAEncoderOutput(local, ds1.xyz, self.global_proj(h3), ds2.xyz, ds2.indices,
                                (ds1.scores, ds2.scores))

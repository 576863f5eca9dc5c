"""Multi-Scale Cross-Modal Fusion (MSCF, paper Sec. "Multi-scale Cross-Modal Fusion", Fig. 2) and C-Loss heads.

Inputs: global set ``F_g`` ``[B, N_g, D_g]`` (128 points), local set ``F_l`` ``[B, N_l, D_l]`` (512 points), image
tokens ``F_I`` (one ``[B, N_s, C_s]`` tensor per Swin stage). Linear projections to one latent size ``D``::

    F'_g = Psi_g(F_g),  F'_l = Psi_l(F_l),  F'_I = concat_s Psi_I^s(F_I^s)   (along tokens)

then one attention layer per fused set (``softmax(Q K^T / sqrt(d)) V``, multi-head, residual + LayerNorm + FFN)::

    F_gg = SelfAttention(F'_g)          F_ll = SelfAttention(F'_l)
    F_gl = CrossAttention(F'_g -> F'_l) (queries from the global set, keys / values from the local set)
    F_Ig = CrossAttention(F'_g -> F'_I) F_Il = CrossAttention(F'_l -> F'_I)

so each scale has one self- and one cross-attention layer (plus its cross-modal layer), as in the paper's
ablation text. All five read the projected sets (parallel, not chained), as the paper's notation has them.

Output layouts (``config.fusion``):

* ``"tokens"``: the sets concatenated along the token axis, ``[B, 128 + 128 + 512 + 128 + 512 = 1408, D]``.
* ``"channels"``: the sets concatenated along channels at the 128 global points, ``[B, 128, 5 D]``. The 512-point
  sets (``F_ll``, ``F_Il``) are brought to the 128 global points by GATHERING the rows of the global points:
  GAD keeps points rather than creating them, so the 128 global points are a subset of the 512 local points and
  the encoder's ``global_index`` says which. (Pooling the local neighbourhood would be the alternative; the
  gather keeps each global point's own local-scale feature and costs nothing.) The decoder then sees 128 tokens
  instead of 1408, ~10x cheaper (platform notes). As only those rows are used, ``F_ll`` and ``F_Il`` are computed
  for the 128 global points' queries only (attending to all 512 local points): the same values, ~4x cheaper.

Ablations: ``use_mscf=False`` = the projected sets ``F'_g, F'_l, F'_I`` concatenated without any attention (same
layout rules; in the channel layout the image tokens, which have no point to sit at, enter as their mean
broadcast to every global point); ``use_image=False`` = no ``Psi_I`` and no cross-modal sets;
``use_local=False`` = no ``Psi_l``, ``F_ll``, ``F_gl``, ``F_Il``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import HGACNetConfig

__all__ = [
    "AttentionLayer",
    "ContrastiveHead",
    "CrossAttention",
    "LatentProjection",
    "MSCF",
    "MSCFOutput",
    "SelfAttention",
]


class LatentProjection(nn.Module):
    """``Psi``: LayerNorm -> Linear, ``[B, T, in_dim] -> [B, T, out_dim]`` (the norm puts point features and the
    backbone's image features on one scale before the linear map)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(in_dim)
        self.linear = nn.Linear(in_dim, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(self.norm(x))


class AttentionLayer(nn.Module):
    """One pre-norm transformer layer: ``x = q + MHA(LN(q), LN(c), LN(c)); x = x + FFN(LN(x))``.

    ``MHA`` is ``nn.MultiheadAttention`` (``softmax(Q K^T / sqrt(d_head)) V`` per head), its parameters used
    directly with ``F.scaled_dot_product_attention`` (:meth:`attend`: the same computation as the module's forward
    without its per-call argument handling, which costs as much as the attention itself at these sizes on CPU).
    Self-attention when ``cross=False`` (the context is the query set itself), cross-attention to ``context``
    otherwise.

    ``post_norm=True`` is XMFNet's layer instead: ``x = LN(q + MHA(q, c, c))``, no FFN (``norm_q`` is then the
    output norm; ``ffn_ratio`` is unused).

    Args:
        dim: token width ``D``; num_heads: heads (``D % num_heads == 0``); ffn_ratio: FFN hidden = ``ratio * D``;
        dropout: attention dropout; cross: whether the layer attends to a separate context set; post_norm:
        XMFNet's post-norm layer without FFN.
    """

    def __init__(self, dim: int, num_heads: int, ffn_ratio: float = 2.0, dropout: float = 0.0,
                 cross: bool = False, post_norm: bool = False) -> None:
        super().__init__()
        self.cross, self.post_norm = cross, post_norm
        self.norm_q = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim) if cross and not post_norm else None
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.norm_ffn: nn.LayerNorm | None = None
        self.ffn: nn.Sequential | None = None
        if not post_norm:
            hidden = int(round(dim * ffn_ratio))
            self.norm_ffn = nn.LayerNorm(dim)
            self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, query: Tensor, context: Tensor | None = None, rows: Tensor | None = None) -> Tensor:
        """``query`` ``[B, T_q, D]``, ``context`` ``[B, T_c, D]`` (cross only) -> ``[B, T_q, D]``.

        ``rows`` ``[B, R]`` (optional): compute only these query rows -> ``[B, R, D]``, equal to the full output
        gathered at ``rows`` (every row of a layer is a function of its own query row and the whole context; a
        self-attention layer still attends to ALL of ``query``)."""
        if self.cross and context is None:
            raise ValueError("CrossAttention needs a context set")
        if self.post_norm:
            kv = context if self.cross else query
            if rows is not None:
                query = query.gather(1, rows.unsqueeze(-1).expand(-1, -1, query.shape[-1]))
            return self.norm_q(query + self.attend(query, kv))
        if rows is None:
            q = self.norm_q(query)
            kv = self.norm_context(context) if self.cross else q
        else:
            index = rows.unsqueeze(-1).expand(-1, -1, query.shape[-1])
            if self.cross:
                kv = self.norm_context(context)
                q = self.norm_q(query.gather(1, index))
            else:
                kv = self.norm_q(query)
                q = kv.gather(1, index)
            query = query.gather(1, index)
        x = query + self.attend(q, kv)
        return x + self.ffn(self.norm_ffn(x))

    def attend(self, q: Tensor, kv: Tensor) -> Tensor:
        """``self.attn(q, kv, kv, need_weights=False)[0]``: ``[B, T_q, D]`` queries, ``[B, T_c, D]`` keys = values."""
        mha = self.attn
        d, h = mha.embed_dim, mha.num_heads
        w, bias = mha.in_proj_weight, mha.in_proj_bias
        b, t_q, _ = q.shape
        t_c = kv.shape[1]
        if q is kv:  # self-attention: one projection for q, k and v
            q_h, k_h, v_h = F.linear(q, w, bias).view(b, t_q, 3, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        else:
            b_q, b_kv = (None, None) if bias is None else (bias[:d], bias[d:])
            q_h = F.linear(q, w[:d], b_q).view(b, t_q, h, d // h).transpose(1, 2)
            k_h, v_h = F.linear(kv, w[d:], b_kv).view(b, t_c, 2, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q_h, k_h, v_h, dropout_p=mha.dropout if self.training else 0.0)
        return mha.out_proj(out.transpose(1, 2).reshape(b, t_q, d))


class SelfAttention(AttentionLayer):
    """Self-attention layer within one set (``F_gg``, ``F_ll``)."""

    def __init__(self, dim: int, num_heads: int, ffn_ratio: float = 2.0, dropout: float = 0.0,
                 post_norm: bool = False) -> None:
        super().__init__(dim, num_heads, ffn_ratio, dropout, cross=False, post_norm=post_norm)

    def forward(self, query: Tensor, context: Tensor | None = None, rows: Tensor | None = None) -> Tensor:
        return super().forward(query, rows=rows)


class CrossAttention(AttentionLayer):
    """Cross-attention layer: queries from one set, keys / values from another (``F_gl``, ``F_Ig``, ``F_Il``)."""

    def __init__(self, dim: int, num_heads: int, ffn_ratio: float = 2.0, dropout: float = 0.0,
                 post_norm: bool = False) -> None:
        super().__init__(dim, num_heads, ffn_ratio, dropout, cross=True, post_norm=post_norm)


class MSCFOutput(NamedTuple):
    """Result of :class:`MSCF`."""

    tokens: Tensor  # [B, T, out_dim] fused set in the configured layout
    global_latent: Tensor  # F'_g [B, N_g, D]
    image_latent: Tensor | None  # F'_I [B, N_I, D]; None without image


class MSCF(nn.Module):
    """Multi-Scale Cross-Modal Fusion, see the module docstring.

    Args:
        config: sizes and switches (``latent_dim``, ``num_heads``, ``ffn_ratio``, ``fusion``, ``use_mscf``).
        global_dim: ``D_g``; local_dim: ``D_l`` or None (no local set); image_dims: ``C_s`` per image stage or
            None (no image).

    Attributes:
        set_names: names of the fused sets in output order (``"gg", "gl", "ll", "Ig", "Il"`` with MSCF; the
            projected ``"g", "l", "I"`` without).
        out_dim: channel width of the output tokens (``D`` or ``D * len(set_names)``).
    """

    def __init__(self, config: HGACNetConfig, global_dim: int, local_dim: int | None,
                 image_dims: Sequence[int] | None) -> None:
        super().__init__()
        d, h, r, p = config.latent_dim, config.num_heads, config.ffn_ratio, config.attn_dropout
        self.layout, self.use_attention = config.fusion, config.use_mscf
        has_local, has_image = local_dim is not None, bool(image_dims)
        self.psi_global = LatentProjection(global_dim, d)
        self.psi_local = LatentProjection(local_dim, d) if has_local else None
        self.psi_image = nn.ModuleList(LatentProjection(c, d) for c in image_dims) if has_image else None
        self.attn_global_global = self.attn_global_local = self.attn_local_local = None
        self.attn_image_global = self.attn_image_local = None
        if self.use_attention:
            self.attn_global_global = SelfAttention(d, h, r, p)  # F_gg
            if has_local:
                self.attn_global_local = CrossAttention(d, h, r, p)  # F_gl
                self.attn_local_local = SelfAttention(d, h, r, p)  # F_ll
            if has_image:
                self.attn_image_global = CrossAttention(d, h, r, p)  # F_Ig
                if has_local:
                    self.attn_image_local = CrossAttention(d, h, r, p)  # F_Il
            names = ["gg", "gl", "ll", "Ig", "Il"]
            keep = {"gg": True, "gl": has_local, "ll": has_local, "Ig": has_image, "Il": has_image and has_local}
        else:
            names = ["g", "l", "I"]
            keep = {"g": True, "l": has_local, "I": has_image}
        self.set_names = tuple(n for n in names if keep[n])
        self.latent_dim = d
        self.out_dim = d if self.layout == "tokens" else d * len(self.set_names)

    def forward(self, global_feats: Tensor, local_feats: Tensor | None, image_tokens: Sequence[Tensor] | None,
                global_index: Tensor) -> MSCFOutput:
        """Args:
            global_feats: ``F_g`` ``[B, N_g, D_g]``; local_feats: ``F_l`` ``[B, N_l, D_l]`` or None;
            image_tokens: per-stage ``[B, N_s, C_s]`` or None; global_index: ``[B, N_g]`` rows of the global
            points in the local set (channel layout).

        Returns: :class:`MSCFOutput`; ``tokens`` is ``[B, sum of set sizes, D]`` ("tokens") or
        ``[B, N_g, D * n_sets]`` ("channels").
        """
        g = self.psi_global(global_feats)
        l = self.psi_local(local_feats) if self.psi_local is not None else None
        img = None
        if self.psi_image is not None:
            if image_tokens is None or len(image_tokens) != len(self.psi_image):
                raise ValueError(f"MSCF needs {len(self.psi_image)} image token set(s)")
            img = torch.cat([psi(t) for psi, t in zip(self.psi_image, image_tokens, strict=True)], dim=1)
        sets: dict[str, tuple[Tensor, str]] = {}  # name -> (tensor, scale: g | l | I)
        if self.use_attention:
            # channel layout: of the 512-point sets only the global points' rows are used, so only those query
            # rows are computed (same values, ~4x less work in F_ll and F_Il)
            rows, scale = (global_index, "g") if self.layout == "channels" else (None, "l")
            sets["gg"] = (self.attn_global_global(g), "g")
            if l is not None:
                sets["gl"] = (self.attn_global_local(g, l), "g")
                sets["ll"] = (self.attn_local_local(l, rows=rows), scale)
            if img is not None:
                sets["Ig"] = (self.attn_image_global(g, img), "g")
                if l is not None:
                    sets["Il"] = (self.attn_image_local(l, img, rows=rows), scale)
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


class ContrastiveHead(nn.Module):
    """C-Loss projection head: pooled feature ``[B, in_dim]`` -> embedding ``[B, out_dim]`` (Linear-ReLU-Linear)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, in_dim), nn.ReLU(), nn.Linear(in_dim, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)

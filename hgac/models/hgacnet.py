"""HGACNet: HGA encoder + frozen Swin image encoder + MSCF + XMFNet-style decoder (paper Fig. 2).

Also the input rules shared by every completion model of the project (:class:`CompletionModel`) and
:func:`resample_partial`, the rule that brings a partial cloud of any size to the model's ``num_points``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from hgac.ops import all_finite, farthest_point_sample

from .config import HGACNetConfig
from .decoder import AttentionDecoder
from .hga_encoder import HGAEncoder, knn_graph
from .image_encoder import SwinImageEncoder
from .mscf import MSCF, ContrastiveHead
from .registry import register_architecture

__all__ = ["CompletionModel", "HGACNet", "resample_partial"]

ImageTokens = Tensor | Sequence[Tensor]
_RGB_TOLERANCE = 1e-3  # slack on [0, 1] for resampling / interpolation overshoot


def resample_partial(points: Tensor | np.ndarray, n: int = 2048, generator: torch.Generator | None = None) -> Tensor:
    """Bring one partial cloud ``[N, 3]`` to exactly ``n`` points (the models need ``config.num_points``).

    * ``N > n``: farthest point sampling (exact, deterministic, ``hgac.ops.farthest_point_sample``);
    * ``N == n``: the points unchanged (FPS of all points would only permute them);
    * ``0 < N < n``: all ``N`` points, then ``n - N`` duplicates drawn uniformly with replacement from them
      (``generator`` makes the draw reproducible);
    * ``N == 0``: ``ValueError`` (nothing to complete from).

    Returns a float tensor ``[n, 3]`` (a ``numpy`` input is converted; its dtype is kept if floating).
    """
    pts = torch.as_tensor(points)
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape [N, 3], got shape {tuple(pts.shape)}")
    if not pts.dtype.is_floating_point:
        pts = pts.float()
    n_in = pts.shape[0]
    if n_in == 0:
        raise ValueError("points is empty (N = 0): a partial cloud needs at least one point to be resampled")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not all_finite(pts):
        raise ValueError("points contains NaN or inf values; expected finite coordinates")
    if n_in > n:
        return pts[farthest_point_sample(pts.unsqueeze(0), n)[0]]
    if n_in == n:
        return pts.clone()
    extra = torch.randint(n_in, (n - n_in,), generator=generator, device="cpu").to(pts.device)
    return torch.cat([pts, pts[extra]], dim=0)


class CompletionModel(nn.Module):
    """Base of the project's cross-modal completion models: input checks and the image branch.

    Subclasses call :meth:`_set_config` first and :meth:`_build_image_encoder` after their point encoder (the
    order fixes which weights a seed gives), and implement ``forward(partial, rgb=None, image_tokens=None) -> dict``.
    """

    config: HGACNetConfig
    image_encoder: SwinImageEncoder | None

    def _set_config(self, config: HGACNetConfig, arch: str) -> None:
        if config.arch != arch:
            raise ValueError(f"{type(self).__name__} needs a config with arch={arch!r}, got {config.arch!r}")
        self.config = config

    def _build_image_encoder(self, image_seed: int | None) -> tuple[int, ...] | None:
        """``self.image_encoder`` (None when ``use_image=False``); returns its token widths (or None).

        ``image_seed``: seed of a frozen random encoder's CPU-independent weights (``SwinImageEncoder(seed=)``).
        """
        self.image_encoder = (SwinImageEncoder.from_config(self.config, seed=image_seed)
                              if self.config.use_image else None)
        return self.image_encoder.token_dims if self.image_encoder is not None else None

    def _build_decoder(self, in_dim: int) -> AttentionDecoder:
        """The coarse-to-fine decoder both architectures share, sized by the config, on ``in_dim``-wide tokens."""
        c = self.config
        return AttentionDecoder(in_dim, c.decoder_branches, c.decoder_points, c.decoder_mlp_dims,
                                c.decoder_attn_dim, c.num_fps_points, c.decoder_offset_dim, c.decoder_code_dim)

    # ------------------------------------------------------------------ input checks
    def check_partial(self, partial: object) -> Tensor:
        """Validate ``partial`` ``[B, num_points, 3]`` (finite, floating) and cast it to the model's dtype."""
        n = self.config.num_points
        want = f"partial of shape [B, {n}, 3] (float xyz)"
        if not isinstance(partial, Tensor):
            raise ValueError(f"expected {want}, got {type(partial).__name__}")
        if partial.ndim != 3 or partial.shape[-1] != 3 or partial.shape[0] < 1:
            raise ValueError(f"expected {want}, got shape {tuple(partial.shape)}")
        if partial.shape[1] != n:
            raise ValueError(
                f"expected {want}, got {partial.shape[1]} points (shape {tuple(partial.shape)}); resample each "
                f"cloud to {n} points first with hgac.models.resample_partial (FPS if more, duplicates if fewer)")
        if not partial.dtype.is_floating_point:
            raise ValueError(f"expected {want}, got dtype {partial.dtype}")
        if not all_finite(partial):
            raise ValueError(f"expected {want} with finite values, got NaN or inf")
        return partial.to(self._dtype())

    def check_rgb(self, rgb: object, batch: int) -> Tensor:
        """Validate ``rgb`` ``[B, 3, S, S]`` float in ``[0, 1]`` (``S = config.image_size``)."""
        s = self.config.image_size
        want = f"rgb of shape [{batch}, 3, {s}, {s}], float in [0, 1]"
        if not isinstance(rgb, Tensor):
            raise ValueError(f"expected {want}, got {type(rgb).__name__}")
        if not rgb.dtype.is_floating_point:
            hint = " (convert with rgb.float() / 255)" if rgb.dtype == torch.uint8 else ""
            raise ValueError(f"expected {want}, got dtype {rgb.dtype}{hint}")
        if tuple(rgb.shape) != (batch, 3, s, s):
            raise ValueError(f"expected {want}, got shape {tuple(rgb.shape)}")
        if not all_finite(rgb):
            raise ValueError(f"expected {want} with finite values, got NaN or inf")
        lo, hi = float(rgb.min()), float(rgb.max())
        if lo < -_RGB_TOLERANCE or hi > 1.0 + _RGB_TOLERANCE:
            raise ValueError(f"expected {want}, got values in [{lo:.3g}, {hi:.3g}] (0-255 or already normalised? "
                             "ImageNet normalisation is applied inside the model)")
        return rgb

    def check_image_tokens(self, tokens: object, batch: int) -> tuple[Tensor, ...]:
        """Validate precomputed image tokens: one ``[B, N_s, C_s]`` float tensor per encoder stage."""
        assert self.image_encoder is not None
        shapes = self.image_encoder.token_shapes
        want = "image_tokens: " + ", ".join(f"[{batch}, {n}, {c}]" for n, c in shapes) + " float (encoder output)"
        seq = (tokens,) if isinstance(tokens, Tensor) else tokens
        if not isinstance(seq, (list, tuple)) or not all(isinstance(t, Tensor) for t in seq):
            raise ValueError(f"expected {want}, got {type(tokens).__name__}")
        given = ", ".join(f"{list(t.shape)} {t.dtype}" for t in seq)
        if len(seq) != len(shapes):
            raise ValueError(f"expected {want}, got {len(seq)} tensor(s): {given}")
        for t, (n, c) in zip(seq, shapes, strict=True):
            if tuple(t.shape) != (batch, n, c) or not t.dtype.is_floating_point:
                raise ValueError(f"expected {want}, got {given}")
            if not all_finite(t):
                raise ValueError(f"expected {want} with finite values, got NaN or inf")
        return tuple(t.to(self._dtype()) for t in seq)

    def check_fps_index(self, fps_index: object, batch: int, device: torch.device) -> Tensor:
        """Validate a precomputed FPS index ``[B, num_fps_points]`` (integer, values in ``[0, num_points)``)."""
        n, m = self.config.num_points, self.config.num_fps_points
        want = f"fps_index of shape [{batch}, {m}], integer indices in [0, {n})"
        if not isinstance(fps_index, Tensor):
            raise ValueError(f"expected {want}, got {type(fps_index).__name__}")
        if tuple(fps_index.shape) != (batch, m) or fps_index.dtype.is_floating_point or fps_index.dtype == torch.bool:
            raise ValueError(f"expected {want}, got shape {tuple(fps_index.shape)} {fps_index.dtype}")
        if fps_index.numel() and (int(fps_index.min()) < 0 or int(fps_index.max()) >= n):
            raise ValueError(f"expected {want}, got values in [{int(fps_index.min())}, {int(fps_index.max())}]")
        return fps_index.to(device=device, dtype=torch.long)

    def check_knn_index(self, knn_index: object, batch: int, device: torch.device) -> Tensor:
        """Validate a precomputed kNN graph of the partial cloud ``[B, num_points, k]`` (integer, values in
        ``[0, num_points)``)."""
        n, k = self.config.num_points, self.config.k
        want = f"knn_index of shape [{batch}, {n}, {k}], integer indices in [0, {n})"
        if not isinstance(knn_index, Tensor):
            raise ValueError(f"expected {want}, got {type(knn_index).__name__}")
        if (tuple(knn_index.shape) != (batch, n, k) or knn_index.dtype.is_floating_point
                or knn_index.dtype == torch.bool):
            raise ValueError(f"expected {want}, got shape {tuple(knn_index.shape)} {knn_index.dtype}")
        lo, hi = torch.aminmax(knn_index)
        if int(lo) < 0 or int(hi) >= n:
            raise ValueError(f"expected {want}, got values in [{int(lo)}, {int(hi)}]")
        return knn_index.to(device=device, dtype=torch.long)

    def input_geometry(self, partial: Tensor) -> dict[str, Tensor]:
        """What ``forward`` computes from the partial cloud ``[B, num_points, 3]`` alone (no weights involved),
        as ``forward``'s keyword arguments: here the decoder's ``fps_index`` ``[B, num_fps_points]``. A caller that
        feeds the same cloud again (training: every epoch) computes it once and passes it back; the outputs are
        then those of a plain call, bit for bit. Checked like ``forward``'s ``partial``. No gradient."""
        partial = self.check_partial(partial).detach()
        with torch.no_grad():
            return self._input_geometry(partial)

    def _input_geometry(self, partial: Tensor) -> dict[str, Tensor]:
        """:meth:`input_geometry` of a checked cloud."""
        return {"fps_index": farthest_point_sample(partial, self.config.num_fps_points)}

    def checked_inputs(self, partial: object, rgb: object | None, image_tokens: object | None,
                       fps_index: object | None) -> tuple[Tensor, tuple[Tensor, ...] | None, Tensor | None]:
        """``forward``'s inputs checked: the partial cloud, the image tokens (:meth:`image_tokens_for`) and the
        FPS index (None when not given)."""
        partial = self.check_partial(partial)
        tokens = self.image_tokens_for(partial.shape[0], rgb, image_tokens)
        if fps_index is not None:
            fps_index = self.check_fps_index(fps_index, partial.shape[0], partial.device)
        return partial, tokens, fps_index

    def image_tokens_for(self, batch: int, rgb: object | None,
                         image_tokens: object | None) -> tuple[Tensor, ...] | None:
        """Image tokens from exactly one of ``rgb`` / ``image_tokens`` (None when the model has no image branch,
        whatever was passed)."""
        if self.image_encoder is None:
            return None
        if (rgb is None) == (image_tokens is None):
            raise ValueError("pass exactly one of rgb [B, 3, 224, 224] (float in [0, 1]) or image_tokens "
                             "(the image encoder's output, e.g. from a feature cache)")
        if image_tokens is not None:
            if self.training and not self.image_encoder.frozen:
                raise ValueError("image_tokens bypass a TRAINABLE image encoder (EGIINet's patch embedding, or "
                                 "image_fallback='trainable-small'), which would then not train: pass rgb while "
                                 "training")
            return self.check_image_tokens(image_tokens, batch)
        return self.image_encoder(self.check_rgb(rgb, batch))

    def _dtype(self) -> torch.dtype:
        return next(p for p in self.parameters()).dtype

    # ------------------------------------------------------------------ parameter accounting
    def parameter_counts(self) -> dict[str, int]:
        """``{"trainable": ..., "frozen": ...}`` numbers of parameters."""
        trainable = sum(p.numel() for p in self.parameters() if p.requires_grad)
        frozen = sum(p.numel() for p in self.parameters() if not p.requires_grad)
        return {"trainable": trainable, "frozen": frozen}


@register_architecture("hgacnet")
class HGACNet(CompletionModel):
    """HGACNet (paper Fig. 2): ``partial [B, 2048, 3]`` + ``rgb [B, 3, 224, 224]`` -> complete cloud ``[B, 2048, 3]``.

    Blocks: :class:`~hgac.models.hga_encoder.HGAEncoder` (``point_encoder``),
    :class:`~hgac.models.image_encoder.SwinImageEncoder` (``image_encoder``, frozen),
    :class:`~hgac.models.mscf.MSCF` (``fusion``), C-Loss heads (``closs_point_head``, ``closs_image_head``) and
    :class:`~hgac.models.decoder.AttentionDecoder` (``decoder``). Switches ``use_local``, ``use_mscf``,
    ``use_closs``, ``use_image`` of the config remove their parts (modules are not built at all).

    Inputs:
        partial: ``[B, num_points, 3]`` float, finite, normalised like the training data. Exactly
            ``num_points`` (2048) points: clouds with fewer (or more) points must be resampled by the caller with
            :func:`resample_partial` (duplicates if fewer, FPS if more); the dataset already provides 2048.
        rgb: ``[B, 3, 224, 224]`` float in ``[0, 1]`` (ImageNet normalisation is applied inside), or
        image_tokens: the image encoder's output for those images (tuple of ``[B, N_s, C_s]``, e.g. cached, as
            the encoder is frozen). Exactly one of the two; both ignored when ``use_image=False``.
        fps_index: optional ``[B, num_fps_points]`` indices of the FPS subsample of ``partial`` appended to the
            prediction, when the caller has them (FPS costs ~10 ms per 2048-point cloud on CPU). A partial made
            by :func:`resample_partial` from MORE than ``num_points`` points is in exact-FPS order, so (FPS being
            greedy) its own FPS is ``arange(num_fps_points)``, exact ties aside: pass that. Default: computed.
        knn_index: optional ``[B, num_points, k]`` kNN graph of ``partial`` (the first graph descriptor's; the
            later ones are over the points GAD keeps, which the weights choose). Default: computed.
        :meth:`input_geometry` computes both (what a trainer caches per sample, ``hgac.train --geometry-cache``);
        given back, the outputs are those of a call without them, bit for bit.

    Returns a dict:
        ``completion`` ``[B, 2048, 3]``: ``coarse`` then the FPS subsample of ``partial``;
        ``coarse`` ``[B, 1024, 3]`` predicted points; ``fps_index`` ``[B, 1024]`` indices into ``partial``;
        ``local_xyz`` ``[B, 512, 3]`` / ``global_xyz`` ``[B, 128, 3]`` the points GAD kept;
        ``point_embedding`` / ``image_embedding`` ``[B, closs_dim]`` (only with C-Loss active): max-pooled
        ``F'_g`` and mean-pooled ``F'_I`` after their projection heads.

    Raises:
        ValueError: wrong type, rank, shape, dtype, point count, image size or non-finite input, saying what
            was expected.
    """

    def __init__(self, config: HGACNetConfig, image_seed: int | None = None) -> None:
        super().__init__()
        self._set_config(config, "hgacnet")
        self.point_encoder = HGAEncoder(config)
        image_dims = self._build_image_encoder(image_seed)
        self.fusion = MSCF(config, self.point_encoder.global_dim, self.point_encoder.local_dim, image_dims)
        if config.closs_active:
            self.closs_point_head = ContrastiveHead(config.latent_dim, config.closs_dim)
            self.closs_image_head = ContrastiveHead(config.latent_dim, config.closs_dim)
        else:
            self.closs_point_head = self.closs_image_head = None
        self.decoder = self._build_decoder(self.fusion.out_dim)

    def _input_geometry(self, partial: Tensor) -> dict[str, Tensor]:
        """The decoder's ``fps_index`` and the encoder's first kNN graph ``knn_index`` (see
        :meth:`CompletionModel.input_geometry`)."""
        return {**super()._input_geometry(partial), "knn_index": knn_graph(partial, self.config.k)}

    def forward(self, partial: Tensor, rgb: Tensor | None = None, image_tokens: ImageTokens | None = None,
                fps_index: Tensor | None = None, knn_index: Tensor | None = None) -> dict[str, Tensor]:
        partial, tokens, fps_index = self.checked_inputs(partial, rgb, image_tokens, fps_index)
        if knn_index is not None:
            knn_index = self.check_knn_index(knn_index, partial.shape[0], partial.device)
        enc = self.point_encoder(partial, knn_index)
        fused = self.fusion(enc.global_features, enc.local_features, tokens, enc.global_index)
        dec = self.decoder(fused.tokens, partial, fps_index)
        out = {"completion": dec.completion, "coarse": dec.coarse, "fps_index": dec.fps_index,
               "local_xyz": enc.local_xyz, "global_xyz": enc.global_xyz}
        if self.closs_point_head is not None and fused.image_latent is not None:
            out["point_embedding"] = self.closs_point_head(fused.global_latent.amax(dim=1))
            out["image_embedding"] = self.closs_image_head(fused.image_latent.mean(dim=1))
        return out

"""Image encoder of HGACNet: a timm Swin Transformer, frozen, returning multi-stage tokens.

Weights, in order of precedence:

* ``weights_path=PATH``: a local state-dict file (``torch.save(model.state_dict())`` of the timm model of the
  same name and kwargs, a ``{"state_dict": ...}`` / ``{"model": ...}`` wrapper of one, or ``.safetensors``).
  Loaded strictly: every backbone tensor must be present with the right shape (the classifier ``head.*`` is
  not used and ignored on both sides); otherwise ``ValueError`` naming the file and the mismatching keys.
* ``pretrained="hub"``: timm's pretrained weights (downloads; works only online). A failure raises
  ``RuntimeError`` suggesting ``weights_path``.
* neither: a :class:`RandomImageEncoderWarning` is emitted and ``fallback`` decides:

  - ``"frozen-random"`` (default for now): the randomly initialised Swin is kept frozen. Random frozen features
    still carry image content (a random projection of it), cost no training time and stay cacheable. With
    ``seed=S`` the weights come from :mod:`hgac.models.portable_init`, bitwise equal on every CPU, thread
    count and library version, so a checkpoint can store the seed instead of 110 MB of weights (this is what
    ``create_model(config, seed=S)`` does). Without a seed they come from torch's global RNG, whose CPU kernels
    differ by vector instruction set (``ATEN_CPU_CAPABILITY``): such weights are reproducible only on the same
    kind of CPU, so a checkpoint keeps them in the file.
  - ``"trainable-small"``: a reduced Swin (``small_kwargs``: narrower, shallower) trained with the rest of the
    model; not cacheable.

  Which fallback completes better is to be measured on data; until then the default stays ``frozen-random``.

The window attention runs through ``F.scaled_dot_product_attention`` (timm's ``fused_attn`` path, which timm
leaves off for Swin): the same tokens to float rounding (~1e-6 on tokens of magnitude ~4) as timm's default path,
~20% faster on CPU at batch 1; the fingerprint does not change with it (tokens cached either way agree to that
rounding).

Tokens: the feature map of each selected stage (``stages``, Swin-T: stage 2 = 14 x 14 x 384, stage 3 =
7 x 7 x 768, the last one after the backbone's final LayerNorm) flattened to ``[B, H * W, C_s]``; a tuple with
one tensor per stage. Projection to the latent size happens later (MSCF ``Psi_I``), so these tokens are what a
feature cache stores; :meth:`SwinImageEncoder.fingerprint` identifies them for cache invalidation.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import timm
import torch
from safetensors.torch import load_file
from torch import Tensor, nn

from .portable_init import PORTABLE_INIT_VERSION, reset_portable

__all__ = ["RandomImageEncoderWarning", "SwinImageEncoder", "load_backbone_state_dict"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class RandomImageEncoderWarning(UserWarning):
    """The image encoder runs on random weights (no ``weights_path`` / ``pretrained`` given)."""


def _read_state_dict(path: Path) -> Mapping[str, Tensor]:
    if not path.is_file():
        raise ValueError(f"image-encoder weights file {str(path)!r} does not exist")
    try:
        if path.suffix == ".safetensors":
            sd: Any = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any reader error becomes one clear message
        raise ValueError(f"cannot read image-encoder weights file {str(path)!r}: {exc}") from exc
    for key in ("state_dict", "model", "state_dict_ema"):
        if isinstance(sd, Mapping) and key in sd and isinstance(sd[key], Mapping):
            sd = sd[key]
            break
    if not isinstance(sd, Mapping) or not all(isinstance(v, Tensor) for v in sd.values()):
        raise ValueError(f"image-encoder weights file {str(path)!r} does not hold a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in sd.items()}


def load_backbone_state_dict(model: nn.Module, path: str | Path, model_name: str = "") -> None:
    """Load ``path`` into ``model`` strictly (classifier ``head.*`` keys ignored), ``ValueError`` on any mismatch."""
    path = Path(path)
    sd = {k: v for k, v in _read_state_dict(path).items() if not k.startswith("head.")}
    own = {k: v for k, v in model.state_dict().items() if not k.startswith("head.")}
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(k for k in set(own) & set(sd) if tuple(own[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or shapes:

        def few(keys: list[str]) -> str:
            return ", ".join(keys[:5]) + (f" ... ({len(keys)} in all)" if len(keys) > 5 else "")

        parts = [f"missing keys: {few(missing)}" if missing else "",
                 f"unexpected keys: {few(unexpected)}" if unexpected else "",
                 "shape mismatch: " + few([f"{k} {tuple(sd[k].shape)} vs {tuple(own[k].shape)}" for k in shapes])
                 if shapes else ""]
        raise ValueError(f"image-encoder weights file {str(path)!r} does not match the image encoder "
                         f"{model_name!r}: " + "; ".join(p for p in parts if p))
    model.load_state_dict(sd, strict=False)  # every backbone key matched above; only head.* may be left out


class SwinImageEncoder(nn.Module):
    """timm Swin Transformer -> multi-stage image tokens ``tuple([B, N_s, C_s] for s in stages)``.

    Args:
        model_name: timm model name (default Swin-T ``swin_tiny_patch4_window7_224``).
        stages: Swin stage indices (0..3) whose feature maps become tokens.
        img_size: input side (224).
        pretrained: ``"hub"`` for timm's pretrained weights (online only), else None.
        weights_path: local state-dict file, see the module docstring.
        fallback: ``"frozen-random"`` | ``"trainable-small"``, used when no weights are given.
        timm_kwargs: extra ``timm.create_model`` kwargs (e.g. a tiny Swin for tests).
        small_kwargs: kwargs of the reduced Swin of ``fallback="trainable-small"``.
        seed: seed of the CPU-independent weights of ``fallback="frozen-random"`` (module docstring); ignored
            when weights are given or the encoder is trainable. None: torch's global RNG (CPU-dependent).

    Attributes:
        frozen: True unless the ``trainable-small`` fallback is active. A frozen encoder has
            ``requires_grad=False`` everywhere and stays in eval mode even when a parent calls ``.train()``.
        token_shapes: ``((N_s, C_s), ...)`` per stage.
        weights_source: ``"hub"``, ``"file:PATH"``, ``"portable:<init version>:seed=S"`` (frozen random,
            CPU-independent) or ``"random"`` (torch's RNG: a trainable encoder, or a frozen one built without seed).
    """

    def __init__(
        self,
        model_name: str = "swin_tiny_patch4_window7_224",
        stages: Sequence[int] = (2, 3),
        img_size: int = 224,
        pretrained: str | None = None,
        weights_path: str | Path | None = None,
        fallback: str = "frozen-random",
        timm_kwargs: Mapping[str, Any] | None = None,
        small_kwargs: Mapping[str, Any] | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if pretrained not in (None, "hub"):
            raise ValueError(f"pretrained must be None or 'hub', got {pretrained!r}")
        if fallback not in ("frozen-random", "trainable-small"):
            raise ValueError(f"fallback must be 'frozen-random' or 'trainable-small', got {fallback!r}")
        kwargs = {"img_size": img_size, **dict(timm_kwargs or {})}
        self.model_name, self.stages, self.img_size = model_name, tuple(int(s) for s in stages), int(img_size)
        if weights_path is not None:
            backbone = timm.create_model(model_name, pretrained=False, **kwargs)
            load_backbone_state_dict(backbone, weights_path, model_name)
            self.weights_source, self.frozen = f"file:{weights_path}", True
        elif pretrained == "hub":
            try:
                backbone = timm.create_model(model_name, pretrained=True, **kwargs)
            except Exception as exc:  # noqa: BLE001 - no network, no cache, unknown tag...
                raise RuntimeError(
                    f"could not fetch pretrained weights of {model_name!r} from the hub ({exc}); offline, pass "
                    "image_weights_path=PATH to a local state-dict file instead") from exc
            self.weights_source, self.frozen = "hub", True
        else:
            self.frozen = fallback == "frozen-random"
            if not self.frozen:
                kwargs = {**kwargs, **dict(small_kwargs or {})}
            what = ("kept FROZEN with random weights (image_fallback='frozen-random')" if self.frozen else
                    "replaced by a reduced Swin trained with the model (image_fallback='trainable-small')")
            warnings.warn(
                f"SwinImageEncoder: no image-encoder weights given, so {model_name!r} is RANDOMLY INITIALISED and "
                f"{what}. To use pretrained weights pass image_weights_path=PATH (a state dict of the timm model, "
                f"e.g. torch.save(timm.create_model({model_name!r}, pretrained=True).state_dict(), PATH) on a "
                "machine with network) or image_pretrained='hub' (needs network).",
                RandomImageEncoderWarning, stacklevel=2)
            backbone = timm.create_model(model_name, pretrained=False, **kwargs)
            self.weights_source = "random"
        self.timm_kwargs = kwargs
        if max(self.stages) >= len(backbone.feature_info):
            raise ValueError(f"{model_name!r} has {len(backbone.feature_info)} stages, asked for {self.stages}")
        info = [backbone.feature_info[s] for s in self.stages]
        backbone.prune_intermediate_layers(list(self.stages), prune_norm=False, prune_head=True)
        self.portable_seed: int | None = None  # the seed of portable random weights, when they are
        if self.weights_source == "random" and self.frozen and seed is not None:
            reset_portable(backbone, int(seed))  # after pruning: only the tensors that are kept are drawn
            self.weights_source = f"portable:{PORTABLE_INIT_VERSION}:seed={int(seed)}"
            self.portable_seed = int(seed)
        for module in backbone.modules():  # timm's SDPA attention path (off by default for Swin): same tokens to
            if hasattr(module, "fused_attn"):  # float rounding (~1e-6), ~20% faster on CPU at batch 1
                module.fused_attn = True
        self.backbone = backbone
        self.token_shapes = tuple(((img_size // i["reduction"]) ** 2, int(i["num_chs"])) for i in info)
        cfg = getattr(backbone, "pretrained_cfg", None) or {}
        self.register_buffer("mean", torch.tensor(cfg.get("mean", IMAGENET_MEAN)).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.get("std", IMAGENET_STD)).view(1, 3, 1, 1), persistent=False)
        if self.frozen:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    @classmethod
    def from_config(cls, config: Any, seed: int | None = None) -> SwinImageEncoder:
        """Build from an :class:`~hgac.models.config.HGACNetConfig` (``seed``: see the class docstring)."""
        return cls(config.image_encoder, config.image_stages, config.image_size, config.image_pretrained,
                   config.image_weights_path, config.image_fallback, dict(config.image_kwargs),
                   dict(config.image_small_kwargs), seed=seed)

    @property
    def portable(self) -> bool:
        """The weights are rebuilt bitwise on any machine: a weights file, or the portable random init."""
        return self.weights_source.startswith(("file:", "portable:"))

    @property
    def token_dims(self) -> tuple[int, ...]:
        return tuple(c for _, c in self.token_shapes)

    @property
    def cacheable(self) -> bool:
        """Tokens depend only on the image (frozen weights): they may be computed once and cached."""
        return self.frozen

    def train(self, mode: bool = True) -> SwinImageEncoder:
        super().train(mode)
        if self.frozen:
            self.backbone.eval()  # frozen: no dropout / drop-path, whatever the parent's mode
        return self

    def forward(self, rgb: Tensor) -> tuple[Tensor, ...]:
        """``rgb`` ``[B, 3, H, W]`` float in ``[0, 1]`` (ImageNet normalisation is applied here) -> tokens.

        Returns: one ``[B, N_s, C_s]`` tensor per stage (``token_shapes``), in the dtype of the weights.
        """
        size = (3, self.img_size, self.img_size)
        if not isinstance(rgb, Tensor) or rgb.ndim != 4 or tuple(rgb.shape[1:]) != size \
                or not rgb.dtype.is_floating_point:
            got = f"{tuple(rgb.shape)} {rgb.dtype}" if isinstance(rgb, Tensor) else type(rgb).__name__
            raise ValueError(f"SwinImageEncoder expects rgb [B, {size[0]}, {size[1]}, {size[2]}] float in [0, 1], "
                             f"got {got}")
        x = (rgb.to(self.mean.dtype) - self.mean) / self.std
        x = x.to(next(self.backbone.parameters()).dtype)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            maps = self.backbone.forward_intermediates(
                x, indices=list(self.stages), norm=True, output_fmt="NCHW", intermediates_only=True)
        return tuple(m.flatten(2).transpose(1, 2) for m in maps)

    @torch.no_grad()
    def encode(self, rgb: Tensor) -> tuple[Tensor, ...]:
        """Tokens of ``rgb`` ``[B, 3, 224, 224]`` in ``[0, 1]``, without gradient (e.g. to fill a feature cache)."""
        return self.forward(rgb)

    def fingerprint(self) -> str:
        """Stable id of what the tokens depend on: model name, stages, input size, normalisation, weights hash.

        Two encoders with equal fingerprints give identical tokens; a feature cache should store it and drop
        entries whose fingerprint differs. Hashes every weight (~0.2 s for Swin-T): compute once per run.
        A trainable encoder is marked ``trainable`` (its tokens change while it trains: do not cache them).
        """
        h = hashlib.sha256()
        for key, value in sorted(self.backbone.state_dict().items()):
            t = value.detach().cpu().contiguous()
            h.update(f"{key}:{tuple(t.shape)}:{t.dtype}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        for buf in (self.mean, self.std):
            h.update(buf.detach().cpu().double().numpy().tobytes())
        mode = "frozen" if self.frozen else "trainable"
        stages = ",".join(map(str, self.stages))
        return f"{self.model_name}|stages={stages}|img={self.img_size}|{mode}|sha256={h.hexdigest()[:32]}"

"""Inference API: complete a partial cloud in metres, from an RGB crop, with a trained model.

    >>> from hgac.completer import Completer
    >>> completer = Completer.from_checkpoint("runs/x/best.pt", device="cpu")     # doctest: +SKIP
    >>> full = completer(partial_xyz, rgb)    # [N, 3] metres + [H, W, 3] uint8 -> [2048, 3] metres  # doctest: +SKIP
    >>> import hgac; full = hgac.complete(partial_xyz, rgb, checkpoint="runs/x/best.pt")   # doctest: +SKIP
    >>> full = hgac.complete(partial_xyz, rgb, model="hgacnet")   # the shipped hgacnet-cpu  # doctest: +SKIP

What one call does (:meth:`Completer.complete_batch`, per cloud):

1. **Validation**: ``partial_xyz`` must be ``[N, 3]`` (numpy or torch), ``N >= 1``, numeric, finite; ``rgb`` a
   ``uint8`` ``[H, W, 3]`` image. Anything else raises ``ValueError`` saying what was expected.
2. **Resampling** to the model's ``num_points`` (2048) with :func:`hgac.models.resample_partial`: exact FPS when
   ``N > 2048``, unchanged when ``N == 2048``, all points plus duplicates drawn uniformly with replacement when
   ``N < 2048``. The draw uses a ``torch.Generator`` seeded with ``seed`` (default 0) afresh for EVERY cloud, so
   a cloud's completion depends neither on earlier calls nor on its position in a batch
   (``completer(x, rgb)`` equals ``completer.complete_batch([x], [rgb])[0]``).
3. **RGB**: ``uint8`` -> float in ``[0, 1]`` (``/ 255``); an image of another size than 224 x 224 is resized to
   224 x 224 with PIL's bilinear filter, the filter :func:`sim.geometry.camera.object_crop` uses for the dataset's crops
   (a non-square image is stretched: crop it square around the object first, as ``object_crop`` does).
4. **Network frame** (:func:`hgac.normalize.partial_frame`, the rule training uses): the resampled cloud is
   centred on its centroid and divided by its largest distance from it (computed in float64).
5. **Model** (``torch.inference_mode``, on ``device``; with ``precision="bf16"`` under bfloat16 autocast, see
   :mod:`hgac.precision`), then the **inverse map** back to the input's frame and units, in float64 on the CPU
   whatever the precision: the returned ``[num_output_points, 3]`` (2048) cloud is in the SAME frame and units
   as ``partial_xyz`` (world or camera, metres), ``float64`` for a ``float64`` input, ``float32`` otherwise.

Because of step 4 a completion is translation- and scale-equivariant (complete ``x + t`` = complete ``x`` + ``t``)
but not rotation-equivariant: give the cloud in a frame ORIENTED like the training data's (the dataset's world
frame is z-up, the camera frame is OpenCV; use the frame the checkpoint was trained in).

The output is the model's ``completion``: its predicted points followed by an FPS subsample (1024 points) of the
resampled input, i.e. the last ``num_fps_points`` rows are input points (to float precision).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch import Tensor, nn

from hgac.models.pretrained import pretrained_path
from hgac.models.registry import shipped_model
from hgac.normalize import partial_frame
from hgac.precision import autocast, check_precision

__all__ = ["Completer", "complete"]

ArrayLike = np.ndarray | Tensor


def resolve_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device``; ``ValueError`` for a malformed one or CUDA on a machine without it."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(dev)!r} requested but CUDA is not available (torch {torch.__version__}); "
                         "use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    return dev


class Completer:
    """A completion model wrapped for inference on clouds in metres (see the module docstring for the rules).

    Args:
        model: a completion model (:class:`~hgac.models.HGACNet` / :class:`~hgac.models.XMFNet`, e.g. from
            :func:`hgac.models.checkpoint.load_model`; it is moved to ``device`` and put in eval mode), or a registered
            model name (:func:`hgac.models.list_models`): an UNTRAINED model, for pipeline tests.
        device: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        seed: seed of the duplicate draw when a cloud has fewer than ``num_points`` points (and of the weights
            when ``model`` is a name).
        batch_size: clouds per forward pass in :meth:`complete_batch`.
        precision: ``"fp32"`` or ``"bf16"``: the network's forward pass under bfloat16 autocast (on CPU or CUDA;
            the weights stay float32, the normalisation and its inverse float64). Measured cost and speed:
            ``python -m devtools.precision``.

    Attributes: ``model``, ``config`` (its :class:`~hgac.models.HGACNetConfig`), ``device``, ``num_points``,
    ``num_output_points``, ``image_size``, ``uses_image``, ``checkpoint`` (path or None), ``model_name``,
    ``precision``.
    """

    def __init__(self, model: nn.Module | str, device: str | torch.device = "cpu", seed: int = 0,
                 batch_size: int = 16, precision: str = "fp32") -> None:
        if isinstance(model, str):
            from hgac.models import create_model

            model = create_model(model, seed=seed)
        if not isinstance(model, nn.Module) or not hasattr(model, "config"):
            raise ValueError(f"model must be an hgac completion model or a model name, got {type(model).__name__}")
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        self.precision = check_precision(precision)
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.config = model.config
        self.seed = int(seed)
        self.batch_size = batch_size
        self.num_points = int(self.config.num_points)
        self.num_output_points = int(self.config.num_output_points)
        self.image_size = int(self.config.image_size)
        self.uses_image = getattr(model, "image_encoder", None) is not None
        self.checkpoint: Path | None = None
        self.model_name: str | None = getattr(self.config, "name", None)
        self._dtype = next(model.parameters()).dtype

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", expected: str | dict | None = None,
                        **kwargs: Any) -> Completer:
        """Load a checkpoint written by :func:`hgac.models.checkpoint.save_checkpoint` (``expected``: see
        ``load_model``).

        Raises :class:`hgac.models.checkpoint.CheckpointError` (a ``ValueError``) for a missing, unreadable or foreign
        file.
        """
        from hgac.models.checkpoint import load_model

        dev = resolve_device(device)
        model, payload = load_model(path, expected=expected, device=dev)
        completer = cls(model, device=dev, **kwargs)
        completer.checkpoint = Path(path)
        completer.model_name = payload.get("model_name") or completer.model_name
        return completer

    @classmethod
    def from_pretrained(cls, name: str, device: str | torch.device = "cpu", **kwargs: Any) -> Completer:
        """The shipped model ``name`` or its alias (``hgacnet`` for the weights of ``hgacnet-cpu``:
        :func:`hgac.models.registry.shipped_model`), checked against its recorded SHA-256. A ``ValueError``
        names the shipped models when none ships under ``name``."""
        shipped = shipped_model(name)
        if shipped is None:
            pretrained_path(name)  # raises: no weights ship under that name, and which do
        return cls.from_checkpoint(pretrained_path(shipped), device=device, expected=shipped, **kwargs)

    def __repr__(self) -> str:
        src = f"checkpoint={str(self.checkpoint)!r}" if self.checkpoint else f"model={self.model_name!r}"
        prec = f", precision={self.precision!r}" if self.precision != "fp32" else ""
        return (f"Completer({src}, device={str(self.device)!r}{prec}, "
                f"points={self.num_points}->{self.num_output_points})")

    # ------------------------------------------------------------------ input preparation
    def prepare_partial(self, partial_xyz: ArrayLike) -> Tensor:
        """Validate one cloud ``[N, 3]`` and resample it to ``[num_points, 3]`` (float64, CPU)."""
        want = "partial_xyz of shape [N, 3] (xyz in metres, finite, at least 2 distinct points)"
        if isinstance(partial_xyz, Tensor):
            pts = partial_xyz.detach().cpu()
        elif isinstance(partial_xyz, (np.ndarray, list, tuple)):
            arr = np.asarray(partial_xyz)
            if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
                raise ValueError(f"expected {want}, got an array of dtype {arr.dtype}")
            pts = torch.from_numpy(np.ascontiguousarray(arr))
        else:
            raise ValueError(f"expected {want} as a numpy array or torch tensor, got {type(partial_xyz).__name__}")
        if pts.dtype == torch.bool or pts.is_complex():
            raise ValueError(f"expected {want}, got dtype {pts.dtype}")
        if pts.ndim != 2 or pts.shape[-1] != 3:
            raise ValueError(f"expected {want}, got shape {tuple(pts.shape)}")
        if pts.shape[0] == 0:
            raise ValueError(f"expected {want}, got an empty cloud (N = 0): nothing to complete from")
        pts = pts.to(torch.float64)
        if not bool(torch.isfinite(pts).all()):
            n_bad = int((~torch.isfinite(pts)).any(dim=1).sum())
            raise ValueError(f"expected {want}, got {n_bad} point(s) with NaN or inf (drop invalid depth first)")
        if not bool((pts != pts[:1]).any()):  # the network frame would divide by a zero extent
            raise ValueError(f"expected {want}, got {pts.shape[0]} copies of one point: no shape to complete from")
        from hgac.models import resample_partial

        generator = torch.Generator().manual_seed(self.seed)
        return resample_partial(pts, self.num_points, generator=generator)

    def prepare_rgb(self, rgb: ArrayLike | None) -> Tensor | None:
        """Validate one ``uint8`` ``[H, W, 3]`` image -> ``[3, S, S]`` float in ``[0, 1]`` (None without image
        branch)."""
        if not self.uses_image:
            return None
        s = self.image_size
        want = f"rgb as a uint8 array [H, W, 3] (an RGB crop of the object, ideally {s} x {s})"
        if rgb is None:
            raise ValueError(f"this model uses the image: expected {want}, got None")
        arr = rgb.detach().cpu().numpy() if isinstance(rgb, Tensor) else rgb
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"expected {want}, got {type(rgb).__name__}")
        if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
            hint = " (channels last, not [3, H, W])" if arr.ndim == 3 and arr.shape[0] == 3 else ""
            raise ValueError(f"expected {want}, got shape {arr.shape}{hint}")
        if arr.dtype != np.uint8:
            hint = " (multiply a [0, 1] float image by 255 and round)" if np.issubdtype(arr.dtype, np.floating) else ""
            raise ValueError(f"expected {want}, got dtype {arr.dtype}{hint}")
        if arr.shape[:2] != (s, s):
            arr = np.asarray(Image.fromarray(np.ascontiguousarray(arr)).resize((s, s), Image.BILINEAR))
        return torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1))).float() / 255.0

    # ------------------------------------------------------------------ inference
    def predict(self, partial: Tensor, rgb: Tensor | None = None, n_valid: Tensor | None = None,
                image_tokens: tuple[Tensor, ...] | None = None) -> Tensor:
        """Batched core: ``partial`` ``[B, num_points, 3]`` (any frame, metres) and ``rgb`` ``[B, 3, S, S]`` float
        in ``[0, 1]`` (ignored without image branch) -> completion ``[B, num_output_points, 3]`` float64 on the
        CPU, in the frame of ``partial``. Normalises with :func:`~hgac.normalize.partial_frame` over each cloud's
        first ``n_valid`` (distinct) points, as training does, runs the model, maps back with ``.invert``.
        ``image_tokens`` (from :meth:`encode_image`, one image's or ``B``'s) replace ``rgb``."""
        with torch.inference_mode():
            p64 = partial.detach().to("cpu", torch.float64)
            frame = partial_frame(p64, n_valid)
            # host -> device copies may overlap (the stream orders them before the model's kernels); the copy
            # back below is a blocking one
            x = frame.apply(p64).to(self._dtype).to(self.device, non_blocking=True)
            image: dict[str, Any] = {}
            if self.uses_image and image_tokens is not None:  # one image's tokens serve the whole batch
                image["image_tokens"] = tuple(t.expand(x.shape[0], -1, -1) if t.shape[0] == 1 else t
                                              for t in image_tokens)
            elif self.uses_image:
                if rgb is None:
                    raise ValueError("this model uses the image: pass rgb [B, 3, 224, 224] float in [0, 1]")
                image["rgb"] = rgb.to(self.device, self._dtype, non_blocking=True)
            with autocast(self.device, self.precision):
                out = self.model(x, **image)["completion"]
            return frame.invert(out.to("cpu", torch.float64))

    def encode_image(self, rgb: ArrayLike) -> tuple[Tensor, ...] | None:
        """The image encoder's tokens of one ``uint8`` ``[H, W, 3]`` image (``[1, N_s, C_s]`` per stage, on
        ``device``; None for a model without image branch), for :meth:`predict`'s ``image_tokens``."""
        if not self.uses_image:
            return None
        image = self.prepare_rgb(rgb)[None].to(self.device, self._dtype)
        with torch.inference_mode(), autocast(self.device, self.precision):
            return tuple(self.model.image_tokens_for(1, image, None))

    def complete_batch(self, partials: Sequence[ArrayLike], rgbs: Sequence[ArrayLike | None] | None = None,
                       ) -> np.ndarray:
        """Complete several clouds (each ``[N_i, 3]``, any ``N_i``) with their images.

        Returns ``[B, num_output_points, 3]``, each cloud in the frame and units of its input (``float64`` when
        every input is ``float64``, else ``float32``). Runs ``batch_size`` clouds per forward pass.
        """
        if isinstance(partials, (np.ndarray, Tensor)) and partials.ndim == 2:
            raise ValueError("complete_batch expects a sequence of [N, 3] clouds; for one cloud call the Completer")
        partials = list(partials)
        if not partials:
            raise ValueError("complete_batch needs at least one cloud")
        if rgbs is None:
            rgbs = [None] * len(partials)
        rgbs = list(rgbs)
        if len(rgbs) != len(partials):
            raise ValueError(f"got {len(partials)} clouds but {len(rgbs)} images")
        doubles = all(getattr(p, "dtype", None) in (np.float64, torch.float64) for p in partials)
        prepared = [(self.prepare_partial(p), self.prepare_rgb(r)) for p, r in zip(partials, rgbs, strict=True)]
        # resample_partial keeps the input points first and appends duplicates: the first min(N, n) are distinct
        n_valid = torch.tensor([min(len(p), self.num_points) for p in partials])
        outs = []
        for i in range(0, len(prepared), self.batch_size):
            chunk = prepared[i: i + self.batch_size]
            pts = torch.stack([p for p, _ in chunk])
            rgb = torch.stack([r for _, r in chunk]) if self.uses_image else None
            outs.append(self.predict(pts, rgb, n_valid[i: i + self.batch_size]))
        return torch.cat(outs).numpy().astype(np.float64 if doubles else np.float32, copy=False)

    def complete_views(self, partials: Sequence[ArrayLike], rgb: ArrayLike | None = None) -> np.ndarray:
        """Complete K clouds seen with ONE image (test-time variants of one view: dropout, rotations) -> ``[K,
        num_output_points, 3]``, each in its input's frame and units.

        The image is encoded once and its tokens are shared by the K clouds: on a CPU the image encoder is most of
        a call's time (``python -m devtools.completion_variants``), so K variants cost one encoding and K point
        branches instead of K of each. Equals ``complete_batch(partials, [rgb] * K)`` to float rounding."""
        if isinstance(partials, (np.ndarray, Tensor)) and partials.ndim == 2:
            raise ValueError("complete_views expects a sequence of [N, 3] clouds; for one cloud call the Completer")
        partials = list(partials)
        if not partials:
            raise ValueError("complete_views needs at least one cloud")
        if not self.uses_image:
            return self.complete_batch(partials, [None] * len(partials))
        if rgb is None:
            raise ValueError("this model uses the image: pass its uint8 [H, W, 3] rgb")
        doubles = all(getattr(p, "dtype", None) in (np.float64, torch.float64) for p in partials)
        prepared = [self.prepare_partial(p) for p in partials]
        tokens = self.encode_image(rgb)
        n_valid = torch.tensor([min(len(p), self.num_points) for p in partials])
        outs = [self.predict(torch.stack(prepared[i: i + self.batch_size]), None, n_valid[i: i + self.batch_size],
                             image_tokens=tokens)
                for i in range(0, len(prepared), self.batch_size)]
        return torch.cat(outs).numpy().astype(np.float64 if doubles else np.float32, copy=False)

    def __call__(self, partial_xyz: ArrayLike, rgb: ArrayLike | None = None) -> np.ndarray:
        """Complete one cloud: ``[N, 3]`` metres + ``uint8`` ``[H, W, 3]`` RGB -> ``[num_output_points, 3]`` in the
        same frame and units."""
        return self.complete_batch([partial_xyz], [rgb])[0]


_CACHE: dict[tuple, Completer] = {}


def complete(partial_xyz: ArrayLike, rgb: ArrayLike | None = None, *, checkpoint: str | Path | None = None,
             model: str | nn.Module | Completer | None = None, device: str | torch.device = "cpu",
             seed: int = 0, precision: str = "fp32") -> np.ndarray:
    """One-call completion: ``hgac.complete(partial_xyz, rgb, checkpoint=PATH)`` or ``model="hgacnet"``
    -> ``[2048, 3]`` (same frame).

    Give exactly one of ``checkpoint`` (loaded once and kept while the file, device, seed and precision stay the
    same: the last one is cached) or ``model``: the name of a shipped model (``hgacnet``, ``hgacnet-cpu``, ...:
    :func:`hgac.models.registry.shipped_model`; cached as a checkpoint is), a model (put in eval mode), or a
    :class:`Completer` (whose own precision is used). See :class:`Completer`.
    """
    if (checkpoint is None) == (model is None):
        raise ValueError("pass exactly one of checkpoint=PATH or model=(a shipped model's name, a model or a "
                         "Completer)")
    if isinstance(model, Completer):
        return model(partial_xyz, rgb)
    if isinstance(model, str):
        key = ("shipped", model, str(device), int(seed), check_precision(precision))
        return _cached(key, lambda: Completer.from_pretrained(model, device=device, seed=seed,
                                                              precision=precision))(partial_xyz, rgb)
    if model is not None:
        return Completer(model, device=device, seed=seed, precision=precision)(partial_xyz, rgb)
    path = Path(checkpoint)
    stat = path.stat() if path.is_file() else None
    key = (str(path.resolve()), stat and stat.st_mtime_ns, stat and stat.st_size, str(device), int(seed),
           check_precision(precision))
    return _cached(key, lambda: Completer.from_checkpoint(path, device=device, seed=seed,
                                                          precision=precision))(partial_xyz, rgb)


def _cached(key: tuple, make: Callable[[], Completer]) -> Completer:
    """The completer kept under ``key``, or a new one from ``make()`` that replaces it (one is kept)."""
    completer = _CACHE.get(key)
    if completer is None:
        completer = make()
        _CACHE.clear()
        _CACHE[key] = completer
    return completer

"""Cache of the frozen image encoder's tokens: computed once per sample, served next to the dataset items.

The Swin of HGACNet is frozen, so its tokens depend only on the image and on the encoder (architecture, stages,
weights): they are computed once (``python -m hgac.features``) and training then never runs the Swin
(``python -m hgac.train --image-features CACHE_DIR``).

Layout (``docs/training.md``)::

    CACHE_DIR/<encoder dir>/manifest.json          format, the encoder's full fingerprint, token shapes, dtype,
                                                   sha256 of the dataset's dataset.json
    CACHE_DIR/<encoder dir>/<key>/<index>.npz      one sample: stage_0, stage_1, ... ([N_s, C_s] float16) and
                                                   rgb_sha256 (hash of the image the tokens came from)

``<encoder dir>`` is ``<timm model name>-<first 16 hex digits of sha256(fingerprint)>``, where ``fingerprint``
is :meth:`~hgac.models.SwinImageEncoder.fingerprint` (it hashes every weight): another encoder, other weights
or other stages give another folder, so a cache can never serve stale tokens. :class:`CachedImageFeatures`
refuses (:class:`FeatureCacheError`) a cache of another encoder, of another dataset (dataset.json differs), a
missing sample, and a sample whose image hash differs from the dataset item's.

Tokens are stored as float16 (half the disk; relative error <= 2^-11 ~ 4.9e-4; the tokens are of order 1: stage 3
passes through the final LayerNorm, stage 2 is a raw stage output) and served as float32. Training on cached tokens
and evaluating with the live float32 Swin is therefore a small (fp16-rounding) input shift. Per sample:
(196 x 384 + 49 x 768) x 2 bytes = 226 KB for Swin-T stages 2 and 3. Each file is written to a temporary name
and renamed: a file under its final name is complete, and a killed run resumes where it stopped (existing files
are skipped). One run at a time writes a cache folder (a :class:`tooling.runfolder.RunFolder`: a second is refused).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from hgac.data.ycb_complete import YCBCompleteDataset
from tooling.cli import build_parser as build_config_parser
from tooling.cli import option, parsed_fields, run_command
from tooling.files import atomic_write, write_error
from tooling.runfolder import RunFolder

__all__ = [
    "CACHE_FORMAT",
    "CACHE_VERSION",
    "CachedImageFeatures",
    "FeatureCacheError",
    "build_feature_cache",
    "cache_folder",
    "dataset_header_sha256",
    "encoder_dirname",
    "main",
    "read_manifest",
    "rgb_sha256",
]

CACHE_FORMAT = "hgac-image-features"
CACHE_VERSION = 1
MANIFEST = "manifest.json"
_DTYPES = {"float16": np.float16, "float32": np.float32}


class FeatureCacheError(ValueError):
    """A feature cache is missing, incomplete, or was made by another encoder or from another dataset."""


def encoder_dirname(fingerprint: str) -> str:
    """Folder name of an encoder's cache: ``<timm model name>-<sha256(fingerprint)[:16]>``."""
    name = fingerprint.split("|", 1)[0] or "encoder"
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return f"{safe}-{hashlib.sha256(fingerprint.encode()).hexdigest()[:16]}"


def cache_folder(cache_root: str | Path, fingerprint: str) -> Path:
    return Path(cache_root) / encoder_dirname(fingerprint)


def dataset_header_sha256(root: str | Path) -> str:
    """sha256 of ``dataset.json``: it holds every generator setting, which with (object, index) fix each sample."""
    return hashlib.sha256((Path(root) / "dataset.json").read_bytes()).hexdigest()


def rgb_sha256(rgb: Tensor) -> str:
    """Hash of a dataset item's ``rgb`` tensor (float32 ``[3, H, W]``), to tie cached tokens to their image."""
    return hashlib.sha256(rgb.detach().cpu().to(torch.float32).contiguous().numpy().tobytes()).hexdigest()


def _atomic_write(path: Path, write) -> None:
    try:
        with atomic_write(path) as fh:  # creates the folder
            write(fh)
    except OSError as exc:  # a full disk: name the file; the tokens written so far are kept
        raise write_error(path, exc, "free space and run the same command again to go on") from exc


def _sample_relpath(item_path: str | Path) -> tuple[str, str]:
    p = Path(item_path)
    return p.parent.name, p.stem  # samples/<key>/<index>.npz


def read_manifest(folder: str | Path) -> dict[str, Any]:
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FeatureCacheError(f"cannot read feature-cache manifest {path}: {exc}") from exc
    if manifest.get("format") != CACHE_FORMAT or manifest.get("version") != CACHE_VERSION:
        raise FeatureCacheError(f"{path} is not an {CACHE_FORMAT} manifest of version {CACHE_VERSION}")
    return manifest


def build_feature_cache(data: str | Path, encoder: nn.Module, cache_root: str | Path, *, batch_size: int = 16,
                        objects: Sequence[str] | None = None, dtype: str = "float16", device: str = "cpu",
                        progress: bool = True) -> Path:
    """Compute and store the tokens of every sample (``split="all"``) of a dataset; returns the encoder's folder.

    ``encoder``: a frozen :class:`~hgac.models.SwinImageEncoder` (``model.image_encoder``). Samples already in the
    cache are skipped. A folder made from another dataset (other ``dataset.json``) raises
    :class:`FeatureCacheError`.
    """
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {tuple(_DTYPES)}, got {dtype!r}")
    if not getattr(encoder, "cacheable", False):
        raise FeatureCacheError("the image encoder is trainable (EGIINet's patch embedding, or "
                                "image_fallback='trainable-small'): its tokens change "
                                "during training and cannot be cached")
    fingerprint = encoder.fingerprint()
    folder = cache_folder(cache_root, fingerprint)
    dataset = YCBCompleteDataset(data, split="all", objects=objects)
    header = dataset_header_sha256(data)
    identity = {"fingerprint": fingerprint, "dataset_json_sha256": header, "dtype": dtype}

    def refused(old: dict, differ: list[str]) -> FeatureCacheError:
        if "fingerprint" in differ:  # a 64-bit folder-name collision
            return FeatureCacheError(f"{folder} holds features of encoder {old.get('fingerprint')!r}, not "
                                     f"{fingerprint!r}")
        if "dataset_json_sha256" in differ:
            return FeatureCacheError(f"{folder} holds features of another dataset ({old.get('dataset_root_hint')}, "
                                     f"other dataset.json); use another --out for {data}")
        return FeatureCacheError(f"{folder} holds {old.get('dtype')} features, asked for {dtype}")

    if (folder / MANIFEST).is_file():
        read_manifest(folder)  # its format and version first
    # one writer; same weights (fingerprint), other kernels: the added tokens agree with the cached ones to float
    # rounding
    with RunFolder(folder, busy=f"another hgac.features run is writing to {folder}: wait for it, or choose "
                   "another --out") as run:
        run.settle_identity(MANIFEST, identity, what=f"feature cache {folder}",
                   fix="delete the cache folder and rerun hgac.features", keys=identity, refused=refused,
                   record={"format": CACHE_FORMAT, "version": CACHE_VERSION,
                           "token_shapes": [list(t) for t in encoder.token_shapes],
                           "dataset_root_hint": str(Path(data).resolve())})
        _compute_missing(dataset, encoder, folder, batch_size, dtype, device, progress)
    return folder


def _compute_missing(dataset: YCBCompleteDataset, encoder: nn.Module, folder: Path, batch_size: int, dtype: str,
                     device: str, progress: bool) -> None:
    """Tokens of every sample of ``dataset`` not yet in ``folder``, each file written atomically."""
    todo = [i for i, f in enumerate(dataset.files) if not (folder / f.parent.name / f"{f.stem}.npz").is_file()]
    if not todo:
        return
    encoder = encoder.to(device).eval()
    loader = DataLoader(torch.utils.data.Subset(dataset, todo), batch_size=batch_size, shuffle=False,
                        collate_fn=lambda items: items)
    np_dtype = _DTYPES[dtype]
    bar = tqdm(total=len(todo), desc="image features", unit="sample", disable=not progress)
    for items in loader:
        rgb = torch.stack([it["rgb"] for it in items]).to(device)
        tokens = [t.detach().float().cpu().numpy() for t in encoder.encode(rgb)]
        for b, it in enumerate(items):
            arrays = {f"stage_{s}": t[b].astype(np_dtype) for s, t in enumerate(tokens)}
            if not all(np.isfinite(a).all() for a in arrays.values()):
                raise FeatureCacheError(f"tokens of {it['path']} are not finite in {dtype} (overflow?)")
            arrays["rgb_sha256"] = np.array(rgb_sha256(it["rgb"]))
            key, index = _sample_relpath(it["path"])
            _atomic_write(folder / key / f"{index}.npz", lambda fh, a=arrays: np.savez(fh, **a))
        bar.update(len(items))
    bar.close()


class CachedImageFeatures(Dataset):
    """A :class:`~hgac.data.YCBCompleteDataset` whose items also carry ``image_tokens`` from a feature cache.

    Args:
        dataset: the dataset to serve (any split / objects of the dataset the cache was built from).
        cache_root: ``CACHE_DIR`` given to ``python -m hgac.features --out``.
        fingerprint: the model's ``image_encoder.fingerprint()`` (or the encoder itself); the cache folder of
            that fingerprint must exist, else :class:`FeatureCacheError` naming what the cache holds.
        keep_rgb: keep the item's ``rgb`` (default: dropped, the model does not need it with tokens).
        verify: check each sample's stored image hash against the item's image.

    Items: the dataset's dict plus ``image_tokens``, a tuple of float32 ``[N_s, C_s]`` tensors (one per stage),
    which the default collate stacks into a list of ``[B, N_s, C_s]`` tensors for ``model(partial,
    image_tokens=...)``.
    """

    def __init__(self, dataset: YCBCompleteDataset, cache_root: str | Path, fingerprint: str | nn.Module, *,
                 keep_rgb: bool = False, verify: bool = True):
        if isinstance(fingerprint, nn.Module):
            fingerprint = fingerprint.fingerprint()
        self.dataset, self.keep_rgb, self.verify = dataset, keep_rgb, verify
        self.cache_root = Path(cache_root)
        self.folder = cache_folder(self.cache_root, fingerprint)
        if not (self.folder / MANIFEST).is_file():
            present = []
            for m in sorted(self.cache_root.glob(f"*/{MANIFEST}")):
                try:
                    present.append(read_manifest(m.parent)["fingerprint"])
                except FeatureCacheError:
                    continue
            held = "; ".join(present) if present else "nothing"
            raise FeatureCacheError(
                f"feature cache {self.cache_root} has no features of the model's image encoder {fingerprint!r} "
                f"(it holds: {held}). The encoder or its weights changed: recompute with `python -m hgac.features "
                f"--data {dataset.root} --out {self.cache_root}` and the model's config, weights and seed")
        self.manifest = read_manifest(self.folder)
        if self.manifest["fingerprint"] != fingerprint:
            raise FeatureCacheError(f"{self.folder} holds features of {self.manifest['fingerprint']!r}, not of "
                                    f"{fingerprint!r}")
        header = dataset_header_sha256(dataset.root)
        if self.manifest["dataset_json_sha256"] != header:
            raise FeatureCacheError(f"feature cache {self.folder} was built from another dataset "
                                    f"({self.manifest.get('dataset_root_hint')}); {dataset.root}/dataset.json differs")
        self.token_shapes = tuple(tuple(s) for s in self.manifest["token_shapes"])
        missing = [f for f in dataset.files if not (self.folder / f.parent.name / f"{f.stem}.npz").is_file()]
        if missing:
            raise FeatureCacheError(f"feature cache {self.folder} lacks {len(missing)} of {len(dataset.files)} samples "
                                    f"(first: {missing[0].parent.name}/{missing[0].name}); run `python -m "
                                    f"hgac.features --data {dataset.root} --out {self.cache_root}` to complete it")

    def __len__(self) -> int:
        return len(self.dataset)

    def tokens(self, i: int) -> tuple[tuple[Tensor, ...], str]:
        """Cached tokens of sample ``i`` (float32) and the stored image hash."""
        f = self.dataset.files[i]
        path = self.folder / f.parent.name / f"{f.stem}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = [z[f"stage_{s}"] for s in range(len(self.token_shapes))]
                digest = str(z["rgb_sha256"])
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise FeatureCacheError(f"cannot read cached features {path}: {exc}") from exc
        for a, shape in zip(arrays, self.token_shapes, strict=True):
            if tuple(a.shape) != shape:
                raise FeatureCacheError(f"{path}: tokens of shape {a.shape}, the manifest says {shape}")
        return tuple(torch.from_numpy(a.astype(np.float32)) for a in arrays), digest

    def __getitem__(self, i: int) -> dict:
        item = self.dataset[i]
        tokens, digest = self.tokens(i)
        if self.verify and digest != rgb_sha256(item["rgb"]):
            raise FeatureCacheError(f"cached features of {item['path']} were computed from another image (dataset "
                                    f"regenerated?): recompute the cache {self.folder}")
        if not self.keep_rgb:
            item = {k: v for k, v in item.items() if k != "rgb"}
        item["image_tokens"] = tokens
        return item


# ---------------------------------------------------------------------------------------------- CLI
@dataclass(frozen=True)
class FeaturesConfig:
    """One run of ``python -m hgac.features`` (the CLI is generated from these fields, :mod:`tooling.cli`)."""

    data: Path = option(None, "dataset folder (holds dataset.json)", required=True)
    config: str = option("hgacnet-cpu", "model config whose image encoder is cached")
    model_overrides: dict[str, Any] = option({}, "JSON object of HGACNetConfig fields to change (as for hgac.train)")
    image_weights: Path | None = option(None, "image-encoder weights file (state dict)")
    seed: int = option(0, "model seed (as hgac.train --seed): fixes a random frozen encoder's weights")
    out: Path | None = option(None, "cache folder (default: DATA/image_features)")
    objects: tuple[str, ...] | None = option(None, "catalog keys (default: all of the dataset)")
    batch_size: int = option(16, "samples per forward pass")
    dtype: str = option("float16", "precision of the stored tokens", choices=tuple(_DTYPES))
    device: str = option("cpu", "torch device of the encoder")
    num_threads: int | None = option(None, "torch.set_num_threads (default: torch's)",
                                     flag=("--threads", "--num-threads"))
    progress: bool = option(True, "tqdm progress bar")


def build_parser() -> argparse.ArgumentParser:
    return build_config_parser(FeaturesConfig, "python -m hgac.features", __doc__.split("\n\n")[0])


def main(argv: Sequence[str] | None = None) -> Path:
    from hgac.completer import resolve_device
    from hgac.models import create_model, model_config_for  # the trainer builds its model the same way

    args = FeaturesConfig(**parsed_fields(FeaturesConfig, build_parser().parse_args(argv)))
    resolve_device(args.device)  # --device cuda without CUDA: refused before the cache folder is touched
    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    config = model_config_for(args.config, args.model_overrides, args.image_weights)
    if not config.use_image:
        raise ValueError(f"config {args.config!r} has no image branch (use_image=False): nothing to cache")
    if not (Path(args.data) / "dataset.json").is_file():  # before building a 27.5M-parameter encoder
        raise FileNotFoundError(f"{args.data} is not a dataset folder (no dataset.json): make one with "
                                f"`python -m sim.generate --out {args.data}`")
    model = create_model(config, seed=args.seed)
    out = args.out if args.out is not None else Path(args.data) / "image_features"
    folder = build_feature_cache(args.data, model.image_encoder, out, batch_size=args.batch_size, objects=args.objects,
                                 dtype=args.dtype, device=args.device, progress=args.progress)
    print(f"image features of {model.image_encoder.fingerprint()} in {folder}")
    return folder


def cli(argv: Sequence[str] | None = None) -> int:
    """``python -m hgac.features``: user errors as one ``error:`` line, exit code 2, Ctrl-C 130 (``run_command``).
    FeatureCacheError is a ValueError; OSError: --out not writable."""
    def body() -> None:
        main(argv)

    return run_command(body,
                       "interrupted: the image features already cached are complete and kept; run the same command "
                       "again to go on")


if __name__ == "__main__":
    sys.exit(cli())

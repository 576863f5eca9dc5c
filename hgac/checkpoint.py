"""Checkpoints: one file holding the model's named config, weights and, for training, the state
needed to resume exactly. Written atomically (temporary file, fsync, rename).

Contents (a ``torch.save`` dict):

    format           "hgac-checkpoint"
    format_version   1
    model_name       named config it was built from (e.g. "hgacnet-cpu"), or None
    model_config     HGACNetConfig.to_dict()
    model_state      state_dict()
    training         optional dict: epoch, step, optimizer/scheduler state, RNG states,
                     data fingerprint, train arguments, metrics (trainer-defined)
    hgac_version     package version that wrote it
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

import hgac

FORMAT = "hgac-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, of another format, or does not match the requested model."""


def save_checkpoint(path: str | Path, model: nn.Module, config_dict: dict, model_name: str | None = None,
                    training: dict | None = None) -> Path:
    """Write a checkpoint atomically; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_name": model_name,
        "model_config": config_dict,
        "model_state": model.state_dict(),
        "training": training,
        "hgac_version": hgac.__version__,
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and validate a checkpoint file's dict (does not build the model)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated zip, pickle errors, ...
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an hgac checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {payload.get('format_version')}, "
                              f"this hgac reads version {FORMAT_VERSION}")
    return payload


def load_model(path: str | Path, expected: str | dict | None = None, device: str | torch.device = "cpu",
               ) -> tuple[nn.Module, dict[str, Any]]:
    """Build the model a checkpoint describes and load its weights.

    ``expected`` (a config name or dict) makes a checkpoint of another config fail with a clear
    :class:`CheckpointError` listing the differing fields, instead of a shape-mismatch traceback.
    Returns the model (in eval mode, on ``device``) and the checkpoint dict.
    """
    from hgac.models import create_model, resolve_config

    payload = read_checkpoint(path)
    config = payload["model_config"]
    if expected is not None:
        want = resolve_config(expected).to_dict()
        diff = sorted(k for k in set(want) | set(config) if want.get(k) != config.get(k))
        if diff:
            details = ", ".join(f"{k}: checkpoint {config.get(k)!r} vs expected {want.get(k)!r}" for k in diff[:8])
            raise CheckpointError(f"checkpoint {path} (config {payload.get('model_name')!r}) does not match "
                                  f"{expected if isinstance(expected, str) else 'the expected config'}: {details}")
    model = create_model(config)
    missing, unexpected = model.load_state_dict(payload["model_state"], strict=False)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path} does not fit its own config: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    return model.to(device).eval(), payload

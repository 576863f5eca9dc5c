"""The weights that ship with hgac: which configs have them, where the files are, and their integrity check.

    >>> from hgac.models import create_model, list_pretrained
    >>> list_pretrained()                                    # doctest: +SKIP
    ['hgacnet-cpu', 'hgacnet-no-image-cpu', 'xmfnet-cpu']
    >>> model = create_model("hgacnet-cpu", pretrained=True)  # doctest: +SKIP

Each shipped model is ``weights/<config>.pt`` (a checkpoint of ``hgac.train``) with its provenance
``weights/<config>.json`` beside it: the training command and config, the data, the validation and evaluation
metrics, and the file's SHA-256, which is checked before the weights are used. In a source checkout
``weights`` is a symlink to ``assets/models/``; an installed wheel carries the files themselves (package data).
The shipped models are the CPU-sized configs, trained on this project's own simulated data
(``docs/training.md``); the paper-sized configs have none.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tooling.files import sha256_file_cached

from .registry import PRETRAINED, list_pretrained, parse_model_name, same_model, shipped_model

__all__ = ["check_model_checkpoint", "model_checkpoint", "pretrained_path", "pretrained_provenance", "weights_dir"]

_PACKAGE_DIR = Path(__file__).resolve().parent
_REPO_ROOT = _PACKAGE_DIR.parents[1]


def weights_dir(package_dir: Path = _PACKAGE_DIR, repo_root: Path = _REPO_ROOT) -> Path:
    """The folder of the shipped weights. A checkout made without symlinks (git's ``core.symlinks=false``) has a
    small text file instead of the ``weights`` link, so the source folder ``assets/models`` is read directly."""
    bundled = package_dir / "weights"
    source = repo_root / "assets" / "models"
    return bundled if bundled.is_dir() or not source.is_dir() else source


def _file(name: str, folder: Path | None) -> Path:
    """The weights file of the shipped config ``name`` (an exact config name: the paper-sized ``hgacnet`` has no
    weights, though the benchmark's ``--model hgacnet`` stands for those of ``hgacnet-cpu``)."""
    if name not in PRETRAINED:
        alias = shipped_model(name)
        hint = (f"; the shipped model that the benchmark's --model {name} and hgac.complete(model={name!r}) load "
                f"is the config {alias!r}: create_model({alias!r}, pretrained=True)" if alias else
                "; train one with python -m hgac.train (docs/training.md) and load its checkpoint")
        raise ValueError(f"no weights ship for model {name!r} (shipped: {', '.join(list_pretrained())}){hint}")
    return (folder or weights_dir()) / PRETRAINED[name]


def pretrained_provenance(name: str, folder: Path | None = None) -> dict[str, Any]:
    """The provenance record of shipped model ``name`` (``weights/<name>.json``)."""
    path = _file(name, folder).with_suffix(".json")
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"the provenance {path} of the shipped model {name!r} is missing") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"the provenance {path} of the shipped model {name!r} is damaged: {exc}") from exc


def pretrained_path(name: str, folder: Path | None = None, verify: bool = True) -> Path:
    """The checkpoint file of shipped model ``name``, checked against the SHA-256 its provenance records.

    ``folder``: where the weights are (default :func:`weights_dir`). Raises ``ValueError`` naming the file and the
    fix when it is unknown, missing or damaged.
    """
    path = _file(name, folder)
    if not path.is_file():
        if not (_REPO_ROOT / "pyproject.toml").is_file():
            raise ValueError(f"the shipped weights of {name!r} are missing from this installation ({path}): "
                             "reinstall hgac (pip install --force-reinstall)")
        raise ValueError(f"the shipped weights of {name!r} are missing ({path}); restore them with git checkout "
                         f"assets/models/{path.name}, or train a model with python -m hgac.train (docs/training.md)")
    if verify:
        want = pretrained_provenance(name, folder).get("sha256")
        have = sha256_file_cached(path)
        if want is not None and have != want:
            raise ValueError(f"the shipped weights {path} are damaged or were replaced: their SHA-256 {have} is not "
                             f"the {want} of {path.with_suffix('.json').name}; restore them (git checkout, or "
                             "reinstall)")
    return path


def model_checkpoint(model: str, checkpoint: str | Path | None = None, verify: bool = True) -> Path:
    """The checkpoint file a model name stands for: ``checkpoint`` when given (a file: a folder or a missing path
    is a ``ValueError`` saying which), else the shipped weights of ``model`` or its alias (``hgacnet`` ->
    ``hgacnet-cpu``), checked against their recorded SHA-256 with ``verify``. A name with no shipped weights is a
    ``ValueError`` naming the shipped ones and what to pass instead (the grasp benchmark's ``--model`` and
    ``--checkpoint``)."""
    if checkpoint is not None:
        from .checkpoint import check_checkpoint_file

        if not Path(checkpoint).exists():
            raise ValueError(f"checkpoint {checkpoint} does not exist")
        return check_checkpoint_file(checkpoint)  # a folder: a CheckpointError (a ValueError) naming its files
    shipped = shipped_model(model)
    if shipped is None:
        names = ", ".join(parse_model_name(name).family for name in PRETRAINED)
        raise ValueError(f"no checkpoint is shipped for --model {model!r} (shipped: {names});"
                         " pass --checkpoint PATH (a checkpoint written by python -m hgac.train)")
    return pretrained_path(shipped, verify=verify)


def check_model_checkpoint(model: str, checkpoint: str | Path | None = None) -> Path:
    """:func:`model_checkpoint` (the shipped weights checked against their recorded hash), read and checked to hold
    the model ``model`` names; returns its path.

    A name labels results (the grasp benchmark's ``--model`` names its columns), so a checkpoint of another model
    would mislabel every one. A config and its CPU-sized variant count as the same model (``hgacnet`` takes an
    ``hgacnet-cpu`` checkpoint, as the shipped one is). ``CONFIG@TAG`` labels one of several checkpoints of a config
    (``hgacnet@seed1``); only ``CONFIG`` is checked. Raises ``ValueError`` (``CheckpointError`` for an unreadable
    file)."""
    from .checkpoint import read_checkpoint

    path = model_checkpoint(model, checkpoint)
    name = read_checkpoint(path).get("model_name")  # None: saved without a config name, nothing to check
    label = parse_model_name(model)
    if name is not None and not same_model(name, model):
        raise ValueError(f"checkpoint {path} holds a {name!r} model, not {label.config!r}: pass --model "
                         f"{parse_model_name(name).family}{'@' + label.tag if label.tag else ''} so the results are "
                         "labelled with the model that made them")
    return path

"""Atomic file writes, shared by everything in hgac and sim that must never leave half a file.

A file is written under a temporary name in its destination folder, flushed and fsynced, given
the mode ``open()`` would give a new file (``mkstemp`` makes 0600), and only then renamed onto
its final name: a reader sees the old file or the complete new one, even after a crash or a
power cut. Torch-free on purpose (the simulator imports it).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


def default_file_mode() -> int:
    """``0o666`` minus the process umask: the mode ``open()`` would give a new file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """``with atomic_write(path) as fh: ...`` writes ``path`` atomically (see the module docstring).

    If the block raises, the temporary file is removed and ``path`` is untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def folder_lock(folder: str | Path, busy_message: str) -> Iterator[None]:
    """Hold an exclusive lock on ``folder/.lock`` for the block; ``ValueError(busy_message)`` when another
    process holds it (two runs must never write one output folder)."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    fh = open(folder / ".lock", "w")  # noqa: SIM115 -- held for the whole block
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise ValueError(busy_message) from None
    try:
        yield
    finally:
        fh.close()


def json_safe(x):
    """``x`` with NaN/inf floats replaced by None, recursively through dicts, lists and tuples (strict JSON)."""
    import math

    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def config_identity(config, skip: tuple[str, ...] = ()) -> dict:
    """The fields of a (nested) config dataclass, except ``skip``, as JSON-ready values (tuples become lists):
    what a run's output folder records so that a resume with other settings can be refused."""
    import dataclasses
    import json

    return {f.name: json.loads(json.dumps(dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v))
            for f in dataclasses.fields(config) if f.name not in skip for v in [getattr(config, f.name)]}

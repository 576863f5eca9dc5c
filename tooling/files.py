"""Atomic file writes and file hashes, shared by everything in hgac and sim that must never leave half a file.

A file is written under a temporary name in its destination folder, flushed and fsynced, given
the mode ``open()`` would give a new file (``mkstemp`` makes 0600), and only then renamed onto
its final name: a reader sees the old file or the complete new one, even after a crash or a
power cut. Torch-free on purpose (the simulator imports it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
import typing
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path, PurePath
from typing import IO, Any

from tooling.provenance import environment, warn_if_different


def default_file_mode() -> int:
    """``0o666`` minus the process umask: the mode ``open()`` would give a new file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """``with atomic_path(path) as tmp: write(tmp)``: a temporary path next to ``path`` for writers that take a
    file name (``np.savez``, ``torch.save``, a mesh exporter), fsynced and renamed onto ``path`` only if the block
    succeeds. If the block raises, the temporary file is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())  # complete on disk before it gets its final name
        os.chmod(tmp_path, default_file_mode())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """``with atomic_write(path) as fh: ...`` writes ``path`` atomically (see the module docstring).

    If the block raises, the temporary file is removed and ``path`` is untouched.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode) as fh:
        yield fh


def write_json_atomic(path: str | Path, obj, **dumps_kwargs) -> None:
    """``json.dumps(obj, indent=1, sort_keys=True)`` (or ``dumps_kwargs``) written atomically to ``path``."""
    with atomic_write(path, "w") as fh:
        fh.write(json.dumps(obj, **({"indent": 1, "sort_keys": True} | dumps_kwargs)))


WRITE_CHECK_BYTES = 1 << 16
"""What :func:`check_writable` writes (and removes): a disk with less free space is as good as full."""


def check_writable(folder: str | Path) -> Path:
    """Create ``folder`` and check that a file can be written in it, before any long computation whose results
    go there; the ``OSError`` (read-only, permission denied, not a directory) names the folder."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=folder)
        try:  # some data too: on a full disk creating an empty file still succeeds
            os.write(fd, bytes(WRITE_CHECK_BYTES))
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot write into {folder}: {exc.strerror or exc}") from exc
    return folder


def write_error(path: str | Path, exc: OSError, next_step: str) -> OSError:
    """``exc`` (a failed write of ``path``) as an error that names the file, the free space on its disk and what
    to do next, for a command's one ``error:`` line; the errno is kept (a full disk stays ENOSPC)."""
    path = Path(path)
    folder = next((p for p in (path.parent, *path.parents) if p.exists()), Path("."))
    try:
        free = f"{shutil.disk_usage(folder).free / 2**20:.1f} MiB free on its disk"
    except OSError:
        free = "free space unknown"
    return OSError(exc.errno, f"cannot write {path} ({exc.strerror or exc}; {free}): {next_step}")


def read_json(path: str | Path, kind: type | None = dict, fix: str = "") -> Any:
    """The JSON document in ``path``; a damaged or foreign file is a ``ValueError`` that names the file, where
    it breaks (line, column) and, when given, what to do (``fix``). ``kind``: the type the document must have
    (a JSON object by default; None accepts any)."""
    path = Path(path)
    hint = f"; {fix}" if fix else ""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is damaged: not UTF-8 text (byte {exc.start}){hint}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        what = "empty" if not text.strip() else f"not valid JSON at line {exc.lineno}, column {exc.colno} ({exc.msg})"
        raise ValueError(f"{path} is damaged: {what}{hint}") from None
    if kind is not None and not isinstance(doc, kind):
        raise ValueError(f"{path} is damaged: a JSON {type(doc).__name__}, not the expected "
                         f"{'object' if kind is dict else kind.__name__}{hint}")
    return doc


def read_json_lines(path: str | Path, fix: str = "", data: bytes | None = None) -> list[tuple[int, dict]]:
    """``(line number, object)`` of every non-blank line of a JSON-lines file (or of ``data``, its bytes as read);
    a line that is not a JSON object is a ``ValueError`` naming the file and line."""
    path = Path(path)
    hint = f"; {fix}" if fix else ""
    out = []
    for n, line in enumerate((path.read_bytes() if data is None else data).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}, line {n}, is damaged: not valid JSON ({exc}){hint}") from None
        if not isinstance(doc, dict):
            raise ValueError(f"{path}, line {n}, is damaged: a JSON {type(doc).__name__}, not an object{hint}")
        out.append((n, doc))
    return out


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


_FILE_HASHES: dict[tuple[str, int, int], str] = {}  # (resolved path, size, mtime_ns) -> sha256


def sha256_file_cached(path: str | Path) -> str:
    """:func:`sha256_file`, computed once per path, size and modification time within the process (for files
    read again and again: checkpoints, installed assets)."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        _FILE_HASHES[key] = sha256_file(path)
    return _FILE_HASHES[key]


def sha256_parts(*parts: str | bytes) -> str:
    """Hash of several strings / bytes, unambiguously separated (each prefixed by its length)."""
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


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
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def config_to_dict(config, skip: tuple[str, ...] = ()) -> dict:
    """The fields of a (nested) config dataclass, except ``skip``, as JSON-ready values: nested configs become
    dicts, tuples lists and paths strings. What a run records of its settings (``train_config.json``, a
    checkpoint's training state) and what its output folder's identity file holds, so that a resume with other
    settings can be refused."""
    return {f.name: _json_ready(getattr(config, f.name)) for f in dataclasses.fields(config) if f.name not in skip}


def config_from_dict(cls: type, data: dict):
    """A (nested, frozen) config dataclass ``cls`` rebuilt from its :func:`config_to_dict` form: nested configs from
    their dicts, lists back to tuples; fields ``data`` lacks keep their defaults (a record written before a field
    existed)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v, hint = data[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            v = config_from_dict(hint, v)
        elif isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        kwargs[f.name] = v
    return cls(**kwargs)


def _json_ready(value):
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value, default=_path_as_text))


def _path_as_text(value) -> str:
    if isinstance(value, PurePath):
        return str(value)
    raise TypeError(f"a config field of type {type(value).__name__} has no JSON form: {value!r}")


def check_or_write_identity(path: str | Path, identity: dict, *, what: str, fix: str,
                            keys: Iterable[str] | None = None, record: dict | None = None,
                            refused: Callable[[dict, list[str]], Exception] | None = None,
                            same_environment: Iterable[str] = ()) -> dict | None:
    """The one way a folder records what its contents depend on (a benchmark's ``run.json``, a feature cache's
    ``manifest.json``), so that a resume with other settings is refused instead of mixing results.

    When ``path`` does not exist, ``identity`` and ``record`` (fields kept but not compared) and the environment
    that made it (``tooling.provenance``) are written atomically, and None is returned. Otherwise the file is read
    (a damaged one is named, with ``fix``), a different environment gives a warning, not a refusal (results
    then agree to float rounding, docs/portability.md), and the keys that differ from ``identity`` among
    ``keys`` (default: every key either side has, but ``environment`` and those of ``record``: pass the same
    ``record`` keys when checking as when writing) raise
    ``refused(recorded, differing)`` (default: a ``ValueError`` naming them); the recorded dict is returned.
    ``what`` names the folder's contents in the warning ("the run in runs/x"). The environment keys in
    ``same_environment`` (e.g. the simulator's version) are refused, not warned about, when they differ: a
    ``ValueError`` naming both values.
    """
    path, record = Path(path), record or {}
    if path.is_file():
        old = read_json(path, fix=fix)
        made_with, here = old.get("environment") or {}, environment()
        changed = [f"{key} {made_with[key]} (here: {here.get(key)})" for key in same_environment
                   if key in made_with and made_with[key] != here.get(key)]
        if changed:
            raise ValueError(f"{what} was made with {', '.join(changed)}, whose releases change results: it cannot "
                             f"be resumed here; install the version it was made with (constraints.txt pins the "
                             f"benchmark's), or use another folder")
        warn_if_different(what, made_with, stacklevel=3)
        if keys is None:
            keys = (set(old) | set(identity)) - {"environment", *record}
        differing = sorted(k for k in keys if old.get(k) != identity.get(k))
        if differing:
            raise (refused(old, differing) if refused is not None else
                   ValueError(f"{path} was written for other settings (differs in: {', '.join(differing)}); use "
                              "the same settings to resume, or another folder"))
        return old
    try:
        write_json_atomic(path, {**identity, **record, "environment": environment()})
    except OSError as exc:  # a full or read-only disk: name the file
        raise write_error(path, exc, "free space (or choose another folder) and run the same command again") from exc
    return None

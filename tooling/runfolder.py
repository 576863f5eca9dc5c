"""One output folder of a long job: what the grasp benchmark, ``hgac.train``, ``hgac.features`` and
``sim.generate`` all need from the folder they write, in one place.

A :class:`RunFolder` is used as ``with RunFolder(out, busy=...) as folder:`` and gives

- **one writer**: ``OUT/.lock`` is held for the block (:func:`tooling.files.folder_lock`); a second run into the
  folder is refused with ``busy`` before it writes anything;
- **refuse or resume**: :meth:`RunFolder.settle_identity` computes the identity (what the results depend on) *once*, and
  writes it to the folder's identity file or checks it against the one there
  (:func:`tooling.files.check_or_write_identity`: another setting or simulator version refused, another machine
  warned about), or hands the file to the job's own ``merge`` hook (``sim.generate``'s ``dataset.json``, which
  grows with the objects a run adds); :meth:`RunFolder.resume` is the same step for a job whose state is a file
  only it can read (a checkpoint);
- **a durable journal**: :meth:`RunFolder.journal`, a JSON-lines file appended one flushed and fsynced line at a
  time; a last line cut short by a crash is dropped on reading, a damaged line before it is named;
- **atomic writes** into the folder (:meth:`RunFolder.write_json`, :meth:`RunFolder.atomic_write`).

Torch-free (the simulator's processes import it).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Hashable, Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import IO, Any, TypeVar

from tooling.files import (
    atomic_write,
    check_or_write_identity,
    folder_lock,
    read_json,
    read_json_lines,
    write_error,
    write_json_atomic,
)

__all__ = ["Journal", "RunFolder"]

T = TypeVar("T")

_JOURNAL_FIX = "move the folder aside (or delete the line) and rerun"
_JOURNAL_NEXT = "the records journalled before are kept; free some space and run the same command again to resume"


class Journal:
    """A JSON-lines file of records, appended durably: each :meth:`append` is one complete line, flushed and
    fsynced before it returns, so a run killed at any moment leaves every finished record and at most one last
    line cut short.

    ``key(record)`` (optional) names a record: :meth:`load` then returns them by key (a later line wins) and a
    record without one (``KeyError``, ``TypeError``, ``ValueError``) is named as ``not {kind}``. ``fix``: what a
    damaged line's error says to do; ``next_step``: what a failed append's error says to do.
    """

    def __init__(self, path: str | Path, key: Callable[[dict], Hashable] | None = None, kind: str = "a record",
                 fix: str = _JOURNAL_FIX, next_step: str = _JOURNAL_NEXT):
        self.path, self.key, self.kind, self.fix, self.next_step = Path(path), key, kind, fix, next_step

    def records(self) -> list[tuple[int, dict]]:
        """``(line number, record)`` of every complete line written so far. A last line cut short by a crash is
        removed from the file, but only once every complete line is known good: a refused journal stays as it
        was. A damaged complete line is a ``ValueError`` naming the file and the line."""
        return self._read(lambda lines: lines)

    def load(self) -> dict[Hashable, dict]:
        """The records by ``key`` (see :meth:`records`; a record without a key refuses the journal too)."""
        if self.key is None:
            raise TypeError(f"{self.path}: a journal without a key has no load(); use records()")

        def by_key(lines: list[tuple[int, dict]]) -> dict[Hashable, dict]:
            out = {}
            for n, r in lines:
                try:
                    out[self.key(r)] = r
                except (KeyError, TypeError, ValueError):
                    raise ValueError(f"{self.path}, line {n}, is not {self.kind}; {self.fix}") from None
            return out

        return self._read(by_key)

    def _read(self, parse: Callable[[list[tuple[int, dict]]], T]) -> T:
        raw = self.path.read_bytes() if self.path.is_file() else b""
        good_end = raw.rfind(b"\n") + 1
        out = parse(read_json_lines(self.path, self.fix, data=raw[:good_end]))
        if good_end != len(raw):  # only once the complete lines are known good: a refused journal stays as it was
            with open(self.path, "r+b") as fh:
                fh.truncate(good_end)
        return out

    def append(self, record: dict) -> None:
        """Add one record (``json.dumps(record, sort_keys=True)``) as a complete, fsynced line."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(record, sort_keys=True) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:  # a full disk: the line cut short is dropped when the run resumes
            raise write_error(self.path, exc, self.next_step) from exc


class RunFolder:
    """The output folder ``path`` of one long job (see the module docstring).

    ``busy``: the refusal when another process writes the folder (``ValueError``). ``lock=False`` for processes
    that share a folder another of them locks (the ranks of a torchrun job). The folder is created by
    ``__enter__`` (the lock lives in it): check bad input that must leave nothing behind before entering.
    """

    def __init__(self, path: str | Path, *, busy: str, lock: bool = True):
        self.path, self.busy, self.lock = Path(path), busy, lock
        self.identity: dict | None = None
        """The identity :meth:`settle_identity` computed (None before, and after a refusal): what the job's other
        outputs record of it."""
        self._stack: ExitStack | None = None

    def __enter__(self) -> RunFolder:
        stack = ExitStack()
        if self.lock:
            stack.enter_context(folder_lock(self.path, self.busy))
        else:
            self.path.mkdir(parents=True, exist_ok=True)
        self._stack = stack
        return self

    def __exit__(self, *exc_info) -> None:
        stack, self._stack = self._stack, None
        if stack is not None:
            stack.close()

    # ------------------------------------------------------------------ refuse or resume
    def settle_identity(self, name: str, identity: dict | Callable[[], dict], *, what: str, fix: str,
               keys: Iterable[str] | None = None, record: dict | None = None,
               refused: Callable[[dict, list[str]], Exception] | None = None, same_environment: Iterable[str] = (),
               merge: Callable[[dict, dict], dict | None] | None = None) -> dict | None:
        """Compute ``identity`` (a dict, or a function computed here, once) and write it to ``OUT/name`` or check
        it against the file there; returns the recorded document (None when this call wrote the file first).

        Without ``merge``: :func:`tooling.files.check_or_write_identity` (``what``, ``fix``, ``keys``, ``record``,
        ``refused`` and ``same_environment`` are its arguments): the file holds ``identity``, ``record`` and the
        environment; a resume with other settings, or under another version of a ``same_environment`` library, is
        refused; under another environment it is warned about.

        With ``merge``: the file is the job's own document, ``identity`` as given (its provenance its own). An
        existing one is read (a damaged one named, with ``fix``) and ``merge(recorded, identity)`` decides: it
        raises to refuse, returns the document to write atomically in its place, or None to leave the file's
        bytes alone; ``self.identity`` is then the document the file holds. ``keys``, ``record``, ``refused`` and
        ``same_environment`` do not apply.
        """
        if self.identity is not None:
            raise RuntimeError(f"{self.path}: the identity of a run folder is settled once")
        identity = identity() if callable(identity) else identity
        path = self.path / name
        if merge is None:
            old = check_or_write_identity(path, identity, what=what, fix=fix, keys=keys, record=record,
                                          refused=refused, same_environment=same_environment)
        else:
            old = read_json(path, fix=fix) if path.is_file() else None
            new = identity if old is None else merge(old, identity)
            if new is not None:
                self.write_json(name, new)
            identity = old if new is None else new
        self.identity = identity
        return old

    def resume(self, name: str, *, allowed: bool, check: Callable[[Path], T],
               refuse: Callable[[Path], Exception]) -> T | None:
        """Refuse or resume on a state file only the job can read (``hgac.train``'s ``last.pt``): None when
        ``OUT/name`` does not exist (a fresh start); ``refuse(path)`` raised when it does and resuming is not
        ``allowed``; else ``check(path)``, which raises to refuse the resume and returns what the job restores."""
        path = self.path / name
        if not path.is_file():
            return None
        if not allowed:
            raise refuse(path)
        return check(path)

    # ------------------------------------------------------------------ files
    def journal(self, name: str, key: Callable[[dict], Hashable] | None = None, kind: str = "a record",
                fix: str = _JOURNAL_FIX, next_step: str = _JOURNAL_NEXT) -> Journal:
        """The durable :class:`Journal` ``OUT/name`` (``next_step``: what a failed append's error says to do)."""
        return Journal(self.path / name, key, kind, fix, next_step)

    @contextmanager
    def atomic_write(self, name: str, mode: str = "wb") -> Iterator[IO]:
        """``with folder.atomic_write(name) as fh``: :func:`tooling.files.atomic_write` of ``OUT/name``."""
        with atomic_write(self.path / name, mode) as fh:
            yield fh

    def write_json(self, name: str, obj: Any, **dumps_kwargs) -> Path:
        """``obj`` as JSON (:func:`tooling.files.write_json_atomic`) in ``OUT/name``; a failed write names the
        file and the free space on its disk."""
        path = self.path / name
        try:
            write_json_atomic(path, obj, **dumps_kwargs)
        except OSError as exc:
            raise write_error(path, exc, "free space (or choose another folder) and run the same command "
                              "again") from exc
        return path

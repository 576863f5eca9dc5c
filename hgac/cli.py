"""Command lines generated from config dataclasses: one ``--flag-name`` per field, its help and choices in the
field's metadata, so that a run's config, its JSON record and its command line cannot drift apart.

    @dataclass
    class FeaturesConfig:
        data: Path = option(None, "dataset folder", required=True)
        batch_size: int = option(16, "samples per forward pass")
        dtype: str = option("float16", "token precision", choices=("float16", "float32"))

    config = config_from_args(FeaturesConfig, argv, prog="python -m hgac.features")

Types: ``bool`` becomes ``--flag / --no-flag``; ``tuple[T, ...]`` takes one or more values (``nargs="+"``);
``dict`` takes a JSON object; ``X | None`` is ``X`` whose default may be None; anything else (``Path``, ``int``,
``float``, ``str``) is the type applied to the string. Extra argparse settings (``choices``, ``metavar``,
``required``) go through :func:`option`.

Exit codes, the same in every command of hgac, sim and benchmarks (:func:`report_error`):

* 0: done;
* 2: bad input: an argument, a file that is missing, damaged or of another run, a folder that cannot be
  written (``ValueError``, ``KeyError``, and the ``OSError`` of a path: not found, not a directory, read-only,
  permission denied);
* 1: a failure while running: a disk that fills up, a damaged asset cache, a simulation that blows up, a worker
  that dies, a training run that diverges (``RuntimeError``, ``FloatingPointError``, any other ``OSError``);
* 130: interrupted (Ctrl-C); what finished is kept and the same command resumes.

Each is one ``error:`` line on stderr naming the file or setting; a bug (any other exception) keeps its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["CLI_ERRORS", "EXIT_INPUT", "EXIT_RUNTIME", "build_parser", "config_from_args", "config_to_dict",
           "exit_code", "option", "parsed_fields", "report_error"]

C = TypeVar("C")


def option(default: Any, help: str, **argparse_kwargs: Any) -> Any:  # noqa: A002 - argparse's name
    """A dataclass field with its command-line help (and extra argparse settings) in the metadata."""
    meta = {"help": help, **argparse_kwargs}
    if isinstance(default, (dict, list, tuple)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _base_type(hint: Any) -> Any:
    """The annotation without ``| None``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        return next(a for a in args if a is not type(None))
    return hint


def build_parser(cls: type, prog: str, description: str | None = None,
                 formatter_class: type[argparse.HelpFormatter] = argparse.ArgumentDefaultsHelpFormatter,
                 ) -> argparse.ArgumentParser:
    """The argparse parser of dataclass ``cls``: one ``--flag-name`` per field (dest = the field's name)."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=formatter_class)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        if "help" not in meta:
            raise TypeError(f"{cls.__name__}.{f.name} has no help: declare it with hgac.cli.option")
        base = _base_type(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kw: dict[str, Any] = {"help": meta.pop("help"), **meta}
        if base is bool:
            kw.update(action=argparse.BooleanOptionalAction, default=default)
        elif typing.get_origin(base) is tuple:
            kw.update(nargs="+", type=typing.get_args(base)[0], default=default)
        elif typing.get_origin(base) is dict or base is dict:
            kw.update(type=json.loads, default=default, metavar=kw.get("metavar", "JSON"))
        else:
            kw.update(type=base)
            if not kw.get("required"):
                kw["default"] = default
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, **kw)
    return p


def parsed_fields(cls: type, namespace: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of ``cls`` from a namespace of :func:`build_parser`'s parser (tuple fields as tuples)."""
    hints = typing.get_type_hints(cls)
    values = vars(namespace)
    out = {}
    for f in dataclasses.fields(cls):
        v = values[f.name]
        out[f.name] = tuple(v) if isinstance(v, list) and typing.get_origin(_base_type(hints[f.name])) is tuple else v
    return out


def config_from_args(cls: type[C], argv: Sequence[str] | None, prog: str, description: str | None = None) -> C:
    """``cls(**parsed)`` of the command line ``argv`` (``sys.argv[1:]`` when None)."""
    return cls(**parsed_fields(cls, build_parser(cls, prog, description).parse_args(argv)))


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as a JSON-safe dict, field by field: paths as strings, tuples as lists."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        out[f.name] = str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
    return out


EXIT_RUNTIME = 1
EXIT_INPUT = 2
#: what a command catches and hands to :func:`report_error` (not KeyError: a command catches that only where it
#: means an unknown name, such as a catalog key, so that a KeyError bug keeps its traceback)
CLI_ERRORS = (ValueError, OSError, RuntimeError, FloatingPointError)
_PATH_ERRNOS = {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.EACCES, errno.EPERM, errno.EROFS,
                errno.ENAMETOOLONG}


def exit_code(exc: BaseException) -> int | None:
    """The exit code of a command that failed with ``exc`` (module docstring), None for a bug (re-raise it)."""
    if isinstance(exc, (ValueError, KeyError)):
        return EXIT_INPUT
    if isinstance(exc, (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError, PermissionError)):
        return EXIT_INPUT  # also when raised with a message only (no errno)
    if isinstance(exc, OSError):
        return EXIT_INPUT if exc.errno in _PATH_ERRNOS else EXIT_RUNTIME
    if isinstance(exc, (RuntimeError, FloatingPointError)):  # FloatingPointError: a training run that diverged
        return EXIT_RUNTIME
    return None


def report_error(exc: BaseException) -> int:
    """Print ``exc`` as one ``error:`` line on stderr and return its :func:`exit_code`; re-raise a bug."""
    code = exit_code(exc)
    if code is None:
        raise exc
    message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    print(f"error: {message}", file=sys.stderr)
    return code

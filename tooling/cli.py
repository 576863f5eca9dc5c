"""Command lines generated from config dataclasses: one ``--flag-name`` per field, its help and choices in the
field's metadata, so that a run's config, its JSON record and its command line cannot drift apart.

    @dataclass
    class FeaturesConfig:
        data: Path = option(None, "dataset folder", required=True)
        batch_size: int = option(16, "samples per forward pass")
        dtype: str = option("float16", "token precision", choices=("float16", "float32"))

    config = config_from_args(FeaturesConfig, argv, prog="python -m hgac.features")

Types: ``bool`` becomes ``--flag / --no-flag``; ``tuple[T, ...]`` takes one or more values (``nargs="+"``),
``tuple[T, T]`` exactly two; ``dict`` takes a JSON object; a nested config dataclass becomes one flag per field
(``--view.search-downscale``); ``X | None`` is ``X`` whose default may be None; anything else (``Path``, ``int``,
``float``, ``str``) is the type applied to the string. Extra argparse settings (``choices``, ``metavar``,
``required``, ``positional=True``, and ``flag="--name"`` or a tuple of names for a flag named otherwise than the
field) go through :func:`option`.

The conventions every command keeps: ``--threads N`` (torch threads), ``--device cpu|cuda|cuda:N``, ``--out``
a folder (a file is ``--out-file``), ``--progress / --no-progress`` where there is a bar, the defaults in
``--help`` (:class:`HelpFormatter`), and the exit codes below, a command's body run by :func:`run_command`.

Exit codes, the same in every command of hgac, sim and benchmarks (:func:`report_error`):

* 0: done;
* 2: bad input: an argument, a file that is missing, damaged or of another run, a folder that cannot be
  written (``ValueError``, ``KeyError``, and the ``OSError`` of a path: not found, not a directory, read-only,
  permission denied);
* 1: a failure while running: a disk that fills up, a damaged asset cache, a simulation that blows up, a worker
  that dies, a training run that diverges (``RuntimeError``, ``FloatingPointError``, any other ``OSError``);
* 130: interrupted (Ctrl-C), 143: terminated (SIGTERM, in the commands with worker pools); what finished is
  kept and the same command resumes.

Each is one ``error:`` line on stderr naming the file or setting (an interrupt: one line saying what is kept); a bug
(any other exception) keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import errno
import json
import signal
import sys
import threading
import types
import typing
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

__all__ = ["CLI_ERRORS", "EXIT_INPUT", "EXIT_INTERRUPT", "EXIT_RUNTIME", "HelpFormatter", "Terminated",
           "add_arguments", "build_parser", "command_from_args", "config_from_args", "exit_code",
           "interrupt_exit_code", "option", "parsed_fields", "raise_on_sigterm", "report_error", "run_command"]

C = TypeVar("C")


def option(default: Any, help: str, **argparse_kwargs: Any) -> Any:  # noqa: A002 - argparse's name
    """A dataclass field with its command-line help (and extra argparse settings) in the metadata."""
    meta = {"help": help, **argparse_kwargs}
    if isinstance(default, (dict, list, tuple)):
        return dataclasses.field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _base_type(hint: Any) -> Any:
    """The annotation without ``| None``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        return next(a for a in args if a is not type(None))
    return hint


def _fields(cls: type, default: Any = None, prefix: str = "") -> list[tuple[str, dataclasses.Field, Any, Any, type]]:
    """``(path, field, type, default, owner)`` of every leaf field of ``cls``, nested dataclasses flattened to
    dotted paths (``view.search_downscale``; ``owner`` is the dataclass declaring the field); defaults are those of
    ``default`` (an instance) where given."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if default is not None:
            value = getattr(default, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = dataclasses.MISSING
        base = _base_type(hints[f.name])
        if dataclasses.is_dataclass(base) and isinstance(base, type):
            out += _fields(base, value if value is not dataclasses.MISSING else None, f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, f, base, value, cls))
    return out


def add_arguments(parser: argparse.ArgumentParser, cls: type, aliases: dict[str, tuple[str, ...]] | None = None,
                  skip: tuple[str, ...] = ()) -> None:
    """Add one ``--flag-name`` per field of dataclass ``cls`` to ``parser`` (dest: the field's dotted path).

    A field of a nested dataclass type becomes ``--outer.inner-name`` (``--view.search-downscale``) with the
    nested instance's default. ``aliases`` gives a path more flags (``{"view.search_downscale":
    ("--search-downscale",)}``); ``skip`` leaves paths (or whole nested dataclasses) to the caller. A field
    whose metadata says ``positional=True`` is a positional argument.
    """
    aliases = aliases or {}
    leaves = [leaf for leaf in _fields(cls) if leaf[0] not in skip and leaf[0].split(".")[0] not in skip]
    groups: dict[str, Any] = {}
    for path, f, base, default, owner in sorted(leaves, key=lambda leaf: "." in leaf[0]):  # top level first
        meta = dict(f.metadata)
        section = path.rpartition(".")[0]
        if "help" not in meta and not section:
            raise TypeError(f"{cls.__name__}.{f.name} has no help: declare it with tooling.cli.option")
        # a help text is plain text: argparse %-formats it (to add the default), so a literal % is doubled
        kw: dict[str, Any] = {"help": meta.pop("help", f"{owner.__name__}.{f.name}").replace("%", "%%"), **meta}
        positional = kw.pop("positional", False)
        flags = kw.pop("flag", None) or "--" + path.replace("_", "-")
        flags = (flags,) if isinstance(flags, str) else tuple(flags)
        if default is dataclasses.MISSING:
            default = None
            if not positional:
                kw.setdefault("required", True)
        args = typing.get_args(base)
        if base is bool:
            kw.update(action=argparse.BooleanOptionalAction, default=default)
        elif typing.get_origin(base) is tuple and len(args) == 2 and args[1] is Ellipsis:
            kw.update(nargs="+", type=args[0], default=default)
        elif typing.get_origin(base) is tuple:
            kw.update(nargs=len(args), type=args[0], default=default)
            kw.setdefault("metavar", tuple(f.name.upper() for _ in args))
        elif typing.get_origin(base) is dict or base is dict:
            kw.update(type=json.loads, default=default, metavar=kw.get("metavar", "JSON"))
        else:
            kw.update(type=base)
            if not kw.get("required"):
                kw["default"] = default
        target = parser
        if section:
            if section not in groups:
                doc = (owner.__doc__ or "").strip().split("\n")[0]
                groups[section] = parser.add_argument_group(f"{section} ({owner.__module__}.{owner.__name__})", doc)
            target = groups[section]
            if "choices" not in kw:
                kw.setdefault("metavar", f.name.upper())
        if positional:
            kw.pop("required", None)
            target.add_argument(path, **kw)
        else:
            target.add_argument(*flags, *aliases.get(path, ()), dest=path, **kw)


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` of every command: the description as written (a module docstring's usage lines stay lines)
    and each flag's default (unless its help already says it: ``(default: ...)`` in the text)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.help and "(default:" in action.help:
            return action.help
        return super()._get_help_string(action)


def build_parser(cls: type, prog: str, description: str | None = None,
                 formatter_class: type[argparse.HelpFormatter] = HelpFormatter,
                 aliases: dict[str, tuple[str, ...]] | None = None, skip: tuple[str, ...] = (),
                 ) -> argparse.ArgumentParser:
    """The argparse parser of dataclass ``cls`` (:func:`add_arguments`)."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=formatter_class)
    add_arguments(p, cls, aliases, skip)
    return p


def parsed_fields(cls: type, namespace: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The keyword arguments of ``cls`` from a namespace of :func:`add_arguments`'s flags: tuple fields as tuples,
    nested dataclasses rebuilt from their flags (``skip``: left out, for the caller to give)."""
    values = vars(namespace)
    out: dict[str, Any] = {}
    for path, _f, base, default, _owner in _fields(cls):
        top = path.split(".")[0]
        if top in skip:
            continue
        if path in skip:  # a nested field the caller sets another way: its default instance's value
            v = default
        else:
            v = values[path]
        if isinstance(v, list) and typing.get_origin(base) is tuple:
            v = tuple(v)
        node = out
        *parents, leaf = path.split(".")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = v

    def build(kind: type, kwargs: dict) -> dict:
        sub = typing.get_type_hints(kind)
        for name, value in kwargs.items():
            if isinstance(value, dict) and dataclasses.is_dataclass(_base_type(sub[name])):
                nested = _base_type(sub[name])
                kwargs[name] = nested(**build(nested, value))
        return kwargs

    return build(cls, out)


def config_from_args(cls: type[C], argv: Sequence[str] | None, prog: str, description: str | None = None,
                     **parser_kwargs: Any) -> C:
    """``cls(**parsed)`` of the command line ``argv`` (``sys.argv[1:]`` when None); ``parser_kwargs`` go to
    :func:`build_parser` (``formatter_class``, ``aliases``, ``skip``)."""
    return cls(**parsed_fields(cls, build_parser(cls, prog, description, **parser_kwargs).parse_args(argv)))


def command_from_args(commands: dict[str, type], argv: Sequence[str] | None, prog: str,
                      description: str | None = None, aliases: dict[str, dict[str, tuple[str, ...]]] | None = None,
                      ) -> tuple[str, Any]:
    """The subcommand ``argv`` names and its config: ``commands`` maps each subcommand to its dataclass (whose
    docstring's first line is the subcommand's help), ``aliases`` each subcommand to its extra flags."""
    p = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    sub = p.add_subparsers(dest="_command", required=True)
    for name, cls in commands.items():
        summary = (cls.__doc__ or "").strip().split("\n")[0]
        add_arguments(sub.add_parser(name, help=summary, description=cls.__doc__, formatter_class=HelpFormatter), cls,
                      (aliases or {}).get(name))
    namespace = p.parse_args(argv)
    cls = commands[namespace._command]
    return namespace._command, cls(**parsed_fields(cls, namespace))


EXIT_RUNTIME = 1
EXIT_INPUT = 2
EXIT_INTERRUPT = 130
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


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a job scheduler's stop), raised in the main thread by :func:`raise_on_sigterm`, so that a
    command stops as on Ctrl-C: worker pools shut down, locks released, what finished kept."""


@contextlib.contextmanager
def raise_on_sigterm() -> Iterator[None]:
    """``with raise_on_sigterm():`` SIGTERM raises :class:`Terminated` in the main thread; a second SIGTERM while
    the command stops kills it at once. The previous handler is back afterwards. Outside the main thread: no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)

    def terminate(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(f"terminated by signal {signum}")

    signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupt_exit_code(exc: KeyboardInterrupt) -> int:
    """130 for Ctrl-C, 143 for SIGTERM (128 + the signal, as a shell reports them)."""
    return 128 + signal.SIGTERM if isinstance(exc, Terminated) else EXIT_INTERRUPT


def run_command(body: Callable[[], int | None], interrupted: str = "interrupted",
                errors: tuple[type[BaseException], ...] = CLI_ERRORS) -> int:
    """A command's exit code: ``body()``'s (0 when it returns None); an exception of ``errors`` as one ``error:``
    line and its :func:`exit_code`; Ctrl-C (or a :class:`Terminated`) as the one line ``interrupted`` (say what is
    kept and how to go on) and 130 (143), never a traceback. A bug keeps its traceback."""
    try:
        code = body()
    except KeyboardInterrupt as exc:
        print(interrupted, file=sys.stderr)
        return interrupt_exit_code(exc)
    except errors as exc:
        return report_error(exc)
    return 0 if code is None else int(code)

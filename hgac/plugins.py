"""Completer plugins: any completion method, evaluated through the same door as hgac's own models.

A plugin is a **factory**, named on a command line as ``MODULE:ATTR`` (importable from the working folder or
``PYTHONPATH``) or by the name a package registers in the entry point group ``hgac.completers``::

    # my_method.py                                   # python -m benchmarks.grasp --model my_method:make --model-arg k=8
    import numpy as np

    def make(k: str = "4"):                          # called once per worker process, with the --model-arg pairs
        def complete(obs):                           # obs: hgac.observation.CompletionObservation
            return np.vstack([obs.partial, obs.partial + [0.0, 0.0, 0.01]])  # (M, 3) world frame, metres
        return complete

The factory returns a **completer**: ``completer(obs) -> (M, 3)`` float array, world frame, metres, any M >= 1;
it may also have ``complete_batch(list_of_obs) -> list of arrays`` for methods that batch. The factory (or its
module) may set ``version`` (or ``__version__``, ``VERSION``): the run's identity records it (else
``--model-version``, else the SHA-256 of the plugin module's source), so a changed plugin cannot resume into
results of the old one.

Torch-free: a plugin that needs no torch never loads it.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from hgac.observation import CompletionObservation

__all__ = ["ENTRY_POINT_GROUP", "Plugin", "check_completion", "is_plugin_name", "load_plugin", "parse_model_args",
           "probe_observation", "probe_plugin", "registered_completers"]

ENTRY_POINT_GROUP = "hgac.completers"


def check_completion(cloud: Any, what: str) -> np.ndarray:
    """``cloud`` as a float64 ``(M, 3)`` array, or a ``ValueError`` naming ``what`` made it and what is wrong."""
    try:
        arr = np.asarray(cloud)
    except Exception as exc:  # e.g. a ragged list
        raise ValueError(f"{what} returned {type(cloud).__name__}, not an (M, 3) array: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"{what} returned an array of shape {arr.shape}, not (M, 3) with M >= 1")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{what} returned {arr.dtype} values, not floats")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} returned {int((~np.isfinite(arr)).any(axis=1).sum())} points with NaN or inf")
    return arr


def parse_model_args(pairs: Sequence[str]) -> dict[str, str]:
    """``("k=8", "mode=fast")`` -> ``{"k": "8", "mode": "fast"}``; a pair without ``=`` or a repeated key is refused."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise ValueError(f"--model-arg takes KEY=VALUE with KEY a Python name, got {pair!r}")
        if key in out:
            raise ValueError(f"--model-arg {key} is given twice")
        out[key] = value
    return out


def registered_completers() -> dict[str, metadata.EntryPoint]:
    """The plugins installed packages register in :data:`ENTRY_POINT_GROUP`, by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def is_plugin_name(name: str) -> bool:
    """Whether ``--model name`` names a plugin: ``MODULE:ATTR`` or a registered entry point."""
    return ":" in name or name.split("@")[0] in registered_completers()


@dataclass(frozen=True)
class Plugin:
    """A loaded plugin factory and what identifies it."""

    spec: str
    """``MODULE:ATTR`` or the entry point's name, as given."""
    factory: Callable[..., Any]
    target: str
    """``MODULE:ATTR`` it resolved to."""
    version: str
    """Its ``version`` attribute, ``--model-version``, or ``sha256:<hex>`` of its module's source."""

    def identity(self, args: Mapping[str, str]) -> dict:
        """What a run records of the plugin (compared on resume)."""
        return {"target": self.target, "version": self.version, "args": dict(sorted(args.items()))}

    def make(self, args: Mapping[str, str]) -> Callable:
        """Call the factory with ``args`` and check that it returns a completer."""
        try:  # the arguments against the signature first: a TypeError inside the factory is the factory's own
            inspect.signature(self.factory).bind(**args)
        except TypeError as exc:
            raise ValueError(f"plugin {self.spec} ({self.target}) does not take --model-arg "
                             f"{', '.join(args) or '(none)'}: {exc}") from None
        except ValueError:  # no signature to read (a builtin): let the call say
            pass
        try:
            completer = self.factory(**args)
        except Exception as exc:
            raise ValueError(f"plugin {self.spec}'s factory {self.target} raised {type(exc).__name__}: {exc}") from exc
        if not callable(completer):
            raise ValueError(f"plugin {self.spec}'s factory {self.target} returned {type(completer).__name__}, not a "
                             "completer (a callable obs -> (M, 3) array)")
        return completer

    def __reduce__(self):
        """Pickled as its spec and version and loaded again where it is unpickled (a pool's worker), as a function
        is pickled by its name."""
        return load_plugin, (self.spec, self.version)


def probe_plugin(plugin: Plugin, args: Mapping[str, str]) -> Plugin:
    """``plugin``, once its completer (made with ``args``) has completed :func:`probe_observation`: a factory that
    raises or a completer that fails or returns anything but finite (M, 3) points is one ``ValueError``."""
    completer = plugin.make(args)
    try:
        out = completer(probe_observation())
    except Exception as exc:
        raise ValueError(f"completer plugin {plugin.spec} failed on a probe observation ({type(exc).__name__}: "
                         f"{exc})") from exc
    check_completion(out, f"completer plugin {plugin.spec} (on a probe observation)")
    return plugin


def load_plugin(spec: str, version: str | None = None) -> Plugin:
    """The plugin ``spec`` names: ``MODULE:ATTR`` (imported with the working folder on the path) or a registered
    entry point. ``ValueError`` (one line) for a module that does not import, a missing attribute, a name that is
    not registered or an attribute that is not callable."""
    name = spec.split("@")[0]
    if ":" in name:
        module_name, _, attr = name.partition(":")
        if not module_name or not attr:
            raise ValueError(f"--model {spec!r}: a plugin is MODULE:ATTR, e.g. my_method:make")
        if "" not in sys.path and str(Path.cwd()) not in sys.path:  # `python -m` has it; a console script may not
            sys.path.insert(0, str(Path.cwd()))
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:
            raise ValueError(f"--model {spec}: module {module_name!r} does not import ({type(exc).__name__}: {exc})"
                             ) from None
        obj: Any = module
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ValueError(f"--model {spec}: module {module_name!r} has no attribute {attr!r}")
            obj = getattr(obj, part)
        target = f"{module_name}:{attr}"
    else:
        eps = registered_completers()
        if name not in eps:
            raise ValueError(f"--model {spec}: no completer plugin of that name is installed (entry point group "
                             f"{ENTRY_POINT_GROUP}: {', '.join(sorted(eps)) or 'none'})")
        try:
            obj = eps[name].load()
        except Exception as exc:
            raise ValueError(f"--model {spec}: its entry point {eps[name].value} does not load "
                             f"({type(exc).__name__}: {exc})") from None
        target, module = eps[name].value.replace(" ", ""), inspect.getmodule(obj)
    if not callable(obj):
        raise ValueError(f"--model {spec}: {target} is a {type(obj).__name__}, not a factory (a callable)")
    return Plugin(spec, obj, target, version or _version_of(obj, module))


def _version_of(factory: Any, module: Any) -> str:
    for owner in (factory, module):
        v = getattr(owner, "version", None) or getattr(owner, "__version__", None) or getattr(owner, "VERSION", None)
        if isinstance(v, str) and v:
            return v
    try:
        source = inspect.getsource(module) if module is not None else inspect.getsource(factory)
    except (OSError, TypeError):
        source = repr(factory)
    return "sha256:" + hashlib.sha256(source.encode()).hexdigest()


def probe_observation() -> CompletionObservation:
    """A small synthetic observation (the near face of a 6 cm box on the table, seen from 0.6 m) to try a completer
    on before any trial: a plugin that cannot complete it is refused with one error line."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.03, 0.03, size=(400, 3))
    pts[:, 1] = -0.03  # the face towards the camera
    pts[:, 2] += 0.03
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # looks along +y, image rows down -z
    T[:3, 3] = [0.0, -0.6, 0.03]
    K = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 60.0], [0.0, 0.0, 1.0]])
    depth = np.full((120, 160), 5.0, np.float32)  # the far plane: free space
    depth[40:80, 60:100] = 0.57
    K_crop = np.array([[1200.0, 0.0, 112.0], [0.0, 1200.0, 112.0], [0.0, 0.0, 1.0]])
    return CompletionObservation(partial=pts, rgb_crop=np.full((224, 224, 3), 128, np.uint8), K_crop=K_crop,
                                 depth=depth, K_depth=K, T_world_camera=T, table_height=0.0, seed=0,
                                 rgb=np.full((120, 160, 3), 128, np.uint8), K_rgb=K)

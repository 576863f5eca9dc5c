"""Where hgac keeps installed assets and content-addressed derived files.

Layout under :func:`cache_root` (``$HGAC_CACHE_DIR``, else ``$XDG_CACHE_HOME/hgac``, else
``~/.cache/hgac``)::

    assets/ycb/<key>/          one installed object (see sim.assets.importer)
    derived/coacd/<sha>.npz    CoACD convex decompositions, keyed by mesh bytes + parameters
    derived/texture/<sha>.png  converted textures, keyed by image bytes + target size

Every file is written to a temporary name in the same folder and renamed into place, so a
crash never leaves a half-written entry under a final name.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

from hgac.io import default_file_mode


def cache_root() -> Path:
    if env := os.environ.get("HGAC_CACHE_DIR"):
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "hgac"


def ycb_install_dir() -> Path:
    return cache_root() / "assets" / "ycb"


def derived_dir(kind: str) -> Path:
    return cache_root() / "derived" / kind


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_parts(*parts: str | bytes) -> str:
    """Hash of several strings/bytes, unambiguously separated."""
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


@contextmanager
def atomic_path(final: Path):
    """Yield a temporary path next to ``final``; rename it onto ``final`` only if the block succeeds."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())  # complete on disk before it gets its final name
        os.chmod(tmp_path, default_file_mode())  # mkstemp makes 0600; caches may be shared
        os.replace(tmp_path, final)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json_atomic(path: Path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))


def cached_file(kind: str, key: str, suffix: str, build: Callable[[Path], None]) -> tuple[Path, bool]:
    """Return ``derived/<kind>/<key><suffix>``, building it with ``build(tmp_path)`` when missing.

    Returns the path and whether it was already cached.
    """
    final = derived_dir(kind) / f"{key}{suffix}"
    if final.is_file():
        return final, True
    with atomic_path(final) as tmp:
        build(tmp)
    return final, False

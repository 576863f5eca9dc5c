"""The catalog of YCB-Video objects: ids, names, published masses and the paper's split.

The data lives in ``assets/ycb/catalog.json`` at the top of the repository; the package ships
it as ``sim/assets/catalog.json`` (a link to that file in a checkout, a copy in a wheel).
``HGAC_YCB_CATALOG`` overrides the path. Masses are the YCB published masses in kilograms; ``split`` is the
HGACNet paper's YCB-Complete split: ``unknown`` objects are held out from training.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

DEFAULT_CATALOG_PATH = Path(__file__).with_name("catalog.json")

SPLITS = ("known", "unknown")


@dataclass(frozen=True)
class CatalogEntry:
    """One YCB object. ``key`` is the official folder name, e.g. ``025_mug``."""

    id: str
    name: str
    mass_kg: float
    split: str

    @property
    def key(self) -> str:
        return f"{self.id}_{self.name}"


class Catalog(Sequence[CatalogEntry]):
    """Ordered, read-only collection of :class:`CatalogEntry`, indexable by position or key."""

    def __init__(self, entries: Sequence[CatalogEntry]):
        self._entries = tuple(entries)
        self._by_key = {e.key: e for e in self._entries}
        if len(self._by_key) != len(self._entries):
            raise ValueError("catalog has duplicate object keys")

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, item):  # type: ignore[override]
        if isinstance(item, str):
            return self.get(item)
        return self._entries[item]

    def __iter__(self) -> Iterator[CatalogEntry]:
        return iter(self._entries)

    def __contains__(self, key: object) -> bool:
        return key in self._by_key

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(e.key for e in self._entries)

    def get(self, key: str) -> CatalogEntry:
        """Entry by key (``025_mug``); a bare name (``mug``) or id (``025``) also resolves."""
        if key in self._by_key:
            return self._by_key[key]
        matches = [e for e in self._entries if key in (e.name, e.id)]
        if len(matches) == 1:
            return matches[0]
        raise KeyError(f"unknown YCB object {key!r}; known objects: {', '.join(self.keys)}")

    def resolve(self, keys: Sequence[str] | None) -> list[CatalogEntry]:
        """Entries for ``keys`` (all when None or empty), in the given order."""
        if not keys:
            return list(self._entries)
        return [self.get(k) for k in keys]

    def index(self, key: str) -> int:  # type: ignore[override]
        """Position of an object in the catalog: the stable integer class id used in datasets."""
        return self._entries.index(self.get(key))


def _parse(data: dict, source: str) -> Catalog:
    try:
        raw = data["objects"]
        entries = [
            CatalogEntry(id=str(o["id"]), name=str(o["name"]), mass_kg=float(o["mass_kg"]), split=o["split"])
            for o in raw
        ]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"malformed catalog {source}: {exc!r}") from exc
    for e in entries:
        if e.split not in SPLITS:
            raise ValueError(f"catalog {source}: object {e.key} has split {e.split!r}, expected one of {SPLITS}")
        if not e.mass_kg > 0:
            raise ValueError(f"catalog {source}: object {e.key} has non-positive mass {e.mass_kg}")
    return Catalog(entries)


@lru_cache(maxsize=8)
def _load_cached(path: str) -> Catalog:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"YCB catalog not found: {p}")
    return _parse(json.loads(p.read_text()), str(p))


def load_catalog(path: str | os.PathLike | None = None) -> Catalog:
    """Load the catalog (``HGAC_YCB_CATALOG`` or the repository's ``assets/ycb/catalog.json``)."""
    if path is None:
        path = os.environ.get("HGAC_YCB_CATALOG", DEFAULT_CATALOG_PATH)
    return _load_cached(str(Path(path).resolve()))

"""Parallel import of many objects with a progress bar; failures are collected, not fatal."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

from sim.assets.catalog import CatalogEntry
from sim.assets.importer import ImportConfig, import_object


def install_objects(
    entries: Sequence[CatalogEntry],
    source_root: Path,
    config: ImportConfig | None = None,
    workers: int | None = None,
    force: bool = False,
    install_root: Path | None = None,
) -> dict[str, dict | Exception]:
    """Import ``entries``; returns key -> meta dict, or the exception that stopped that object.

    CoACD is single-threaded, so objects run in ``workers`` processes (default: CPU count).
    The slowest meshes are started first so the pool drains evenly.
    """
    config = config or ImportConfig()
    workers = max(1, min(workers or os.cpu_count() or 1, len(entries)))
    results: dict[str, dict | Exception] = {}
    # big files take longest in CoACD; start them first
    order = sorted(
        entries,
        key=lambda e: -((Path(source_root) / e.key / "google_16k" / "textured.obj").stat().st_size
                        if (Path(source_root) / e.key / "google_16k" / "textured.obj").is_file() else 0),
    )
    bar = tqdm(total=len(order), desc="importing YCB objects", unit="obj")
    if workers == 1:
        for e in order:
            bar.set_postfix_str(e.key)
            try:
                results[e.key] = import_object(e, source_root, config, install_root, force)
            except Exception as exc:  # reported per object; the others still import
                results[e.key] = exc
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(import_object, e, source_root, config, install_root, force): e for e in order}
            for fut in as_completed(futures):
                e = futures[fut]
                try:
                    results[e.key] = fut.result()
                except Exception as exc:
                    results[e.key] = exc
                bar.set_postfix_str(e.key)
                bar.update()
    bar.close()
    return {e.key: results[e.key] for e in entries}

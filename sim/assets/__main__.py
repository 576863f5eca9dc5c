"""``python -m sim.assets``: install, download and list the YCB objects.

    python -m sim.assets install --from DIR [--objects KEY ...] [--workers N] [--force]
    python -m sim.assets download [--objects KEY ...]
    python -m sim.assets list
    python -m sim.assets verify [--objects KEY ...]

``verify`` re-hashes every file of the installed objects against the SHA-256s their import recorded (``list``
does the same and also shows the catalog); exit code 0 when every object asked for is installed and intact, 1
when one is damaged or missing (repair: ``install --from DIR --objects KEY --force``), 2 for an unknown key.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.assets.cache import cache_root, ycb_install_dir
from sim.assets.catalog import load_catalog
from sim.assets.errors import AssetError, AssetNotInstalledError, DownloadError
from sim.assets.importer import ImportConfig, verify_installed
from sim.assets.install import install_objects


def _add_import_options(p: argparse.ArgumentParser) -> None:
    d = ImportConfig()
    p.add_argument("--objects", nargs="*", default=None, help="object keys (default: all 21)")
    p.add_argument("--workers", type=int, default=None, help="parallel imports (default: CPU count)")
    p.add_argument("--force", action="store_true", help="re-import objects that are already installed")
    p.add_argument("--texture-size", type=int, default=d.texture_size)
    p.add_argument("--coacd-threshold", type=float, default=d.coacd_threshold)
    p.add_argument("--coacd-max-hull-vertices", type=int, default=d.coacd_max_hull_vertices)


def _config(args) -> ImportConfig:
    return ImportConfig(
        texture_size=args.texture_size,
        coacd_threshold=args.coacd_threshold,
        coacd_max_hull_vertices=args.coacd_max_hull_vertices,
    )


def _verify(keys: list[str]) -> int:
    from hgac.io import sha256_file

    bad = []
    for key in keys:
        try:
            meta = verify_installed(key)
        except AssetNotInstalledError:
            bad.append(key)
            print(f"  {key:<26} missing")
            continue
        except AssetError as exc:
            bad.append(key)
            print(f"  {key:<26} DAMAGED: {exc}")
            continue
        unverified = "" if "files_sha256" in meta else " (installed before hashes were recorded: presence only)"
        # verify_installed caches hashes per process; hash once more from disk so a file changed since is caught
        folder = ycb_install_dir() / key
        changed = [n for n, h in (meta.get("files_sha256") or {}).items() if sha256_file(folder / n) != h]
        if changed:
            bad.append(key)
            print(f"  {key:<26} DAMAGED: {', '.join(changed)} changed")
        else:
            print(f"  {key:<26} ok{unverified}")
    print(f"{len(keys) - len(bad)} of {len(keys)} objects intact in {ycb_install_dir()}")
    if bad:
        print(f"error: {len(bad)} object(s) damaged or missing: python -m sim.assets install --from DIR --objects "
              f"{' '.join(bad)} --force", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.assets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p_install = sub.add_parser("install", help="import meshes from a folder in the official YCB layout")
    p_install.add_argument("--from", dest="source", required=True, type=Path,
                           help="folder holding <key>/google_16k/textured.obj for each object")
    _add_import_options(p_install)
    p_dl = sub.add_parser("download", help="fetch the official google_16k archives, then install them")
    _add_import_options(p_dl)
    p_dl.add_argument("--base-url", default=None, help="mirror of the YCB data folder")
    p_dl.add_argument("--timeout", type=float, default=10.0, help="network timeout per request, seconds")
    sub.add_parser("list", help="show which objects are installed")
    p_verify = sub.add_parser("verify", help="check the installed objects' files against their recorded hashes")
    p_verify.add_argument("--objects", nargs="*", default=None, help="object keys (default: all 21)")
    args = parser.parse_args(argv)

    catalog = load_catalog()
    try:
        if args.command == "list":
            root = ycb_install_dir()
            print(f"asset cache: {root}")
            damaged = 0
            for e in catalog:
                try:
                    meta = verify_installed(e.key)
                    state = f"installed ({meta['n_hulls']} hulls)" + ("" if "files_sha256" in meta else
                                                                     ", unverified: `install` records its hashes")
                except AssetNotInstalledError:
                    state = "missing"
                except AssetError as exc:
                    damaged += 1
                    state = f"DAMAGED: {exc}"
                print(f"  {e.key:<26} {e.split:<8} {e.mass_kg:7.4f} kg  {state}")
            return 1 if damaged else 0
        entries = catalog.resolve(args.objects)
        if args.command == "verify":
            return _verify([e.key for e in entries])
        if args.command == "download":
            from sim.assets.download import YCB_BASE_URL, download_archive

            dest = cache_root() / "sources" / "ycb"
            dest.mkdir(parents=True, exist_ok=True)
            for e in entries:
                print(f"downloading {e.key} ...", flush=True)
                download_archive(e.key, dest, args.base_url or YCB_BASE_URL, timeout_s=args.timeout)
            source = dest
        else:
            source = args.source
            if not source.is_dir():
                raise AssetError(f"--from {source}: not a folder")
        results = install_objects(entries, source, _config(args), workers=args.workers, force=args.force)
    except (AssetError, KeyError) as exc:
        print(f"error: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        return 2 if isinstance(exc, (DownloadError, KeyError)) else 1  # an unknown key, an unreachable server
    failed = [k for k, r in results.items() if isinstance(r, Exception)]
    for k in failed:
        print(f"error: {k}: {results[k]}", file=sys.stderr)
    print(f"installed {len(results) - len(failed)}/{len(results)} objects into {ycb_install_dir()}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Load installed objects: what a scene builder or a ground-truth sampler needs of one YCB object."""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from sim.assets.cache import ycb_install_dir
from sim.assets.catalog import CatalogEntry, load_catalog
from sim.assets.errors import INSTALL_HINT, AssetError, AssetNotInstalledError
from sim.assets.importer import load_hulls, verify_installed
from sim.geometry.mesh import face_areas


@dataclass(frozen=True, eq=False)
class ObjectAsset:
    """One installed YCB object. All geometry is in the OBJ frame, in metres."""

    entry: CatalogEntry
    folder: Path
    mass: float
    """kg"""
    com: np.ndarray
    """(3,) centre of mass, OBJ frame."""
    inertia: np.ndarray
    """(3, 3) inertia about the COM, OBJ axes, kg m^2."""
    surface_vertices: np.ndarray
    """(V, 3) float64 vertices of the closed surface mesh."""
    surface_faces: np.ndarray
    """(F, 3) int64 triangles of the surface mesh."""
    hulls: tuple[tuple[np.ndarray, np.ndarray], ...]
    """Convex collision parts as (vertices (n, 3), faces (m, 3))."""

    @property
    def key(self) -> str:
        return self.entry.key

    @property
    def visual_mesh_path(self) -> Path:
        return self.folder / "visual.obj"

    @property
    def texture_path(self) -> Path:
        return self.folder / "texture.png"

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds of the surface, OBJ frame."""
        return np.stack([self.surface_vertices.min(0), self.surface_vertices.max(0)])

    @property
    def radius(self) -> float:
        """Largest distance of a surface vertex from the COM, metres."""
        return float(np.linalg.norm(self.surface_vertices - self.com, axis=1).max())

    @cached_property
    def cumulative_face_area(self) -> np.ndarray:
        """Running sum of the surface's triangle areas (m^2), for area-uniform sampling."""
        return np.cumsum(face_areas(self.surface_vertices, self.surface_faces))

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.surface_vertices, self.surface_faces, process=False)


@lru_cache(maxsize=64)
def _load(key: str, root: str) -> ObjectAsset:
    entry = load_catalog().get(key)
    folder = Path(root) / entry.key
    meta = verify_installed(entry.key, Path(root))  # a damaged file is an error here, not a wrong sample later
    try:
        with np.load(folder / "surface.npz") as z:
            vertices, faces = z["vertices"], z["faces"]
        hulls = tuple(load_hulls(folder / "collision.npz"))
        mass, com, inertia = meta["mass_kg"], meta["com_m"], meta["inertia_kgm2"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:  # a truncated .npz: BadZipFile
        raise AssetError(f"installed object {entry.key!r} is damaged: cannot read {folder} ({type(exc).__name__}: "
                         f"{exc}); re-run `python -m sim.assets install --force`") from exc
    for a in (vertices, faces):
        a.setflags(write=False)
    return ObjectAsset(entry=entry, folder=folder, mass=float(mass), com=np.asarray(com, dtype=np.float64),
                       inertia=np.asarray(inertia, dtype=np.float64), surface_vertices=vertices,
                       surface_faces=faces, hulls=hulls)


def load_object(key: str, install_root: Path | None = None) -> ObjectAsset:
    """Load an installed object by key (``025_mug``), name (``mug``) or id (``025``)."""
    root = Path(install_root or ycb_install_dir()).resolve()
    return _load(load_catalog().get(key).key, str(root))


def missing_objects(keys=None, install_root: Path | None = None) -> list[str]:
    """Keys of catalog objects (all, or ``keys``) that are not installed."""
    root = Path(install_root or ycb_install_dir())
    return [e.key for e in load_catalog().resolve(keys) if not (root / e.key / "meta.json").is_file()]


def require_installed(keys=None, install_root: Path | None = None) -> None:
    """Raise :class:`AssetNotInstalledError` listing every missing object."""
    missing = missing_objects(keys, install_root)
    if missing:
        root = Path(install_root or ycb_install_dir())
        raise AssetNotInstalledError(
            f"{len(missing)} YCB object(s) not installed in {root}: {', '.join(missing)}\n{INSTALL_HINT}"
        )

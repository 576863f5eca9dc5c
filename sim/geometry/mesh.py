"""Small geometry utilities on numpy arrays (metres)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area of each triangle (F,), in squared units of ``vertices``."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def point_to_mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                           candidates: int = 16) -> np.ndarray:
    """Unsigned distance (N,) from each point to a triangle mesh, in the points' units.

    Exact point-triangle distances over the ``candidates`` triangles whose centroids are
    nearest; exact for points on or near the surface of a mesh with fine, even triangles (the
    YCB scans), an upper bound otherwise.
    """
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    k = min(candidates, len(tri))
    _, idx = cKDTree(tri.mean(axis=1)).query(points, k=k)
    idx = idx.reshape(len(points), k)
    best = np.full(len(points), np.inf)
    for j in range(k):
        closest = trimesh.triangles.closest_point(tri[idx[:, j]], points)
        best = np.minimum(best, np.linalg.norm(closest - points, axis=1))
    return best

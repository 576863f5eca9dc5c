"""Input checks and de-duplication of point clouds for the grasp planners.

Every array here is in the world frame, in metres, unless stated otherwise.
"""

from __future__ import annotations

import numpy as np


def as_cloud(cloud: np.ndarray, name: str = "cloud") -> np.ndarray:
    """``cloud`` as a float64 (N, 3) array, or a ``ValueError`` naming what is wrong with it.

    Rejects anything that is not (N, 3), an empty cloud and non-finite coordinates.
    """
    try:
        points = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric (N, 3) array: {e}") from None
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ValueError(f"{name} is empty (0 points)")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} point(s) with NaN or inf coordinates "
                         f"(first at row {int(np.argmax(bad))})")
    return points


def as_normals(normals: np.ndarray, n_points: int, name: str = "normals") -> np.ndarray:
    """``normals`` as unit float64 (n_points, 3) vectors, or a ``ValueError``.

    Rejects a shape other than the cloud's, non-finite values and (near-)zero vectors.
    """
    try:
        n = np.asarray(normals, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric (N, 3) array: {e}") from None
    if n.shape != (n_points, 3):
        raise ValueError(f"{name} must have the cloud's shape ({n_points}, 3), got {n.shape}")
    if not np.isfinite(n).all():
        raise ValueError(f"{name} contain NaN or inf")
    length = np.linalg.norm(n, axis=1)
    if (length < 1e-9).any():
        raise ValueError(f"{name} contain {int((length < 1e-9).sum())} zero-length vector(s)")
    return n / length[:, None]


def as_point3(value: np.ndarray, name: str) -> np.ndarray:
    """A finite (3,) float64 vector, or a ``ValueError``."""
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric (3,) vector: {e}") from None
    if v.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name} has NaN or inf: {v}")
    return v


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (sorted, int64) of one point per occupied cube of side ``voxel`` (metres).

    The kept point of a cube is the first one of the input that falls in it, so the result is an
    actual input point (its normal stays valid) and does not depend on anything but the input
    order. Exact duplicates (clouds padded to a fixed size by repeating points) always collapse
    to one point; ``voxel <= 0`` removes exact duplicates only.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    key = np.floor(points / voxel).astype(np.int64) if voxel > 0 else points
    order = np.lexsort(key.T[::-1])  # stable: equal keys stay in input order
    ordered = key[order]
    first = np.r_[True, (ordered[1:] != ordered[:-1]).any(axis=1)]
    return np.sort(order[first])

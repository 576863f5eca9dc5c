"""Surface normals of point clouds: PCA over nearest neighbours, then a consistent orientation.

World frame, metres. Two ways to choose each normal's sign:

* **towards a viewpoint** (``viewpoint`` = the camera position): right for a single-view
  (partial) cloud, whose every point was seen from there, so its outward normal faces the camera.
* **outward, by propagation** (no viewpoint): for a full cloud (completed, or sampled from the
  ground-truth mesh), where no single viewpoint saw everything. Following Hoppe et al. 1992
  ("Surface reconstruction from unorganized points"), the signs are made consistent along a
  minimum spanning tree of the kNN graph weighted by ``1 - |n_i . n_j|`` (so the propagation
  prefers to cross between nearly parallel normals and goes around sharp edges where it can) plus
  ``ACROSS_WEIGHT * max(|n_i . d|, |n_j . d|)`` (d: the edge's unit direction; an edge along the
  normals leads through a thin wall to its other side, where the orientation flips, so the tree
  should rather go around the rim), starting, in every connected part of the graph, at its point
  farthest from the cloud's centroid, whose normal is set to point away from the centroid: on any
  closed surface that point's outward normal does.

  Limitation: a wall thinner than the point spacing (a mug's 5 mm wall in a 2048-point cloud) is
  one surface to the PCA; both of its sides then get the outer side's orientation (measured: the
  inner wall of a 4 cm mug is oriented wrongly at 2048 and 4000 points, mostly right at 8000).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from sim.planning.cloud import as_cloud, as_point3

ACROSS_WEIGHT = 1.0
"""Extra MST edge weight per unit of ``|n . d|`` (d: the edge's unit direction): see orient_outward."""
DEFAULT_K = 16
"""Neighbours (the point itself included) of the PCA fit."""


def pca_normals(points: np.ndarray, k: int = DEFAULT_K, tree: cKDTree | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unoriented unit normals (N, 3), surface variation (N,) and the kNN indices (N, k).

    The normal is the covariance eigenvector of least eigenvalue over each point's ``k`` nearest
    neighbours (itself included); the surface variation ``l0 / (l0 + l1 + l2)`` is 0 on a plane
    and at most 1/3. ``points`` must be (N, 3) with N >= 3; duplicates should be removed first
    (a neighbourhood of identical points has no defined normal). ``tree``: a ``cKDTree`` of ``points``
    already built (it is built here otherwise).
    """
    n = len(points)
    k = int(min(k, n))
    _, nn = (cKDTree(points) if tree is None else tree).query(points, k=k)
    nn = np.asarray(nn, dtype=np.int64).reshape(n, k)
    q = points[nn]
    q = q - q.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    w, v = np.linalg.eigh(cov)
    normals = np.ascontiguousarray(v[:, :, 0])
    variation = w[:, 0] / np.maximum(w.sum(axis=1), 1e-30)
    return normals, variation, nn


def orient_towards(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """``normals`` flipped where needed so that each points towards ``viewpoint`` (3,)."""
    s = np.einsum("ij,ij->i", normals, viewpoint[None, :] - points)
    return np.where((s < 0)[:, None], -normals, normals)


def orient_outward(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """``normals`` (unoriented, unit) given consistent, outward signs by MST propagation.

    ``neighbours`` (N, k) are kNN indices (a point's own index may be among them). See the module
    docstring for the method.
    """
    n, k = neighbours.shape
    if k > 1 and (neighbours[:, 0] == np.arange(n)).all():  # each point first among its own neighbours
        # (always so for distinct points): the same edges as below, the rows' gathers as repeats
        rows = np.repeat(np.arange(n), k - 1)
        cols = np.ascontiguousarray(neighbours[:, 1:]).reshape(-1)
        p_rows, n_rows = np.repeat(points, k - 1, axis=0), np.repeat(normals, k - 1, axis=0)
    else:
        rows = np.repeat(np.arange(n), k)
        cols = neighbours.reshape(-1)
        keep = rows != cols
        rows, cols = rows[keep], cols[keep]
        p_rows, n_rows = points[rows], normals[rows]
    # Riemannian-graph weight 1 - |n_i . n_j| (Hoppe et al.), plus a cost for edges that run along
    # the normals rather than along the surface (from one side of a thin wall to the other); the
    # small constant keeps exactly parallel pairs as edges (a sparse graph drops explicit zeros)
    n_cols = normals[cols]
    offset = points[cols] - p_rows
    offset /= np.maximum(np.linalg.norm(offset, axis=1), 1e-12)[:, None]
    across = np.maximum(np.abs(np.einsum("ij,ij->i", n_rows, offset)),
                        np.abs(np.einsum("ij,ij->i", n_cols, offset)))
    weight = 1.0 - np.abs(np.einsum("ij,ij->i", n_rows, n_cols)) + ACROSS_WEIGHT * across + 1e-6
    graph = coo_matrix((weight, (rows, cols)), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(graph)
    n_parts, label = connected_components(tree, directed=False)
    centroid = points.mean(axis=0)
    dist = np.linalg.norm(points - centroid, axis=1)
    # root of every part: its point farthest from the centroid (ties -> lowest index)
    order = np.lexsort((np.arange(n), -dist, label))
    first = np.r_[True, label[order][1:] != label[order][:-1]]
    roots = order[first]
    # join the parts' roots to one virtual node (index n) so that a single BFS reaches everything
    t = tree.tocoo()
    r = np.concatenate([t.row, np.full(n_parts, n)])
    c = np.concatenate([t.col, roots])
    forest = coo_matrix((np.ones(len(r)), (r, c)), shape=(n + 1, n + 1)).tocsr()
    _, pred = breadth_first_order(forest, n, directed=False, return_predecessors=True)
    pred = pred.astype(np.int64)
    # sign of each node relative to its parent; a root's relative to "away from the centroid"
    sign = np.ones(n + 1)
    child = np.arange(n)
    parent = pred[child]
    is_root = parent == n
    rel = np.einsum("ij,ij->i", normals[child[~is_root]], normals[parent[~is_root]])
    sign[child[~is_root]] = np.where(rel < 0, -1.0, 1.0)
    away = np.einsum("ij,ij->i", normals[roots], points[roots] - centroid)
    sign[roots] = np.where(away < 0, -1.0, 1.0)
    # product of the relative signs along each node's path to the virtual root, by pointer
    # jumping: log2(depth) vectorised rounds instead of a Python loop over the BFS order
    nxt = pred.copy()
    nxt[n] = -1
    while True:
        active = np.nonzero(nxt >= 0)[0]
        if len(active) == 0:
            break
        up = nxt[active]
        new_sign = sign.copy()
        new_sign[active] = sign[active] * sign[up]
        new_nxt = nxt.copy()
        new_nxt[active] = nxt[up]
        sign, nxt = new_sign, new_nxt
    return normals * sign[:n, None]


def estimate_normals(cloud: np.ndarray, k: int = DEFAULT_K, viewpoint: np.ndarray | None = None) -> np.ndarray:
    """Oriented unit normals (N, 3) of ``cloud`` (N, 3), world frame, metres.

    PCA over the ``k`` nearest neighbours (the point included). With ``viewpoint`` (the camera
    position, world frame) every normal points towards it, which is right for a single-view cloud;
    without, normals point outward, made consistent by minimum-spanning-tree propagation (see the
    module docstring), which is right for a full cloud of a closed or cup-like surface.
    Needs at least 3 points and ``k >= 3``; remove duplicate points first (see
    :func:`sim.planning.cloud.voxel_downsample`).
    """
    points = as_cloud(cloud)
    if k < 3:
        raise ValueError(f"k must be >= 3 neighbours, got {k}")
    if len(points) < 3:
        raise ValueError(f"cloud needs at least 3 points for normals, got {len(points)}")
    normals, _, nn = pca_normals(points, k)
    if viewpoint is not None:
        return orient_towards(points, normals, as_point3(viewpoint, "viewpoint"))
    return orient_outward(points, normals, nn)

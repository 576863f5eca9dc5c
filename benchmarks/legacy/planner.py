"""The grasp planners as they were before their speed rewrite: a frozen, slow copy for side-by-side timing.

``plan_reference(planner, cloud, rng, ...)`` runs the pipeline the hgac 0.1 benchmark tables were made with, for
an :class:`~sim.planning.AntipodalPlanner` or :class:`~sim.planning.OneSidedPlanner` and its config. Every stage
that the fast path rewrote is copied here verbatim: cloud preparation with the normals (PCA, MST orientation),
the antipodal pair search, pad corridor check (per pair) and candidate expansion, the one-sided axis
neighbourhoods and slab extents, the flat ``Candidates`` arrays, the table test, the swept-hand collision check
and the ranking. What it imports from the planners' modules was not changed by that rewrite (input checks and
voxel reduction, ``PreparedCloud``, ``ApproachFrames``, ``seed_offsets``, ``_best_per_group``, the
``HandModel``'s compiled boxes, ``Grasp``); an edit there changes both paths alike.

It is not part of the package's behaviour: ``tests/golden/planning.json`` holds what it returned (written by
``tests/golden/make_golden.py``, bit-for-bit equal to the fast planners there), and the planner tests compare
with that file. ``python -m benchmarks.planning_speed --compare`` times both side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from sim.planning.antipodal import _best_per_group
from sim.planning.base import ApproachFrames, PlannerConfig, PreparedCloud, seed_offsets, weighted_distance
from sim.planning.cloud import as_cloud, as_normals, as_point3, voxel_downsample
from sim.planning.collision import HandModel
from sim.planning.grasp import Grasp
from sim.planning.normals import ACROSS_WEIGHT, DEFAULT_K


@dataclass
class Candidates:
    """The old flat candidate arrays: every candidate's rotation and TCP built up front."""

    rotation: np.ndarray
    tcp: np.ndarray
    opening: np.ndarray
    contact_width: np.ndarray
    depth: np.ndarray
    terms: dict[str, np.ndarray]

    @staticmethod
    def empty() -> Candidates:
        z = np.zeros(0)
        return Candidates(np.zeros((0, 3, 3)), np.zeros((0, 3)), z, z, z, {})

    def __len__(self) -> int:
        return len(self.tcp)


def plan_reference(planner, cloud: np.ndarray, rng: np.random.Generator, *, normals: np.ndarray | None = None,
                   viewpoint: np.ndarray | None = None, table_height: float = 0.0) -> list[Grasp]:
    """What ``planner.plan(cloud, rng, ...)`` returned before the speed work (same arguments)."""
    cfg = planner.config
    prepared = _prepare_cloud(cloud, normals, viewpoint, table_height, cfg)
    if prepared is None:
        return []
    if planner.name == "antipodal":
        cands = _antipodal_candidates(planner, prepared, rng)
    elif planner.name == "one-sided":
        cands = _one_sided_candidates(planner, prepared, rng)
    else:
        raise ValueError(f"no reference implementation of planner {planner.name!r}")
    return _rank_candidates(cands, prepared, planner.hand, planner.score_weights(), cfg.w_support, table_height,
                            cfg, planner.name)


# ---------------------------------------------------------------------------------- cloud and normals
def _prepare_cloud(cloud: np.ndarray, normals: np.ndarray | None, viewpoint: np.ndarray | None,
                  table_height: float, config: PlannerConfig) -> PreparedCloud | None:
    """Validate the inputs, reduce the cloud to voxels and get its normals; None if too few points.

    Raises ``ValueError`` for an empty, non-finite or non-(N, 3) cloud, normals of another shape,
    a malformed viewpoint or a non-finite table height.
    """
    points = as_cloud(cloud)
    given = None if normals is None else as_normals(normals, len(points))
    view = None if viewpoint is None else as_point3(viewpoint, "viewpoint")
    if not math.isfinite(table_height):
        raise ValueError(f"table_height must be finite, got {table_height}")
    obstacles = points[voxel_downsample(points, 0.0)]
    keep = voxel_downsample(points, config.voxel_size)
    points = points[keep]
    if len(points) < config.min_points:
        return None
    if given is not None:
        nrm = given[keep]
    else:
        nrm, _, nn = _pca_normals(points, config.normal_k)
        nrm = _orient_towards(points, nrm, view) if view is not None else _orient_outward(points, nrm, nn)
    centroid = points.mean(axis=0)
    radius = float(weighted_distance(points - centroid, config.vertical_weight).max())
    return PreparedCloud(points, obstacles, nrm, centroid, max(radius, 1e-6), config.vertical_weight)



def _pca_normals(points: np.ndarray, k: int = DEFAULT_K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unoriented unit normals (N, 3), surface variation (N,) and the kNN indices (N, k).

    The normal is the covariance eigenvector of least eigenvalue over each point's ``k`` nearest
    neighbours (itself included); the surface variation ``l0 / (l0 + l1 + l2)`` is 0 on a plane
    and at most 1/3. ``points`` must be (N, 3) with N >= 3; duplicates should be removed first
    (a neighbourhood of identical points has no defined normal).
    """
    n = len(points)
    k = int(min(k, n))
    _, nn = cKDTree(points).query(points, k=k)
    nn = np.asarray(nn, dtype=np.int64).reshape(n, k)
    q = points[nn]
    q = q - q.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    w, v = np.linalg.eigh(cov)
    normals = np.ascontiguousarray(v[:, :, 0])
    variation = w[:, 0] / np.maximum(w.sum(axis=1), 1e-30)
    return normals, variation, nn


def _orient_towards(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray) -> np.ndarray:
    """``normals`` flipped where needed so that each points towards ``viewpoint`` (3,)."""
    s = np.einsum("ij,ij->i", normals, viewpoint[None, :] - points)
    return np.where((s < 0)[:, None], -normals, normals)


def _orient_outward(points: np.ndarray, normals: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """``normals`` (unoriented, unit) given consistent, outward signs by MST propagation.

    ``neighbours`` (N, k) are kNN indices (a point's own index may be among them). See the module
    docstring for the method.
    """
    n = len(points)
    rows = np.repeat(np.arange(n), neighbours.shape[1])
    cols = neighbours.reshape(-1)
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    # Riemannian-graph weight 1 - |n_i . n_j| (Hoppe et al.), plus a cost for edges that run along
    # the normals rather than along the surface (from one side of a thin wall to the other); the
    # small constant keeps exactly parallel pairs as edges (a sparse graph drops explicit zeros)
    offset = points[cols] - points[rows]
    offset /= np.maximum(np.linalg.norm(offset, axis=1), 1e-12)[:, None]
    across = np.maximum(np.abs(np.einsum("ij,ij->i", normals[rows], offset)),
                        np.abs(np.einsum("ij,ij->i", normals[cols], offset)))
    weight = 1.0 - np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols])) + ACROSS_WEIGHT * across + 1e-6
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



# ------------------------------------------------------------------------------------------ antipodal
def _contact_pairs(planner, prepared: PreparedCloud, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cfg = planner.config
    pts, nrm = prepared.points, prepared.normals
    n = len(pts)
    seeds = rng.choice(n, size=min(cfg.n_seeds, n), replace=False)
    reach2 = (planner.gripper.max_opening - 2 * cfg.min_clearance) ** 2
    min2 = max(cfg.min_contact_width, 1e-9) ** 2
    cos_cone = math.cos(math.radians(cfg.friction_cone_deg))
    rows, cols = [], []
    for b, length2, (along,) in seed_offsets(pts, pts[seeds], nrm[seeds]):
        inward = -along  # (p2 - p1) . (-n1)
        ok = inward * inward >= cos_cone * cos_cone * length2
        if cfg.signed_normals:
            ok &= inward > 0
        ok &= (length2 <= reach2) & (length2 >= min2)
        r, c = np.nonzero(ok)
        rows.append(seeds[b + r])
        cols.append(c)
    i, j = np.concatenate(rows), np.concatenate(cols)
    d = pts[j] - pts[i]
    u = d / np.linalg.norm(d, axis=1)[:, None]
    cos1 = -np.einsum("ij,ij->i", u, nrm[i])
    cos2 = np.einsum("ij,ij->i", u, nrm[j])
    if not cfg.signed_normals:
        cos1, cos2 = np.abs(cos1), np.abs(cos2)
    keep = (cos1 >= cos_cone) & (cos2 >= cos_cone)
    i, j, u, cos1, cos2 = i[keep], j[keep], u[keep], cos1[keep], cos2[keep]
    top = _best_per_group(i, -(cos1 + cos2), j, 2 * cfg.partners_per_seed)
    i, j, u, cos1, cos2 = i[top], j[top], u[top], cos1[top], cos2[top]
    keep = _corridors_free(planner, pts, pts[i], pts[j], u)
    i, j = i[keep], j[keep]
    ang = np.arccos(np.clip(cos1[keep], -1, 1)) + np.arccos(np.clip(cos2[keep], -1, 1))
    antipodality = 1.0 - ang / (2 * math.radians(cfg.friction_cone_deg))
    if len(i) == 0:
        return i, j, antipodality
    sel = _best_per_group(i, -antipodality, j, cfg.partners_per_seed)
    i, j, antipodality = i[sel], j[sel], antipodality[sel]
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    _, once = np.unique(lo * n + hi, return_index=True)
    once = np.sort(once)
    return i[once], j[once], antipodality[once]


def _corridors_free(planner, pts: np.ndarray, p1: np.ndarray, p2: np.ndarray, u: np.ndarray) -> np.ndarray:
    cfg, g = planner.config, planner.gripper
    half = g.pad_size / 2
    lo, hi = cfg.collision_margin, cfg.clearance + g.pad_thickness
    ok = np.ones(len(p1), dtype=bool)
    if len(p1) == 0:
        return ok
    tree = cKDTree(pts)
    reach = math.hypot(hi, half * math.sqrt(2))
    k = min(len(pts), 128)
    for contact, sign in ((p1, -1.0), (p2, 1.0)):
        dist, idx = tree.query(contact, k=k, distance_upper_bound=reach)
        valid = np.isfinite(dist.reshape(len(contact), -1))
        idx = np.where(valid, idx.reshape(len(contact), -1), 0)
        rel = pts[idx] - contact[:, None, :]  # (P, k, 3)
        s = sign * np.einsum("pkj,pj->pk", rel, u)
        lateral2 = np.einsum("pkj,pkj->pk", rel, rel) - s * s
        blocked = valid & (s > lo) & (s < hi) & (lateral2 < half * half)
        ok &= ~blocked.any(axis=1)
    return ok


def _antipodal_candidates(planner, prepared: PreparedCloud, rng: np.random.Generator) -> Candidates:
    cfg = planner.config
    i, j, antipodality = _contact_pairs(planner, prepared, rng)
    if len(i) == 0:
        return Candidates.empty()
    p1, p2 = prepared.points[i], prepared.points[j]
    width = np.linalg.norm(p2 - p1, axis=1)
    centre = 0.5 * (p1 + p2)
    frames = ApproachFrames.about((p2 - p1) / width[:, None], cfg.n_approaches)
    s_idx, k_idx = np.nonzero(frames.approach_z() <= cfg.max_approach_z)
    depths = np.asarray(cfg.depths)
    s_idx = np.repeat(s_idx, len(depths))
    k_idx = np.repeat(k_idx, len(depths))
    depth = np.tile(depths, len(s_idx) // len(depths))
    rot = frames.rotations(s_idx, k_idx)
    tcp = centre[s_idx] + depth[:, None] * rot[:, :, 2]
    opening = np.minimum(width[s_idx] + 2 * cfg.clearance, planner.gripper.max_opening)
    terms = {
        "antipodality": antipodality[s_idx],
        "centering": prepared.centering(centre)[s_idx],
        "top_down": np.maximum(0.0, -rot[:, 2, 2]),
    }
    return Candidates(rot, tcp, opening, width[s_idx], depth, terms)


# ------------------------------------------------------------------------------------------ one-sided
def _axis_neighbourhoods(planner, prepared: PreparedCloud, seeds: np.ndarray, frames: ApproachFrames):
    pts = prepared.points
    half_pad = planner.gripper.pad_size / 2
    reach = float(np.hypot(half_pad, half_pad + max(abs(d) for d in planner.config.depths)))
    rows, cols, coords = [], [], []
    for b, length2, (qx, qu, qv) in seed_offsets(pts, pts[seeds], frames.x, frames.u, frames.v):
        r, c = np.nonzero((np.abs(qx) <= planner.gripper.max_opening) & (length2 - qx ** 2 <= reach ** 2))
        rows.append(b + r)
        cols.append(c)
        coords.append([qx[r, c], qu[r, c], qv[r, c]])
    row, col = np.concatenate(rows), np.concatenate(cols)
    qx, qu, qv = (np.concatenate([c[a] for c in coords]) for a in range(3))
    counts = np.bincount(row, minlength=len(seeds))
    slot = np.arange(len(row)) - np.r_[0, np.cumsum(counts)[:-1]][row]
    shape = (len(seeds), max(int(counts.max()), 1))
    index = np.zeros(shape, dtype=np.int64)
    mask = np.zeros(shape, dtype=bool)
    index[row, slot] = col
    mask[row, slot] = True
    out = []
    for values in (qx, qu, qv):
        a = np.zeros(shape, dtype=np.float32)
        a[row, slot] = values
        out.append(a)
    return index, mask, out[0], out[1], out[2]


def _one_sided_candidates(planner, prepared: PreparedCloud, rng: np.random.Generator) -> Candidates:
    cfg, grip = planner.config, planner.gripper
    pts, nrm = prepared.points, prepared.normals
    n = len(pts)
    seeds = rng.choice(n, size=min(cfg.n_seeds, n), replace=False)
    frames = ApproachFrames.about(-nrm[seeds], cfg.n_approaches)
    s_idx, k_idx = np.nonzero(frames.approach_z() <= cfg.max_approach_z)
    if len(s_idx) == 0:
        return Candidates.empty()
    index, mask, qx, qu, qv = _axis_neighbourhoods(planner, prepared, seeds, frames)
    order = np.argsort(np.where(mask, qx, np.inf), axis=1, kind="stable")
    index, mask, qx, qu, qv = (np.take_along_axis(a, order, axis=1) for a in (index, mask, qx, qu, qv))
    c = frames.cos[k_idx].astype(np.float32)[:, None]
    sn = frames.sin[k_idx].astype(np.float32)[:, None]
    qu_f, qv_f = qu[s_idx], qv[s_idx]
    half_pad = np.float32(grip.pad_size / 2)
    strip = mask[s_idx] & (np.abs(sn * qu_f - c * qv_f) < half_pad)
    hz = c * qu_f + sn * qv_f
    last = index.shape[1] - 1
    rows = np.arange(len(s_idx))
    parts: list[tuple[np.ndarray, ...]] = []
    for depth in cfg.depths:
        slab = strip & (np.abs(hz - np.float32(depth)) < half_pad)
        count = slab.sum(axis=1)
        near = slab.argmax(axis=1)
        far = last - slab[:, ::-1].argmax(axis=1)
        x0 = qx[s_idx, near].astype(np.float64)
        x1 = qx[s_idx, far].astype(np.float64)
        extent = x1 - x0
        ok = (count >= max(cfg.min_support, 1)) & (extent >= cfg.min_extent)
        ok &= extent <= grip.max_opening - 2 * cfg.min_clearance
        f = rows[ok]
        if len(f) == 0:
            continue
        near, far, x0, x1, extent = near[f], far[f], x0[f], x1[f], extent[f]
        x_axis = frames.x[s_idx[f]]
        n_near = nrm[index[s_idx[f], near]]
        n_far = nrm[index[s_idx[f], far]]
        alignment = 0.5 * (np.maximum(0.0, -np.einsum("ij,ij->i", n_near, x_axis))
                           + np.maximum(0.0, np.einsum("ij,ij->i", n_far, x_axis)))
        centre = pts[seeds[s_idx[f]]] + (0.5 * (x0 + x1))[:, None] * x_axis
        parts.append((f, np.full(len(f), depth), extent, alignment, centre))
    if not parts:
        return Candidates.empty()
    f, depth, extent, alignment, centre = (np.concatenate(col) for col in zip(*parts, strict=True))
    rot = frames.rotations(s_idx[f], k_idx[f])
    tcp = centre + depth[:, None] * rot[:, :, 2]
    if cfg.open_fully:
        opening = np.full(len(f), grip.max_opening)
    else:
        opening = np.minimum(extent + 2 * cfg.clearance, grip.max_opening)
    terms = {"alignment": alignment, "centering": prepared.centering(centre),
             "top_down": np.maximum(0.0, -rot[:, 2, 2])}
    return Candidates(rot, tcp, opening, extent, depth, terms)


# ------------------------------------------------------------------------------------- check and rank
_BLOCK_ELEMENTS = 1 << 15


def _table_clear(hand: HandModel, rotation: np.ndarray, tcp: np.ndarray, opening: np.ndarray,
                 table_height: float) -> np.ndarray:
    boxes = hand.boxes(opening)
    origin_z = tcp[:, 2] - hand.tcp_offset * rotation[:, 2, 2]
    rz = rotation[:, 2, :]
    ends = boxes * rz[:, None, None, :]
    lowest = origin_z[:, None] + ends.min(axis=2).sum(axis=2)
    return (lowest >= table_height + hand.table_margin).all(axis=1)


def _check_cloud(hand: HandModel, points: np.ndarray, rotation: np.ndarray, tcp: np.ndarray, opening: np.ndarray,
                 chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = len(tcp)
    free = np.zeros(m, dtype=bool)
    support = np.zeros(m, dtype=np.int64)
    coverage = np.zeros(m)
    if m == 0:
        return free, support, coverage
    tests = hand._tests
    pts = np.ascontiguousarray(points, dtype=np.float32)
    w = np.minimum(np.asarray(opening, dtype=np.float64), hand.gripper.max_opening)
    half_w = (0.5 * w).astype(np.float32)
    x_lo = [(t.x_base[0] + t.x_rate[0] * w).astype(np.float32) for t in tests]
    x_hi = [(t.x_base[1] + t.x_rate[1] * w).astype(np.float32) for t in tests]
    half_pad = hand.gripper.pad_size / 2
    cells = hand.support_grid
    to_cell = cells / (2 * half_pad)
    for s in range(0, m, chunk):
        e = min(s + chunk, m)
        rot = rotation[s:e]
        origin = tcp[s:e] - hand.tcp_offset * rot[:, :, 2]
        shift = np.einsum("mi,mij->mj", origin, rot).astype(np.float32)
        axes = [np.ascontiguousarray(rot[:, :, a].T, dtype=np.float32) for a in range(3)]
        alive = np.arange(e - s)
        count = np.zeros(e - s, dtype=np.int64)
        occupied = np.zeros((e - s, cells * cells), dtype=bool)
        block = max(16, _BLOCK_ELEMENTS // (e - s))
        for b in range(0, len(pts), block):
            if len(alive) == 0:
                break
            p = pts[b:b + block]
            sh = shift[alive]
            x = p @ axes[0][:, alive] - sh[:, 0]
            y = p @ axes[1][:, alive] - sh[:, 1]
            z = p @ axes[2][:, alive] - sh[:, 2]
            ax, ay = np.abs(x), np.abs(y)
            hit = np.zeros(x.shape, dtype=bool)
            for t, lo, hi in zip(tests, x_lo, x_hi, strict=True):
                xs = ax if t.mirrored else x
                inside = (xs >= lo[s + alive]) & (xs <= hi[s + alive]) & (ay <= t.y_half)
                inside &= (z >= t.z_lo) & (z <= t.z_hi)
                hit |= inside
            zc = z - np.float32(hand.tcp_offset)
            between = (ax < half_w[s + alive]) & (ay <= half_pad) & (np.abs(zc) <= half_pad)
            rows, cols = np.nonzero(between)
            if len(cols):
                count[alive] += np.bincount(cols, minlength=len(alive))
                iy = np.clip(((y[rows, cols] + half_pad) * to_cell).astype(np.int64), 0, cells - 1)
                iz = np.clip(((zc[rows, cols] + half_pad) * to_cell).astype(np.int64), 0, cells - 1)
                occupied[alive[cols], iy * cells + iz] = True
            alive = alive[~hit.any(axis=0)]
        free[s + alive] = True
        support[s + alive] = count[alive]
        coverage[s + alive] = occupied[alive].sum(axis=1) / (cells * cells)
    return free, support, coverage


def _rank_candidates(cands: Candidates, prepared: PreparedCloud, hand: HandModel, weights: dict[str, float],
                     w_support: float, table_height: float, config: PlannerConfig, planner: str) -> list[Grasp]:
    if len(cands) == 0:
        return []
    ok = cands.rotation[:, 2, 2] <= config.max_approach_z + 1e-12
    ok &= _table_clear(hand, cands.rotation, cands.tcp, cands.opening, table_height)
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return []
    pre = np.zeros(len(idx))
    for name, w in weights.items():
        pre += w * cands.terms[name][idx]
    bound = pre + w_support
    order = np.argsort(-bound, kind="stable")[: config.max_candidates]
    kept_pos: list[np.ndarray] = []
    kept_score: list[np.ndarray] = []
    kept_support: list[np.ndarray] = []
    kept_cover: list[np.ndarray] = []
    best: np.ndarray = np.zeros(0)
    k = config.max_grasps
    for s in range(0, len(order), config.chunk_size):
        if len(best) >= k and best[k - 1] >= bound[order[s]]:
            break
        pos = order[s:s + config.chunk_size]
        c = idx[pos]
        free, support, cover = _check_cloud(hand, prepared.obstacles, cands.rotation[c], cands.tcp[c],
                                            cands.opening[c], chunk=config.chunk_size)
        good = free & (support >= config.min_support)
        if not good.any():
            continue
        score = pre[pos[good]] + w_support * cover[good]
        kept_pos.append(pos[good])
        kept_score.append(score)
        kept_support.append(support[good])
        kept_cover.append(cover[good])
        best = np.sort(np.concatenate([best, score]))[::-1][:k]
    if not kept_pos:
        return []
    pos = np.concatenate(kept_pos)
    score = np.concatenate(kept_score)
    support = np.concatenate(kept_support)
    cover = np.concatenate(kept_cover)
    rank = np.lexsort((pos, -score))[:k]
    grasps = []
    for r in rank:
        c = idx[pos[r]]
        details = {name: float(cands.terms[name][c]) for name in weights}
        details.update(support=float(cover[r]), support_points=float(support[r]), depth=float(cands.depth[c]),
                       opening=float(cands.opening[c]))
        grasps.append(Grasp(cands.tcp[c], cands.rotation[c], float(cands.opening[c]), float(score[r]),
                            float(cands.contact_width[c]), planner, details))
    return grasps

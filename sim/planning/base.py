"""What the grasp planners share: configuration, cloud preparation, approach sampling, ranking.

World frame (z up, the table plane at ``z = table_height``), metres. Hand frame and TCP as in
:mod:`sim.physics.gripper` and :class:`sim.planning.grasp.Grasp`.

A planner proposes *candidates*: a closing axis and a grasp centre on the object, turned into
hand poses by sampling ``n_approaches`` approach directions about the closing axis and ``depths``
of the TCP along the approach. :func:`rank_candidates` then checks and ranks them:

1. drop approaches from below (approach z-component > ``max_approach_z``) and poses whose swept
   hand goes below the table (:meth:`HandModel.table_clear`);
2. each candidate's score is ``sum_t w_t * term_t`` over terms in [0, 1]; all but the support term
   are known before the collision check, so candidates are checked in chunks in descending order of
   their score's upper bound (support = 1), and checking stops as soon as no unchecked candidate
   can enter the best ``max_grasps``: the result is the same as checking them all;
3. a candidate survives if its swept hand holds no cloud point and at least ``min_support`` points
   lie between the pads (:meth:`HandModel.check_cloud`).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from sim.physics.gripper import GripperConfig
from sim.planning.cloud import as_cloud, as_normals, as_point3, voxel_downsample
from sim.planning.collision import HandModel
from sim.planning.grasp import Grasp
from sim.planning.normals import orient_outward, orient_towards, pca_normals


class GraspPlanner(Protocol):
    """What every planner offers (see :class:`sim.planning.AntipodalPlanner` for the contract)."""

    name: str
    config: PlannerConfig
    gripper: GripperConfig

    def plan(self, cloud: np.ndarray, rng: np.random.Generator, *, normals: np.ndarray | None = None,
             viewpoint: np.ndarray | None = None, table_height: float = 0.0) -> list[Grasp]: ...


PLAN_OPTIONS = ("context", "stats", "obstacles")
"""Optional keyword arguments of the built-in planners' ``plan`` beyond the protocol's: ``context``
(:class:`sim.planning.context.PlanContext`: the observed partial cloud and the camera's view, apart from the cloud
planned on) and ``stats`` (a dict the planner fills with its rejection counts, :class:`Rejections`). A caller passes
them only to a planner whose ``plan`` takes them (:func:`plan_options`), so planners of your own keep the protocol.
``obstacles`` ((M, 3) world points of other objects, clutter) must stay out of the swept hand and from between the
pads."""


def plan_options(planner) -> frozenset[str]:
    """Which of :data:`PLAN_OPTIONS` ``planner.plan`` accepts (by its signature; ``**kwargs`` accepts all)."""
    try:
        params = inspect.signature(planner.plan).parameters
    except (TypeError, ValueError):
        return frozenset()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return frozenset(PLAN_OPTIONS)
    return frozenset(o for o in PLAN_OPTIONS if o in params)


class Rejections(dict):
    """Counts of one planner call, stage by stage (a ``dict[str, int]``, JSON-ready; docs/planning.md lists the
    stages of each planner). Counting changes nothing a planner returns: the same calls, the same arithmetic, the
    same generator draws."""

    def add(self, stage: str, n) -> None:
        self[stage] = self.get(stage, 0) + int(n)


@dataclass(frozen=True)
class PlannerConfig:
    """Settings both planners share. Lengths in metres, angles in degrees."""

    voxel_size: float = 0.003
    """Side of the cubes the cloud is reduced to one point per for sampling seeds, normals and
    widths (duplicates and padding go away, density becomes even); the collision check uses every
    distinct input point."""
    min_points: int = 10
    """Fewer distinct points than this (after the voxel reduction): no grasp, ``[]``."""
    normal_k: int = 16
    """Neighbours of the PCA normal fit when the caller passes no normals."""
    n_seeds: int = 200
    """Seed points drawn (without replacement) from the reduced cloud per call."""
    n_approaches: int = 12
    """Approach directions sampled evenly about each closing axis (angle 0: the most downward)."""
    max_approach_z: float = 0.1
    """Largest world-z component of the approach direction (unit vector): 0 is horizontal, -1
    straight down; 0.1 allows at most ~5.7 degrees upwards, never from below the table."""
    depths: tuple[float, ...] = (-0.008, -0.004, 0.0, 0.005, 0.01)
    """Offsets of the TCP past the grasp centre along the approach, metres (positive: deeper,
    negative: shallower; within ``pad_size / 2`` the centre stays between the pads). Shallower
    offsets keep the fingertips off the table for thin objects lying flat (a marker, scissors):
    with the pads at the fingertips, a TCP at the centre of a 2 cm object puts the tips in the table."""
    clearance: float = 0.01
    """Per side: the pre-grasp opening is ``contact_width + 2 * clearance`` (capped at the
    gripper's ``max_opening``)."""
    min_clearance: float = 0.0025
    """Per side, at the full opening: objects wider than ``max_opening - 2 * min_clearance`` are
    not attempted."""
    pregrasp_distance: float = 0.10
    """The approach starts this far behind the grasp (along -approach); the hand's boxes are swept
    over it. The executor must use the same value."""
    collision_margin: float = 0.003
    """No cloud point may lie within this distance of the swept hand boxes."""
    table_margin: float = 0.005
    """Every swept hand box corner stays at least this high above the table."""
    min_support: int = 5
    """Fewest distinct cloud points between the pads (inside the pad square, between the pad faces)."""
    support_grid: int = 4
    """Support term: the fraction of the ``support_grid`` x ``support_grid`` cells of the pad square
    that hold a point between the pads (independent of the cloud's density once it is dense)."""
    max_grasps: int = 20
    """Most grasps returned."""
    max_candidates: int = 4000
    """Most candidates collision-checked per call (those with the highest score bound)."""
    chunk_size: int = 256
    """Candidates per batch of the collision check, and between two early-stop tests (the cloud goes
    through a batch in blocks of points, so memory stays below ~1 MB)."""
    vertical_weight: float = 0.5
    """Centering: weight of the vertical offset from the centroid against the horizontal ones
    (a horizontal offset makes gravity twist the object in the grip; a vertical one does not)."""
    w_centering: float = 0.5
    """Score weight of the centering term ``1 - d / d_max`` (d: weighted distance of the grasp centre
    from the cloud centroid, d_max: the same for the farthest cloud point)."""
    w_support: float = 0.3
    """Score weight of the pad-coverage term."""
    w_top_down: float = 0.5
    """Score weight of ``max(0, -approach_z)``: 1 straight down, 0 horizontal."""

    def __post_init__(self) -> None:
        positive = ("voxel_size", "n_seeds", "n_approaches", "pregrasp_distance", "max_grasps", "max_candidates",
                    "chunk_size", "normal_k", "support_grid")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        non_negative = ("clearance", "min_clearance", "collision_margin", "table_margin", "min_support",
                        "vertical_weight", "w_centering", "w_support", "w_top_down")
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.normal_k < 3:
            raise ValueError(f"normal_k must be >= 3, got {self.normal_k}")
        if self.min_points < 3:
            raise ValueError(f"min_points must be >= 3, got {self.min_points}")
        if not -1.0 <= self.max_approach_z <= 1.0:
            raise ValueError(f"max_approach_z is a unit vector's component, in [-1, 1]; got {self.max_approach_z}")
        if len(self.depths) == 0 or not all(math.isfinite(d) for d in self.depths):
            raise ValueError(f"depths must be a non-empty tuple of finite offsets (m), got {self.depths}")
        object.__setattr__(self, "depths", tuple(float(d) for d in self.depths))

    def hand_model(self, gripper: GripperConfig) -> HandModel:
        return HandModel(gripper, self.pregrasp_distance, self.collision_margin, self.table_margin, self.support_grid)


class PlannerBase:
    """What both planners share: :meth:`plan` (input checks, cloud preparation, collision check and
    ranking). A subclass sets ``name`` and provides ``_candidates`` and ``score_weights``."""

    name = ""

    def __init__(self, config: PlannerConfig, gripper: GripperConfig):
        self.config = config
        self.gripper = gripper
        self.hand = config.hand_model(gripper)

    def score_weights(self) -> dict[str, float]:
        """Weights of the planner's score terms known before the collision check (support is added to them)."""
        raise NotImplementedError

    def _candidates(self, prepared: PreparedCloud, rng: np.random.Generator,
                    counts: Rejections | None = None) -> Candidates:
        """The candidates of one call; ``counts`` (when given) gets the generation stages' rejections."""
        raise NotImplementedError

    def plan(self, cloud: np.ndarray, rng: np.random.Generator, *, normals: np.ndarray | None = None,
             viewpoint: np.ndarray | None = None, table_height: float = 0.0, context=None,
             stats: dict | None = None, obstacles: np.ndarray | None = None) -> list[Grasp]:
        """Grasps for ``cloud`` (N, 3), world frame, metres, ranked best first.

        Args:
            cloud: the object's points (no table points).
            rng: draws the seed points; the same cloud and generator state give the same grasps.
            normals: (N, 3) outward normals of ``cloud``; estimated when None.
            viewpoint: camera position (3,), world; orients estimated normals towards it (partial
                cloud). Without it they are oriented outward by propagation (full cloud).
            table_height: world z of the table plane, metres.
            context: a :class:`sim.planning.context.PlanContext` (observed partial cloud and camera view); the
                antipodal and one-sided planners ignore it.
            stats: a dict to fill with this call's rejection counts (:class:`Rejections`; docs/planning.md);
                None counts nothing. The grasps are the same either way.
            obstacles: (M, 3) points of other objects (clutter), world, metres: a candidate whose swept hand holds
                one, or that has one between its pads, is rejected (counted as ``collision``). None: no others.

        Returns:
            Up to ``max_grasps`` grasps (``planner=self.name``, ``details`` = score terms); ``[]``
            when none is found, including for a cloud of fewer than ``min_points`` distinct points.

        Raises:
            ValueError: empty, non-finite or non-(N, 3) cloud; normals of another shape; bad viewpoint;
                ``rng`` not a ``numpy.random.Generator``.
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got "
                             f"{type(rng).__name__}")
        cfg = self.config
        counts = Rejections() if stats is not None else None
        prepared = prepare_cloud(cloud, normals, viewpoint, table_height, cfg)
        if prepared is None:
            if stats is not None:
                stats.update(too_few_points=1)
            return []
        prepared.neighbours = as_obstacles(obstacles)
        cands = self._candidates(prepared, rng, counts)
        grasps = rank_candidates(cands, prepared, self.hand, self.score_weights(), cfg.w_support, table_height, cfg,
                                 self.name, counts)
        if stats is not None:
            stats.update(counts)
        return grasps


@dataclass
class PreparedCloud:
    """A planner's view of its input: the reduced cloud and its unit outward normals (world, m)."""

    points: np.ndarray
    """(N, 3) one point per occupied voxel: seeds, contacts, normals and widths come from these."""
    obstacles: np.ndarray
    """(M, 3) every distinct input point: the collision check and the pad support use all of them,
    so no input point can end up inside the hand."""
    normals: np.ndarray
    """(N, 3) unit, outward (towards the viewpoint for a partial cloud)."""
    centroid: np.ndarray
    """(3,) mean of ``points``."""
    radius: float
    """Centering-weighted distance of the farthest point from the centroid (> 0)."""
    vertical_weight: float
    tree: object = None
    """scipy ``cKDTree`` of ``points`` (built by the normal estimation, else on first use of :meth:`kdtree`)."""
    neighbours: np.ndarray | None = None
    """(K, 3) float32 points of other objects (clutter) that no candidate may hold in its swept hand or between its
    pads; None: none."""

    def kdtree(self):
        """The KD-tree of ``points``, built once."""
        if self.tree is None:
            self.tree = cKDTree(self.points)
        return self.tree

    def centering(self, centre: np.ndarray) -> np.ndarray:
        """Term in [0, 1] for grasp centres (M, 3): 1 at the centroid, 0 as far out as the farthest point."""
        return np.clip(1.0 - weighted_distance(centre - self.centroid, self.vertical_weight) / self.radius, 0.0, 1.0)


def as_obstacles(obstacles: np.ndarray | None) -> np.ndarray | None:
    """Other objects' points for :attr:`PreparedCloud.neighbours`: (K, 3) float32, or None when there are none."""
    if obstacles is None or len(obstacles) == 0:
        return None
    return np.ascontiguousarray(as_cloud(obstacles, "obstacles"), dtype=np.float32)


def weighted_distance(offset: np.ndarray, vertical_weight: float) -> np.ndarray:
    return np.sqrt(offset[..., 0] ** 2 + offset[..., 1] ** 2 + (vertical_weight * offset[..., 2]) ** 2)


def prepare_cloud(cloud: np.ndarray, normals: np.ndarray | None, viewpoint: np.ndarray | None,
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
    tree = None
    if given is not None:
        nrm = given[keep]
    else:
        tree = cKDTree(points)
        nrm, _, nn = pca_normals(points, config.normal_k, tree=tree)
        nrm = orient_towards(points, nrm, view) if view is not None else orient_outward(points, nrm, nn)
    centroid = points.mean(axis=0)
    radius = float(weighted_distance(points - centroid, config.vertical_weight).max())
    return PreparedCloud(points, obstacles, nrm, centroid, max(radius, 1e-6), config.vertical_weight, tree)


_BLOCK_ELEMENTS = 1 << 15
"""Seeds x points per block of :func:`seed_offsets` (small products stay single-threaded in BLAS)."""


def seed_offsets(points: np.ndarray, seed_points: np.ndarray, *directions: np.ndarray
                 ) -> Iterator[tuple[int, np.ndarray, list[np.ndarray]]]:
    """Per block of seeds: ``(start, length2, along)`` for seeds ``start:start + B``.

    ``length2[s, j] = |p_j - q_s|^2`` (B, N) and, for each direction set d (S, 3) given,
    ``along[s, j] = (p_j - q_s) . d_s`` (B, N), for points p (N, 3) and seed points q (S, 3), from
    (B, 3) x (3, N) products: the brute-force (seeds x points) geometry both planners prune their
    neighbourhoods with. On one object's cloud a KD-tree ball query is slower (its ball, of radius
    ~ max_opening, holds most points anyway).
    """
    pt = np.ascontiguousarray(points.T)
    sq = np.einsum("ij,ij->i", points, points)
    block = max(1, _BLOCK_ELEMENTS // max(len(points), 1))
    for b in range(0, len(seed_points), block):
        q = seed_points[b:b + block]
        length2 = sq[None, :] + np.einsum("ij,ij->i", q, q)[:, None] - 2.0 * (q @ pt)
        along = []
        for d in directions:
            d = d[b:b + block]
            along.append(d @ pt - np.einsum("ij,ij->i", q, d)[:, None])
        yield b, np.maximum(length2, 0.0), along


@dataclass
class ApproachFrames:
    """Hand rotations for S closing axes and K approaches about each (world frame).

    Approach k is ``a = cos(phi_k) u + sin(phi_k) v`` with ``phi_k = 2 pi k / K``, where u is the
    direction perpendicular to the closing axis x that points most downwards (world -z; world +x
    projected if the axis is vertical) and ``v = x cross u``: approach 0 is the most top-down one.
    The hand's y axis is ``a cross x = sin(phi) u - cos(phi) v``.
    """

    x: np.ndarray
    """(S, 3) unit closing axes."""
    u: np.ndarray
    """(S, 3)."""
    v: np.ndarray
    """(S, 3)."""
    cos: np.ndarray
    """(K,) cos(phi_k)."""
    sin: np.ndarray
    """(K,) sin(phi_k)."""

    @staticmethod
    def about(closing: np.ndarray, n_approaches: int) -> ApproachFrames:
        x = closing / np.linalg.norm(closing, axis=1, keepdims=True)
        down = np.array([0.0, 0.0, -1.0])
        u = down[None] - (x @ down)[:, None] * x
        vertical = np.linalg.norm(u, axis=1) < 1e-3
        if vertical.any():
            ex = np.array([1.0, 0.0, 0.0])
            u[vertical] = ex[None] - (x[vertical] @ ex)[:, None] * x[vertical]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        phi = 2 * np.pi * np.arange(n_approaches) / n_approaches
        return ApproachFrames(x, u, np.cross(x, u), np.cos(phi), np.sin(phi))

    def approach_z(self) -> np.ndarray:
        """(S, K) world-z component of each approach direction."""
        return self.cos[None] * self.u[:, None, 2] + self.sin[None] * self.v[:, None, 2]

    def approach_z_of(self, s: np.ndarray, k: np.ndarray) -> np.ndarray:
        """(M,) world z of the approach of each (seed ``s``, approach ``k``) pair: ``rotations(s, k)[:, 2, 2]``."""
        return self.cos[k] * self.u[s, 2] + self.sin[k] * self.v[s, 2]

    def world_z(self, s: np.ndarray, k: np.ndarray) -> np.ndarray:
        """(M, 3): the last row of :meth:`rotations` ``(s, k)`` (world z of the hand's x, y and approach axes),
        computed alone, with the same arithmetic (so the values are identical)."""
        c, sn = self.cos[k], self.sin[k]
        uz, vz = self.u[s, 2], self.v[s, 2]
        return np.stack([self.x[s, 2], sn * uz - c * vz, self.approach_z_of(s, k)], axis=-1)

    def rotations(self, s: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Rotations (M, 3, 3) (columns: x, y, approach) of the (seed ``s``, approach ``k``) pairs."""
        c, sn = self.cos[k][:, None], self.sin[k][:, None]
        u, v = self.u[s], self.v[s]
        a = c * u + sn * v
        y = sn * u - c * v
        return np.stack([self.x[s], y, a], axis=-1)


@dataclass
class Candidates:
    """M candidate grasps (world frame, metres) and their pre-check score terms.

    A candidate is a (closing axis ``axis``, approach ``approach``) pair of ``frames``, a grasp centre and a
    TCP depth past it. Rotations and TCPs are built only for the candidates that get checked
    (:meth:`rotation`, :meth:`tcp`, and for the table test :meth:`world_z`, :meth:`tcp_z`): a call proposes
    ~20 000 and checks a few hundred. Every value is computed with the same arithmetic as for the whole
    set at once, so it does not depend on which candidates are asked for.
    """

    frames: ApproachFrames | None
    """The closing axes and approaches (None when M = 0)."""
    axis: np.ndarray
    """(M,) int: row of ``frames`` (closing axis)."""
    approach: np.ndarray
    """(M,) int: approach about it."""
    centre: np.ndarray
    """(M, 3) grasp centre."""
    opening: np.ndarray
    """(M,) pre-grasp pad distance."""
    contact_width: np.ndarray
    """(M,) the object's estimated width between the pads."""
    depth: np.ndarray
    """(M,) TCP offset past the grasp centre."""
    terms: dict[str, np.ndarray]
    """Score terms in [0, 1] known before the collision check, each (M,)."""
    approach_z: np.ndarray = None  # type: ignore[assignment]
    """(M,) world z of the approach direction (set from ``frames``)."""

    def __post_init__(self) -> None:
        if self.approach_z is None:
            self.approach_z = (np.zeros(0) if self.frames is None
                               else self.frames.approach_z_of(self.axis, self.approach))

    @staticmethod
    def empty() -> Candidates:
        z = np.zeros(0)
        i = np.zeros(0, dtype=np.int64)
        return Candidates(None, i, i, np.zeros((0, 3)), z, z, z, {})

    def __len__(self) -> int:
        return len(self.depth)

    def rotation(self, c: np.ndarray) -> np.ndarray:
        """(len(c), 3, 3) rotations of candidates ``c`` (hand axes as columns)."""
        return self.frames.rotations(self.axis[c], self.approach[c])

    def tcp(self, c: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """(len(c), 3) TCPs of candidates ``c``, given their ``rotation(c)``."""
        return self.centre[c] + self.depth[c][:, None] * rotation[:, :, 2]

    def world_z(self, c: np.ndarray) -> np.ndarray:
        """(len(c), 3) the last rows of ``rotation(c)``: world z of the hand's x, y and approach axes."""
        return self.frames.world_z(self.axis[c], self.approach[c])

    def tcp_z(self, c: np.ndarray) -> np.ndarray:
        """(len(c),) world z of the TCPs of candidates ``c`` (the last column of ``tcp(c, rotation(c))``)."""
        return self.centre[c, 2] + self.depth[c] * self.approach_z[c]


def rank_candidates(cands: Candidates, prepared: PreparedCloud, hand: HandModel, weights: dict[str, float],
                    w_support: float, table_height: float, config: PlannerConfig, planner: str,
                    counts: Rejections | None = None) -> list[Grasp]:
    """Check and rank candidates (see the module docstring); best first, at most ``max_grasps``.

    ``counts`` (when given) gets: ``candidates`` (poses proposed), ``from_below`` (approach from below),
    ``table`` (swept hand below the table, of those tested), ``collision`` (a cloud point in the swept hand),
    ``pad_support`` (collision-free, fewer than ``min_support`` points between the pads), ``valid`` (passed every
    check), ``unchecked`` (never reached: the early stop proved they cannot enter the best ``max_grasps``, or past
    ``max_candidates``) and ``returned``. ``from_below + table + collision + pad_support + valid + unchecked``
    is ``candidates``.
    """
    if counts is not None:
        counts.add("candidates", len(cands))
        for stage in ("from_below", "table", "collision", "pad_support", "valid", "unchecked", "returned"):
            counts.add(stage, 0)
    if len(cands) == 0:
        return []
    # the table test runs lazily, on the candidates in descending order of the score bound, as far as the
    # collision check gets: ranking the table-clear ones alone (a stable sort) gives the same order
    pre = np.zeros(len(cands))
    for name, w in weights.items():
        pre += w * cands.terms[name]
    bound = pre + w_support
    upward = np.nonzero(cands.approach_z <= config.max_approach_z + 1e-12)[0]
    if counts is not None:
        counts.add("from_below", len(cands) - len(upward))
    order = upward[np.argsort(-bound[upward], kind="stable")]
    clear = np.zeros(0, dtype=np.int64)  # table-clear candidates found so far, in order
    scanned = 0
    scan = 4 * config.chunk_size

    def find_clear(n: int) -> np.ndarray:
        nonlocal clear, scanned
        while len(clear) < n and scanned < len(order):
            c = order[scanned:scanned + scan]
            scanned += len(c)
            ok = hand.table_clear_z(cands.world_z(c), cands.tcp_z(c), cands.opening[c], table_height)
            clear = np.concatenate([clear, c[ok]])
        return clear[:n]

    kept_c: list[np.ndarray] = []
    kept_score: list[np.ndarray] = []
    kept_support: list[np.ndarray] = []
    kept_cover: list[np.ndarray] = []
    best: np.ndarray = np.zeros(0)
    k = config.max_grasps
    checked = 0
    for s in range(0, config.max_candidates, config.chunk_size):
        queue = find_clear(min(s + config.chunk_size, config.max_candidates))
        if s >= len(queue):
            break
        if len(best) >= k and best[k - 1] >= bound[queue[s]]:
            break  # no unchecked candidate can enter the best k
        c = queue[s:]
        rot = cands.rotation(c)
        free, support, cover = hand.check_cloud(prepared.obstacles, rot, cands.tcp(c, rot), cands.opening[c],
                                                chunk=config.chunk_size)
        if prepared.neighbours is not None and free.any():  # clutter: nothing of another object in or between
            f = np.nonzero(free)[0]
            free_n, between_n, _ = hand.check_cloud(prepared.neighbours, rot[f], cands.tcp(c[f], rot[f]),
                                                    cands.opening[c[f]], chunk=config.chunk_size)
            free[f] = free_n & (between_n == 0)
        good = free & (support >= config.min_support)
        if counts is not None:
            counts.add("collision", (~free).sum())
            counts.add("pad_support", (free & ~good).sum())
            counts.add("valid", good.sum())
            checked += len(c)
        if not good.any():
            continue
        score = pre[c[good]] + w_support * cover[good]
        kept_c.append(c[good])
        kept_score.append(score)
        kept_support.append(support[good])
        kept_cover.append(cover[good])
        best = np.sort(np.concatenate([best, score]))[::-1][:k]
    if counts is not None:
        table = scanned - len(clear)
        counts.add("table", table)
        counts.add("unchecked", len(upward) - table - checked)
    if not kept_c:
        return []
    kept = np.concatenate(kept_c)
    score = np.concatenate(kept_score)
    support = np.concatenate(kept_support)
    cover = np.concatenate(kept_cover)
    rank = np.lexsort((kept, -score))[:k]  # score descending, ties in checking order (= candidate order)
    chosen = kept[rank]
    rotation = cands.rotation(chosen)
    tcp = cands.tcp(chosen, rotation)
    grasps = []
    for n, (r, c) in enumerate(zip(rank, chosen, strict=True)):
        details = {name: float(cands.terms[name][c]) for name in weights}
        details.update(support=float(cover[r]), support_points=float(support[r]), depth=float(cands.depth[c]),
                       opening=float(cands.opening[c]))
        grasps.append(Grasp(tcp[n], rotation[n], float(cands.opening[c]), float(score[r]),
                            float(cands.contact_width[c]), planner, details))
    if counts is not None:
        counts.add("returned", len(grasps))
    return grasps

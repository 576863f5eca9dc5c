"""Completion-aware grasp planner: observed points where the camera saw, predicted points only where it could not.

The one-sided planner (:mod:`sim.planning.one_sided`) trusts nothing but the observed partial cloud; the antipodal
planner on a completion trusts every predicted point like an observed one. This planner takes both apart (the
cloud it is given is the prediction, ``context`` (:class:`sim.planning.context.PlanContext`) holds the observed
points and the camera's depth frame) and uses each for what it is good at. World frame, metres.

Method (one call of :meth:`CompletionAwarePlanner.plan`):

1. every predicted point is classified (counted in ``stats``):

   * ``below_table``: under the table plane: dropped;
   * against the depth frame (:func:`hgac.observation.visibility`, tolerance ``visibility_tolerance``):
     ``free_space`` (in front of the measured surface along its camera ray: the camera saw through it): dropped;
     ``on_observed_surface`` (within the tolerance of the measured depth: the observed points already cover it):
     dropped; ``unknown_depth`` (outside the frame or on a pixel without a return): kept as *uncertain*;
     the rest is *hidden* (behind the measured surface);
   * ``isolated``: fewer than ``min_density`` other kept predicted points within ``density_radius``: dropped (the
     halo of stray points a completion network leaves around an object);
   * a plane fit (PCA) over the kept predicted points within ``fit_radius``: a hidden point with at least
     ``min_fit_support`` of them and a surface variation (smallest eigenvalue over their sum) at most
     ``max_fit_variation`` is *consistent*, its normal from the fit (oriented away from the object's centroid);
     any other is *uncertain* (``unfit``);

2. the near side is the one-sided planner's, on the observed points: seeds are drawn from the observed points only
   (their normals face the camera), so contacts on the near side are always observed;
3. the slab between the pads (the one-sided planner's width and centre, :mod:`sim.planning.one_sided`) runs over the
   observed and the *consistent* predicted points: a far-side contact on predicted points has a fitted surface
   with enough support behind it, and its normal (from that fit) enters the alignment term; the grasp is centred
   on the object's predicted extent, and an object predicted wider than the hand is not attempted;
4. collision: the observed and the consistent predicted points are hard obstacles (the swept hand holds none); the
   *uncertain* ones are soft: a grasp whose swept hand holds one loses ``soft_collision_cost`` from its score
   (``details["soft_collision"] = 1``) and the grasps are ranked again;
5. with K > 1 completions of the view (``context.alternatives``, ``--completions-per-trial K``), each returned grasp
   is checked under every other completion too, and its score counts the fraction it stays valid under
   (:meth:`CompletionAwarePlanner._robust`, after Lundell et al. 2019).

It reduces to the one-sided planner when the completion adds nothing: with no predicted point consistent or
uncertain (all dropped), the call *is* ``OneSidedPlanner.plan`` on the observed points with the camera as viewpoint
(the same grasps, bit for bit; tested). Without a completion (the partial-cloud condition, ``context.
cloud_is_observed``) it plans on the observed points alone and says so (``stats["partial_only"] = 1``, a note in
the benchmark's record). Without any ``context`` it plans as the one-sided planner on the cloud it is given
(``stats["no_context"] = 1``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from hgac.observation import visibility
from sim.physics.gripper import GripperConfig
from sim.planning.base import (
    PreparedCloud,
    Rejections,
    as_obstacles,
    prepare_cloud,
    rank_candidates,
    weighted_distance,
)
from sim.planning.cloud import as_cloud, as_point3, voxel_downsample
from sim.planning.context import PlanContext
from sim.planning.grasp import Grasp
from sim.planning.one_sided import OneSidedConfig, OneSidedPlanner

PREDICTED_STAGES = ("predicted", "duplicate", "below_table", "free_space", "on_observed_surface", "unknown_depth",
                    "isolated", "unfit", "consistent", "uncertain")
"""The counts of step 1 (module docstring): ``predicted`` points given, of which ``duplicate`` (repeats of a point),
``below_table``, ``free_space``, ``on_observed_surface`` and ``isolated`` are dropped and ``consistent`` and
``uncertain`` survive (these seven sum to ``predicted``); ``unknown_depth`` counts the points the depth frame says
nothing about (kept unless isolated, as uncertain), ``unfit`` the hidden dense points whose fit failed (uncertain)."""


@dataclass(frozen=True)
class CompletionAwareConfig(OneSidedConfig):
    """Completion-aware planner settings (plus the one-sided ones). Metres."""

    visibility_tolerance: float = 0.005
    """Depth tolerance of the free-space test: a predicted point more than this in front of the measured depth on
    its pixel is free space, within it on the observed surface, more than this behind it hidden (the simulated
    RealSense noise is ~1-3 mm at the benchmark's distances)."""
    density_radius: float = 0.01
    """Radius of the local density test."""
    min_density: int = 6
    """Fewest other predicted points within ``density_radius`` for a point not to be isolated."""
    fit_radius: float = 0.012
    """Radius of the local plane fit of a predicted point (its ``normal_k`` nearest within it)."""
    min_fit_support: int = 10
    """Fewest predicted points (itself included) within ``fit_radius`` for a fit."""
    max_fit_variation: float = 0.08
    """Largest surface variation of a fit (0: a plane; 1/3: isotropic); ~0.05 for a plane with 2 mm noise."""
    soft_collision_cost: float = 0.5
    """Score lost by a grasp whose swept hand holds an uncertain predicted point."""
    w_robustness: float = 1.0
    """With K completions (``context.alternatives``): score lost per unit of the fraction of completions a grasp is
    *not* valid under (``score += w_robustness * (robustness - 1)``); no effect with one completion."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("visibility_tolerance", "density_radius", "fit_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0 m, got {getattr(self, name)}")
        if self.min_density < 0:
            raise ValueError(f"min_density must be >= 0, got {self.min_density}")
        if self.min_fit_support < 3:
            raise ValueError(f"min_fit_support must be >= 3 points (a plane), got {self.min_fit_support}")
        if not 0.0 <= self.max_fit_variation <= 1.0 / 3.0:
            raise ValueError(f"max_fit_variation must be in [0, 1/3], got {self.max_fit_variation}")
        if not self.soft_collision_cost >= 0:
            raise ValueError(f"soft_collision_cost must be >= 0, got {self.soft_collision_cost}")
        if not self.w_robustness >= 0:
            raise ValueError(f"w_robustness must be >= 0, got {self.w_robustness}")


@dataclass
class MixedCloud(PreparedCloud):
    """A prepared cloud whose first ``n_observed`` points are observed (seeds come from them) and the rest
    consistent predicted points."""

    n_observed: int = 0


@dataclass
class PredictedSplit:
    """The predicted points sorted by trust (world, metres)."""

    consistent: np.ndarray
    """(C, 3) hidden, dense, with a good plane fit."""
    normals: np.ndarray
    """(C, 3) unit outward normals of ``consistent`` (from the fit)."""
    uncertain: np.ndarray
    """(U, 3) kept as soft obstacles only."""


class CompletionAwarePlanner(OneSidedPlanner):
    """One-sided grasps from the observed side, widths, centres and collisions completed where the prediction is
    consistent with the depth image and with itself."""

    name = "completion-aware"

    def __init__(self, config: CompletionAwareConfig = CompletionAwareConfig(),  # noqa: B008
                 gripper: GripperConfig = GripperConfig()):  # noqa: B008
        super().__init__(config, gripper)

    def _draw_seeds(self, prepared: PreparedCloud, rng: np.random.Generator) -> np.ndarray:
        n = prepared.n_observed if isinstance(prepared, MixedCloud) else len(prepared.points)
        return rng.choice(n, size=min(self.config.n_seeds, n), replace=False)

    def split_predicted(self, predicted: np.ndarray, context: PlanContext, table_height: float,
                        counts: dict | None = None) -> PredictedSplit:
        """Step 1 of the module docstring on ``predicted`` (P, 3); ``counts`` gets :data:`PREDICTED_STAGES`."""
        local = Rejections()
        split = self._split(as_cloud(predicted, "the completion"), context, table_height, local)
        if counts is not None:
            for k, v in local.items():
                counts[k] = counts.get(k, 0) + v
        return split

    def _split(self, predicted: np.ndarray, context: PlanContext, table_height: float,
               counts: Rejections) -> PredictedSplit:
        cfg = self.config
        for stage in PREDICTED_STAGES:
            counts.add(stage, 0)
        counts.add("predicted", len(predicted))
        pts = predicted[voxel_downsample(predicted, 0.0)]  # distinct points (a padded completion repeats some)
        counts.add("duplicate", len(predicted) - len(pts))
        above = pts[:, 2] >= table_height
        counts.add("below_table", len(pts) - int(above.sum()))
        pts = pts[above]
        if context.observation is not None and len(pts):
            vis = visibility(context.observation, pts, cfg.visibility_tolerance)
            counts.add("free_space", vis.free_space.sum())
            counts.add("on_observed_surface", vis.on_surface.sum())
            counts.add("unknown_depth", vis.unknown.sum())
            keep = vis.hidden | vis.unknown
            pts, sure = pts[keep], vis.hidden[keep]
        else:  # no depth frame: nothing can be refuted, and nothing is known to be hidden
            counts.add("unknown_depth", len(pts))
            sure = np.zeros(len(pts), dtype=bool)
        empty = np.zeros((0, 3))
        if len(pts) == 0:
            return PredictedSplit(empty, empty, empty)
        tree = cKDTree(pts)
        density = tree.query_ball_point(pts, cfg.density_radius, return_length=True) - 1
        dense = density >= cfg.min_density
        counts.add("isolated", (~dense).sum())
        pts, sure = pts[dense], sure[dense]
        if len(pts) == 0:
            return PredictedSplit(empty, empty, empty)
        normals, good = self._fit(pts)
        consistent = sure & good
        counts.add("unfit", (sure & ~good).sum())
        counts.add("consistent", consistent.sum())
        counts.add("uncertain", (~consistent).sum())
        centre = np.vstack([context.observed, pts]).mean(axis=0)
        nrm = normals[consistent]
        c_pts = pts[consistent]
        flip = np.einsum("ij,ij->i", nrm, c_pts - centre) < 0
        nrm = np.where(flip[:, None], -nrm, nrm)
        return PredictedSplit(c_pts, nrm, pts[~consistent])

    def _fit(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals (P, 3) of a plane fit over each point's ``normal_k`` nearest within ``fit_radius``, and
        whether the fit holds (enough support, small surface variation)."""
        cfg = self.config
        k = int(min(max(cfg.normal_k, cfg.min_fit_support), len(pts)))
        dist, nn = cKDTree(pts).query(pts, k=k, distance_upper_bound=cfg.fit_radius)
        dist, nn = dist.reshape(len(pts), k), nn.reshape(len(pts), k)
        valid = np.isfinite(dist)
        nn = np.where(valid, nn, np.arange(len(pts))[:, None])
        w = valid.astype(np.float64)
        support = w.sum(axis=1)
        q = pts[nn]
        mean = (q * w[:, :, None]).sum(axis=1) / support[:, None]
        d = (q - mean[:, None]) * w[:, :, None]
        cov = np.einsum("nki,nkj->nij", d, d)
        eig, vec = np.linalg.eigh(cov)
        variation = eig[:, 0] / np.maximum(eig.sum(axis=1), 1e-30)
        good = (support >= cfg.min_fit_support) & (variation <= cfg.max_fit_variation)
        return np.ascontiguousarray(vec[:, :, 0]), good

    def plan(self, cloud: np.ndarray, rng: np.random.Generator, *, normals: np.ndarray | None = None,
             viewpoint: np.ndarray | None = None, table_height: float = 0.0, context: PlanContext | None = None,
             stats: dict | None = None, obstacles: np.ndarray | None = None) -> list[Grasp]:
        """Grasps on the observed points completed by the trusted part of ``cloud`` (the prediction), best first.

        Args:
            cloud: (P, 3) the predicted (completed) cloud, world frame, metres; with ``context.cloud_is_observed``
                the observed cloud itself.
            rng: draws the seeds (from the observed points).
            normals: ignored with a context (the observed normals face the camera, the predicted ones come from
                the fits); without one, as for the one-sided planner.
            viewpoint: the camera position (3,); default the context's camera.
            table_height: world z of the table plane, metres.
            context: the observed points and the camera's view (:class:`sim.planning.context.PlanContext`).
            stats: a dict to fill with this call's counts (the one-sided planner's, :data:`PREDICTED_STAGES`,
                ``soft_collision``, and ``partial_only`` / ``no_context`` / ``nothing_added`` when it planned on
                the observed points alone).
            obstacles: other objects' points (clutter), as for the one-sided planner.

        Raises:
            ValueError: the one-sided planner's, and for a prediction that is empty, not (P, 3) or not finite
                (naming the completion).
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got "
                             f"{type(rng).__name__}")
        if context is None:
            if stats is not None:
                stats["no_context"] = 1
            return super().plan(cloud, rng, normals=normals, viewpoint=viewpoint, table_height=table_height,
                                stats=stats, obstacles=obstacles)
        if viewpoint is None and context.observation is not None:
            viewpoint = context.observation.camera_position
        view = None if viewpoint is None else as_point3(viewpoint, "viewpoint")
        if context.cloud_is_observed:
            if stats is not None:
                stats["partial_only"] = 1
            return super().plan(context.observed, rng, viewpoint=view, table_height=table_height, stats=stats,
                                obstacles=obstacles)
        predicted = as_cloud(cloud, f"the completion ({context.source or 'predicted cloud'})")
        counts = Rejections()
        split = self.split_predicted(predicted, context, table_height, counts)
        counts.add("soft_collision", 0)
        alternatives = [as_cloud(a, f"the completion ({context.source or 'predicted cloud'}), alternative {n + 1}")
                        for n, a in enumerate(context.alternatives)]
        if len(split.consistent) == 0 and len(split.uncertain) == 0:  # the completion adds nothing
            counts["nothing_added"] = 1
            grasps = super().plan(context.observed, rng, viewpoint=view, table_height=table_height,
                                  stats=counts if stats is not None else None, obstacles=obstacles)
            if alternatives and grasps:
                grasps = self._robust(grasps, alternatives, context, table_height, counts)
            if stats is not None:
                stats.update(counts)
            return grasps
        cfg = self.config
        observed = prepare_cloud(context.observed, None, view, table_height, cfg)
        if observed is None:
            counts["too_few_points"] = 1
            if stats is not None:
                stats.update(counts)
            return []
        prepared = self._mixed(observed, split)
        prepared.neighbours = as_obstacles(obstacles)
        cands = self._candidates(prepared, rng, counts)
        grasps = rank_candidates(cands, prepared, self.hand, self.score_weights(), cfg.w_support, table_height, cfg,
                                 self.name, counts)
        if len(split.uncertain) and grasps:
            grasps = self._soften(grasps, split.uncertain, counts)
        if alternatives and grasps:
            grasps = self._robust(grasps, alternatives, context, table_height, counts)
        if stats is not None:
            stats.update(counts)
        return grasps

    def planned_cloud(self, cloud: np.ndarray, context: PlanContext | None, table_height: float = 0.0
                      ) -> np.ndarray:
        """The points a call with these arguments takes contacts from (world, metres): the observed points and the
        consistent predicted ones (``cloud`` itself without a context; the observed points alone when ``cloud``
        is the observation). The benchmark places the executed grasp's contacts on it."""
        if context is None:
            return as_cloud(cloud)
        if context.cloud_is_observed:
            return context.observed
        split = self.split_predicted(cloud, context, table_height)
        return np.vstack([context.observed, split.consistent])

    def _mixed(self, observed: PreparedCloud, split: PredictedSplit) -> MixedCloud:
        """The observed prepared cloud with the consistent predicted points appended (one per voxel not already
        holding an observed point); obstacles: every distinct observed and consistent predicted point."""
        cfg = self.config
        n_obs = len(observed.points)
        merged = np.vstack([observed.points, split.consistent])
        keep = voxel_downsample(merged, cfg.voxel_size)  # observed points come first and win their voxels
        normals = np.vstack([observed.normals, split.normals])[keep]
        points = merged[keep]
        obstacles = np.vstack([observed.obstacles, split.consistent])
        centroid = points.mean(axis=0)
        radius = float(weighted_distance(points - centroid, cfg.vertical_weight).max())
        return MixedCloud(points, obstacles, normals, centroid, max(radius, 1e-6), cfg.vertical_weight, None,
                          n_observed=int(np.sum(keep < n_obs)))

    def _robust(self, grasps: list[Grasp], alternatives: list[np.ndarray], context: PlanContext,
                table_height: float, counts: Rejections) -> list[Grasp]:
        """``grasps`` scored over K = 1 + len(alternatives) completions (Lundell et al. 2019, "Robust grasp planning
        over uncertain shape completions"): under each alternative, a grasp is valid when its swept hand holds no
        observed or consistent predicted point of it (step 1 on that alternative) and ``min_support`` of them lie
        between the pads; ``details["robustness"]`` is the fraction of the K completions it is valid under (the
        first, planned on, counts as valid), and ``score += w_robustness * (robustness - 1)``; ranked again."""
        cfg = self.config
        rot = np.stack([g.rotation for g in grasps])
        tcp = np.stack([g.position for g in grasps])
        opening = np.array([g.width for g in grasps])
        observed = context.observed[voxel_downsample(context.observed, 0.0)]
        valid = np.ones(len(grasps))
        for alt in alternatives:
            consistent = self.split_predicted(alt, context, table_height).consistent
            free, support, _ = self.hand.check_cloud(np.vstack([observed, consistent]), rot, tcp, opening,
                                                     chunk=cfg.chunk_size)
            valid += free & (support >= cfg.min_support)
        robustness = valid / (1 + len(alternatives))
        counts.add("completions", 1 + len(alternatives))
        counts.add("not_robust", (robustness < 1).sum())
        out = [replace(g, score=g.score + cfg.w_robustness * (r - 1.0), details={**g.details, "robustness": float(r)})
               for g, r in zip(grasps, robustness, strict=True)]
        order = sorted(range(len(out)), key=lambda n: -out[n].score)
        return [out[n] for n in order]

    def _soften(self, grasps: list[Grasp], uncertain: np.ndarray, counts: Rejections) -> list[Grasp]:
        """``grasps`` with ``soft_collision_cost`` taken from those whose swept hand holds an uncertain point,
        ranked again (stable: ties keep their order)."""
        rot = np.stack([g.rotation for g in grasps])
        tcp = np.stack([g.position for g in grasps])
        opening = np.array([g.width for g in grasps])
        free, _, _ = self.hand.check_cloud(uncertain, rot, tcp, opening, chunk=self.config.chunk_size)
        counts.add("soft_collision", (~free).sum())
        cost = self.config.soft_collision_cost
        out = [replace(g, score=g.score - (0.0 if ok else cost), details={**g.details, "soft_collision": float(not ok)})
               for g, ok in zip(grasps, free, strict=True)]
        order = sorted(range(len(out)), key=lambda n: -out[n].score)
        return [out[n] for n in order]

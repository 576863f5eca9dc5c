"""Could any grasp of this object, in this pose, succeed? Feasibility from the mesh and the gripper alone.

Part of the grasp task (what success can mean), not of the agent: it looks at the true surface, which no
planner of the benchmark sees. A trial is *feasible* when some parallel-jaw grasp of the object at its
settled pose passes the geometric conditions every grasp needs:

1. **an antipodal pair within the opening**: two surface points closer than the gripper's usable opening
   (``max_opening - 2 * min_clearance``) whose contact line lies in both friction cones (the antipodal
   planner's cone, 25 degrees, on the normal axes of the exact mesh faces);
2. **the table out of the way**: an approach that does not come from below (``max_approach_z``) with the
   swept hand above the table plane, for one of the planner's approach directions and depths;
3. **no collision with the object itself**: the open fingers and palm, swept along the approach, clear the
   object's surface.

The checks are those of :mod:`sim.planning` (the antipodal planner's candidate generation, table test and
collision check), run exhaustively on a dense area-uniform sample of the true mesh with exact face
normals: every sample is a seed. The first condition that no candidate passes is the ``reason`` a trial is
infeasible (``wider_than_opening``, ``table_blocks``, ``hand_collides``). Physics can still fail a feasible
grasp (a slip, a heavy object); an infeasible trial cannot be won by any planner with this gripper.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.physics.gripper import GripperConfig
from sim.planning import make_planner
from sim.planning.base import prepare_cloud, rank_candidates

REASONS = {
    "feasible": "an antipodal grasp within the opening clears the table and the object",
    "wider_than_opening": "no antipodal pair of surface points is narrower than the gripper's opening",
    "table_blocks": "every antipodal pair within the opening needs the hand in or below the table",
    "hand_collides": "every antipodal pair within the opening and above the table makes the hand hit the object",
}


@dataclass(frozen=True)
class Feasibility:
    """Outcome of :func:`grasp_feasibility`; counts are of candidate grasps (pair x approach x depth)."""

    feasible: bool
    reason: str
    """A key of :data:`REASONS`."""
    candidates: int
    """Grasps from antipodal pairs within the opening, before the table and collision checks."""
    table_clear: int
    """Of those, the ones with an allowed approach and the swept hand above the table."""

    def to_dict(self) -> dict:
        return asdict(self)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-uniform points on a triangle mesh and the unit normals of their faces (mesh frame)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise ValueError("mesh has no surface area (degenerate faces only)")
    face = np.searchsorted(np.cumsum(area), rng.random(n) * area.sum(), side="right").clip(0, len(f) - 1)
    r1, r2 = rng.random(n), rng.random(n)
    s1 = np.sqrt(r1)
    pts = (1 - s1)[:, None] * a[face] + (s1 * (1 - r2))[:, None] * b[face] + (s1 * r2)[:, None] * c[face]
    normals = cross[face] / np.maximum(area[face], 1e-300)[:, None]
    return pts, normals


def grasp_feasibility(vertices: np.ndarray, faces: np.ndarray, T_world_object: np.ndarray,
                      gripper: GripperConfig | None = None, table_height: float = 0.0, n_points: int = 6000,
                      seed: int = 0, max_checked: int = 100_000) -> Feasibility:
    """Whether any grasp of the mesh at ``T_world_object`` (4x4, mesh frame to z-up world, metres) passes the
    geometric conditions of the module docstring, and if not, the first one that fails. Seeded.

    The collision check stops at the first free grasp; it looks at up to ``max_checked`` table-clear
    candidates, best score first (a grasp found among them proves feasibility; none found is reported as
    ``hand_collides``)."""
    rng = np.random.default_rng(seed)
    pts, nrm = surface_samples(vertices, faces, n_points, rng)
    T = np.asarray(T_world_object, dtype=np.float64)
    pts_w, nrm_w = pts @ T[:3, :3].T + T[:3, 3], nrm @ T[:3, :3].T
    planner = make_planner("antipodal", gripper=gripper, n_seeds=n_points, partners_per_seed=8, max_grasps=1,
                           max_candidates=max_checked)
    cfg = planner.config
    prepared = prepare_cloud(pts_w, nrm_w, None, table_height, cfg)
    if prepared is None:
        return Feasibility(False, "wider_than_opening", 0, 0)
    cands = planner._candidates(prepared, rng)
    if len(cands) == 0:
        return Feasibility(False, "wider_than_opening", 0, 0)
    upward = np.nonzero(cands.approach_z <= cfg.max_approach_z + 1e-12)[0]
    clear = planner.hand.table_clear_z(cands.world_z(upward), cands.tcp_z(upward), cands.opening[upward],
                                       table_height) if len(upward) else np.zeros(0, dtype=bool)
    n_clear = int(np.count_nonzero(clear))
    if n_clear == 0:
        return Feasibility(False, "table_blocks", len(cands), 0)
    grasps = rank_candidates(cands, prepared, planner.hand, planner.score_weights(), cfg.w_support, table_height,
                             cfg, planner.name)
    return Feasibility(bool(grasps), "feasible" if grasps else "hand_collides", len(cands), n_clear)

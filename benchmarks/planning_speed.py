"""Milliseconds per ``plan`` call of both grasp planners on synthetic 2048-point clouds.

    python -m benchmarks.planning_speed [--runs 15] [--warmup 2] [--points 2048] [--json FILE]

Clouds (world frame, metres, standing on the table z = 0): a 5 x 5 x 10 cm box and a cylinder of
radius 3 cm, height 12 cm; *complete* = 2048 points uniform on the whole surface (normals estimated
by MST propagation), *partial* = 2048 points uniform on the part whose outward normal faces a camera
at (0.4, 0.25, 0.35) m (normals oriented towards it), as a single view would give after resampling.
Each timed call gets its own seeded generator (different seeds, so the seed points differ); the
median and the 90th percentile are printed with the number of grasps found. The machine is shared:
the load average before and after is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

from sim.planning.synthetic import box_surface, cylinder_surface

CAMERA = np.array([0.4, 0.25, 0.35])


def clouds(n: int) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Name -> (cloud (n, 3), viewpoint or None)."""
    rng = np.random.default_rng(0)
    out = {}
    for name, shape in (("box", box_surface), ("cylinder", cylinder_surface)):
        pts, _ = shape(rng, n)
        out[f"{name}/complete"] = (pts, None)
        dense, nrm = shape(rng, 8 * n)
        seen = dense[np.einsum("ij,ij->i", nrm, CAMERA - dense) > 0]
        out[f"{name}/partial"] = (seen[rng.choice(len(seen), n, replace=False)], CAMERA)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.planning_speed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=15)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--json", default=None, help="also write the rows here")
    a = p.parse_args(argv)

    from sim.planning import PLANNERS, make_planner

    load0 = os.getloadavg()
    rows = []
    for cloud_name, (cloud, viewpoint) in clouds(a.points).items():
        for planner_name in PLANNERS:
            planner = make_planner(planner_name)
            for w in range(a.warmup):
                planner.plan(cloud, np.random.default_rng(10_000 + w), viewpoint=viewpoint)
            times, found = [], []
            for r in range(a.runs):
                rng = np.random.default_rng(r)
                t0 = time.perf_counter()
                grasps = planner.plan(cloud, rng, viewpoint=viewpoint)
                times.append(1e3 * (time.perf_counter() - t0))
                found.append(len(grasps))
            times.sort()
            rows.append({"cloud": cloud_name, "planner": planner_name, "median_ms": statistics.median(times),
                         "p90_ms": times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))],
                         "grasps_median": statistics.median(found), "runs": a.runs})
    load1 = os.getloadavg()
    print(f"{'cloud':<20} {'planner':<10} {'median ms':>10} {'p90 ms':>8} {'grasps':>7}")
    for r in rows:
        print(f"{r['cloud']:<20} {r['planner']:<10} {r['median_ms']:>10.1f} {r['p90_ms']:>8.1f} "
              f"{r['grasps_median']:>7.0f}")
    print(f"{a.points} points, {a.runs} runs each; load average before {load0[0]:.2f}, after {load1[0]:.2f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "load_before": load0, "load_after": load1}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

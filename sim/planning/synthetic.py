"""Synthetic object clouds with exact outward normals (world frame, metres), for the planners' tests and
speed benchmark: surfaces of primitives standing on the table plane z = 0."""

from __future__ import annotations

import numpy as np


def box_surface(rng: np.random.Generator, n: int, size=(0.05, 0.05, 0.10), z0: float = 0.0, offset=(0.0, 0.0)):
    """Points (n, 3) uniform on the surface of an axis-aligned box standing at z0, and their normals."""
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2]] * 2 + [size[0] * size[2]] * 2 + [size[0] * size[1]] * 2)
    face = rng.choice(6, n, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    pts = (rng.random((n, 3)) - 0.5) * size
    pts[np.arange(n), axis] = sign * size[axis] / 2
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    pts += np.array([offset[0], offset[1], z0 + size[2] / 2])
    return pts, nrm


def cylinder_surface(rng: np.random.Generator, n: int, radius=0.03, height=0.12):
    wall, cap = 2 * np.pi * radius * height, np.pi * radius ** 2
    n_wall = int(round(n * wall / (wall + 2 * cap)))
    t = rng.random(n_wall) * 2 * np.pi
    p_wall = np.c_[radius * np.cos(t), radius * np.sin(t), rng.random(n_wall) * height]
    n_wall_ = np.c_[np.cos(t), np.sin(t), np.zeros(n_wall)]
    m = n - n_wall
    r, t = radius * np.sqrt(rng.random(m)), rng.random(m) * 2 * np.pi
    top = rng.random(m) < 0.5
    p_cap = np.c_[r * np.cos(t), r * np.sin(t), np.where(top, height, 0.0)]
    n_cap = np.c_[np.zeros((m, 2)), np.where(top, 1.0, -1.0)]
    return np.r_[p_wall, p_cap], np.r_[n_wall_, n_cap]

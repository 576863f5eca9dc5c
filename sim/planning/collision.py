"""The planners' collision model of the hand: boxes from :meth:`GripperConfig.collision_boxes`.

Hand frame as in :mod:`sim.physics.gripper`: origin at the centre of the palm's inner face, x the closing
axis, z the approach (palm towards fingertips), y = z x x; metres. A candidate grasp is a rotation
``R`` (hand axes as columns, world frame), a TCP position and an opening (pad distance); the
hand origin is ``tcp - tcp_offset * R[:, 2]``.

The hand reaches a grasp by opening to the grasp's width at the pre-grasp pose, ``pregrasp_distance``
behind the grasp along the approach, and moving straight in. What it sweeps is, exactly, each of its
boxes stretched backwards along -z by that distance; those swept boxes, grown by ``margin`` on
every side, must contain no cloud point, and none of their corners may lie lower than
``table_height + table_margin``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.physics.gripper import GripperConfig

_BLOCK_ELEMENTS = 1 << 15
"""Points x candidates per block of the cloud check (float32 arrays of 128 KiB)."""


@dataclass(frozen=True)
class _BoxTest:
    """One point-in-box test in hand coordinates, possibly covering a box and its mirror image in x."""

    mirrored: bool
    """Test ``|x|`` (the box is symmetric about x = 0, or stands for itself and its mirror image)."""
    x_base: tuple[float, float]
    """x bounds at opening 0 (grown), metres."""
    x_rate: tuple[float, float]
    """d(bound) / d(opening)."""
    y_half: float
    z_lo: float
    z_hi: float


class HandModel:
    """Swept, margin-grown hand boxes for a gripper, and batched checks of candidate grasps.

    Args:
        gripper: the hand's geometry; its ``collision_boxes(opening)`` is the only source of the
            box shapes used here.
        pregrasp_distance: how far behind the grasp (metres, along -approach) the hand starts its
            straight approach; the executor must use the same value.
        margin: clearance (metres) the swept boxes must keep from every cloud point.
        table_margin: clearance (metres) every swept box corner must keep above the table plane.
        support_grid: cells per side of the grid over the pad square that measures pad coverage.
    """

    def __init__(self, gripper: GripperConfig, pregrasp_distance: float, margin: float, table_margin: float,
                 support_grid: int = 4):
        if pregrasp_distance < 0 or margin < 0 or table_margin < 0:
            raise ValueError("pregrasp_distance, margin and table_margin must be >= 0 m")
        if support_grid < 1:
            raise ValueError(f"support_grid must be >= 1 cell per side, got {support_grid}")
        self.gripper = gripper
        self.pregrasp_distance = float(pregrasp_distance)
        self.margin = float(margin)
        self.table_margin = float(table_margin)
        self.support_grid = int(support_grid)
        self.tcp_offset = gripper.tcp_offset
        # collision_boxes is affine in the opening up to max_opening (the fingers slide along x):
        # boxes(w) = base + rate * w. Recover base and rate from it and check that model.
        w_max = gripper.max_opening
        base = np.asarray(gripper.collision_boxes(0.0), dtype=np.float64)
        rate = (np.asarray(gripper.collision_boxes(w_max), dtype=np.float64) - base) / w_max
        for w in (0.25 * w_max, 0.6 * w_max):
            if not np.allclose(base + rate * w, gripper.collision_boxes(w), atol=1e-9):
                raise ValueError("GripperConfig.collision_boxes is not affine in the opening; HandModel needs it to be")
        if not np.allclose(rate[:, :, 1:], 0.0):
            raise ValueError("GripperConfig.collision_boxes: only the x extents may depend on the opening")
        if not np.allclose(base[:, 0, 1], -base[:, 1, 1]):
            raise ValueError("GripperConfig.collision_boxes: HandModel needs boxes centred on the hand's y = 0 plane")
        swept = base.copy()
        swept[:, 0, 2] -= self.pregrasp_distance
        self._swept = swept
        self._rate = rate
        self._tests = self._compile_tests()
        # |x| >= a negative lower bound that does not move with the opening holds for every point: skipped
        self._no_lower = tuple(t.mirrored and t.x_base[0] < 0 and t.x_rate[0] == 0 for t in self._tests)

    def _compile_tests(self) -> tuple[_BoxTest, ...]:
        """Point-in-box tests of the margin-grown swept boxes; mirror-image pairs share one |x| test."""
        boxes, rate = self._swept + np.array([-self.margin, self.margin])[:, None], self._rate
        tests = []
        used = set()
        for b in range(len(boxes)):
            if b in used:
                continue
            (x0, y0, z0), (x1, y1, z1) = boxes[b]
            r0, r1 = rate[b, 0, 0], rate[b, 1, 0]
            y_half = float(y1)
            if np.isclose(x0, -x1) and np.isclose(r0, -r1):  # symmetric about x = 0: |x| <= x1
                tests.append(_BoxTest(True, (-1.0, float(x1)), (0.0, float(r1)), y_half, float(z0), float(z1)))
                continue
            mirror = next((c for c in range(b + 1, len(boxes)) if c not in used
                           and np.allclose(boxes[c, :, 1:], boxes[b, :, 1:])
                           and np.isclose(boxes[c, 0, 0], -x1) and np.isclose(boxes[c, 1, 0], -x0)
                           and np.isclose(rate[c, 0, 0], -r1) and np.isclose(rate[c, 1, 0], -r0)), None)
            if mirror is not None:
                used.add(mirror)
                if x1 < 0:  # describe the pair by its +x member
                    x0, x1, r0, r1 = -x1, -x0, -r1, -r0
                tests.append(_BoxTest(True, (float(x0), float(x1)), (float(r0), float(r1)), y_half, float(z0),
                                      float(z1)))
            else:
                tests.append(_BoxTest(False, (float(x0), float(x1)), (float(r0), float(r1)), y_half, float(z0),
                                      float(z1)))
        return tuple(tests)

    def boxes(self, opening: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """Swept boxes (M, B, 2, 3) (min, max corners, hand frame) at ``opening`` (M,), grown by ``grow`` m."""
        w = np.minimum(np.asarray(opening, dtype=np.float64), self.gripper.max_opening)
        grown = self._swept + np.array([-grow, grow])[:, None]
        return grown[None] + self._rate[None] * w[:, None, None, None]

    def table_clear(self, rotation: np.ndarray, tcp: np.ndarray, opening: np.ndarray,
                    table_height: float) -> np.ndarray:
        """(M,) bool: no swept box corner lies below ``table_height + table_margin`` (world z).

        ``rotation`` (M, 3, 3), ``tcp`` (M, 3), ``opening`` (M,). A box's lowest corner takes, on
        each hand axis, the end whose world z is lower, so its height is a sum of per-axis minima.
        """
        return self.table_clear_z(rotation[:, 2, :], tcp[:, 2], opening, table_height)

    def table_clear_z(self, world_z: np.ndarray, tcp_z: np.ndarray, opening: np.ndarray,
                      table_height: float) -> np.ndarray:
        """:meth:`table_clear` from what it needs of the poses: ``world_z`` (M, 3), the rotations' last
        rows (world z of the hand's x, y and approach axes), and ``tcp_z`` (M,), the TCPs' heights.

        Per box and hand axis, ``min(lo * r, hi * r)`` on (M,) arrays (the box ends ``lo``, ``hi`` at each
        candidate's opening, r the axis' world z), summed over the axes as an (M, boxes, 3) array.
        """
        w = np.minimum(np.asarray(opening, dtype=np.float64), self.gripper.max_opening)
        world_z = np.asarray(world_z, dtype=np.float64)
        origin_z = tcp_z - self.tcp_offset * world_z[:, 2]
        base, rate = self._swept, self._rate
        ends = np.empty((len(w), len(base), 3))
        for b in range(len(base)):
            for a in range(3):
                r = world_z[:, a]
                lo = (base[b, 0, a] + rate[b, 0, a] * w) * r
                hi = (base[b, 1, a] + rate[b, 1, a] * w) * r
                np.minimum(lo, hi, out=ends[:, b, a])
        lowest = origin_z[:, None] + ends.sum(axis=2)  # (M, B)
        return (lowest >= table_height + self.table_margin).all(axis=1)

    def check_cloud(self, points: np.ndarray, rotation: np.ndarray, tcp: np.ndarray, opening: np.ndarray,
                    chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Collision and pad support of M candidates against a cloud (N, 3).

        Returns ``free`` (M,) bool (no point inside any swept, margin-grown box), ``support`` (M,)
        int (points between the pads: ``|x| < opening / 2`` and inside the pad square,
        ``|y| <= pad_size / 2``, ``|z - tcp_offset| <= pad_size / 2``, hand frame) and ``coverage``
        (M,) float in [0, 1] (the fraction of the ``support_grid`` x ``support_grid`` cells of the pad
        square, seen along x, that hold a support point). ``support`` and ``coverage`` are 0 for
        candidates in collision.

        Candidates go in chunks of ``chunk``; the cloud in blocks of points sized so that a block's
        (points x candidates) float32 coordinate arrays stay in cache (and the (block, 3) x (3, chunk)
        products under OpenBLAS's multithreading threshold, which on a busy machine costs more than
        it gains); a candidate leaves the remaining blocks as soon as a point hits it.
        """
        m = len(tcp)
        free = np.zeros(m, dtype=bool)
        support = np.zeros(m, dtype=np.int64)
        coverage = np.zeros(m)
        if m == 0:
            return free, support, coverage
        pts = np.ascontiguousarray(points, dtype=np.float32)
        w = np.minimum(np.asarray(opening, dtype=np.float64), self.gripper.max_opening)
        half_w = (0.5 * w).astype(np.float32)
        x_lo = [(t.x_base[0] + t.x_rate[0] * w).astype(np.float32) for t in self._tests]
        x_hi = [(t.x_base[1] + t.x_rate[1] * w).astype(np.float32) for t in self._tests]
        half_pad = self.gripper.pad_size / 2
        cells = self.support_grid
        to_cell = cells / (2 * half_pad)
        for s in range(0, m, chunk):
            e = min(s + chunk, m)
            rot = rotation[s:e]
            origin = tcp[s:e] - self.tcp_offset * rot[:, :, 2]
            shift = np.einsum("mi,mij->mj", origin, rot).astype(np.float32)  # hand origin, rotated coordinates
            axes = [np.ascontiguousarray(rot[:, :, a].T, dtype=np.float32) for a in range(3)]  # (3, c) each
            alive = np.arange(e - s)
            count = np.zeros(e - s, dtype=np.int64)
            occupied = np.zeros((e - s, cells * cells), dtype=bool)
            block = max(16, _BLOCK_ELEMENTS // (e - s))
            changed = True
            for b in range(0, len(pts), block):
                if len(alive) == 0:
                    break
                if changed:  # the alive candidates' parameters, gathered again only when some died
                    sh = shift[alive]
                    a0, a1, a2 = (axes[a][:, alive] for a in range(3))
                    lo_a = [lo[s + alive] for lo in x_lo]
                    hi_a = [hi[s + alive] for hi in x_hi]
                    hw_a = half_w[s + alive]
                p = pts[b:b + block]
                x = p @ a0 - sh[:, 0]  # (block, alive), hand frame
                y = p @ a1 - sh[:, 1]
                z = p @ a2 - sh[:, 2]
                ax, ay = np.abs(x), np.abs(y)
                hit = None
                for t, lo, hi, trivial in zip(self._tests, lo_a, hi_a, self._no_lower, strict=True):
                    xs = ax if t.mirrored else x
                    inside = xs <= hi
                    if not trivial:
                        inside &= xs >= lo
                    inside &= ay <= t.y_half
                    inside &= z >= t.z_lo
                    inside &= z <= t.z_hi
                    if hit is None:
                        hit = inside
                    else:
                        hit |= inside
                zc = z - np.float32(self.tcp_offset)
                between = ax < hw_a
                between &= ay <= half_pad
                between &= np.abs(zc) <= half_pad
                flat = np.flatnonzero(between)  # (point, candidate) pairs, row-major
                if len(flat):
                    cols = flat % len(alive)
                    count[alive] += np.bincount(cols, minlength=len(alive))
                    iy = np.clip(((y.ravel()[flat] + half_pad) * to_cell).astype(np.int64), 0, cells - 1)
                    iz = np.clip(((zc.ravel()[flat] + half_pad) * to_cell).astype(np.int64), 0, cells - 1)
                    occupied.ravel()[alive[cols] * (cells * cells) + iy * cells + iz] = True
                dead = hit.any(axis=0)
                changed = bool(dead.any())
                if changed:
                    alive = alive[~dead]
            free[s + alive] = True
            support[s + alive] = count[alive]
            coverage[s + alive] = occupied[alive].sum(axis=1) / (cells * cells)
        return free, support, coverage

"""Farthest point sampling (FPS) and index gathering.

FPS here is the exact greedy algorithm: start at ``start_index``; keep for every point its squared distance
to the selected set; repeatedly select the unselected point with the largest such distance, exact ties going
to the HIGHEST index. Points already selected are never selected again, so ``n_samples == N`` returns a
permutation even when the cloud contains duplicate points.

CPU tensors (and :func:`fps_numpy`) use the Rust ``fpsample`` package (``fpsample.fps_sampling``), which
implements the same exact algorithm in float32 and (empirically, fpsample 1.0.2) breaks exact ties by the
highest index too; the torch loop uses that rule and sums ``(dx^2 + dy^2) + dz^2`` in fpsample's order, so
on float32 input the two give identical indices, regular grids with many exact ties included (checked in
``tests/test_ops.py``). Remaining differences:

* once only duplicates of already selected points remain, ``fpsample`` repeats indices; such outputs are
  detected and recomputed with the (masking) torch loop, so the no-repeat guarantee holds on every path;
* ``fpsample`` computes in float32, so float64 inputs may differ from the float64 torch loop at near-ties.

Pass ``backend="torch"`` to force the torch loop on CPU (e.g. for float64 FPS).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .knn import check_points

try:
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - exercised only without fpsample
    _fpsample = None

__all__ = ["farthest_point_sample", "fps_numpy", "gather_points"]

_BACKENDS = ("auto", "torch", "fpsample")


def _check_counts(n_points: int, n_samples: int, start_index: int) -> None:
    if not isinstance(n_samples, (int, np.integer)) or isinstance(n_samples, bool) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive int, got {n_samples!r}")
    if n_samples > n_points:
        raise ValueError(
            f"n_samples={n_samples} is larger than the number of points N={n_points}; "
            "FPS cannot return more distinct points than the cloud has"
        )
    if not isinstance(start_index, (int, np.integer)) or isinstance(start_index, bool):
        raise ValueError(f"start_index must be an int, got {start_index!r}")
    if not 0 <= start_index < n_points:
        raise ValueError(f"start_index must satisfy 0 <= start_index < N={n_points}, got {start_index}")


def _fps_torch(xyz: Tensor, n_samples: int, start_index: int) -> Tensor:
    """Reference exact FPS loop on any device; ``xyz`` ``[B, N, D]`` -> ``[B, n_samples]`` int64.

    Exact ties go to the HIGHEST index (the rule ``fpsample`` uses). To get that from ``argmax`` (which
    returns the first maximum) the loop works on the points in reversed order, ``r = N - 1 - index``.
    """
    b, n, d = xyz.shape
    dtype = torch.promote_types(xyz.dtype, torch.float32)
    device = xyz.device
    with torch.no_grad():
        # coordinate planes [B, D, N] (reversed along N): per-coordinate elementwise ops are much faster than
        # a reduction over a size-3 inner dim, and sum in the same order as fpsample ((dx^2 + dy^2) + dz^2)
        pts = xyz.detach().to(dtype).flip(1).transpose(1, 2).contiguous()
        planes = pts.unbind(1) if d <= 8 else None
        out = torch.empty(b, n_samples, dtype=torch.long, device=device)
        dist = torch.full((b, n), float("inf"), dtype=dtype, device=device)
        cur = torch.full((b, 1), n - 1 - start_index, dtype=torch.long, device=device)  # reversed index
        for i in range(n_samples):
            out[:, i : i + 1] = cur
            if i == n_samples - 1:
                break
            centre = pts.gather(2, cur.unsqueeze(1).expand(b, d, 1))  # [B, D, 1]
            if planes is not None:
                d2 = (planes[0] - centre[:, 0]).square_()
                for j in range(1, d):
                    d2 += (planes[j] - centre[:, j]).square_()
            else:
                d2 = (pts - centre).square_().sum(1)
            torch.minimum(dist, d2, out=dist)
            dist.scatter_(1, cur, -1.0)  # selected points stay at -1: never picked again
            cur = dist.argmax(dim=-1, keepdim=True)
    return (n - 1) - out


def _fps_numpy_loop(points: np.ndarray, n_samples: int, start_index: int) -> np.ndarray:
    """Same algorithm and tie rule (highest index) as :func:`_fps_torch`, float64, one cloud."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[::-1].T)  # [D, N], reversed
    n = pts.shape[1]
    out = np.empty(n_samples, dtype=np.int64)
    dist = np.full(n, np.inf)
    cur = n - 1 - int(start_index)
    for i in range(n_samples):
        out[i] = cur
        if i == n_samples - 1:
            break
        d2 = (pts[0] - pts[0, cur]) ** 2
        for j in range(1, pts.shape[0]):
            d2 += (pts[j] - pts[j, cur]) ** 2
        np.minimum(dist, d2, out=dist)
        dist[cur] = -1.0  # stays -1 under np.minimum: never picked again
        cur = int(np.argmax(dist))
    return (n - 1) - out


def _fps_one_fpsample(points: np.ndarray, n_samples: int, start_index: int) -> np.ndarray | None:
    """fpsample indices (int64) for one cloud, or None when it repeated an index (duplicate points)."""
    idx = np.asarray(_fpsample.fps_sampling(points, int(n_samples), start_idx=int(start_index)))
    idx = idx.astype(np.int64, copy=False)
    if np.unique(idx).size != idx.size:
        return None
    return idx


def farthest_point_sample(
    xyz: Tensor,
    n_samples: int,
    start_index: int = 0,
    backend: str = "auto",
) -> Tensor:
    """Exact, deterministic farthest point sampling.

    Args:
        xyz: ``[B, N, D]`` points (``D = 3`` for xyz, any units), finite.
        n_samples: number of points to select, ``1 <= n_samples <= N``.
        start_index: index of the first selected point (same for every batch element), ``0 <= . < N``.
        backend: ``"auto"`` (``fpsample`` for CPU tensors when installed, the torch loop otherwise),
            ``"torch"`` (loop on ``xyz.device``), or ``"fpsample"`` (CPU tensors; error if not installed).

    Returns:
        ``[B, n_samples]`` ``int64`` indices on ``xyz.device``; column 0 is ``start_index``; no index repeats
        (``n_samples == N`` gives a permutation). No gradient flows through FPS.

    Raises:
        ValueError: bad shape / non-finite input, ``n_samples > N`` or ``< 1``, bad ``start_index``/backend.
    """
    check_points(xyz, "xyz", None)
    b, n, _ = xyz.shape
    _check_counts(n, n_samples, start_index)
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "fpsample":
        if _fpsample is None:
            raise ValueError("backend='fpsample' needs the fpsample package, which is not importable")
        if xyz.device.type != "cpu":
            raise ValueError(f"backend='fpsample' needs a CPU tensor, got device {xyz.device}")
    use_fpsample = backend == "fpsample" or (
        backend == "auto" and _fpsample is not None and xyz.device.type == "cpu"
    )
    if not use_fpsample:
        return _fps_torch(xyz, n_samples, start_index)
    pts = xyz.detach().to(torch.float32).numpy()
    out = torch.empty(b, n_samples, dtype=torch.long)
    for i in range(b):
        idx = _fps_one_fpsample(pts[i], n_samples, start_index)
        if idx is None:  # duplicates exhausted the distinct points: use the masking reference loop
            out[i] = _fps_torch(xyz[i : i + 1], n_samples, start_index)[0]
        else:
            out[i] = torch.from_numpy(idx)
    return out


def fps_numpy(points: np.ndarray, n_samples: int, start_index: int = 0, method: str = "exact") -> np.ndarray:
    """Farthest point sampling of one cloud, for non-torch callers.

    Args:
        points: ``[N, D]`` array (``D = 3`` for xyz), finite.
        n_samples: ``1 <= n_samples <= N``.
        start_index: first selected index, ``0 <= start_index < N``.
        method: ``"exact"`` (below) or ``"bucket"``: fpsample's bucket kd-line FPS
            (``bucket_fps_kdline_sampling``, tree height 7), an approximation that spreads points as
            evenly at ~15x the speed on 30k-point clouds; deterministic for a given ``start_index``,
            but neither its first index nor its order equal exact FPS. Falls back to exact FPS where
            fpsample is missing or repeats indices.

    Returns:
        ``[n_samples]`` ``int64`` indices into ``points``, first = ``start_index``, no repeats. Uses
        ``fpsample`` when installed (falling back to a numpy loop for clouds whose duplicates make it repeat
        indices), otherwise a float64 numpy loop. Same conventions as :func:`farthest_point_sample`.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 1:
        raise ValueError(f"points must have shape [N, D] (e.g. [N, 3]), got shape {pts.shape}")
    if pts.shape[0] == 0:
        raise ValueError("points must contain at least one point (N >= 1), got N=0")
    if not np.issubdtype(pts.dtype, np.number) or not np.isfinite(pts).all():
        raise ValueError("points contains NaN/inf or non-numeric values; expected finite coordinates")
    _check_counts(pts.shape[0], n_samples, start_index)
    if method not in ("exact", "bucket"):
        raise ValueError(f"method must be 'exact' or 'bucket', got {method!r}")
    if method == "bucket" and _fpsample is not None and n_samples < pts.shape[0]:
        idx = np.asarray(
            _fpsample.bucket_fps_kdline_sampling(np.asarray(pts, dtype=np.float32), int(n_samples), h=7,
                                                 start_idx=int(start_index)),
            dtype=np.int64,
        )
        if len(np.unique(idx)) == n_samples:
            return idx
    if _fpsample is not None:
        idx = _fps_one_fpsample(np.asarray(pts, dtype=np.float32), n_samples, start_index)
        if idx is not None:
            return idx
    return _fps_numpy_loop(pts, int(n_samples), int(start_index))


def gather_points(xyz: Tensor, idx: Tensor) -> Tensor:
    """Gather points / per-point features by index, differentiably w.r.t. ``xyz``.

    Args:
        xyz: ``[B, N, C]`` points or features.
        idx: ``[B, M]`` (or ``[B, *S]``, e.g. the ``[B, M, k]`` output of :func:`~hgac.ops.knn.knn`) integer
            indices in ``[0, N)`` on the same device.

    Returns:
        ``[B, M, C]`` (``[B, *S, C]``): ``out[b, m] = xyz[b, idx[b, m]]``.
    """
    if not isinstance(xyz, Tensor) or xyz.ndim != 3:
        shape = tuple(xyz.shape) if isinstance(xyz, Tensor) else type(xyz).__name__
        raise ValueError(f"xyz must be a tensor of shape [B, N, C], got {shape}")
    if not isinstance(idx, Tensor) or idx.ndim < 2 or idx.shape[0] != xyz.shape[0]:
        shape = tuple(idx.shape) if isinstance(idx, Tensor) else type(idx).__name__
        raise ValueError(f"idx must be an integer tensor of shape [B, M] with B={xyz.shape[0]}, got {shape}")
    if idx.dtype.is_floating_point or idx.dtype.is_complex or idx.dtype == torch.bool:
        raise ValueError(f"idx must be an integer tensor, got dtype {idx.dtype}")
    b, _, c = xyz.shape
    flat = idx.reshape(b, -1).long()
    out = torch.gather(xyz, 1, flat.unsqueeze(-1).expand(b, flat.shape[1], c))
    return out.reshape(*idx.shape, c)

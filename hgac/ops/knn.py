"""k-nearest-neighbour search on batched point clouds.

All functions take batched clouds ``[B, N, D]`` (``D`` is 3 for xyz; the torch backend also works for
feature spaces of any dimension, e.g. DGCNN's dynamic graphs) and return squared Euclidean distances in
the squared units of the input (m^2 for metre clouds) together with ``int64`` indices into ``ref``.

Two backends find the neighbour *indices*:

* ``"torch"``: chunked brute force with the matmul expansion ``|q|^2 - 2 q.r + |r|^2`` (clamped at 0,
  after centring both clouds on the mean of ``ref`` to limit cancellation), then ``topk``/``argmin``.
  Works on any device; memory per chunk is about ``B * chunk * N`` elements of the compute dtype.
* ``"kdtree"``: ``scipy.spatial.cKDTree`` per batch element (CPU only, float64 internally).

``"auto"`` uses ``"kdtree"`` for CPU tensors with ``D <= 8`` when scipy is importable, ``"torch"`` otherwise.

Whatever the backend, the returned distances are recomputed exactly from the chosen indices by a gather,
``((q - ref[idx]) ** 2).sum(-1)``, so they are differentiable w.r.t. both ``query`` and ``ref`` with exact
gradients (the index choice itself is piecewise constant and carries no gradient). The two backends
therefore agree to float tolerance; they can only differ in *which* index is returned when two candidates
are at (numerically) the same distance.

:func:`knn_indices` returns the indices alone, ordered by the backend's own distances, without that gather
and re-sort: for callers that use the neighbour SET only (graph descriptors, edge pooling), where it saves
the recomputation (~20% of a ``knn`` call on 2048 points) at batch 1 on CPU.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

try:  # scipy is a hard dependency of the package, but keep the torch path usable without it
    from scipy.spatial import cKDTree as _cKDTree
except ImportError:  # pragma: no cover - exercised only without scipy
    _cKDTree = None

__all__ = ["all_finite", "knn", "knn_indices", "nearest_neighbor", "neighbour_dist2", "check_points"]

_BACKENDS = ("auto", "torch", "kdtree")
# Upper bound on the number of elements of one [B, chunk, N] distance block of the torch backend
# (2**26 float32 = 256 MiB). The effective chunk is min(chunk_size, this // (B * N)), at least 1.
_MAX_BLOCK_ELEMS = 2**26
_KDTREE_MAX_DIM = 8
_KDTREE_PARALLEL_MIN_QUERIES = 8192


def all_finite(x: Tensor) -> bool:
    """Whether every element of ``x`` is finite (no NaN / inf).

    One reduction in the common case: a finite sum means every element is finite (a NaN or inf element makes the
    sum NaN or inf); only when the sum is not finite (a non-finite element, or finite values whose sum overflows)
    is the element-wise check run. ~10x cheaper than ``torch.isfinite(x).all()`` on an image-sized tensor."""
    if not x.is_floating_point():
        return bool(torch.isfinite(x).all())
    return math.isfinite(x.detach().sum().item()) or bool(torch.isfinite(x).all())


def check_points(x: object, name: str, dim: int | None = 3) -> Tensor:
    """Validate a batched point cloud and return it unchanged.

    Args:
        x: the object to check; must be a floating-point ``torch.Tensor`` of shape ``[B, N, dim]``
            (any ``D >= 1`` when ``dim`` is None) with ``B >= 1``, ``N >= 1`` and only finite values.
        name: argument name used in the error messages.
        dim: required size of the last dimension, or None for any size.

    Raises:
        ValueError: naming ``name`` and what was expected.
    """
    want = f"[B, N, {dim if dim is not None else 'D'}]"
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {want}, got {type(x).__name__}")
    if x.ndim != 3:
        raise ValueError(f"{name} must have shape {want} (3 dims), got shape {tuple(x.shape)}")
    if dim is not None and x.shape[-1] != dim:
        raise ValueError(f"{name} must have shape {want}: last dim must be {dim}, got shape {tuple(x.shape)}")
    if x.shape[-1] < 1:
        raise ValueError(f"{name} must have shape {want} with D >= 1, got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.shape[0] == 0:
        raise ValueError(f"{name} must have batch size B >= 1, got shape {tuple(x.shape)}")
    if x.shape[1] == 0:
        raise ValueError(f"{name} must contain at least one point (N >= 1), got shape {tuple(x.shape)}")
    if not all_finite(x):
        raise ValueError(f"{name} contains NaN or inf values; expected finite coordinates")
    return x


def _check_pair(query: Tensor, ref: Tensor, dim: int | None) -> None:
    check_points(query, "query", dim)
    check_points(ref, "ref", dim)
    _check_shapes(query, ref)


def _check_shapes(query: Tensor, ref: Tensor) -> None:
    for name, x in (("query", query), ("ref", ref)):
        if not isinstance(x, Tensor) or x.ndim != 3 or 0 in x.shape or not x.is_floating_point():
            what = f"shape {tuple(x.shape)} {x.dtype}" if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must be a floating-point tensor of shape [B, N, D], got {what}")
    if query.shape[0] != ref.shape[0]:
        raise ValueError(
            f"query and ref must have the same batch size, got {query.shape[0]} and {ref.shape[0]}"
        )
    if query.shape[-1] != ref.shape[-1]:
        raise ValueError(
            f"query and ref must have the same last dim, got {query.shape[-1]} and {ref.shape[-1]}"
        )
    if query.device != ref.device:
        raise ValueError(f"query and ref must be on the same device, got {query.device} and {ref.device}")


def _resolve_backend(backend: str, query: Tensor) -> str:
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "kdtree":
        if _cKDTree is None:
            raise ValueError("backend='kdtree' needs scipy, which is not importable")
        if query.device.type != "cpu":
            raise ValueError(f"backend='kdtree' needs CPU tensors, got device {query.device}")
        return "kdtree"
    if backend == "auto":
        if _cKDTree is not None and query.device.type == "cpu" and query.shape[-1] <= _KDTREE_MAX_DIM:
            return "kdtree"
        return "torch"
    return "torch"


def _compute_dtype(*tensors: Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    # half / bfloat16 are far too coarse for the expansion; search in at least float32
    return torch.promote_types(dtype, torch.float32)


@torch.no_grad()
def _indices_torch(query: Tensor, ref: Tensor, k: int, chunk_size: int) -> Tensor:
    """Brute-force k-NN indices ``[B, M, k]`` (ascending by the expanded distance)."""
    dtype = _compute_dtype(query, ref)
    with torch.autocast(device_type=query.device.type, enabled=False):
        ref_c = ref.to(dtype)
        center = ref_c.mean(dim=1, keepdim=True)  # translation invariance; reduces cancellation
        ref_c = ref_c - center
        q_c = query.to(dtype) - center
        b, m, _ = q_c.shape
        n = ref_c.shape[1]
        r2 = (ref_c * ref_c).sum(-1).unsqueeze(1)  # [B, 1, N]
        ref_t = ref_c.transpose(1, 2)  # [B, D, N]
        rows = max(1, min(int(chunk_size), _MAX_BLOCK_ELEMS // max(1, b * n)))
        out = torch.empty(b, m, k, dtype=torch.long, device=query.device)
        for s in range(0, m, rows):
            q = q_c[:, s : s + rows]
            d2 = torch.baddbmm(r2, q, ref_t, beta=1.0, alpha=-2.0)  # r2 - 2 q.r
            d2.add_((q * q).sum(-1, keepdim=True)).clamp_(min=0.0)
            if k == 1:
                out[:, s : s + rows, 0] = d2.argmin(dim=-1)
            else:
                out[:, s : s + rows] = d2.topk(k, dim=-1, largest=False, sorted=True).indices
    return out


@torch.no_grad()
def _indices_kdtree(query: Tensor, ref: Tensor, k: int) -> Tensor:
    """k-NN indices ``[B, M, k]`` from one cKDTree per batch element (CPU)."""
    r_np = ref.detach().to(torch.float64).numpy()
    q_np = r_np if query is ref else query.detach().to(torch.float64).numpy()  # self-neighbourhoods: one copy
    b, m, _ = q_np.shape
    out = torch.empty(b, m, k, dtype=torch.long)
    workers = -1 if m >= _KDTREE_PARALLEL_MIN_QUERIES else 1  # thread start-up dominates small queries
    for i in range(b):
        _, ii = _cKDTree(r_np[i]).query(q_np[i], k=k, workers=workers)
        out[i] = torch.from_numpy(ii.astype("int64", copy=False).reshape(m, k))
    return out


def _gather_dist2(query: Tensor, ref: Tensor, idx: Tensor) -> Tensor:
    """Exact, differentiable squared distances ``|query[b, i] - ref[b, idx[b, i, j]]|^2`` -> ``[B, M, k]``."""
    b, m, k = idx.shape
    d = ref.shape[-1]
    nbr = torch.gather(ref, 1, idx.reshape(b, m * k, 1).expand(b, m * k, d)).reshape(b, m, k, d)
    diff = query.unsqueeze(2) - nbr
    return (diff * diff).sum(-1)


def neighbour_dist2(query: Tensor, ref: Tensor, idx: Tensor) -> Tensor:
    """Exact, differentiable squared distances ``|query[b, i] - ref[b, idx[b, i]]|^2`` -> ``[B, M]`` for given
    neighbour indices ``idx`` ``[B, M]`` (e.g. found earlier): the same operations as :func:`nearest_neighbor`'s
    distances, so with its indices the values and gradients are its own, bit for bit."""
    return _gather_dist2(query, ref, idx.unsqueeze(-1)).squeeze(-1)


def knn(
    query: Tensor,
    ref: Tensor,
    k: int,
    chunk_size: int = 1024,
    backend: str = "auto",
) -> tuple[Tensor, Tensor]:
    """k nearest neighbours in ``ref`` of every point of ``query``.

    Args:
        query: ``[B, M, D]`` query points (``D = 3`` for xyz; any ``D >= 1`` is accepted).
        ref: ``[B, N, D]`` reference points, same batch size, dim, and device as ``query``.
        k: number of neighbours, ``1 <= k <= N``.
        chunk_size: number of query points processed per block by the torch backend (memory is about
            ``B * chunk_size * N`` elements; the block is shrunk further if that exceeds ~2**26 elements).
            Results do not depend on it.
        backend: ``"auto"`` | ``"torch"`` | ``"kdtree"``, see the module docstring.

    Returns:
        ``(dist2, idx)``: ``dist2`` ``[B, M, k]`` squared Euclidean distances (input units squared),
        ascending along the last dim, differentiable w.r.t. ``query`` and ``ref``; ``idx`` ``[B, M, k]``
        ``int64`` indices into ``ref``'s point dim.

    Notes:
        The query point itself is NOT excluded: when ``query`` is ``ref`` (DGCNN-style graphs) each point's
        first neighbour is itself at distance 0 (or an exact duplicate of it, also at distance 0), so ask for
        ``k + 1`` and drop column 0 if self-loops are unwanted. Order among exactly tied distances is
        unspecified.

    Raises:
        ValueError: on bad shapes, empty or non-finite clouds, ``k < 1`` or ``k > N``, unknown backend.
    """
    idx = knn_indices(query, ref, k, chunk_size=chunk_size, backend=backend)
    dist2 = _gather_dist2(query, ref, idx)
    if k > 1:  # the exact distances may reorder near-ties of the search; keep them ascending
        dist2, order = dist2.sort(dim=-1, stable=True)
        idx = idx.gather(-1, order)
    return dist2, idx


def knn_indices(
    query: Tensor,
    ref: Tensor,
    k: int,
    chunk_size: int = 1024,
    backend: str = "auto",
    check_finite: bool = True,
) -> Tensor:
    """Indices ``[B, M, k]`` (``int64``) of the ``k`` nearest neighbours in ``ref`` of every ``query`` point.

    The search of :func:`knn` without its exact distance recomputation: no distances, no gradient, and the
    neighbours come in the order of the backend's own distances (float64 cKDTree distances, or the torch
    backend's matmul expansion), so near-ties may be ordered differently from :func:`knn`'s output while the
    neighbour sets agree (up to which of several equidistant candidates is taken). Same arguments and errors
    as :func:`knn`; ``check_finite=False`` skips the NaN/inf scan of both clouds (shapes are still checked),
    for callers that validated them already.
    """
    if check_finite:
        _check_pair(query, ref, None)
    else:
        _check_shapes(query, ref)
    n = ref.shape[1]
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ValueError(f"k must be a positive int, got {k!r}")
    if k > n:
        raise ValueError(f"k={k} is larger than the number of reference points N={n}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if _resolve_backend(backend, query) == "kdtree":
        return _indices_kdtree(query, ref, k)
    return _indices_torch(query, ref, k, chunk_size)


def nearest_neighbor(
    query: Tensor,
    ref: Tensor,
    chunk_size: int = 2048,
    backend: str = "auto",
) -> tuple[Tensor, Tensor]:
    """Nearest neighbour (k = 1 fast path of :func:`knn`).

    On CPU (``backend="auto"`` with scipy) the indices come from a cKDTree under ``no_grad``; on other
    devices from a chunked matmul expansion + ``argmin``. Either way the distance is then recomputed exactly
    by a gather, so values and gradients are exact and agree between backends to float tolerance.

    Args:
        query: ``[B, M, D]`` query points.
        ref: ``[B, N, D]`` reference points.
        chunk_size: query points per block of the torch backend (see :func:`knn`).
        backend: ``"auto"`` | ``"torch"`` | ``"kdtree"``.

    Returns:
        ``(dist2, idx)``: ``dist2`` ``[B, M]`` squared distance to the nearest ``ref`` point
        (differentiable w.r.t. both inputs), ``idx`` ``[B, M]`` ``int64`` index of that point in ``ref``.
    """
    dist2, idx = knn(query, ref, 1, chunk_size=chunk_size, backend=backend)
    return dist2.squeeze(-1), idx.squeeze(-1)

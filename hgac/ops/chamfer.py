"""Chamfer distance and F-score between batched point clouds.

Conventions (those of XMFNet / HGACNet):

* :func:`chamfer_distance` is the squared-L2 Chamfer ``L_CD2``::

      CD(P, G) = mean_{x in P} min_{y in G} |x - y|^2  +  mean_{y in G} min_{x in P} |y - x|^2

  i.e. the two directional means are SUMMED (not halved). Units are the squared input units (m^2 for
  metre clouds). Papers' "CD x 10^-3" tables report this value times 1000. ``metric="l1"`` gives the L1
  Chamfer of PCN-style papers instead: the means of the Euclidean (not squared) distances, halved, in input
  units; as a loss it weighs a far point linearly rather than quadratically.
* :func:`f_score` with ``squared=True`` (default) thresholds SQUARED nearest-neighbour distances, the
  reference codes' "F-Score@0.001" convention (``threshold=0.001`` = radius ~0.0316 on unit-ball clouds);
  with ``squared=False`` it thresholds Euclidean distances in input units (``threshold=0.005`` = F-Score@5 mm
  on metre clouds).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .knn import check_points, nearest_neighbor

__all__ = ["CHAMFER_METRICS", "chamfer_distance", "chamfer_from_distances", "f_score"]

_REDUCTIONS = ("mean", "sum", "none")
CHAMFER_METRICS = ("l2", "l1")
_L1_EPS = 1e-12


def _check_pair(pred: Tensor, gt: Tensor) -> None:
    check_points(pred, "pred", 3)
    check_points(gt, "gt", 3)
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred and gt must have the same batch size, got {pred.shape[0]} and {gt.shape[0]}")
    if pred.device != gt.device:
        raise ValueError(f"pred and gt must be on the same device, got {pred.device} and {gt.device}")


def chamfer_distance(
    pred: Tensor,
    gt: Tensor,
    reduction: str = "mean",
    chunk_size: int = 2048,
    backend: str = "auto",
    metric: str = "l2",
) -> Tensor:
    """Squared-L2 Chamfer distance ``L_CD2`` (directional means summed), differentiable w.r.t. both inputs; or,
    with ``metric="l1"``, the L1 Chamfer (directional means of Euclidean distances, halved).

    Args:
        pred: ``[B, N, 3]`` predicted cloud.
        gt: ``[B, M, 3]`` ground-truth cloud (``M`` may differ from ``N``).
        reduction: ``"mean"`` (scalar, mean over the batch), ``"sum"`` (scalar) or ``"none"`` (``[B]``).
        chunk_size, backend: passed to :func:`~hgac.ops.knn.nearest_neighbor`.
        metric: ``"l2"`` (squared distances, summed) or ``"l1"`` (distances, halved).

    Returns:
        Chamfer distance in squared input units (``l1``: input units): a scalar, or ``[B]`` for
        ``reduction="none"``.

    Raises:
        ValueError: wrong rank / last dim != 3, empty clouds, NaN/inf, batch mismatch, bad reduction.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if metric not in CHAMFER_METRICS:
        raise ValueError(f"metric must be one of {CHAMFER_METRICS}, got {metric!r}")
    _check_pair(pred, gt)
    d_pg, _ = nearest_neighbor(pred, gt, chunk_size=chunk_size, backend=backend)  # [B, N] squared
    d_gp, _ = nearest_neighbor(gt, pred, chunk_size=chunk_size, backend=backend)  # [B, M]
    return chamfer_from_distances(d_pg, d_gp, reduction, metric)


def chamfer_from_distances(d_pg: Tensor, d_gp: Tensor, reduction: str = "mean", metric: str = "l2") -> Tensor:
    """:func:`chamfer_distance` from its two directional SQUARED nearest-neighbour distances: ``d_pg`` ``[B, N]``
    (each predicted point to the ground truth) and ``d_gp`` ``[B, M]`` (each ground-truth point to the prediction),
    e.g. assembled from parts computed apart (``hgac.losses.chamfer_loss`` with cached terms)."""
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if metric not in CHAMFER_METRICS:
        raise ValueError(f"metric must be one of {CHAMFER_METRICS}, got {metric!r}")
    if metric == "l1":  # the epsilon keeps the gradient of sqrt finite where a point sits on its neighbour
        cd = 0.5 * ((d_pg + _L1_EPS).sqrt().mean(dim=1) + (d_gp + _L1_EPS).sqrt().mean(dim=1))
    else:
        cd = d_pg.mean(dim=1) + d_gp.mean(dim=1)
    if reduction == "mean":
        return cd.mean()
    if reduction == "sum":
        return cd.sum()
    return cd


def f_score(
    pred: Tensor,
    gt: Tensor,
    threshold: float,
    squared: bool = True,
    chunk_size: int = 2048,
    backend: str = "auto",
) -> Tensor:
    """F-score per batch element (not differentiable).

    ``precision`` = fraction of ``pred`` points whose nearest ``gt`` point is closer than ``threshold``;
    ``recall`` = fraction of ``gt`` points whose nearest ``pred`` point is closer than ``threshold``;
    ``F = 2 P R / (P + R)``, and 0 where ``P + R = 0``. Comparisons are strict (``<``).

    Args:
        pred: ``[B, N, 3]`` predicted cloud.
        gt: ``[B, M, 3]`` ground-truth cloud.
        threshold: with ``squared=True`` compared against SQUARED distances (squared input units; the
            reference codes' "F-Score@0.001" is ``threshold=0.001`` -> radius ~0.0316 on unit-ball clouds);
            with ``squared=False`` compared against Euclidean distances in input units (F-Score@5 mm on metre
            clouds is ``threshold=0.005, squared=False``). Must be finite and > 0.
        squared: which convention ``threshold`` uses, see above.
        chunk_size, backend: passed to :func:`~hgac.ops.knn.nearest_neighbor`.

    Returns:
        ``[B]`` F-scores in ``[0, 1]``, dtype of the (promoted, at least float32) inputs.
    """
    threshold = float(threshold)
    if not (threshold > 0.0 and threshold < float("inf")):
        raise ValueError(f"threshold must be a finite positive number, got {threshold!r}")
    _check_pair(pred, gt)
    with torch.no_grad():
        d_pg, _ = nearest_neighbor(pred, gt, chunk_size=chunk_size, backend=backend)
        d_gp, _ = nearest_neighbor(gt, pred, chunk_size=chunk_size, backend=backend)
        dtype = torch.promote_types(d_pg.dtype, torch.float32)
        d_pg, d_gp = d_pg.to(dtype), d_gp.to(dtype)
        if not squared:
            d_pg, d_gp = d_pg.sqrt(), d_gp.sqrt()
        precision = (d_pg < threshold).to(dtype).mean(dim=1)
        recall = (d_gp < threshold).to(dtype).mean(dim=1)
        denom = precision + recall
        f = torch.where(denom > 0, 2.0 * precision * recall / denom.clamp_min(torch.finfo(dtype).tiny), 0.0)
    return f

"""Training losses of HGACNet: ``L_total = lambda_cd * L_CD2 + lambda_contrast * L_contrast`` (0.8 / 0.2); of the
EGIINet baseline: ``lambda_cd * L_CD + lambda_guidance * L_guidance`` (1 / 0.01, its reference's recipe)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from hgac.models.config import CD_TARGETS, HGACNetConfig
from hgac.ops import (
    chamfer_distance,
    chamfer_from_distances,
    check_points,
    gather_points,
    nearest_neighbor,
    neighbour_dist2,
)

__all__ = ["CD_TARGETS", "KEPT_TERMS", "chamfer_loss", "completion_loss", "contrastive_loss", "guidance_term",
           "total_loss"]


def contrastive_loss(point_emb: Tensor, image_emb: Tensor, temperature: float = 0.07) -> Tensor:
    """C-Loss: symmetric InfoNCE between paired point and image embeddings over the batch.

    ``logits[i, j] = cos(point_i, image_j) / temperature``; the loss is the mean of the cross-entropy of each
    row against its diagonal (point -> image) and of each column (image -> point), i.e.
    ``-(1/2) [mean_i log softmax_j logits[i, j]|_{j=i} + mean_i log softmax_j logits[j, i]|_{j=i}]``. The
    paper writes sums over ``i``; the batch mean is used so the 0.8 / 0.2 weighting does not depend on B.

    Args:
        point_emb, image_emb: ``[B, D]`` with ``B >= 2`` (negatives come from the other samples).
        temperature: ``tau > 0``.

    Returns: scalar loss.

    Raises:
        ValueError: shapes differ / not 2-D, ``B < 2``, ``temperature <= 0``.
    """
    if not isinstance(point_emb, Tensor) or not isinstance(image_emb, Tensor):
        raise ValueError("point_emb and image_emb must be tensors of shape [B, D]")
    if point_emb.ndim != 2 or point_emb.shape != image_emb.shape:
        raise ValueError(f"point_emb and image_emb must both be [B, D], got {tuple(point_emb.shape)} and "
                         f"{tuple(image_emb.shape)}")
    if point_emb.shape[0] < 2:
        raise ValueError(f"contrastive_loss needs a batch of at least 2 pairs (negatives come from the batch), "
                         f"got B={point_emb.shape[0]}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    p = F.normalize(point_emb, dim=-1)
    i = F.normalize(image_emb, dim=-1)
    logits = p @ i.t() / temperature
    target = torch.arange(logits.shape[0], device=logits.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target))


def completion_loss(pred: Tensor, gt: Tensor, metric: str = "l2") -> Tensor:
    """``L_CD2`` (squared-L2 Chamfer, the two directional means summed; ``metric="l1"``: the L1 Chamfer), mean
    over the batch."""
    return chamfer_distance(pred, gt, reduction="mean", metric=metric)


#: optional output entries with the nearest neighbours of the copied input points, which the weights do not change:
#: ``kept_gt_index`` ``[B, n_fps]`` (each copied point's nearest ground-truth point) and ``gt_kept_index`` ``[B, M]``
#: (each ground-truth point's nearest copied point, an index into the copied points); see :func:`chamfer_loss`
KEPT_TERMS = ("kept_gt_index", "gt_kept_index")


def _chamfer_with_kept_terms(outputs: Mapping[str, Tensor], gt: Tensor, config: HGACNetConfig,
                             reduction: str) -> Tensor:
    """:func:`chamfer_loss` from the predicted points' nearest neighbours and the copied points' given ones."""
    coarse, completion = outputs.get("coarse"), outputs.get("completion")
    i_kg, i_gk = (outputs[k] for k in KEPT_TERMS)
    check_points(coarse, "outputs['coarse']", 3)
    check_points(completion, "outputs['completion']", 3)
    check_points(gt, "gt", 3)
    (b, m), n_c = gt.shape[:2], coarse.shape[1]
    if completion.shape[:2] != (b, n_c + i_kg.shape[-1]) or i_kg.shape[0] != b or tuple(i_gk.shape) != (b, m):
        raise ValueError(f"{KEPT_TERMS} must be [B, n_fps] and [B, M] for a completion of the predicted points then "
                         f"n_fps copied ones: got {tuple(i_kg.shape)} and {tuple(i_gk.shape)} for coarse "
                         f"{tuple(coarse.shape)}, completion {tuple(completion.shape)}, gt {tuple(gt.shape)}")
    d_cg, i_cg = nearest_neighbor(coarse, gt)
    d_gc, i_gc = nearest_neighbor(gt, coarse)
    terms = []
    if config.cd_target in ("completion", "both"):
        # the completion's nearest neighbours without a search: a predicted point's are its own, a copied point's
        # are given, and a ground-truth point's is the nearer (in float64, as the search measures) of its nearest
        # predicted and nearest copied point; the distances are then gathered from the completion as
        # nearest_neighbor gathers them, so values and gradients are the plain Chamfer's
        with torch.no_grad():
            g64 = gt.detach().double()
            d_gk64 = (g64 - gather_points(completion.detach()[:, n_c:].double(), i_gk)).square().sum(-1)
            d_gc64 = (g64 - gather_points(coarse.detach().double(), i_gc)).square().sum(-1)
            i_gp = torch.where(d_gk64 < d_gc64, i_gk + n_c, i_gc)
            i_pg = torch.cat([i_cg, i_kg], dim=1)
        d_pg, d_gp = neighbour_dist2(completion, gt, i_pg), neighbour_dist2(gt, completion, i_gp)
        terms.append(chamfer_from_distances(d_pg, d_gp, reduction, config.cd_loss))
    if config.cd_target in ("predicted", "both"):
        terms.append(chamfer_from_distances(d_cg, d_gc, reduction, config.cd_loss))
    return terms[0] if len(terms) == 1 else terms[0] + terms[1]


def chamfer_loss(outputs: Mapping[str, Tensor], gt: Tensor, config: HGACNetConfig,
                 reduction: str = "mean") -> Tensor:
    """The Chamfer term of the training loss as ``config.cd_target`` and ``config.cd_loss`` choose it (network
    frame, squared units for ``"l2"``): a scalar, or ``[B]`` with ``reduction="none"``.

    ``cd_target`` (one of :data:`CD_TARGETS`) is what is compared with the ground truth:

    * ``"completion"``: the whole output (predicted points and the copied FPS input points), the paper's L_CD2;
    * ``"predicted"``: the decoder's predicted points alone (``outputs["coarse"]``), so every ground-truth point,
      hidden or seen, needs a predicted point near it;
    * ``"both"``: the sum of the two.

    A ground-truth point near the copied input points costs the predicted points nothing under ``"completion"``;
    a hidden one whose nearest output point is a copied input point passes no gradient to the decoder either.

    With the :data:`KEPT_TERMS` in ``outputs`` (the trainer's geometry cache finds them once per sample), the
    completion's nearest neighbours follow from the predicted points' (which ``"both"`` needs anyway) and those
    given, without a search over the completion: the same loss and gradients, bit for bit (a ground-truth point's
    nearest output point is the nearer of its nearest predicted and its nearest copied point).
    """
    if config.cd_target not in CD_TARGETS:
        raise ValueError(f"cd_target must be one of {CD_TARGETS}, got {config.cd_target!r}")
    if all(k in outputs for k in KEPT_TERMS):
        return _chamfer_with_kept_terms(outputs, gt, config, reduction)
    terms = []
    if config.cd_target in ("completion", "both"):
        terms.append(chamfer_distance(outputs["completion"], gt, reduction=reduction, metric=config.cd_loss))
    if config.cd_target in ("predicted", "both"):
        if "coarse" not in outputs:
            raise ValueError(f"cd_target={config.cd_target!r} needs the predicted points (outputs['coarse'])")
        terms.append(chamfer_distance(outputs["coarse"], gt, reduction=reduction, metric=config.cd_loss))
    return terms[0] if len(terms) == 1 else terms[0] + terms[1]


def guidance_term(outputs: Mapping[str, Tensor], config: HGACNetConfig) -> Tensor:
    """EGIINet's per-sample explicit-guidance loss ``outputs["guidance"]`` ``[B]`` (see
    :func:`hgac.models.egi_encoder.guidance_loss`), checked; ``ValueError`` when the model did not return it."""
    g = outputs.get("guidance")
    if not isinstance(g, Tensor) or g.ndim != 1:
        raise ValueError(f"config {config.name!r} trains with the guidance loss, but the outputs lack a per-sample "
                         "'guidance' [B] tensor (an EGIINet with its image branch returns it)")
    return g


def total_loss(outputs: Mapping[str, Tensor], gt: Tensor, config: HGACNetConfig) -> dict[str, Tensor]:
    """``loss = lambda_cd * L_CD2(completion, gt) + lambda_contrast * L_contrast`` (paper: 0.8 / 0.2).

    ``L_CD2`` is :func:`chamfer_loss` (``config.cd_target``, ``config.cd_loss``); the logged ``cd`` is it too.

    The contrast term is dropped (not computed, ``contrast`` absent) when ``config.use_closs`` or
    ``config.use_image`` is off; the CD term keeps its 0.8 weight then. EGIINet (``config.guidance_active``) adds
    ``lambda_guidance * mean_b outputs["guidance"]`` instead (logged as ``guidance``).

    Args:
        outputs: a model's output dict (``completion``; ``point_embedding`` / ``image_embedding`` with C-Loss).
        gt: ``[B, M, 3]`` complete cloud.
        config: the model's :class:`~hgac.models.config.HGACNetConfig`.

    Returns: ``{"loss": scalar, "cd": L_CD2, "contrast": L_contrast (when active), "guidance" (EGIINet)}``.
    """
    cd = chamfer_loss(outputs, gt, config)
    parts = {"cd": cd}
    loss = config.lambda_cd * cd
    if config.use_closs and config.use_image:
        if "point_embedding" not in outputs or "image_embedding" not in outputs:
            raise ValueError("C-Loss is active but outputs lack point_embedding / image_embedding")
        contrast = contrastive_loss(outputs["point_embedding"], outputs["image_embedding"], config.closs_temperature)
        parts["contrast"] = contrast
        loss = loss + config.lambda_contrast * contrast
    if config.guidance_active:
        guidance = guidance_term(outputs, config).mean()
        parts["guidance"] = guidance
        loss = loss + config.lambda_guidance * guidance
    return {"loss": loss, **parts}

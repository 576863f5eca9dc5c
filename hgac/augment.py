"""Training-time augmentation of YCB-Complete-style batches.

Yaw augmentation turns a sample's partial and complete clouds together about the world's vertical
(gravity) axis. Turning the object *and* the camera together about that axis leaves the camera's picture
unchanged, up to the lighting and the table pattern behind the object, so the sample's RGB image (or its
cached image tokens) stays consistent with the turned clouds. The clouds must therefore be given in the
dataset's z-up world frame: in the camera frame the same turn would move the camera relative to the object.

The angle of a sample depends only on ``(seed, epoch, class_index, sample_index)``: not on the batch it lands
in, the process that reads it (torchrun ranks, DataLoader workers) or an interruption, so a resumed or
data-parallel run sees exactly the angles of the single-process run.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


def yaw_angles(seed: int, epoch: int, class_index: Tensor, sample_index: Tensor) -> Tensor:
    """Angles in radians, uniform in ``[0, 2 pi)``, one per sample, float64 ``[B]``."""
    angles = []
    for c, i in zip(class_index.tolist(), sample_index.tolist(), strict=True):
        state = np.random.SeedSequence([int(seed), 7, int(epoch), int(c), int(i)]).generate_state(2, dtype=np.uint32)
        u = (int(state[0]) * 2**21 + (int(state[1]) >> 11)) / 2**53  # 53 random bits, exact in float64
        angles.append(2.0 * math.pi * u)
    return torch.tensor(angles, dtype=torch.float64)


def yaw_matrices(angles: Tensor) -> Tensor:
    """Rotations about +z by ``angles`` (radians, ``[B]``): ``[B, 3, 3]`` float64, column-vector convention."""
    c, s = torch.cos(angles), torch.sin(angles)
    zeros, ones = torch.zeros_like(angles), torch.ones_like(angles)
    return torch.stack([torch.stack([c, -s, zeros], -1),
                        torch.stack([s, c, zeros], -1),
                        torch.stack([zeros, zeros, ones], -1)], -2)


def yaw_augment(batch: dict, seed: int, epoch: int) -> dict:
    """A copy of ``batch`` whose ``partial`` and ``complete`` clouds (world frame, metres, ``[B, N, 3]``) are
    turned about the world z axis through the origin, each sample by its own :func:`yaw_angles` angle.

    ``T_world_camera`` is turned with them, so the camera keeps its pose relative to the object. Everything else
    (the image, its cached tokens, indices) is passed through unchanged. A rotation about the origin rather than
    about the object is enough: the network frame (:func:`hgac.normalize.partial_frame`) removes translation.
    """
    for key in ("partial", "complete", "class_index", "sample_index"):
        if key not in batch:
            raise KeyError(f"yaw_augment: the batch has no {key!r}")
    sample_index = batch["sample_index"]
    sample_index = sample_index if isinstance(sample_index, Tensor) else torch.as_tensor(sample_index)
    R = yaw_matrices(yaw_angles(seed, epoch, batch["class_index"], sample_index))
    out = dict(batch)
    for key in ("partial", "complete"):
        pts = batch[key]
        out[key] = (pts.to(torch.float64) @ R.transpose(1, 2)).to(pts.dtype)  # row vectors: p' = p R^T
    if "T_world_camera" in batch:
        T = batch["T_world_camera"].to(torch.float64).clone()
        T[:, :3, :] = R @ T[:, :3, :]
        out["T_world_camera"] = T.to(batch["T_world_camera"].dtype)
    return out

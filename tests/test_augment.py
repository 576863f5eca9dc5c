"""Yaw augmentation: seeded per sample, a rigid turn about world z of both clouds and the camera, and a
trainer option that resumes exactly."""

from __future__ import annotations

import math

import pytest
import torch

from hgac.augment import yaw_angles, yaw_augment, yaw_matrices


def _batch(b: int = 4, n: int = 50, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4).repeat(b, 1, 1)
    T[:, :3, 3] = torch.randn(b, 3, generator=g)
    q, _ = torch.linalg.qr(torch.randn(b, 3, 3, generator=g))
    T[:, :3, :3] = q * torch.sign(torch.linalg.det(q)).reshape(-1, 1, 1)
    return {"partial": torch.randn(b, n, 3, generator=g), "complete": torch.randn(b, 2 * n, 3, generator=g),
            "class_index": torch.arange(b) % 3, "sample_index": torch.arange(b) * 7, "T_world_camera": T,
            "rgb": torch.rand(b, 3, 8, 8, generator=g)}


def test_angles_depend_only_on_seed_epoch_and_sample():
    c, i = torch.tensor([0, 1, 2, 5]), torch.tensor([3, 3, 9, 40])
    a = yaw_angles(0, 2, c, i)
    assert a.shape == (4,) and a.dtype == torch.float64
    assert ((a >= 0) & (a < 2 * math.pi)).all()
    # the same sample gets the same angle in another batch, at another position
    assert torch.equal(yaw_angles(0, 2, c[[2, 0]], i[[2, 0]]), a[[2, 0]])
    assert not torch.equal(yaw_angles(0, 3, c, i), a)  # a new angle every epoch
    assert not torch.equal(yaw_angles(1, 2, c, i), a)  # and for another seed
    # uniform on the circle: over many samples the mean resultant length is small, each quadrant is used
    many = yaw_angles(0, 0, torch.zeros(4000, dtype=torch.int64), torch.arange(4000))
    assert abs(torch.exp(1j * many).mean()) < 0.05
    assert torch.histc(many, bins=4, min=0, max=2 * math.pi).min() > 900


def test_matrices_are_rotations_about_z():
    R = yaw_matrices(torch.tensor([0.0, math.pi / 2, 1.234], dtype=torch.float64))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(R[1] @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)  # +x turns to +y
    assert torch.equal(R[0], torch.eye(3, dtype=torch.float64))


def test_augment_turns_clouds_and_camera_together():
    batch = _batch()
    out = yaw_augment(batch, seed=0, epoch=1)
    R = yaw_matrices(yaw_angles(0, 1, batch["class_index"], batch["sample_index"])).float()
    for key in ("partial", "complete"):
        assert out[key].shape == batch[key].shape and out[key].dtype == batch[key].dtype
        assert torch.allclose(out[key][..., 2], batch[key][..., 2])  # heights above the table are kept
        assert torch.allclose(out[key], batch[key] @ R.transpose(1, 2), atol=1e-6)
        assert not torch.allclose(out[key], batch[key])
    # the same turn for both clouds: every partial-to-complete distance is kept
    assert torch.allclose(torch.cdist(out["partial"], out["complete"]), torch.cdist(batch["partial"],
                                                                                      batch["complete"]), atol=1e-5)

    # the clouds seen from the turned camera are the clouds seen from the original one
    def in_camera(b):
        T = b["T_world_camera"]
        return (b["partial"] - T[:, None, :3, 3]) @ T[:, :3, :3]

    assert torch.allclose(in_camera(out), in_camera(batch), atol=1e-5)
    assert out["rgb"] is batch["rgb"]  # the picture is the same
    assert torch.equal(batch["partial"], _batch()["partial"])  # the input batch is not modified


def test_augment_names_a_missing_field():
    batch = _batch()
    del batch["sample_index"]
    with pytest.raises(KeyError, match="sample_index"):
        yaw_augment(batch, 0, 0)


def test_train_config_refuses_yaw_in_the_camera_frame(tmp_path):
    from hgac.train import TrainConfig

    with pytest.raises(ValueError, match="yaw_augmentation.*frame 'world'"):
        TrainConfig(data=tmp_path, yaw_augmentation=True, frame="camera")

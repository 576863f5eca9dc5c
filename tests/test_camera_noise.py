import numpy as np
import pytest

from sim.geometry.camera import (
    CameraPose,
    backproject,
    camera_to_world,
    intrinsics_from_fovy,
    object_crop,
    transform_points,
)
from sim.sensors.noise import DepthNoiseConfig, apply_depth_noise


def test_intrinsics_follow_fovy_and_image_size():
    K = intrinsics_from_fovy(90.0, 200, 100)
    assert K[0, 0] == pytest.approx(50.0) and K[1, 1] == pytest.approx(50.0)
    assert (K[0, 2], K[1, 2]) == (100.0, 50.0)


def test_backprojection_inverts_projection_at_pixel_centres():
    K = intrinsics_from_fovy(45.0, 64, 48)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 1.0, size=(48, 64))
    mask = rng.random((48, 64)) < 0.3
    pts, pix = backproject(depth, mask, K)
    uv = pts[:, :2] / pts[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.allclose(uv, pix[:, ::-1] + 0.5)
    assert np.allclose(pts[:, 2], depth[mask])


def test_camera_pose_looks_at_its_target_and_world_transform_is_rigid():
    pose = CameraPose(distance=0.6, azimuth_deg=30, elevation_deg=40, target=(0.1, 0.0, 0.05))
    R = pose.mujoco_rotation()
    assert np.allclose(R.T @ R, np.eye(3))
    T = camera_to_world(pose.position(), R)
    # the OpenCV optical axis (+z) points from the eye to the target
    axis = T[:3, 2]
    to_target = np.asarray(pose.target) - pose.position()
    assert np.allclose(axis, to_target / np.linalg.norm(to_target))
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # a point on the optical axis maps back onto the target
    assert np.allclose(transform_points(T, np.array([[0, 0, 0.6]])), [pose.target])
    # image "down" (+y, OpenCV) points down in the world when the camera is level-ish
    assert T[2, 1] < 0


def test_depth_noise_is_seeded_distance_dependent_and_drops_edges():
    cfg = DepthNoiseConfig(random_dropout_prob=0.0, depth_unit_m=0.0)
    depth = np.full((100, 100), 0.5)
    depth[:, 50:] = 1.0  # a depth edge between columns 49 and 50
    a = apply_depth_noise(depth, cfg, np.random.default_rng(1))
    b = apply_depth_noise(depth, cfg, np.random.default_rng(1))
    assert np.array_equal(a, b)
    near, far = a[:, 5:40], a[:, 60:95]
    assert np.std(near - 0.5) == pytest.approx(cfg.sigma(0.5), rel=0.1)
    assert np.std(far - 1.0) == pytest.approx(cfg.sigma(1.0), rel=0.1)
    assert cfg.sigma(1.0) == pytest.approx(4 * cfg.sigma(0.5))
    edge = a[:, 49:51]
    assert 0.3 < np.mean(edge == 0) < 0.7  # edge_dropout_prob = 0.5
    assert np.all(a[:, 5:40] > 0)


def test_depth_noise_quantises_and_keeps_background():
    cfg = DepthNoiseConfig(random_dropout_prob=0.0, edge_dropout_prob=0.0)
    depth = np.full((10, 10), 0.6123)
    depth[0, 0] = 5.0
    out = apply_depth_noise(depth, cfg, np.random.default_rng(0), far=5.0)
    assert np.allclose(out[1:, 1:] * 1000, np.round(out[1:, 1:] * 1000), atol=1e-3)
    assert out[0, 0] == 5.0


def _reference_depth_noise(depth, config, rng, far=None):
    """The noise model written out directly, with scipy's filters (what apply_depth_noise computes faster)."""
    from scipy.ndimage import maximum_filter, minimum_filter

    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0
    if far is not None:
        valid &= depth < far * 0.999
    noisy = depth + rng.standard_normal(depth.shape) * config.sigma(depth)
    edges = maximum_filter(depth, size=3) - minimum_filter(depth, size=3) > config.edge_threshold_m
    drop = (edges & (rng.random(depth.shape) < config.edge_dropout_prob)) | (
        rng.random(depth.shape) < config.random_dropout_prob)
    if config.depth_unit_m > 0:
        noisy = np.round(noisy / config.depth_unit_m) * config.depth_unit_m
    out = np.where(valid & ~drop, noisy, 0.0)
    if far is not None:
        out = np.where(valid | (depth <= 0), out, depth)
    return out.astype(np.float32)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_depth_noise_is_the_reference_model_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 1.2, size=(37, 53))
    depth[rng.random(depth.shape) < 0.1] = 0.0  # no reading
    depth[:5] = 5.0  # background at the far plane
    depth[20:30, 10:25] = 0.4  # an object in front: edges on every side, some on the image border
    depth[0, 0], depth[-1, -1] = 0.9, 0.1
    for config in (DepthNoiseConfig(), DepthNoiseConfig(depth_unit_m=0.0, edge_threshold_m=0.05)):
        for far in (None, 5.0):
            for seed in range(3):
                ref = _reference_depth_noise(depth.astype(dtype), config, np.random.default_rng(seed), far)
                out = apply_depth_noise(depth.astype(dtype), config, np.random.default_rng(seed), far)
                assert out.dtype == np.float32 and np.array_equal(out, ref), (config, far, seed)
    for shape in ((1, 1), (1, 7), (6, 1), (2, 2)):  # degenerate images
        d = rng.uniform(0.3, 1.0, size=shape).astype(dtype)
        assert np.array_equal(apply_depth_noise(d, DepthNoiseConfig(), np.random.default_rng(0)),
                              _reference_depth_noise(d, DepthNoiseConfig(), np.random.default_rng(0)))


def test_object_crop_centres_the_mask_and_its_intrinsics_are_exact():
    K = intrinsics_from_fovy(45.0, 640, 480)
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    mask = np.zeros((480, 640), dtype=bool)
    mask[100:160, 400:440] = True  # 60 x 40 box, centre (row 130, col 420)
    image[mask] = 255
    crop, K_crop, box = object_crop(image, mask, K, out_size=224, margin=0.25)
    x0, y0, side = box
    assert side == 90 and (x0, y0) == (375, 85)
    scale = 224 / side
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(0.4, 1.0, 50)]
    uv = pts[:, :2] / pts[:, 2:] @ np.diag([K[0, 0], K[1, 1]]) + K[:2, 2]
    uv_crop = pts[:, :2] / pts[:, 2:] @ np.diag([K_crop[0, 0], K_crop[1, 1]]) + K_crop[:2, 2]
    assert np.allclose(uv_crop, (uv - [x0, y0]) * scale)
    bright = np.argwhere(crop[..., 0] > 127)
    assert np.allclose(bright.mean(0), [111.5, 111.5], atol=1.0)  # centred
    assert np.allclose(bright.max(0) - bright.min(0) + 1, [60 * scale, 40 * scale], atol=2)


def test_object_crop_pads_outside_the_image_with_black_and_rejects_empty_masks():
    K = intrinsics_from_fovy(45.0, 64, 48)
    image = np.full((48, 64, 3), 200, dtype=np.uint8)
    mask = np.zeros((48, 64), dtype=bool)
    mask[0:10, 0:10] = True
    crop, _, box = object_crop(image, mask, K, out_size=32, margin=0.5, min_side=8)
    assert box[0] < 0 and box[1] < 0
    assert crop[0, 0].max() == 0 and crop[-1, -1].min() == 200
    with pytest.raises(ValueError, match="empty mask"):
        object_crop(image, np.zeros((48, 64), dtype=bool), K)

"""Pinhole camera geometry: placement, intrinsics, frames and back-projection.

Frames and conventions
----------------------
* MuJoCo cameras look along their local -z with +y up and +x right ("RUB").
* The OpenCV camera frame looks along +z with +y down and +x right ("RDF"). Intrinsics ``K``
  here are OpenCV-style: a camera-frame point (x, y, z) projects to continuous pixel
  coordinates (u, v) = (fx x / z + cx, fy y / z + cy), and pixel (row i, column j) covers
  [j, j+1) x [i, i+1), so its centre is (j + 0.5, i + 0.5).
* ``T_world_camera`` is the 4x4 pose of the OpenCV camera frame in the world frame (metres):
  p_world = R p_cam + t.
* Quaternions are MuJoCo's (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from PIL import Image

# OpenCV (RDF) <- MuJoCo (RUB): flip y and z.
RUB_TO_RDF = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraPose:
    """Camera placed on a sphere around a look-at point.

    ``azimuth`` is measured in the world xy-plane from +x towards +y, ``elevation`` above the
    xy-plane, both in degrees; ``distance`` in metres from ``target``.
    """

    distance: float
    azimuth_deg: float
    elevation_deg: float
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def position(self) -> np.ndarray:
        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return np.asarray(self.target, dtype=np.float64) + self.distance * direction

    def mujoco_rotation(self) -> np.ndarray:
        """3x3 rotation of the MuJoCo camera frame (RUB) in the world: columns are its axes."""
        return look_at_rotation(self.position(), np.asarray(self.target, dtype=np.float64))


def look_at_rotation(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation whose -z axis points from ``eye`` to ``target`` with +y as close to ``up`` as possible."""
    back = eye - target
    norm = np.linalg.norm(back)
    if norm < 1e-9:
        raise ValueError("camera position coincides with its look-at target")
    z = back / norm
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:  # looking straight down: any horizontal "up" will do
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def rotation_to_quat_wxyz(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, dtype=np.float64).reshape(-1))
    return q


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """OpenCV 3x3 K of a MuJoCo camera (square pixels; ``fovy`` is the vertical field of view)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def camera_to_world(mujoco_xpos: np.ndarray, mujoco_xmat: np.ndarray) -> np.ndarray:
    """4x4 ``T_world_camera`` of the OpenCV camera frame from MuJoCo's ``cam_xpos``/``cam_xmat``."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(mujoco_xmat, dtype=np.float64).reshape(3, 3) @ RUB_TO_RDF
    T[:3, 3] = mujoco_xpos
    return T


def backproject(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project masked depth pixels to OpenCV camera-frame points.

    ``depth`` is (H, W) distance along the optical axis in metres (MuJoCo's depth buffer after
    linearisation is exactly this). Returns points (N, 3) float64 and their (N, 2) pixel
    indices (row, column), in row-major order.
    """
    if depth.ndim != 2 or mask.shape != depth.shape:
        raise ValueError(f"depth (H, W) and mask of the same shape expected, got {depth.shape} and {mask.shape}")
    rows, cols = np.nonzero(mask)
    z = depth[rows, cols].astype(np.float64)
    x = (cols + 0.5 - K[0, 2]) / K[0, 0] * z
    y = (rows + 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1), np.stack([rows, cols], axis=1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def object_crop(image: np.ndarray, mask: np.ndarray, K: np.ndarray, out_size: int = 224,
                margin: float = 0.15, min_side: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Square crop of ``image`` around the bounding box of ``mask``, resized to ``out_size``.

    This is the image a completion network sees: the object centred and filling the frame, as
    a real pipeline crops by instance mask. The square's side is the box's longer side plus
    ``margin`` on each side (at least ``min_side`` pixels); parts outside the image are black.

    Returns the crop (out_size, out_size, C), its OpenCV intrinsics (the crop is an exact
    scale + shift of the camera's pixel coordinates) and the box (x0, y0, side) in camera
    pixels (x0, y0 may be negative).
    """
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        raise ValueError("cannot crop around an empty mask")
    top, bottom, left, right = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    side = max(min_side, int(np.ceil(max(bottom - top, right - left) * (1 + 2 * margin))))
    x0 = int(round((left + right) / 2 - side / 2))
    y0 = int(round((top + bottom) / 2 - side / 2))
    crop = Image.fromarray(image).crop((x0, y0, x0 + side, y0 + side))
    crop = np.asarray(crop.resize((out_size, out_size), Image.BILINEAR))
    scale = out_size / side
    K_crop = np.array([[K[0, 0] * scale, 0.0, (K[0, 2] - x0) * scale],
                       [0.0, K[1, 1] * scale, (K[1, 2] - y0) * scale],
                       [0.0, 0.0, 1.0]])
    return crop, K_crop, np.array([x0, y0, side], dtype=np.int32)

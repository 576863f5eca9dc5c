"""A RealSense-like depth noise model (active stereo), applied to a rendered depth image.

* Axial noise: Gaussian with the stereo-matching standard deviation
  sigma(z) = subpixel * z^2 / (focal_px * baseline)   [metres], e.g. 1.5 mm at 0.6 m with the
  defaults (a D435-class camera: 50 mm baseline, ~385 px depth focal length at 640x480,
  0.08 px subpixel accuracy).
* Edge dropout: pixels at depth discontinuities (the 3x3 neighbourhood spans more than
  ``edge_threshold_m``) are lost with probability ``edge_dropout_prob`` — stereo matching
  fails at occlusion boundaries.
* Random dropout of isolated pixels with probability ``random_dropout_prob``.
* Quantisation to ``depth_unit_m`` (the sensor's 1 mm depth unit).

Lost pixels read 0, as on the sensor. Everything is driven by the caller's ``numpy`` Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter, minimum_filter


@dataclass(frozen=True)
class DepthNoiseConfig:
    baseline_m: float = 0.05
    focal_px: float = 385.0
    subpixel_px: float = 0.08
    edge_threshold_m: float = 0.01
    edge_dropout_prob: float = 0.5
    random_dropout_prob: float = 0.005
    depth_unit_m: float = 0.001

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial standard deviation (metres) at depth ``z`` (metres)."""
        return self.subpixel_px * np.square(z) / (self.focal_px * self.baseline_m)


def apply_depth_noise(depth: np.ndarray, config: DepthNoiseConfig, rng: np.random.Generator,
                      far: float | None = None) -> np.ndarray:
    """Noisy copy of ``depth`` (H, W) metres; invalid pixels are 0. Pixels at ``far`` stay background."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0
    if far is not None:
        valid &= depth < far * 0.999
    noisy = depth + rng.standard_normal(depth.shape) * config.sigma(depth)
    span = maximum_filter(depth, size=3) - minimum_filter(depth, size=3)
    edges = span > config.edge_threshold_m
    drop = (edges & (rng.random(depth.shape) < config.edge_dropout_prob)) | (
        rng.random(depth.shape) < config.random_dropout_prob
    )
    if config.depth_unit_m > 0:
        noisy = np.round(noisy / config.depth_unit_m) * config.depth_unit_m
    out = np.where(valid & ~drop, noisy, 0.0)
    if far is not None:
        out = np.where(valid | (depth <= 0), out, depth)  # background stays at the far plane
    return out.astype(np.float32)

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


def _span3x3(a: np.ndarray) -> np.ndarray:
    """Max minus min over each pixel's 3x3 neighbourhood, border pixels over the part inside the
    image (``scipy.ndimage``'s 3x3 maximum/minimum filters, reflect mode, ~5x faster), as float64."""
    hi, lo = (_filter3x3(a, op) for op in (np.maximum, np.minimum))
    span = hi.astype(np.float64)
    span -= lo  # in float64, as the difference of scipy's float64 filters
    return span


def _filter3x3(a: np.ndarray, op) -> np.ndarray:
    rows = a.copy()
    op(rows[1:], a[:-1], out=rows[1:])
    op(rows[:-1], a[1:], out=rows[:-1])
    out = rows.copy()
    op(out[:, 1:], rows[:, :-1], out=out[:, 1:])
    op(out[:, :-1], rows[:, 1:], out=out[:, :-1])
    return out


def apply_depth_noise(depth: np.ndarray, config: DepthNoiseConfig, rng: np.random.Generator,
                      far: float | None = None) -> np.ndarray:
    """Noisy copy of ``depth`` (H, W) metres; invalid pixels are 0. Pixels at ``far`` stay background."""
    depth = np.asarray(depth)
    # the neighbourhood span needs no arithmetic before the subtraction: float32 input is filtered as is
    span = _span3x3(depth if depth.dtype == np.float32 else depth.astype(np.float64))
    z = depth.astype(np.float64)
    valid = z > 0
    if far is not None:
        valid &= z < far * 0.999
    noisy = rng.standard_normal(z.shape)
    noisy *= config.sigma(z)
    noisy += z
    edges = span > config.edge_threshold_m
    drop = (edges & (rng.random(z.shape) < config.edge_dropout_prob)) | (
        rng.random(z.shape) < config.random_dropout_prob
    )
    if config.depth_unit_m > 0:
        noisy /= config.depth_unit_m
        np.rint(noisy, out=noisy)
        noisy *= config.depth_unit_m
    out = noisy.astype(np.float32)
    np.copyto(out, 0.0, where=~(valid & ~drop))
    if far is not None:  # background stays at the far plane
        np.copyto(out, z.astype(np.float32), where=~valid & ~(z <= 0))
    return out

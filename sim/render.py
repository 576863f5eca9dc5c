"""Offscreen RGB, depth and segmentation rendering of a :class:`~sim.scene.Scene`.

Headless machines need ``MUJOCO_GL=egl`` set before ``mujoco`` is first imported (the
``sim`` package sets it when it is unset). Observations are rendered without shadows: they
cost ~90% of an RGB frame on a CPU renderer and carry no information the network needs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.scene import CAMERA_NAME, COLLISION_GROUP, OCCLUDER_GROUP, Scene

_TRITON_CHECKED = False


def load_triton_before_gl() -> None:
    """Import triton's native library, when it is installed, before the first GL context exists.

    Mesa's CPU renderer (llvmpipe, what ``MUJOCO_GL=egl`` uses without a GPU) and triton (installed
    with torch's CUDA wheels, imported by ``torch._dynamo``, e.g. through timm/torchvision) each
    carry their own LLVM. Importing triton *after* Mesa has loaded crashes the process with a
    segmentation fault; importing it first works. Costs ~0.4 s once per process, only when triton
    is installed.
    """
    global _TRITON_CHECKED
    if _TRITON_CHECKED:
        return
    _TRITON_CHECKED = True
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        try:
            import triton._C.libtriton  # noqa: F401
        except Exception:  # a broken triton is torch's problem, not the renderer's
            pass


# body-level labels of the segmentation images
LABEL_BACKGROUND, LABEL_TABLE, LABEL_TARGET, LABEL_OCCLUDER, LABEL_GRIPPER = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class RenderConfig:
    rgb_size: tuple[int, int] = (224, 224)
    """(height, width) of the RGB image, pixels."""
    depth_size: tuple[int, int] | None = None
    """(height, width) of depth and segmentation; None = same as RGB."""
    shadows: bool = False

    @property
    def depth_hw(self) -> tuple[int, int]:
        return self.depth_size or self.rgb_size


class SceneRenderer:
    """Renders a scene's observer camera. Holds one GL context per image size; ``close()`` frees them."""

    def __init__(self, scene: Scene, config: RenderConfig = RenderConfig()):
        self.scene, self.config = scene, config
        limit = scene.config.max_image_size
        for h, w in (config.rgb_size, config.depth_hw):
            if max(h, w) > limit:
                raise ValueError(f"image size {(h, w)} exceeds the scene's framebuffer {limit}; "
                                 "raise SceneConfig.max_image_size")
        load_triton_before_gl()
        self._rgb = mujoco.Renderer(scene.model, *config.rgb_size)
        self._depth = (self._rgb if config.depth_hw == config.rgb_size
                       else mujoco.Renderer(scene.model, *config.depth_hw))
        m = scene.model
        self._geom_label = np.full(m.ngeom, LABEL_BACKGROUND, dtype=np.int32)
        self._geom_label[m.geom("table").id] = LABEL_TABLE
        self._geom_label[list(scene.target_geoms)] = LABEL_TARGET
        for occ in scene.occluders:
            self._geom_label[list(occ.geom_ids)] = LABEL_OCCLUDER
        if scene.gripper is not None:
            self._geom_label[list(scene.gripper.geoms)] = LABEL_GRIPPER
        self.seconds = 0.0
        """Wall time spent rendering so far (for timing breakdowns; reset it freely)."""

    def close(self) -> None:
        self._rgb.close()
        if self._depth is not self._rgb:
            self._depth.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _option(self, occluders: bool) -> mujoco.MjvOption:
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 1
        opt.geomgroup[COLLISION_GROUP] = 0
        opt.geomgroup[5] = 0
        opt.geomgroup[OCCLUDER_GROUP] = int(occluders)
        return opt

    def _update(self, r: mujoco.Renderer, occluders: bool) -> None:
        r.update_scene(self.scene.data, camera=CAMERA_NAME, scene_option=self._option(occluders))
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.config.shadows)

    def rgb(self, occluders: bool = True) -> np.ndarray:
        """(H, W, 3) uint8."""
        t0 = time.perf_counter()
        self._update(self._rgb, occluders)
        out = self._rgb.render().copy()
        self.seconds += time.perf_counter() - t0
        return out

    def depth(self, occluders: bool = True) -> np.ndarray:
        """(H, W) float32 distance along the optical axis, metres; background at the far plane."""
        r = self._depth
        t0 = time.perf_counter()
        r.enable_depth_rendering()
        try:
            self._update(r, occluders)
            return r.render().astype(np.float32)
        finally:
            r.disable_depth_rendering()
            self.seconds += time.perf_counter() - t0

    def segmentation(self, occluders: bool = True) -> np.ndarray:
        """(H, W) int32 body-level labels: 0 background, 1 table, 2 target, 3 occluder, 4 gripper."""
        r = self._depth
        t0 = time.perf_counter()
        r.enable_segmentation_rendering()
        try:
            self._update(r, occluders)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
            self.seconds += time.perf_counter() - t0
        ids, types = seg[..., 0], seg[..., 1]
        is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        labels = np.full(ids.shape, LABEL_BACKGROUND, dtype=np.int32)
        labels[is_geom] = self._geom_label[ids[is_geom]]
        return labels

    def far_plane(self) -> float:
        m = self.scene.model
        return float(m.vis.map.zfar * m.stat.extent)

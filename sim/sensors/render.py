"""Offscreen RGB, depth and segmentation rendering of a :class:`~sim.physics.scene.Scene`.

Headless machines need ``MUJOCO_GL=egl`` set before ``mujoco`` is first imported (the
``sim`` package sets it when it is unset). Observations are rendered without shadows: they
cost ~90% of an RGB frame on a CPU renderer and carry no information the network needs.

The renderer drives MuJoCo's low-level API (``mjv_updateScene``, ``mjr_render``,
``mjr_readPixels``) itself, with two GL contexts: RGB in one with the model's multisampling
(antialiased edges), depth and segmentation in one without it. MuJoCo draws depth and
segmentation with multisampling off anyway, so the images are the same bytes as
``mujoco.Renderer``'s, but not clearing and resolving a 4x buffer halves their cost on a CPU
renderer; one pass also gives both (:meth:`SceneRenderer.depth_and_segmentation`), and a
segmentation at a fraction of the resolution costs a fraction of a frame.
"""

from __future__ import annotations

import importlib.util
import os
import time
from collections import Counter
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.physics.scene import CAMERA_NAME, COLLISION_GROUP, OCCLUDER_GROUP, Scene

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

    if importlib.util.find_spec("triton") is not None:
        try:
            import triton._C.libtriton  # noqa: F401
        except Exception:  # a broken triton is torch's problem, not the renderer's
            pass


def one_rasteriser_thread_per_worker() -> None:
    """In a worker process of a parallel job: let Mesa's CPU rasteriser (llvmpipe) use one thread.

    llvmpipe starts one rendering thread per core in every process; with one worker per core those
    threads contend (measured: 2 generator workers on 2 cores 21.2 s -> 18.0 s for 90 samples, the
    same bytes). Call before the process's first GL context; an ``LP_NUM_THREADS`` set by the user wins.
    """
    os.environ.setdefault("LP_NUM_THREADS", "1")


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


class _Context:
    """One GL context and MuJoCo render context drawing into MuJoCo's offscreen buffer."""

    def __init__(self, model: mujoco.MjModel, samples: int):
        self.gl = mujoco.GLContext(model.vis.global_.offwidth, model.vis.global_.offheight)
        self.gl.make_current()
        saved = model.vis.quality.offsamples
        model.vis.quality.offsamples = samples  # read once, when the context's buffers are made
        try:
            self.mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        finally:
            model.vis.quality.offsamples = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.mjr)
        self.mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # as mujoco.Renderer: reversed z

    def render(self, scene: mujoco.MjvScene, h: int, w: int, rgb: np.ndarray | None,
               depth: np.ndarray | None) -> None:
        """Draw ``scene`` in an (h, w) viewport and read it back (bottom row first, as GL stores it)."""
        rect = mujoco.MjrRect(0, 0, w, h)
        self.gl.make_current()
        mujoco.mjr_render(rect, scene, self.mjr)
        mujoco.mjr_readPixels(rgb, depth, rect, self.mjr)

    def close(self) -> None:
        self.gl.make_current()
        self.mjr.free()
        self.gl.free()


class SceneRenderer:
    """Renders a scene's observer camera. Holds two GL contexts; ``close()`` frees them."""

    def __init__(self, scene: Scene, config: RenderConfig = RenderConfig()):
        self.scene, self.config = scene, config
        self._contexts: list[_Context] = []
        limit = scene.config.max_image_size
        for h, w in (config.rgb_size, config.depth_hw):
            if max(h, w) > limit:
                raise ValueError(f"image size {(h, w)} exceeds the scene's framebuffer {limit}; "
                                 "raise SceneConfig.max_image_size")
        load_triton_before_gl()
        m = scene.model
        try:
            self._color = _Context(m, int(m.vis.quality.offsamples))
            self._contexts.append(self._color)
            self._ids = _Context(m, 0)
            self._contexts.append(self._ids)
        except Exception:
            self.close()
            raise
        self._vscene = mujoco.MjvScene(m, maxgeom=10000)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = m.camera(CAMERA_NAME).id
        self._options = {occluders: self._option(occluders) for occluders in (True, False)}
        self._geom_label = np.full(m.ngeom, LABEL_BACKGROUND, dtype=np.int32)
        self._geom_label[m.geom("table").id] = LABEL_TABLE
        self._geom_label[list(scene.target_geoms)] = LABEL_TARGET
        for occ in scene.occluders:
            self._geom_label[list(occ.geom_ids)] = LABEL_OCCLUDER
        if scene.gripper is not None:
            self._geom_label[list(scene.gripper.geoms)] = LABEL_GRIPPER
        # depth buffer (reversed z, float32) to metres, with mujoco.Renderer's arithmetic
        znear = np.float32(m.vis.map.znear * m.stat.extent)
        zfar = np.float32(m.vis.map.zfar * m.stat.extent)
        self._depth_c = np.float32(-0.5) * (-(zfar + znear) / (zfar - znear)) - np.float32(0.5)
        self._depth_d = np.float32(-0.5) * (-(np.float32(2) * zfar * znear) / (zfar - znear))
        self._znear, self._zfar = znear, zfar
        self.seconds = 0.0
        """Wall time spent rendering so far (for timing breakdowns; reset it freely)."""
        self.passes: Counter[str] = Counter()
        """Render passes so far by kind: ``rgb``, ``ids`` (depth and/or segmentation), ``ids/n`` (at 1/n)."""

    def close(self) -> None:
        while self._contexts:
            self._contexts.pop().close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # at interpreter exit the GL library may be gone already
            pass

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

    def _update(self, occluders: bool, ids: bool) -> mujoco.MjvScene:
        if not self._contexts:
            raise RuntimeError("the renderer is closed")
        s = self._vscene
        mujoco.mjv_updateScene(self.scene.model, self.scene.data, self._options[occluders], None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, s)
        s.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.config.shadows)
        s.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = int(ids)
        s.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = int(ids)
        return s

    def _depth_size(self, downscale: int) -> tuple[int, int]:
        h, w = self.config.depth_hw
        if downscale < 1:
            raise ValueError(f"downscale must be >= 1, got {downscale}")
        return max(1, round(h / downscale)), max(1, round(w / downscale))

    def rgb(self, occluders: bool = True) -> np.ndarray:
        """(H, W, 3) uint8."""
        t0 = time.perf_counter()
        scene = self._update(occluders, ids=False)
        h, w = self.config.rgb_size
        buf = np.empty((h, w, 3), dtype=np.uint8)
        self._color.render(scene, h, w, buf, None)
        self.passes["rgb"] += 1
        self.seconds += time.perf_counter() - t0
        return buf[::-1].copy()

    def _render_ids(self, occluders: bool, downscale: int, want_depth: bool):
        t0 = time.perf_counter()
        scene = self._update(occluders, ids=True)
        h, w = self._depth_size(downscale)
        ids = np.empty((h, w, 3), dtype=np.uint8)
        zbuf = np.empty((h, w), dtype=np.float32) if want_depth else None
        self._ids.render(scene, h, w, ids, zbuf)
        self.passes["ids" if downscale == 1 else f"ids/{downscale}"] += 1
        labels = self._labels(scene, ids[::-1])
        depth = self._metric_depth(scene, zbuf[::-1]) if want_depth else None
        self.seconds += time.perf_counter() - t0
        return depth, labels

    def _labels(self, scene: mujoco.MjvScene, ids: np.ndarray) -> np.ndarray:
        """Body-level labels of an ID-colour image: colour ``segid + 1`` is geom ``segid`` of the scene."""
        n = scene.ngeom
        lut = np.full(n + 1, LABEL_BACKGROUND, dtype=np.int32)
        for i in range(n):
            g = scene.geoms[i]
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.objid >= 0:
                lut[g.segid + 1] = self._geom_label[g.objid]
        if n + 1 <= 256:  # every colour has its green and blue bytes at 0
            return lut[ids[..., 0]]
        code = ids[..., 0].astype(np.int32) | (ids[..., 1].astype(np.int32) << 8) | (ids[..., 2].astype(np.int32) << 16)
        return lut[code]

    def _metric_depth(self, scene: mujoco.MjvScene, zbuf: np.ndarray) -> np.ndarray:
        z = zbuf.astype(np.float64)  # float64 as mujoco.Renderer, then back to float32
        if scene.camera[0].orthographic:
            return (self._zfar - z * (self._zfar - self._znear)).astype(np.float32)
        return (self._depth_d / (z + self._depth_c)).astype(np.float32)

    def depth(self, occluders: bool = True) -> np.ndarray:
        """(H, W) float32 distance along the optical axis, metres; background at the far plane."""
        return self._render_ids(occluders, 1, want_depth=True)[0]

    def segmentation(self, occluders: bool = True, downscale: int = 1) -> np.ndarray:
        """(H, W) int32 body-level labels: 0 background, 1 table, 2 target, 3 occluder, 4 gripper.

        ``downscale`` n > 1 renders the same view at 1/n of the depth resolution (rounded), for
        cheap estimates of what is visible: about n^2 times fewer pixels, a few ms a frame.
        """
        return self._render_ids(occluders, downscale, want_depth=False)[1]

    def depth_and_segmentation(self, occluders: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`depth` and :meth:`segmentation` of one render pass (the cost of either alone)."""
        return self._render_ids(occluders, 1, want_depth=True)

    def far_plane(self) -> float:
        m = self.scene.model
        return float(m.vis.map.zfar * m.stat.extent)

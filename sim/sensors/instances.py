"""One side view of a clutter scene and each object's partial cloud, segmented by a *perfect* segmenter.

The segmenter is the renderer's own segmentation: every pixel is labelled with the object whose mesh drew it
(:class:`InstanceRenderer`), so no pixel is ever given to the wrong object and none is lost. A real robot's
segmenter errs at edges and between touching objects; this one does not, on purpose: the benchmark measures what
completion does with what the camera sees of each object, not a segmenter's mistakes.

Each object's partial cloud is what the camera sees of it with its neighbours in place: they occlude it. Depth
carries the noise model given (the full protocol's RealSense-like noise, :mod:`sim.sensors.noise`), applied once to
the whole frame before segmentation. World frame, metres, float32 clouds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.geometry.camera import CameraPose, backproject, camera_to_world, intrinsics_from_fovy, transform_points
from sim.physics.clutter import ClutterScene
from sim.sensors.noise import DepthNoiseConfig, apply_depth_noise
from sim.sensors.observe import Observation
from sim.sensors.render import LABEL_BACKGROUND, LABEL_OCCLUDER, LABEL_TARGET, RenderConfig, SceneRenderer

LABEL_INSTANCE0 = 10
"""Segmentation label of object 0 in :class:`InstanceRenderer`'s images; object i is ``LABEL_INSTANCE0 + i``."""

SIDE_VIEW = CameraPose(distance=0.6, azimuth_deg=-90.0, elevation_deg=30.0, target=(0.0, 0.0, 0.0))
"""The clutter view: GIGA's single side view (r = 2 x the 0.30 m workspace = 0.6 m, 60 degrees from the vertical),
looking at the workspace's centre on the table."""

VGN_VIEWS = tuple(CameraPose(distance=0.6, azimuth_deg=60.0 * k, elevation_deg=60.0, target=(0.0, 0.0, 0.0))
                  for k in range(6))
"""VGN's views (ethz-asl/vgn, ``simulation.py``, ``acquire_tsdf(n=6)``): six cameras equally spaced on a circle of
radius 2 x the workspace (0.6 m) at 30 degrees from the vertical, looking at the workspace's centre on the table.
VGN fuses their depth into a TSDF; here each object's partial cloud is the union of its points in the six views."""

VIEWS = ("side", "vgn")
"""The clutter views: ``side`` (:data:`SIDE_VIEW`, GIGA's one view) or ``vgn`` (:data:`VGN_VIEWS`, fused)."""


class InstanceRenderer(SceneRenderer):
    """A :class:`SceneRenderer` of a clutter scene whose segmentation labels each object apart (instance masks):
    0 background, 1 table, 4 gripper, ``LABEL_INSTANCE0 + i`` object i."""

    def __init__(self, scene: ClutterScene, config: RenderConfig = RenderConfig()):  # noqa: B008
        super().__init__(scene, config)
        for i, body in enumerate(scene.object_bodies):
            geoms = np.nonzero(scene.model.geom_bodyid == body)[0]
            self._geom_label[geoms] = LABEL_INSTANCE0 + i
        for body in scene.wall_bodies:
            self._geom_label[np.nonzero(scene.model.geom_bodyid == body)[0]] = LABEL_BACKGROUND


@dataclass
class ClutterObservation:
    """One RGB-D frame of a clutter scene and the instance masks of the perfect segmenter."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(h, w) float32 metres (noisy with a noise model; 0 = no reading)."""
    instances: np.ndarray
    """(h, w) int32 labels (:class:`InstanceRenderer`)."""
    K_rgb: np.ndarray
    K_depth: np.ndarray
    T_world_camera: np.ndarray
    """(4, 4) pose of the OpenCV camera frame in the world."""
    camera: CameraPose

    def mask(self, index: int) -> np.ndarray:
        """(h, w) bool: the pixels of object ``index``."""
        return self.instances == LABEL_INSTANCE0 + index

    def visible_pixels(self, index: int) -> int:
        return int(self.mask(index).sum())

    def object_observation(self, scene: ClutterScene, index: int) -> Observation:
        """Object ``index`` seen as a single-object :class:`~sim.sensors.observe.Observation`: its pixels are the
        target, every other object's the occluders; its partial cloud is its valid depth pixels, back-projected."""
        mask = self.mask(index)
        seg = np.where(mask, LABEL_TARGET, np.where(self.instances >= LABEL_INSTANCE0, LABEL_OCCLUDER,
                                                    self.instances)).astype(np.int32)
        pts_cam, pix = backproject(self.depth, mask & (self.depth > 0), self.K_depth)
        pts_world = transform_points(self.T_world_camera, pts_cam)
        visible = int(mask.sum())
        return Observation(rgb=self.rgb, depth=self.depth, segmentation=seg, K_rgb=self.K_rgb, K_depth=self.K_depth,
                           T_world_camera=self.T_world_camera, T_world_object=scene.object_transform(index),
                           partial_camera=pts_cam.astype(np.float32), partial_world=pts_world.astype(np.float32),
                           pixels=pix.astype(np.int32), visible_pixels=visible, unoccluded_pixels=visible)


def observe_clutter(scene: ClutterScene, renderer: InstanceRenderer, camera: CameraPose = SIDE_VIEW,
                    noise: DepthNoiseConfig | None = None, rng: np.random.Generator | None = None
                    ) -> ClutterObservation:
    """Place the camera at ``camera`` and render RGB, depth (noisy with ``noise``) and the instance masks."""
    if noise is not None and rng is None:
        raise ValueError("a depth noise model needs an rng")
    scene.set_camera(camera)
    fovy = float(scene.model.cam_fovy[scene.camera_id])
    (h, w), (H, W) = renderer.config.depth_hw, renderer.config.rgb_size
    T_wc = camera_to_world(scene.data.cam_xpos[scene.camera_id], scene.data.cam_xmat[scene.camera_id])
    rgb = renderer.rgb()
    depth, instances = renderer.depth_and_segmentation()
    if noise is not None:
        depth = apply_depth_noise(depth, noise, rng, far=renderer.far_plane())
    return ClutterObservation(rgb, depth, instances, intrinsics_from_fovy(fovy, W, H), intrinsics_from_fovy(fovy, w, h),
                              T_wc, camera)

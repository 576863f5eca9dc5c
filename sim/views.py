"""Random single-view episodes: a settled object pose, a camera and optional occluders.

Everything is drawn from the caller's ``numpy`` Generator, so one seed gives one view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sim.camera import CameraPose
from sim.noise import DepthNoiseConfig
from sim.observe import Observation, observe
from sim.render import LABEL_TARGET, SceneRenderer
from sim.scene import Occluder, Scene, SimulationError


@dataclass(frozen=True)
class ViewDistribution:
    """Ranges the generator draws from (uniform unless stated). Metres and degrees."""

    camera_distance: tuple[float, float] = (0.45, 0.8)
    camera_elevation_deg: tuple[float, float] = (20.0, 70.0)
    camera_azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    look_at_jitter: float = 0.01
    """Uniform offset of the look-at point from the target's COM, per axis."""
    target_xy: float = 0.03
    """The target is dropped at a uniform xy in [-target_xy, target_xy]^2."""
    occluder_probability: float = 0.5
    ycb_occluder_fraction: float = 0.5
    """Given an occluder, the chance it is a YCB object (when the scene has any) rather than a primitive."""
    occlusion_range: tuple[float, float] = (0.05, 0.7)
    """An occluder placement is kept only if it hides this fraction of the target's silhouette."""
    occluder_attempts: int = 6
    min_partial_points: int = 256
    """Views whose partial cloud has fewer points are redrawn (a new pose and camera)."""
    view_attempts: int = 8


@dataclass
class View:
    observation: Observation
    camera: CameraPose
    occluder: str | None
    """Name of the occluder in place (``occluder_box``, ``occluder_ycb0``, ...), or None."""
    occluder_key: str | None
    """Catalog key of a YCB occluder, ``box``/``cylinder`` for primitives, None without one."""
    settle_seconds: float


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _place_occluder(scene: Scene, occ: Occluder, camera: CameraPose, rng: np.random.Generator) -> None:
    """Stand ``occ`` on the table between the camera and the target, partly in the line of sight."""
    com = scene.target_com()
    eye = camera.position()
    toward = eye[:2] - com[:2]
    horizontal = float(np.linalg.norm(toward))
    toward = toward / max(horizontal, 1e-9)
    side = np.array([-toward[1], toward[0]])
    r_target = scene.target_asset.radius
    if occ.kind == "ycb":
        r_occ = occ.asset.radius
        height = None
    else:
        r_occ = float(rng.uniform(0.015, 0.05))
        top = com[2] + r_target * float(rng.uniform(0.0, 1.0))
        height = float(np.clip(top, 0.03, 2 * 0.15))
    gap = r_target + r_occ + 0.01
    dist = gap + float(rng.uniform(0.0, max(0.02, 0.5 * horizontal - gap)))
    lateral = float(rng.uniform(-1.0, 1.0)) * (r_target + 0.5 * r_occ)
    xy = com[:2] + dist * toward + lateral * side
    yaw = float(rng.uniform(-np.pi, np.pi))
    if occ.kind == "ycb":
        scene.place_ycb_occluder(occ, xy, yaw)
    else:
        scene.place_primitive_occluder(occ, xy, yaw, r_occ / (np.sqrt(2) if occ.kind == "box" else 1.0),
                                       height / 2)


def sample_view(scene: Scene, renderer: SceneRenderer, dist: ViewDistribution, rng: np.random.Generator,
                noise: DepthNoiseConfig | None = None) -> View:
    """Drop the target, settle it, place the camera (and maybe an occluder) and observe.

    Raises :class:`SimulationError` if no acceptable view is found in ``dist.view_attempts``.
    """
    for _ in range(dist.view_attempts):
        scene.reset()
        scene.restore_primitive_sizes()
        rotation = Rotation.random(random_state=rng).as_matrix()
        xy = rng.uniform(-dist.target_xy, dist.target_xy, size=2)
        scene.drop_target(rotation, xy)
        settle = scene.settle()
        look_at = scene.target_com() + rng.uniform(-dist.look_at_jitter, dist.look_at_jitter, size=3)
        camera = CameraPose(
            distance=_uniform(rng, dist.camera_distance),
            azimuth_deg=_uniform(rng, dist.camera_azimuth_deg),
            elevation_deg=_uniform(rng, dist.camera_elevation_deg),
            target=tuple(float(x) for x in look_at),
        )
        scene.set_camera(camera)
        occluder = None
        if scene.occluders and rng.random() < dist.occluder_probability:
            ycb = [o for o in scene.occluders if o.kind == "ycb"]
            prim = [o for o in scene.occluders if o.kind != "ycb"]
            pool = ycb if (ycb and (not prim or rng.random() < dist.ycb_occluder_fraction)) else prim
            occ = pool[int(rng.integers(len(pool)))]
            for _attempt in range(dist.occluder_attempts):
                _place_occluder(scene, occ, camera, rng)
                if occ.kind == "ycb":
                    settle += scene.settle()
                else:
                    scene.forward()
                full = int((renderer.segmentation(occluders=False) == LABEL_TARGET).sum())
                seen = int((renderer.segmentation() == LABEL_TARGET).sum())
                ratio = 1.0 - seen / full if full else 1.0
                if dist.occlusion_range[0] <= ratio <= dist.occlusion_range[1]:
                    occluder = occ
                    break
                scene.park(occ)
                scene.forward()
        obs = observe(scene, renderer, noise=noise, rng=rng)
        if len(obs.partial_world) >= dist.min_partial_points:
            key = None
            if occluder is not None:
                key = occluder.asset.key if occluder.kind == "ycb" else occluder.kind
            return View(obs, camera, occluder.name if occluder else None, key, settle)
    raise SimulationError(
        f"no view of {scene.target_asset.key} with >= {dist.min_partial_points} partial points "
        f"in {dist.view_attempts} attempts"
    )

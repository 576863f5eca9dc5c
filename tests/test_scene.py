"""Scenes, rendering and observations on the real YCB scans."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.assets import load_catalog
from sim.geometry.camera import CameraPose, transform_points
from sim.geometry.mesh import point_to_mesh_distance
from sim.physics.scene import Scene, SceneConfig
from sim.sensors.observe import complete_cloud, observe
from sim.sensors.render import LABEL_OCCLUDER, LABEL_TARGET, RenderConfig, SceneRenderer

pytestmark = pytest.mark.ycb


def settled_scene(key: str, seed: int, **config) -> Scene:
    scene = Scene(SceneConfig(key, **config))
    rng = np.random.default_rng(seed)
    scene.drop_target(Rotation.random(random_state=rng).as_matrix())
    scene.settle()
    return scene


def look_at_target(scene: Scene, azimuth=30.0, elevation=35.0, distance=0.6) -> CameraPose:
    pose = CameraPose(distance, azimuth, elevation, tuple(scene.target_com()))
    scene.set_camera(pose)
    return pose


def test_model_carries_the_exact_mass_properties(ycb):
    ycb(["025_mug"])
    scene = Scene(SceneConfig("025_mug", primitive_occluders=False))
    m, a = scene.model, scene.target_asset
    b = scene.target_body
    assert m.body_mass[b] == pytest.approx(0.118)
    # MuJoCo stores the COM in the body frame (= OBJ frame) and the inertia as principal moments
    assert np.allclose(m.body_ipos[b], a.com, atol=1e-9)
    assert np.allclose(np.sort(m.body_inertia[b]), np.sort(np.linalg.eigvalsh(a.inertia)), rtol=1e-6)
    # the mug is hollow: its signed volume is ~138 cm^3; a convex-hull fallback gives ~600 cm^3
    from sim.assets import installed_meta

    assert installed_meta("025_mug")["volume_m3"] == pytest.approx(138.1e-6, rel=0.02)


@pytest.mark.slow
def test_partial_cloud_lies_on_the_mesh_for_every_object(ycb):
    """Noise-free back-projection of the segmented depth lands on the scan at the body pose."""
    ycb()
    report = {}
    for i, entry in enumerate(load_catalog()):
        scene = settled_scene(entry.key, seed=i, primitive_occluders=False)
        # settled: resting on the table, lowest collision vertex at z ~ 0
        T = scene.target_transform()
        lowest = min(transform_points(T, v)[:, 2].min() for v, _ in scene.target_asset.hulls)
        assert abs(lowest) < 3e-3, f"{entry.key} is not resting on the table (lowest point {lowest:.4f} m)"
        look_at_target(scene, azimuth=37.0 * i, elevation=30 + i)
        with SceneRenderer(scene, RenderConfig(rgb_size=(224, 224))) as renderer:
            obs = observe(scene, renderer)
        assert len(obs.partial_world) > 100, f"{entry.key}: only {len(obs.partial_world)} points"
        a = scene.target_asset
        d = point_to_mesh_distance(obs.partial_world, transform_points(T, a.surface_vertices), a.surface_faces)
        report[entry.key] = (len(d), d.mean(), np.percentile(d, 99))
        assert d.mean() < 1e-5, f"{entry.key}: mean surface distance {d.mean() * 1e3:.4f} mm"
        assert np.percentile(d, 99) < 1e-4, f"{entry.key}: p99 surface distance {np.percentile(d, 99):.2e} m"
        # camera frame and world frame agree
        assert np.allclose(transform_points(obs.T_world_camera, obs.partial_camera), obs.partial_world, atol=1e-5)
    assert len(report) == 21


def test_occluder_removes_exactly_the_pixels_behind_it(ycb):
    ycb(["006_mustard_bottle"])
    scene = settled_scene("006_mustard_bottle", seed=3)
    pose = look_at_target(scene, azimuth=0.0, elevation=25.0)
    box = next(o for o in scene.occluders if o.kind == "box")
    with SceneRenderer(scene, RenderConfig(rgb_size=(224, 224))) as renderer:
        clear_seg = renderer.segmentation()
        clear_depth = renderer.depth()
        # a 6 cm wide, 12 cm tall box halfway between camera and bottle, offset sideways
        com, eye = scene.target_com(), pose.position()
        xy = com[:2] + 0.45 * (eye[:2] - com[:2]) + np.array([0.0, 0.03])
        scene.place_primitive_occluder(box, xy, yaw=0.3, half_extent=0.03, half_height=0.06)
        scene.forward()
        seg, depth = renderer.segmentation(), renderer.depth()
        hidden_view = renderer.segmentation(occluders=False)
        obs = observe(scene, renderer)
    clear, visible, occ = clear_seg == LABEL_TARGET, seg == LABEL_TARGET, seg == LABEL_OCCLUDER
    lost = clear & ~visible
    assert lost.sum() > 50 and visible.sum() > 50, "the test occluder should hide part of the bottle"
    assert np.array_equal(lost, clear & occ), "lost pixels must be exactly the target pixels under the occluder"
    assert not (visible & ~clear).any(), "an occluder cannot reveal target pixels"
    assert (depth[lost] < clear_depth[lost]).all(), "the occluder is in front of every pixel it hides"
    assert np.array_equal(hidden_view, clear_seg), "hiding occluders restores the clear view"
    assert obs.unoccluded_pixels == clear.sum() and obs.visible_pixels == visible.sum()
    assert obs.occlusion_ratio == pytest.approx(lost.sum() / clear.sum())


def test_complete_cloud_is_on_the_surface_and_covers_it(ycb):
    ycb(["025_mug"])
    scene = settled_scene("025_mug", seed=0, primitive_occluders=False)
    rng = np.random.default_rng(0)
    cloud = complete_cloud(scene, 2048, rng)
    assert cloud.shape == (2048, 3) and cloud.dtype == np.float32
    a, T = scene.target_asset, scene.target_transform()
    surface = transform_points(T, a.surface_vertices)
    d = point_to_mesh_distance(cloud, surface, a.surface_faces, candidates=64)
    assert d.max() < 1e-5
    # even coverage: every surface vertex has a sample within 1 cm (the mug is ~12 cm across)
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(cloud).query(surface)
    assert gap.max() < 0.01
    again = complete_cloud(scene, 2048, np.random.default_rng(0))
    assert np.array_equal(cloud, again)


def test_rgb_is_rendered_without_shadows_by_default_and_sized_as_configured(ycb):
    ycb(["003_cracker_box"])
    scene = settled_scene("003_cracker_box", seed=1)
    look_at_target(scene)
    with SceneRenderer(scene, RenderConfig(rgb_size=(96, 128), depth_size=(192, 256))) as r:
        rgb, depth, seg = r.rgb(), r.depth(), r.segmentation()
    assert rgb.shape == (96, 128, 3) and rgb.dtype == np.uint8
    assert depth.shape == seg.shape == (192, 256)
    assert (seg == LABEL_TARGET).any() and rgb.std() > 5
    with SceneRenderer(scene, RenderConfig(rgb_size=(96, 128), shadows=True)) as r:
        shadowed = r.rgb()
    assert not np.array_equal(rgb, shadowed), "the shadow flag must reach the renderer"


def test_reset_restores_occluder_sizes_camera_and_parks_everything(ycb):
    ycb(["006_mustard_bottle", "025_mug"])
    scene = Scene(SceneConfig("006_mustard_bottle", occluder_objects=("025_mug",)))
    model0 = (scene.model.geom_size.copy(), scene.model.cam_pos.copy(), scene.model.cam_quat.copy())
    qpos0 = scene.data.qpos.copy()
    box = next(o for o in scene.occluders if o.kind == "box")
    mug = next(o for o in scene.occluders if o.kind == "ycb")
    scene.place_primitive_occluder(box, (0.2, 0.0), 0.1, half_extent=0.02, half_height=0.03)
    scene.place_ycb_occluder(mug, (0.2, 0.2), 0.5)
    look_at_target(scene)
    assert not scene.is_parked(box) and not scene.is_parked(mug)
    scene.reset()
    assert np.array_equal(scene.model.geom_size, model0[0])
    assert np.array_equal(scene.model.cam_pos, model0[1]) and np.array_equal(scene.model.cam_quat, model0[2])
    assert np.array_equal(scene.data.qpos, qpos0)
    assert all(scene.is_parked(o) for o in scene.occluders)


def test_ycb_occluder_stands_between_camera_and_target_with_its_com_where_asked(ycb):
    ycb(["061_foam_brick", "005_tomato_soup_can"])
    scene = settled_scene("061_foam_brick", seed=0, occluder_objects=("005_tomato_soup_can",))
    can = next(o for o in scene.occluders if o.kind == "ycb")
    scene.place_ycb_occluder(can, (0.25, -0.1), yaw=1.0)
    scene.forward()
    com = scene.data.xipos[can.body_id]
    assert np.allclose(com[:2], (0.25, -0.1), atol=1e-9), "the COM, not the OBJ origin, goes to xy"


def test_views_with_forced_ycb_occluders_hide_the_promised_fraction(ycb):
    from sim.sensors.views import ViewDistribution, sample_view

    ycb(["003_cracker_box", "021_bleach_cleanser", "006_mustard_bottle"])
    scene = Scene(SceneConfig("003_cracker_box", occluder_objects=("021_bleach_cleanser", "006_mustard_bottle"),
                              primitive_occluders=False))
    dist = ViewDistribution(occluder_probability=1.0, ycb_occluder_fraction=1.0, camera_elevation_deg=(15, 30))
    kept = 0
    with SceneRenderer(scene, RenderConfig(rgb_size=(240, 320))) as renderer:
        for seed in range(6):
            view = sample_view(scene, renderer, dist, np.random.default_rng(seed))
            ratio = view.observation.occlusion_ratio
            if view.occluder is None:
                assert ratio == 0.0
                continue
            kept += 1
            assert view.occluder_key in ("021_bleach_cleanser", "006_mustard_bottle")
            assert dist.occlusion_range[0] <= ratio <= dist.occlusion_range[1]
            occ = next(o for o in scene.occluders if o.name == view.occluder)
            toward = view.camera.position()[:2] - scene.target_com()[:2]
            offset = scene.data.xipos[occ.body_id][:2] - scene.target_com()[:2]
            assert np.dot(offset, toward) > 0, "the occluder stands on the camera's side"
            # everything came to rest: another second of physics moves nothing
            before = scene.data.qpos.copy()
            scene.settle(max_seconds=1.0)
            assert np.abs(scene.data.qpos - before).max() < 2e-3
    assert kept >= 3, f"only {kept} of 6 low views kept a YCB occluder"


def test_noisy_observation_keeps_only_valid_target_pixels_near_the_surface(ycb):
    from sim.sensors.noise import DepthNoiseConfig

    ycb(["006_mustard_bottle"])
    scene = settled_scene("006_mustard_bottle", seed=2, primitive_occluders=False)
    look_at_target(scene, distance=0.6)
    with SceneRenderer(scene, RenderConfig(rgb_size=(240, 320))) as renderer:
        clean = observe(scene, renderer)
        noisy = observe(scene, renderer, noise=DepthNoiseConfig(), rng=np.random.default_rng(0))
    assert 0.5 * len(clean.partial_world) < len(noisy.partial_world) < len(clean.partial_world)
    rows, cols = noisy.pixels.T
    assert (noisy.depth[rows, cols] > 0).all() and noisy.target_mask[rows, cols].all()
    a, T = scene.target_asset, scene.target_transform()
    d = point_to_mesh_distance(noisy.partial_world, transform_points(T, a.surface_vertices), a.surface_faces)
    sigma = DepthNoiseConfig().sigma(0.6)
    assert 0.3 * sigma < np.median(d) < 3 * sigma
    with pytest.raises(ValueError, match="rng"):
        observe(scene, renderer, noise=DepthNoiseConfig())


def test_rendering_then_importing_timm_does_not_crash(ycb):
    """Mesa's llvmpipe and triton (torch's CUDA wheels) each carry an LLVM: triton loaded after Mesa
    segfaulted the process. A fresh interpreter renders a scene, then imports timm (-> torch._dynamo -> triton)."""
    import subprocess
    import sys

    ycb(["061_foam_brick"])
    code = ("import os; os.environ.setdefault('MUJOCO_GL', 'egl')\n"
            "from sim.physics.scene import Scene, SceneConfig\n"
            "from sim.sensors.render import SceneRenderer, RenderConfig\n"
            "s = Scene(SceneConfig('061_foam_brick', primitive_occluders=False))\n"
            "r = SceneRenderer(s, RenderConfig(rgb_size=(32, 32))); r.rgb()\n"
            "import timm, torchvision.ops  # noqa\nprint('imported')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "imported" in res.stdout, (res.returncode, res.stderr[-2000:])

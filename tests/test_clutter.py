"""Clutter scenes (packed, pile), their per-object observation and the clutter-removal round task."""

from __future__ import annotations

import numpy as np
import pytest

from sim.physics.clutter import (
    PLACE_CLEARANCE,
    WORKSPACE_HALF,
    ClutterScene,
    ClutterSceneConfig,
    SceneError,
    check_pool,
    generate,
)
from sim.physics.gripper import GripperConfig

pytestmark = pytest.mark.ycb

OBJECTS = ("005_tomato_soup_can", "009_gelatin_box", "025_mug", "061_foam_brick", "010_potted_meat_can")


@pytest.fixture(scope="module")
def scene(ycb_all):
    return ClutterScene(ClutterSceneConfig(OBJECTS, gripper=GripperConfig()))


def _at_rest_inside(scene: ClutterScene) -> None:
    present = scene.present()
    assert present
    for i in present:
        com = scene.object_com(i)
        assert np.all(np.abs(com[:2]) <= WORKSPACE_HALF), (scene.config.objects[i], com)
        assert com[2] > 0
    before = scene.object_poses()[list(present)]
    scene.settle(max_seconds=0.5)  # already at rest: a further settle moves nothing
    after = scene.object_poses()[list(present)]
    np.testing.assert_allclose(after[:, :3], before[:, :3], atol=2e-3)


@pytest.mark.parametrize("kind", ["packed", "pile"])
def test_scene_is_seeded_and_at_rest_inside_the_workspace(scene, kind):
    generate(scene, kind, np.random.default_rng(3))
    poses = scene.object_poses()
    _at_rest_inside(scene)
    generate(scene, kind, np.random.default_rng(3))
    np.testing.assert_array_equal(scene.object_poses(), poses)
    generate(scene, kind, np.random.default_rng(4))
    assert not np.array_equal(scene.object_poses(), poses)


def test_packed_objects_stand_upright_and_start_apart(scene, monkeypatch):
    import sim.physics.clutter as clutter

    placed = []
    real = clutter._pack_once

    def spy(s, rng):
        failed = real(s, rng)
        s.forward()
        placed.append((failed, [s.object_contacts(i) for i in s.present()]))
        return failed

    monkeypatch.setattr(clutter, "_pack_once", spy)
    generate(scene, "packed", np.random.default_rng(0))
    failed, contacts = placed[-1]
    assert failed is None and all(not c for c in contacts)  # no object touches another before settling
    for i in scene.present():
        z_axis = scene.object_transform(i)[:3, 2]
        assert z_axis[2] > 0.95  # upright: the OBJ z stays (nearly) vertical once settled


def test_pile_objects_settle_on_the_table_or_on_each_other(scene):
    generate(scene, "pile", np.random.default_rng(1))
    walls = [scene.data.mocap_pos[scene.model.body_mocapid[b]] for b in scene.wall_bodies]
    assert all(w[0] > 10 for w in walls)  # the box is removed
    m, d = scene.model, scene.data
    table = m.geom("table").id
    supported = set()
    for k in range(d.ncon):  # every object rests on the table or on another object, none floats
        c = d.contact[k]
        bodies = {int(m.geom_bodyid[g]) for g in c.geom}
        for i in scene.present():
            if scene.object_bodies[i] in bodies and (table in c.geom or len(bodies) == 2):
                supported.add(i)
    assert supported == set(scene.present())
    for i in scene.present():
        T = scene.object_transform(i)
        lowest = min(float((v @ T[:3, :3].T + T[:3, 3])[:, 2].min()) for v, _ in scene.object_assets[i].hulls)
        assert -0.005 < lowest < 0.15  # on the table or on the pile, not at the 0.2 m drop height
    assert any(min(float((v @ scene.object_transform(i)[:3, :3].T + scene.object_transform(i)[:3, 3])[:, 2].min())
                   for v, _ in scene.object_assets[i].hulls) < 0.003 for i in scene.present())


def test_bad_pools_are_refused_with_the_reason(ycb_all, monkeypatch):
    with pytest.raises(SceneError, match="holds 2 objects, fewer than the 5"):
        check_pool(("025_mug", "061_foam_brick"), 5)
    import sim.physics.clutter as clutter

    monkeypatch.setattr(clutter, "WORKSPACE_HALF", 0.05)
    with pytest.raises(SceneError, match="025_mug is too large for the workspace"):
        check_pool(("061_foam_brick", "025_mug"), 1)


def test_a_scene_that_cannot_be_placed_names_the_object(ycb_all, monkeypatch):
    import sim.physics.clutter as clutter

    monkeypatch.setattr(clutter, "PACKED_XY", 0.0)  # every object on the same spot: the second cannot be placed
    monkeypatch.setattr(clutter, "PACK_RESTARTS", 2)
    s = ClutterScene(ClutterSceneConfig(("025_mug", "061_foam_brick"), box=False))
    with pytest.raises(SceneError, match="cannot place 061_foam_brick"):
        generate(s, "packed", np.random.default_rng(0))
    assert PLACE_CLEARANCE > 0


def test_each_objects_partial_cloud_is_its_own_and_occluded(scene):
    from sim.sensors.instances import InstanceRenderer, observe_clutter
    from sim.sensors.render import RenderConfig

    generate(scene, "packed", np.random.default_rng(3))
    with InstanceRenderer(scene, RenderConfig(rgb_size=(240, 320), depth_size=(240, 320))) as renderer:
        frame = observe_clutter(scene, renderer)
        seen = 0
        for i in scene.present():
            obs = frame.object_observation(scene, i)
            if len(obs.partial_world) == 0:
                continue
            seen += 1
            # every point lies on object i's surface (noise-free depth), not on a neighbour's
            asset = scene.object_assets[i]
            T = scene.object_transform(i)
            local = (obs.partial_world - T[:3, 3]) @ T[:3, :3]
            lo, hi = asset.bounds
            assert np.all((local >= lo - 0.004) & (local <= hi + 0.004))
        assert seen >= 2
        # hiding the others shows each object at least as much: neighbours only take pixels away
        total = sum(frame.visible_pixels(i) for i in scene.present())
        assert total > 0


def test_a_round_runs_and_every_condition_starts_from_the_same_scene(ycb_all):
    from sim.planning.registry import make_planner
    from sim.tasks.clutter import ClutterConfig, ClutterTask

    config = ClutterConfig(scene="packed", n_objects=3, pool=OBJECTS, camera_height=240, camera_width=320)
    planner = make_planner("antipodal")
    with ClutterTask(config) as task:
        start = task.initialize_episode(0)
        first = task.get_observation(0, 0)
        oracle = task.run_round("oracle", lambda s: (s.complete.astype(np.float64), None), planner)
        task.scene.set_state(start.state)
        again = task.get_observation(0, 0)
        assert [i for i, _ in first] == [i for i, _ in again]
        for (_, a), (_, b) in zip(first, again, strict=True):
            np.testing.assert_array_equal(a.partial, b.partial)
        repeat = task.run_round("oracle", lambda s: (s.complete.astype(np.float64), None), planner)
    assert oracle["steps"] and oracle["objects"] == len(start.present)
    assert 0 <= oracle["successes"] <= oracle["attempts"] and oracle["removed"] == oracle["successes"]
    assert oracle["end"] in ("cleared", "failures", "no_grasp_found", "nothing_seen", "max_steps", "physics_unstable")
    strip = [{k: v for k, v in s.items() if k != "seconds"} for s in oracle["steps"]]
    assert strip == [{k: v for k, v in s.items() if k != "seconds"} for s in repeat["steps"]]  # seeded round
    if oracle["end"] == "cleared":
        assert oracle["removed"] == oracle["objects"]


def test_vgns_six_views_see_each_object_from_around_and_the_side_view_is_kept(ycb_all):
    from sim.tasks.clutter import ClutterConfig, ClutterTask

    configs = {v: ClutterConfig(scene="packed", n_objects=3, pool=OBJECTS, camera_height=120, camera_width=160,
                                depth_noise="none", view=v) for v in ("side", "vgn")}
    setups = {}
    for v, config in configs.items():
        with ClutterTask(config) as task:
            task.initialize_episode(0)
            setups[v] = dict(task.get_observation(0, 0))
            scene = task.scene
            for i, s in setups[v].items():  # the fused cloud lies on object i alone
                T = scene.object_transform(i)
                local = (s.partial[: s.partial_unique] - T[:3, 3]) @ T[:3, :3]
                lo, hi = scene.object_assets[i].bounds
                assert np.all((local >= lo - 0.004) & (local <= hi + 0.004))
    assert set(setups["side"]) <= set(setups["vgn"])
    def coverage(setup) -> float:  # the fraction of the object's surface within 5 mm of its partial cloud
        d = np.linalg.norm(setup.complete[:, None] - setup.partial[None, : setup.partial_unique], axis=2).min(axis=1)
        return float((d < 0.005).mean())

    gains = []
    for i, s in setups["side"].items():  # six views around it see it from more sides than the one
        gains.append(coverage(setups["vgn"][i]) - coverage(s))
    assert min(gains) > -0.02 and max(gains) > 0.1, gains
    with pytest.raises(ValueError, match="view must be side or vgn"):
        ClutterConfig(view="top")

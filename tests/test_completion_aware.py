"""The completion-aware planner (sim/planning/completion_aware.py) on synthetic scenes with a synthetic depth frame:
its filters (free space, isolated points, a consistent far side kept), its reduction to the one-sided planner, a
box whose far side makes a grasp the one-sided planner cannot, and bad completions."""

from __future__ import annotations

import numpy as np
import pytest

from hgac.observation import CompletionObservation
from sim.physics.gripper import GripperConfig
from sim.planning import CompletionAwarePlanner, OneSidedPlanner, PlanContext, make_planner
from sim.planning.context import grasp_contacts
from sim.planning.grasp import Grasp

H, W, F = 120, 160, 220.0
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
FAR = 5.0


def look_at(camera: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV camera pose (z forward, y down) at ``camera`` looking at ``target`` (world z up)."""
    z = (target - camera) / np.linalg.norm(target - camera)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = camera
    return T


def box_surface(size=(0.04, 0.06, 0.10), spacing=0.002) -> np.ndarray:
    """Points on the faces of a box standing on the table (z = 0), centred on the world's z axis; metres."""
    sx, sy, sz = size
    faces = []
    for axis, half in ((0, sx / 2), (1, sy / 2), (2, None)):
        others = [a for a in range(3) if a != axis]
        lo = [-sx / 2, -sy / 2, 0.0]
        hi = [sx / 2, sy / 2, sz]
        u = np.arange(lo[others[0]], hi[others[0]] + 1e-9, spacing)
        v = np.arange(lo[others[1]], hi[others[1]] + 1e-9, spacing)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        for value in ((-half, half) if half is not None else (0.0, sz)):
            p = np.zeros((uu.size, 3))
            p[:, others[0]], p[:, others[1]], p[:, axis] = uu.ravel(), vv.ravel(), value
            faces.append(p)
    return np.unique(np.vstack(faces).round(6), axis=0)


def _pixels(points: np.ndarray, T: np.ndarray):
    p = (points - T[:3, 3]) @ T[:3, :3]
    u = np.floor(F * p[:, 0] / p[:, 2] + W / 2).astype(int)
    v = np.floor(F * p[:, 1] / p[:, 2] + H / 2).astype(int)
    return u, v, p[:, 2], (u >= 0) & (u < W) & (v >= 0) & (v < H)


def render(dense: np.ndarray, surface: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A z-buffer depth frame (H, W) of ``dense`` (points finer than a pixel) and the points of ``surface`` it
    sees (within 1.5 mm of the depth on their pixel)."""
    u, v, z, ok = _pixels(dense, T)
    depth = np.full((H, W), FAR, dtype=np.float32)
    np.minimum.at(depth, (v[ok], u[ok]), z[ok].astype(np.float32))
    u, v, z, ok = _pixels(surface, T)
    seen = ok & (z <= depth[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)] + 0.0015)
    return depth, surface[seen]


def scene(camera=(-0.45, 0.0, 0.05), size=(0.04, 0.06, 0.10)):
    """(full box surface, partial cloud, observation) for a camera at ``camera`` looking at the box's centre."""
    full = box_surface(size)
    T = look_at(np.asarray(camera, dtype=float), np.array([0.0, 0.0, size[2] / 2]))
    depth, partial = render(box_surface(size, 0.0005), full, T)
    obs = CompletionObservation(partial=partial, rgb_crop=np.zeros((8, 8, 3), np.uint8), K_crop=K.copy(),
                                depth=depth, K_depth=K.copy(), T_world_camera=T, table_height=0.0, seed=0)
    return full, partial, obs


def context(partial, obs, **kw) -> PlanContext:
    return PlanContext(observed=partial, observation=obs, **kw)


def test_free_space_points_are_dropped():
    """A predicted point between the camera and the observed surface (the camera saw through it) is free space."""
    full, partial, obs = scene()
    planner = CompletionAwarePlanner()
    camera = obs.camera_position
    # a 2 cm patch of 100 points half way to the camera: dense and flat, so only the free-space test removes it
    g = np.stack(np.meshgrid(np.linspace(-0.01, 0.01, 10), np.linspace(0.04, 0.06, 10)), -1).reshape(-1, 2)
    patch = np.c_[np.full(len(g), -0.2), g]
    counts = {}
    split = planner.split_predicted(np.vstack([full, patch]), context(partial, obs), 0.0, counts)
    assert counts["free_space"] >= len(patch)
    assert not np.isin(split.consistent.round(6), patch.round(6)).all(axis=1).any()
    assert not np.isin(split.uncertain.round(6), patch.round(6)).all(axis=1).any()
    assert np.linalg.norm(camera - patch.mean(0)) < np.linalg.norm(camera - partial.mean(0))
    # the seven kinds add up to every point given
    kinds = ("duplicate", "below_table", "free_space", "on_observed_surface", "isolated", "consistent", "uncertain")
    assert sum(counts[k] for k in kinds) == counts["predicted"] == len(full) + len(patch)


def test_isolated_points_are_dropped_and_the_far_side_kept():
    """Stray points behind the box (hidden, but alone) are dropped; the box's far face (hidden, dense, flat) is
    consistent, its fitted normals pointing away from the box (+x)."""
    full, partial, obs = scene()
    rng = np.random.default_rng(0)
    stray = np.c_[rng.uniform(0.06, 0.12, 20), rng.uniform(-0.05, 0.05, 20), rng.uniform(0.02, 0.08, 20)]
    stray = stray[np.argsort(stray[:, 0])][::1]
    stray[:, 0] += np.arange(20) * 0.02  # at least 2 cm apart: no neighbour within density_radius
    counts = {}
    planner = CompletionAwarePlanner()
    split = planner.split_predicted(np.vstack([full, stray]), context(partial, obs), 0.0, counts)
    assert counts["isolated"] >= len(stray)
    kept = np.vstack([split.consistent, split.uncertain])
    assert np.min(np.linalg.norm(kept[:, None] - stray[None], axis=2)) > 1e-6
    far = np.abs(split.consistent[:, 0] - 0.02) < 1e-9
    assert far.sum() > 0.8 * (np.abs(full[:, 0] - 0.02) < 1e-9).sum()  # most of the far face
    inner = far & (np.abs(split.consistent[:, 1]) < 0.02) & (np.abs(split.consistent[:, 2] - 0.05) < 0.03)
    assert np.all(split.normals[inner] @ [1.0, 0.0, 0.0] > 0.99)
    # the front face is observed: its predicted copy lies on the observed surface, and is dropped
    assert not (np.abs(kept[:, 0] + 0.02) < 1e-9).any()
    assert counts["on_observed_surface"] > 0


def test_reduces_to_one_sided_when_the_completion_adds_nothing():
    """A completion every point of which the filters drop (free space and the observed surface itself): the grasps
    are the one-sided planner's on the partial cloud, bit for bit; and without a completion (the partial condition)
    it says it planned on the partial alone."""
    full, partial, obs = scene(camera=(-0.35, 0.25, 0.30))
    camera = obs.camera_position
    ctx = context(partial, obs)
    nothing = np.vstack([partial, 0.5 * (partial + camera)])  # the observed surface, and points in front of it
    one = OneSidedPlanner().plan(partial, np.random.default_rng(4), viewpoint=camera)
    stats = {}
    aware = CompletionAwarePlanner().plan(nothing, np.random.default_rng(4), context=ctx, stats=stats)
    assert stats["nothing_added"] == 1 and stats["consistent"] == stats["uncertain"] == 0
    assert len(one) > 0 and len(aware) == len(one)
    for a, b in zip(aware, one, strict=True):
        assert np.array_equal(a.position, b.position) and np.array_equal(a.rotation, b.rotation)
        assert (a.width, a.score, a.contact_width, a.details) == (b.width, b.score, b.contact_width, b.details)
        assert a.planner == "completion-aware"
    stats = {}
    alone = make_planner("completion-aware").plan(partial, np.random.default_rng(4), viewpoint=camera,
                                                  context=context(partial, obs, cloud_is_observed=True), stats=stats)
    assert stats["partial_only"] == 1
    assert [g.position.tolist() for g in alone] == [g.position.tolist() for g in one]


def test_a_consistent_far_side_enables_a_grasp_the_one_sided_planner_cannot_make():
    """A box seen face on, the camera at its mid height: only the front face is observed, so every one-sided slab
    is the front face alone (``head_on``) and there is no grasp. With the box's completion the far face is
    consistent and the planner grasps across the box's 4 cm depth, centred on it, both contacts on the box."""
    full, partial, obs = scene()
    camera = obs.camera_position
    assert np.ptp(partial[:, 0]) < 1e-6  # the front face only
    one_stats = {}
    assert OneSidedPlanner().plan(partial, np.random.default_rng(0), viewpoint=camera, stats=one_stats) == []
    assert one_stats["slabs"] == 0 and one_stats["head_on"] > 0
    stats = {}
    grasps = CompletionAwarePlanner().plan(full, np.random.default_rng(0), context=context(partial, obs),
                                           stats=stats)
    assert grasps and stats["consistent"] > 0
    best = grasps[0]
    assert abs(abs(best.closing_axis[0]) - 1.0) < 0.05  # closes across the box's depth (x)
    assert best.contact_width == pytest.approx(0.04, abs=0.003)
    centre = best.position - best.details["depth"] * best.approach
    assert abs(centre[0]) < 0.003 and abs(centre[1]) < 0.03
    planned = CompletionAwarePlanner().planned_cloud(full, context(partial, obs))
    assert len(planned) == len(partial) + stats["consistent"]
    assert np.array_equal(planned[: len(partial)], partial) and (np.abs(planned[:, 0] - 0.02) < 1e-9).any()
    contacts = grasp_contacts(best, planned, GripperConfig(), partial)
    assert sorted(c["on"] for c in contacts) == ["observed", "predicted"]


def test_uncertain_points_are_a_soft_cost():
    """A dense but rough (non-planar) cluster right where the best grasp's fingers sweep is kept as uncertain: the
    grasp through it loses soft_collision_cost and is ranked below the others, not removed."""
    full, partial, obs = scene()
    ctx = context(partial, obs)
    plain = CompletionAwarePlanner().plan(full, np.random.default_rng(0), context=ctx)
    best = plain[0]
    # a ball of random points (variation ~1/3: no plane fits) around the +x finger's path, behind the box
    rng = np.random.default_rng(1)
    finger = best.position + best.closing_axis * (best.width / 2 + 0.008) - 0.04 * best.approach
    ball = finger + rng.normal(scale=0.004, size=(200, 3))
    stats = {}
    soft = CompletionAwarePlanner().plan(np.vstack([full, ball]), np.random.default_rng(0), context=ctx, stats=stats)
    assert stats["uncertain"] > 0 and stats["soft_collision"] > 0
    hit = [g for g in soft if g.details["soft_collision"] == 1.0]
    assert hit and all(g.score <= soft[0].score for g in hit)
    assert [g.score for g in soft] == sorted((g.score for g in soft), reverse=True)


@pytest.mark.parametrize("bad, message", [
    (np.full((100, 3), np.nan), "NaN"),
    (np.zeros((0, 3)), "empty"),
    (np.zeros((100, 2)), "shape"),
])
def test_bad_completion_is_an_error_naming_the_completion(bad, message):
    full, partial, obs = scene()
    with pytest.raises(ValueError, match=message) as info:
        CompletionAwarePlanner().plan(bad, np.random.default_rng(0), context=context(partial, obs, source="net"))
    assert "completion (net)" in str(info.value)


def test_the_other_planners_ignore_the_context_and_counting_changes_no_grasp():
    full, partial, obs = scene(camera=(-0.35, 0.25, 0.30))
    for name in ("antipodal", "one-sided"):
        planner = make_planner(name)
        a = planner.plan(full, np.random.default_rng(3))
        stats = {}
        b = planner.plan(full, np.random.default_rng(3), context=context(partial, obs), stats=stats)
        assert [g.to_dict() for g in a] == [g.to_dict() for g in b]
        total = sum(stats[k] for k in ("from_below", "table", "collision", "pad_support", "valid", "unchecked"))
        assert total == stats["candidates"] and stats["returned"] == len(a) and stats["seeds"] == 200


def test_grasp_contacts_rule():
    """The pads' contacts are the extreme cloud points between them; on observed points within 3 mm of one."""
    rot = np.eye(3)
    g = Grasp(np.array([0.0, 0.0, 0.0]), rot, 0.08)
    grip = GripperConfig()
    origin = g.hand_origin(grip.tcp_offset)
    cloud = origin + np.array([[-0.02, 0.0, grip.tcp_offset], [0.03, 0.0, grip.tcp_offset],
                               [0.0, 0.0, grip.tcp_offset], [0.05, 0.0, grip.tcp_offset]])
    observed = cloud[:1] + [0.0, 0.0, 0.002]
    c = grasp_contacts(g, cloud, grip, observed)
    assert [x["pad"] for x in c] == ["-x", "+x"]
    assert np.allclose(c[0]["position"], cloud[0]) and np.allclose(c[1]["position"], cloud[1])
    assert c[0]["on"] == "observed" and c[0]["observed_mm"] == pytest.approx(2.0)
    assert c[1]["on"] == "predicted" and c[1]["observed_mm"] > 3.0
    assert grasp_contacts(g, cloud + [0.0, 1.0, 0.0], grip, observed) == []


# ------------------------------------------------------------------------------------ in a benchmark trial
@pytest.fixture(scope="module")
def soup_trial(ycb_all):
    """A runner with the completion-aware planner on the partial cloud and on the oracle's, and one trial's record."""
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.runner import TrialRunner

    config = BenchmarkConfig(conditions=(Condition("partial", "completion-aware"), Condition("oracle", "one-sided"),
                                         Condition("oracle", "completion-aware")),
                             objects=("005_tomato_soup_can",), trials_per_object=1, progress=False, threads=1)
    runner = TrialRunner(config)
    record, _ = runner.run("005_tomato_soup_can", 0)
    yield runner, record
    runner.close()


@pytest.mark.ycb
def test_trial_records_rejections_contacts_and_the_partial_only_note(soup_trial):
    _, record = soup_trial
    partial = record["conditions"]["partial/completion-aware"]
    assert partial["rejections"]["partial_only"] == 1 and "partial cloud alone" in partial["note"]
    oracle = record["conditions"]["oracle/completion-aware"]
    assert "note" not in oracle and oracle["rejections"]["predicted"] > 0
    for cond in record["conditions"].values():
        assert cond["rejections"]["candidates"] >= cond["rejections"]["returned"] == cond["n_grasps"]
        if cond["grasp"] is not None:
            assert len(cond["contacts"]) == 2 and {c["on"] for c in cond["contacts"]} <= {"observed", "predicted"}
    assert {c["on"] for c in partial.get("contacts", [])} <= {"observed"}


@pytest.mark.ycb
@pytest.mark.parametrize("bad, message", [
    (np.full((50, 3), np.nan), "50 point(s) with NaN"),
    (np.zeros((0, 3)), "is empty"),
    (np.zeros((50, 2)), "shape (N, 3)"),
])
def test_a_bad_completion_is_a_crashed_condition_naming_the_problem(soup_trial, bad, message):
    """The oracle's source replaced by one that hands the planner a bad cloud: the condition is ``crashed`` and its
    error names the completion and what is wrong with it."""
    from benchmarks.grasp.sources import SourceCloud

    runner, _ = soup_trial
    good = runner.sources["oracle"]
    runner.sources["oracle"] = lambda setup: SourceCloud(bad, None)
    try:
        record, _ = runner.run("005_tomato_soup_can", 0)
    finally:
        runner.sources["oracle"] = good
    out = record["conditions"]["oracle/completion-aware"]
    assert out["failure_mode"] == "crashed" and out["success"] is False
    assert "completion (oracle)" in out["error"] and message in out["error"], out["error"]
    assert record["conditions"]["partial/completion-aware"]["failure_mode"] != "crashed"


# ------------------------------------------------------------------------------- K completions per trial
def test_robustness_counts_the_completions_a_grasp_stays_valid_under():
    """A second completion that makes the box 7 cm deep (its far face where the far finger goes down) invalidates
    the grasps across the 4 cm depth: their robustness is 1/2 and they lose w_robustness / 2. A second completion
    equal to the first changes no score and no order (K = 1 and K = 2 of the same completion agree)."""
    full, partial, obs = scene()
    planner = CompletionAwarePlanner()
    one = planner.plan(full, np.random.default_rng(0), context=context(partial, obs))
    same = planner.plan(full, np.random.default_rng(0), context=context(partial, obs, alternatives=(full,)))
    assert [g.score for g in same] == [g.score for g in one]
    assert [g.position.tolist() for g in same] == [g.position.tolist() for g in one]
    assert all(g.details["robustness"] == 1.0 for g in same)
    deep = box_surface((0.07, 0.06, 0.10)) + [0.015, 0.0, 0.0]  # front face still at x = -0.02
    stats = {}
    two = planner.plan(full, np.random.default_rng(0), context=context(partial, obs, alternatives=(deep,)),
                       stats=stats)
    across = [g for g in two if abs(g.closing_axis[0]) > 0.95 and g.contact_width < 0.05]
    assert across and all(g.details["robustness"] == 0.5 for g in across)
    cfg = planner.config
    for g in two:  # the documented score terms, less w_robustness per unit of robustness missing
        d = g.details
        terms = (cfg.w_alignment * d["alignment"] + cfg.w_centering * d["centering"] + cfg.w_support * d["support"]
                 + cfg.w_top_down * d["top_down"])
        assert g.score == pytest.approx(terms + cfg.w_robustness * (d["robustness"] - 1.0))
    assert sorted(g.score for g in two) < sorted(g.score for g in one)
    assert stats["completions"] == 2 and stats["not_robust"] >= len(across)
    with pytest.raises(ValueError, match=r"alternative 1 .*NaN"):
        planner.plan(full, np.random.default_rng(0),
                     context=context(partial, obs, alternatives=(np.full((10, 3), np.nan),)))


def test_partial_variants_drop_points_of_the_view_seeded():
    from types import SimpleNamespace

    from benchmarks.grasp.sources import DROPOUT, partial_variants

    rng = np.random.default_rng(0)
    distinct = rng.random((1500, 3)).astype(np.float32)
    padded = np.vstack([distinct, distinct[:548]])
    setup = SimpleNamespace(partial=padded, partial_unique=1500, class_index=3, index=1)
    v = partial_variants(setup, 4, seed=0)
    assert len(v) == 4 and all(x.shape == (2048, 3) and x.dtype == np.float32 for x in v)
    assert v[0] is not padded and np.array_equal(v[0], padded)
    for x in v[1:]:
        kept = np.unique(x, axis=0)
        assert np.isin(kept.view([("", kept.dtype)] * 3), distinct.view([("", distinct.dtype)] * 3)).all()
        assert abs(len(kept) / 1500 - (1 - DROPOUT)) < 0.05
    assert not np.array_equal(v[1], v[2])
    again = partial_variants(setup, 4, seed=0)
    assert all(np.array_equal(a, b) for a, b in zip(v, again, strict=True))
    assert len(partial_variants(setup, 1, seed=0)) == 1


def test_completions_per_trial_config():
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.plan import run_identity

    conds = (Condition("partial", "completion-aware"), Condition("hgacnet", "completion-aware"))
    base = BenchmarkConfig(conditions=conds, objects=("061_foam_brick",), trials_per_object=1)
    assert "completions_per_trial" not in run_identity(base, {}, {})  # runs made before K keep their identity
    assert run_identity(BenchmarkConfig(conditions=conds, objects=("061_foam_brick",), trials_per_object=1,
                                        completions_per_trial=4), {}, {})["completions_per_trial"] == 4
    with pytest.raises(ValueError, match="needs a completion model"):
        BenchmarkConfig(conditions=conds[:1], objects=("061_foam_brick",), trials_per_object=1,
                        completions_per_trial=2)
    with pytest.raises(ValueError, match=">= 1"):
        BenchmarkConfig(conditions=conds, objects=("061_foam_brick",), trials_per_object=1, completions_per_trial=0)


@pytest.mark.ycb
def test_k_completions_of_a_trial_share_the_crop_and_reach_the_planner(ycb_all):
    """``--completions-per-trial 3`` with the shipped hgacnet: the source's first cloud is the single completion's
    (to float rounding), the other two are completions of dropout variants of the same view, and the condition's
    record says how many completions its planner was given."""
    from benchmarks.grasp.config import BenchmarkConfig, Condition
    from benchmarks.grasp.runner import TrialRunner
    from benchmarks.grasp.sources import CompletionSource, partial_variants
    from hgac.models.pretrained import pretrained_path
    from hgac.models.registry import shipped_model

    config = BenchmarkConfig(conditions=(Condition("hgacnet", "completion-aware"),), objects=("025_mug",),
                             trials_per_object=1, progress=False, threads=1, completions_per_trial=3)
    runner = TrialRunner(config)
    try:
        record, _ = runner.run("025_mug", 0)
        setup = runner.world("025_mug").setup(0)
    finally:
        runner.close()
    cond = record["conditions"]["hgacnet/completion-aware"]
    assert cond["failure_mode"] != "crashed", cond.get("error")
    assert cond["completions"] == 3 and cond["rejections"]["completions"] == 3
    ckpt = pretrained_path(shipped_model("hgacnet"))
    three = CompletionSource("hgacnet", ckpt, k=3)(setup)
    one = CompletionSource("hgacnet", ckpt, k=1)(setup)
    assert len(three.alternatives) == 2 and not np.array_equal(three.alternatives[0], three.alternatives[1])
    np.testing.assert_allclose(three.cloud, one.cloud, atol=1e-5)
    variants = partial_variants(setup, 3, 0)
    direct = CompletionSource("hgacnet", ckpt).completer.complete_batch(variants, [setup.rgb_crop] * 3)
    assert direct.shape == (3, 2048, 3)
    np.testing.assert_allclose(np.stack([three.cloud, *three.alternatives]), direct, atol=1e-5)

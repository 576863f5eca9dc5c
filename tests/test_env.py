"""The Gymnasium environment ``hgac/YCBGrasp-v0`` (sim.tasks.env): API conformance, spaces, frames, determinism,
rewards of known good and bad grasps, invalid actions and rendering."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.tasks.env as se
from sim.planning.grasp import Grasp

SIZE = (120, 160)
BRICK, CAN = "061_foam_brick", "005_tomato_soup_can"


def _make(objects=(BRICK,), **kwargs) -> gym.Env:
    return gym.make(se.ENV_ID, objects=list(objects), camera_size=SIZE, **kwargs)


def _top_down(info: dict, depth: float = 0.03, offset=(0.0, 0.0, 0.0)) -> Grasp:
    """A top-down grasp at the object's centre of mass, closing across its narrowest horizontal extent, the TCP
    ``depth`` below the object's top (computed from the privileged ground truth)."""
    cloud = info["privileged"]["complete_cloud"].astype(np.float64)
    com = info["privileged"]["object_com"]
    xy = cloud[:, :2] - cloud[:, :2].mean(axis=0)
    minor = np.linalg.eigh(xy.T @ xy)[1][:, 0]
    x, z = np.array([minor[0], minor[1], 0.0]), np.array([0.0, 0.0, -1.0])
    rotation = np.stack([x, np.cross(z, x), z], axis=1)
    top = float(cloud[:, 2].max())
    return Grasp(np.array([com[0], com[1], top - min(depth, top / 2)]) + offset, rotation, 0.08)


def _gym_warnings(caught) -> list[str]:
    return [str(w.message) for w in caught if "WARN:" in str(w.message)]


# ---------------------------------------------------------------------------------------------- no meshes
def test_registered_with_the_documented_entry_point():
    spec = gym.spec(se.ENV_ID)
    assert spec.entry_point == "sim.tasks.env:YCBGraspEnv"
    assert spec.namespace == "hgac" and spec.name == "YCBGrasp" and spec.version == 0
    assert not spec.nondeterministic


def test_action_and_grasp_convert_both_ways():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        g = Grasp(rng.uniform(-0.2, 0.2, 3), q, float(rng.uniform(0.01, 0.08)))
        a = se.action_from_grasp(g)
        assert a.shape == (8,) and a.dtype == np.float32 and a[3] >= 0
        assert np.linalg.norm(a[3:7]) == pytest.approx(1.0, abs=1e-6)
        back = se.grasp_from_action(a)
        np.testing.assert_allclose(back.position, g.position, atol=1e-6)
        np.testing.assert_allclose(back.rotation, g.rotation, atol=1e-5)
        assert back.width == pytest.approx(g.width, abs=1e-7)
    scaled = se.action_from_grasp(g)
    scaled[3:7] *= 0.1  # any non-zero scale of the quaternion is the same orientation
    np.testing.assert_allclose(se.grasp_from_action(scaled).rotation, g.rotation, atol=1e-5)
    for bad in (np.zeros(8), np.full(8, np.nan)):
        with pytest.raises(ValueError):
            se.grasp_from_action(bad)
    with pytest.raises(ValueError, match="shape"):
        se.grasp_from_action(np.zeros(7))


def test_constructor_arguments_are_checked():
    with pytest.raises(KeyError, match="unknown YCB object"):
        se.YCBGraspEnv(objects=["no_such_object"])
    with pytest.raises(ValueError, match="empty"):
        se.YCBGraspEnv(objects=[])
    with pytest.raises(ValueError, match="render_mode"):
        se.YCBGraspEnv(objects=[BRICK], render_mode="human")
    with pytest.raises(ValueError, match="occluder_probability"):
        se.YCBGraspEnv(objects=[BRICK], occluder_probability=1.5)
    with pytest.raises(ValueError, match="depth_noise"):
        se.YCBGraspEnv(objects=[BRICK], depth_noise="kinect")
    from sim.tasks.trials import TrialConfig, with_occluders

    for probability in (-0.1, 2.0):  # benchmarks.planners --occluder-probability goes through this too
        with pytest.raises(ValueError, match="occluder_probability must be in"):
            with_occluders(TrialConfig(), probability)
    for size in ((0, 0), (-5, 10), (240,), (240.5, 320)):
        with pytest.raises(ValueError, match="camera_size"):
            se.YCBGraspEnv(objects=[BRICK], camera_size=size)
    assert se.YCBGraspEnv(objects=BRICK).objects == (BRICK,)  # one key as a str, not its characters


# ---------------------------------------------------------------------------------------------- with meshes
def test_gymnasium_env_checker_passes(ycb):
    ycb([BRICK])
    env = _make(render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # with a spec: also builds fresh envs to check rendering and close()
    assert _gym_warnings(caught) == []
    env.close()
    env.close()


def test_make_without_importing_the_module_first(ycb):
    ycb([BRICK])
    code = ("import gymnasium as gym, sys; assert 'sim.tasks.env' not in sys.modules; "
            f"env = gym.make('sim.tasks.env:{se.ENV_ID}', objects=['{BRICK}'], camera_size=(60, 80)); "
            "print(type(env.unwrapped).__name__, env.observation_space['rgb'].shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["YCBGraspEnv", "(60,", "80,", "3)"]


def test_observations_are_in_their_spaces_and_frames_agree(ycb):
    ycb([BRICK, CAN])
    env = _make((BRICK, CAN), render_mode="rgb_array")
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.render()
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.step(env.action_space.sample())
    obs, info = env.reset(seed=3)
    space = env.observation_space
    assert set(obs) == set(space.spaces) == {"rgb", "depth", "segmentation", "partial_cloud", "camera_intrinsics",
                                             "camera_pose"}
    assert obs in space
    H, W = SIZE
    n = env.unwrapped.config.n_points
    assert obs["rgb"].shape == (H, W, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (H, W) and obs["depth"].dtype == np.float32
    assert obs["segmentation"].shape == (H, W) and obs["partial_cloud"].shape == (n, 3)
    assert info["object"] in (BRICK, CAN) and info["trial_index"] >= 0 and info["occlusion_ratio"] == 0.0
    assert "complete_cloud" not in obs and info["privileged"]["complete_cloud"].shape == (n, 3)

    # the world-frame partial cloud projects, through camera_pose and camera_intrinsics, onto target pixels
    # at the depth the depth image reads
    K, T = obs["camera_intrinsics"].astype(np.float64), obs["camera_pose"].astype(np.float64)
    cam = (obs["partial_cloud"] - T[:3, 3]) @ T[:3, :3]
    uv = cam @ K.T
    cols, rows = (uv[:, 0] / uv[:, 2]).astype(int), (uv[:, 1] / uv[:, 2]).astype(int)
    assert (obs["segmentation"][rows, cols] == 2).all()
    np.testing.assert_allclose(obs["depth"][rows, cols], cam[:, 2], atol=1e-3)
    # and lies on the ground-truth surface
    complete = info["privileged"]["complete_cloud"]
    nearest = np.sqrt(((obs["partial_cloud"][:, None] - complete[None]) ** 2).sum(-1)).min(1)
    assert np.median(nearest) < 0.005

    frame = env.render()
    assert frame.shape == (H, W, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_same_seed_same_episode_and_options_replay_it(ycb):
    ycb([BRICK, CAN])
    a, b = _make((BRICK, CAN)), _make((BRICK, CAN))
    obs_a, info_a = a.reset(seed=11)
    obs_b, info_b = b.reset(seed=11)
    assert info_a["object"] == info_b["object"] and info_a["trial_index"] == info_b["trial_index"]
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
        assert obs_a[key].dtype == obs_b[key].dtype
    np.testing.assert_array_equal(info_a["privileged"]["complete_cloud"], info_b["privileged"]["complete_cloud"])
    action = se.action_from_grasp(_top_down(info_a))
    step_a, step_b = a.step(action), b.step(action)
    assert step_a[1:4] == step_b[1:4] and step_a[4] == step_b[4]

    obs_c, info_c = b.reset(seed=12)
    assert (info_c["object"], info_c["trial_index"]) != (info_a["object"], info_a["trial_index"])
    assert not np.array_equal(obs_c["partial_cloud"], obs_a["partial_cloud"])
    obs_d, info_d = b.reset(options={"object": info_a["object"], "trial_index": info_a["trial_index"]})
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_d[key])
    with pytest.raises(ValueError, match="unknown reset options"):
        b.reset(options={"trial": 1})
    a.close()
    b.close()


def test_good_grasp_lifts_the_can_and_a_grasp_beside_it_closes_on_air(ycb):
    ycb([CAN])
    env = _make((CAN,), render_mode="rgb_array")
    obs, info = env.reset(seed=1)
    before = env.render()
    good = _top_down(info)
    obs2, reward, terminated, truncated, step_info = env.step(se.action_from_grasp(good))
    assert (reward, terminated, truncated) == (1.0, True, False), step_info["detail"]
    assert step_info["success"] and step_info["failure_mode"] == "success"
    assert step_info["outcome"]["lift"] >= env.unwrapped.config.execution.success_height
    assert "wall_time" not in step_info["outcome"]
    np.testing.assert_allclose(step_info["grasp"]["position"], good.position, atol=1e-6)
    for key in obs:  # the step returns the episode's observation again, as a fresh copy
        np.testing.assert_array_equal(obs2[key], obs[key])
        assert obs2[key] is not obs[key]
    assert not np.array_equal(env.render(), before)  # the lifted can and the hand are in the frame
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.step(se.action_from_grasp(good))  # one grasp per episode

    env.reset(seed=1)
    _, reward, terminated, _, far = env.step(se.action_from_grasp(_top_down(info, offset=(0.2, 0.0, 0.0))))
    assert reward == 0.0 and terminated and not far["success"]
    assert far["failure_mode"] == "empty_close"
    assert far["outcome"]["lift"] is None  # NaN fields read None
    env.close()


def test_invalid_actions_end_the_episode_without_an_exception(ycb):
    ycb([BRICK])
    env = _make()
    for bad in (np.array([0, 0, 0.1, 0, 0, 0, 0, 0.05], np.float32),
                np.array([0, 0, 0.1, 1e-5, 0, 0, 0, 0.05], np.float32),
                np.array([np.nan, 0, 0.1, 1, 0, 0, 0, 0.05], np.float32)):
        env.reset(seed=0)
        _, reward, terminated, truncated, info = env.step(bad)
        assert (reward, terminated, truncated) == (0.0, True, False)
        assert info["failure_mode"] == se.INVALID_ACTION and not info["success"] and info["outcome"] is None
    # a malformed call raises before the episode is used up, so the same episode can still be stepped
    env.reset(seed=0)
    good = np.array([0, 0, 0.1, 1, 0, 0, 0, 0.05], np.float32)
    for wrong in (good[:7], good.reshape(2, 4), good[None], "grasp"):
        with pytest.raises(ValueError, match="an action"):
            env.step(wrong)
    _, _, terminated, _, info = env.step(good)
    assert terminated and info["failure_mode"] != se.INVALID_ACTION
    with pytest.raises(ValueError, match="trial_index must be an int"):
        env.reset(seed=0, options={"trial_index": 2.7})
    # out-of-bounds values are clipped, not rejected: a huge position and width still run a grasp
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.array([5, -5, 9, 2, 0, 0, 0, 1.0], np.float32))
    assert reward == 0.0 and info["failure_mode"] != se.INVALID_ACTION
    assert info["grasp"]["position"] == pytest.approx([se.ACTION_XY_LIMIT, -se.ACTION_XY_LIMIT,
                                                       se.ACTION_Z_RANGE[1]])
    assert info["grasp"]["width"] == pytest.approx(env.unwrapped.config.gripper.max_opening)
    env.close()


def test_occluders_hide_part_of_the_object(ycb):
    ycb([CAN])
    env = _make((CAN,), occluder_probability=1.0)
    infos = []
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        infos.append(info)
        if info["occluder"] is not None:
            assert 0.0 < info["occlusion_ratio"] < 1.0
            assert (obs["segmentation"] == 3).any()
            break
    assert any(i["occluder"] is not None for i in infos)
    env.close()


def test_the_env_and_the_benchmark_run_one_task(ycb):
    """The benchmark's runner and ``protocol="full"``'s environment hold the same task (:func:`sim.tasks.task.
    grasp_task` of the same trial settings), and an episode pinned to a trial observes what the benchmark's trial
    observes, array for array."""
    from dataclasses import replace

    from benchmarks.grasp.__main__ import GraspCommand
    from benchmarks.grasp.runner import TrialRunner
    from sim.tasks.task import SingleObjectGrasp

    ycb()  # the protocol's objects: all 21
    bench = replace(GraspCommand(model="partial", protocol="full", planner=("antipodal",)).benchmark_config(),
                    rerun=None, progress=False)
    env = gym.make(se.ENV_ID, protocol="full")
    try:
        with TrialRunner(bench) as runner:
            assert isinstance(runner.task, SingleObjectGrasp) and runner.task == env.unwrapped.task
            obs, info = env.reset(options={"object": CAN, "trial_index": 3})
            setup = runner.task.initialize_episode(runner.world(CAN), 3)
            expected = runner.task.get_observation(setup)
            assert obs.keys() == expected.keys()
            for k in obs:
                np.testing.assert_array_equal(obs[k], expected[k], err_msg=k)
            record, _ = runner.run(CAN, 3)
        assert (info["occluder"], info["upright"]) == (record["occluder"], record["upright"])
        assert info["occlusion_ratio"] == record["occlusion_ratio"]
    finally:
        env.close()


def test_an_episode_with_a_protocol_is_the_benchmarks_trial(ycb):
    """``protocol="full"``: the benchmark's trial settings and objects, and the episode pinned to a trial is the
    benchmark's trial (the same setup), judged as the benchmark judges it (``TrialWorld.execute``)."""
    from benchmarks.grasp.__main__ import GraspCommand
    from sim.tasks.trials import TrialWorld

    ycb()  # the protocol's objects: all 21
    bench = GraspCommand(protocol="full").benchmark_config()
    env = gym.make(se.ENV_ID, protocol="full")
    try:
        assert env.unwrapped.config == bench.trial and env.unwrapped.objects == bench.objects
        obs, info = env.reset(options={"object": CAN, "trial_index": 3})
        with TrialWorld(CAN, bench.trial) as world:
            setup = world.setup(3)
            np.testing.assert_array_equal(obs["partial_cloud"], setup.partial)
            np.testing.assert_array_equal(env.unwrapped.setup.state, setup.state)
            grasp = _top_down(info)
            expected = world.execute(setup, grasp).success
        _, reward, *_ = env.step(se.action_from_grasp(grasp))
        assert reward == float(expected)
    finally:
        env.close()
    with pytest.raises(ValueError, match="protocol= .* or config=, not both"):
        se.YCBGraspEnv(protocol="full", config=bench.trial)
    with pytest.raises(ValueError, match="unknown protocol 'quick'"):
        se.YCBGraspEnv(protocol="quick")

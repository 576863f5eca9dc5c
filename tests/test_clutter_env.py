"""``gymnasium.make("hgac/YCBGrasp-v0", scene="packed"|"pile")``: an episode is a clutter round of the benchmark."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.tasks.env as se
from sim.planning import make_planner
from sim.planning.grasp import Grasp
from sim.sensors.instances import LABEL_INSTANCE0
from sim.tasks.clutter import ClutterConfig, ClutterTask
from sim.tasks.clutter_env import NOT_SEEN, ClutterGraspEnv

pytestmark = pytest.mark.ycb

POOL = ("005_tomato_soup_can", "009_gelatin_box", "025_mug", "061_foam_brick", "010_potted_meat_can")
SIZE = (120, 160)


def _make(scene="packed") -> gym.Env:
    return gym.make(se.ENV_ID, scene=scene, objects=list(POOL), scene_objects=3, camera_size=SIZE)


def test_the_env_checker_passes_and_observations_are_per_object(ycb_all):
    env = _make("pile")
    assert isinstance(env.unwrapped, ClutterGraspEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert [str(w.message) for w in caught if "WARN:" in str(w.message)] == []
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert len(info["objects"]) == 3 and obs["visible"].sum() >= 1
    for i in np.nonzero(obs["visible"])[0]:  # each visible object's cloud lies on its own pixels' surface
        assert (obs["instances"] == LABEL_INSTANCE0 + i).any()
        cloud, truth = obs["clouds"][i], info["privileged"]["complete_clouds"][i]
        d = np.linalg.norm(cloud[:200, None] - truth[None], axis=2).min(axis=1)
        assert np.median(d) < 0.005
    again, info2 = env.reset(seed=3)  # the same seed, the same round
    assert info2["round"] == info["round"] and np.array_equal(again["clouds"], obs["clouds"])
    hidden = int(np.nonzero(obs["visible"] == 0)[0][0]) if (obs["visible"] == 0).any() else None
    if hidden is not None:
        _, r, term, _, step_info = env.step({"object": hidden, "grasp": np.array([0, 0, .1, 1, 0, 0, 0, .08])})
        assert r == 0.0 and step_info["failure_mode"] == NOT_SEEN
    env.close()


def test_an_episode_with_the_rounds_grasps_is_the_benchmarks_round(ycb_all):
    config = ClutterConfig(scene="packed", n_objects=3, pool=POOL, camera_height=SIZE[0], camera_width=SIZE[1])
    planner = make_planner("antipodal", gripper=config.gripper)
    with ClutterTask(config) as task:
        task.initialize_episode(1)
        record = task.run_round("partial/antipodal", lambda s: (s.partial[: s.partial_unique], None), planner)
    env = gym.make(se.ENV_ID, scene="packed", config=config)
    _, info = env.reset(options={"round": 1})
    assert info["objects"] == list(task.start.objects)
    rewards, end = [], None
    for step in record["steps"]:
        if "grasp" not in step:
            break
        g = step["grasp"]
        action = {"object": step["object_index"], "grasp": se.action_from_grasp(Grasp.from_dict(g))}
        _, reward, terminated, truncated, step_info = env.step(action)
        rewards.append(reward)
        assert step_info["failure_mode"] == step["outcome"] and step_info["lenient_success"] == step["lenient_success"]
        end = step_info.get("end")
    assert rewards == [1.0 if s["success"] else 0.0 for s in record["steps"] if "grasp" in s]
    if record["end"] in ("cleared", "failures"):
        assert end == record["end"]
    env.close()


def test_single_stays_the_default_and_bad_scenes_are_refused():
    assert type(se.YCBGraspEnv(objects="061_foam_brick")).__name__ == "YCBGraspEnv"
    with pytest.raises(ValueError, match="scene must be"):
        se.YCBGraspEnv(scene="heap")

"""The grasp task, in dm_control's sense: what an episode is, what is observed, and how success is judged, kept
apart from the physics (:class:`sim.tasks.trials.TrialWorld`: the scene, its renderer and the grasp's execution)
and from the agent (a planner, or a Gymnasium policy).

A :class:`Task` has three parts, as a dm_control suite task has:

* a **scene builder** (:meth:`Task.build_world`) and :meth:`Task.initialize_episode`: the seeded setup of episode
  ``index`` in that scene (drop, settle, camera, occluders; :class:`sim.tasks.trials.TrialSetup`);
* :meth:`Task.get_observation`: what the agent sees of an episode (RGB-D, segmentation, partial cloud, camera);
* the **verdict**: :meth:`Task.judge` executes a grasp by the grasp protocol from the episode's settled state
  (:mod:`sim.tasks.execution`), whoever planned it, and :meth:`Task.get_reward` turns it into a reward.

The benchmark (``benchmarks.grasp.runner``) and the Gymnasium environment (:mod:`sim.tasks.env`) both run their
episodes through :func:`grasp_task`, so an episode of ``gym.make("hgac/YCBGrasp-v0", protocol=P)`` pinned to a
trial is the benchmark's trial. The single-object trial (:class:`SingleObjectGrasp`) is one task; a scene of
several objects (clutter) is another subclass with its own scene builder and setup, and the same observation and
verdict.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sim.planning.base import plan_options
from sim.planning.grasp import Grasp
from sim.tasks.execution import FailureMode, GraspOutcome, StepCallback
from sim.tasks.trials import ConditionResult, TrialConfig, TrialSetup, TrialWorld

if TYPE_CHECKING:
    from sim.physics.scene import Scene

__all__ = ["DEPTH_LIMIT", "CLOUD_LIMIT", "SingleObjectGrasp", "Task", "grasp_task"]

DEPTH_LIMIT = 10.0
"""Upper bound of an observation's depth, metres (background reads the far plane, 5 m in the project's scenes)."""
CLOUD_LIMIT = 10.0
"""Bound of world coordinates of an observation's cloud points and camera position, metres (loose)."""


class Task(ABC):
    """A grasp task: a scene builder, the seeded setup of an episode, its observation and its verdict (see the
    module docstring). ``config``: the trial settings (:class:`sim.tasks.trials.TrialConfig`)."""

    config: TrialConfig

    @abstractmethod
    def build_world(self, key: str) -> TrialWorld:
        """The physics of episodes about object ``key``: its scene (with the gripper) and renderer, built once and
        reused for all of its episodes (a scene compile, ~0.1-1 s)."""

    @abstractmethod
    def initialize_episode(self, world: TrialWorld, index: int) -> TrialSetup:
        """Set up episode ``index`` in ``world`` from its own seed; raises
        :class:`sim.physics.scene.SimulationError` when no acceptable view is found."""

    def get_observation(self, setup: TrialSetup) -> dict[str, np.ndarray]:
        """What the agent observes of an episode, as fresh arrays (the env's observation space):

        ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres along the optical axis, clipped to [0,
        :data:`DEPTH_LIMIT`]; ``segmentation`` (H, W) int32; ``partial_cloud`` (n_points, 3) float32 world frame,
        metres, clipped to +-:data:`CLOUD_LIMIT`; ``camera_intrinsics`` (3, 3) float32 OpenCV K; ``camera_pose``
        (4, 4) float32 ``T_world_camera``."""
        obs = setup.view.observation
        return {
            "rgb": obs.rgb.astype(np.uint8),
            "depth": np.clip(obs.depth, 0.0, DEPTH_LIMIT).astype(np.float32),
            "segmentation": obs.segmentation.astype(np.int32),
            "partial_cloud": np.clip(setup.partial, -CLOUD_LIMIT, CLOUD_LIMIT).astype(np.float32),
            "camera_intrinsics": obs.K_depth.astype(np.float32),
            "camera_pose": obs.T_world_camera.astype(np.float32),
        }

    @abstractmethod
    def judge(self, world: TrialWorld, setup: TrialSetup, grasp: Grasp, callback: StepCallback | None = None,
              scene: Scene | None = None) -> GraspOutcome:
        """The verdict on ``grasp``: executed by the grasp protocol from the episode's settled state, on ``scene``
        (the world's, or a fork of it for grasps of one episode run side by side)."""

    def get_reward(self, outcome: GraspOutcome) -> float:
        """1.0 for a grasp the verdict calls a success, else 0.0."""
        return 1.0 if outcome.success else 0.0

    def attempt(self, world: TrialWorld, setup: TrialSetup, condition: str, cloud: np.ndarray, planner,
                callback: StepCallback | None = None, viewpoint: np.ndarray | None = None,
                scene: Scene | None = None, context=None) -> ConditionResult:
        """Plan on ``cloud`` (world frame) with ``planner`` (:meth:`TrialWorld.plan`: the condition's own
        generator) and judge its best grasp (:meth:`judge`); no grasp is ``no_grasp``.

        ``viewpoint`` (the camera position) orients normals of a single-view cloud; leave it None for a complete
        (ground-truth or completed) cloud. ``scene``: where the grasp runs (see :meth:`judge`); the model is shared:
        nothing may edit it (a setup does) while a fork steps. ``context``: a
        :class:`sim.planning.context.PlanContext` for a planner that takes one. The result carries the planner's
        rejection counts when it counts them."""
        stats: dict = {}
        grasps, plan_seconds = world.plan(setup, condition, cloud, planner, viewpoint, context=context, stats=stats)
        rejections = stats if "stats" in plan_options(planner) else None
        if not grasps:
            (world.scene if scene is None else scene).set_state(setup.state)
            outcome = GraspOutcome(success=False, failure_mode=FailureMode.NO_GRASP, detail="the planner found none")
            return ConditionResult(condition, planner.name, 0, None, outcome, plan_seconds, rejections)
        outcome = self.judge(world, setup, grasps[0], callback, scene=scene)
        return ConditionResult(condition, planner.name, len(grasps), grasps[0], outcome, plan_seconds, rejections)


@dataclass(frozen=True)
class SingleObjectGrasp(Task):
    """One YCB object dropped on the table and seen once (maybe partly hidden by an occluder, parked before the
    gripper moves), grasped once: the grasp benchmark's trial (:mod:`sim.tasks.trials`)."""

    config: TrialConfig = TrialConfig()

    def build_world(self, key: str) -> TrialWorld:
        return TrialWorld(key, self.config)

    def initialize_episode(self, world: TrialWorld, index: int) -> TrialSetup:
        return world.setup(index)

    def judge(self, world: TrialWorld, setup: TrialSetup, grasp: Grasp, callback: StepCallback | None = None,
              scene: Scene | None = None) -> GraspOutcome:
        return world.execute(setup, grasp, callback, scene=scene)


def grasp_task(config: TrialConfig) -> Task:
    """The task whose episodes ``config`` draws: what the benchmark and the Gymnasium environment both run."""
    return SingleObjectGrasp(config)

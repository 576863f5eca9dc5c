"""A Gymnasium environment for single-shot grasping of YCB objects: one observation, one grasp.

``scene="packed"`` or ``"pile"`` (``gymnasium.make(ENV_ID, scene="pile")``) makes the clutter-removal
environment of :mod:`sim.tasks.clutter_env` instead: an episode is a round of the clutter benchmark.

``import sim.tasks.env`` registers :data:`ENV_ID` (``hgac/YCBGrasp-v0``); without the import,
``gymnasium.make("sim.tasks.env:hgac/YCBGrasp-v0")`` imports it on the fly. (Gymnasium 1.x no longer
loads third-party environments from package entry points, so there is no plugin hook to rely on.)

Each episode is one trial of :mod:`sim.tasks.trials`: an object drawn from ``objects``, dropped and
settled on the table, seen from a random camera (maybe partly hidden by an occluder, which is
moved away before the gripper acts). The agent answers with one grasp; :func:`sim.tasks.execution.execute_grasp`
carries it out and the episode ends with reward 1 if the object was lifted and held through the shake,
0 otherwise. Frames and units: world frame z up, table top at z = 0, metres, quaternions (w, x, y, z).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from sim.assets import load_catalog, require_installed
from sim.physics.scene import COLLISION_GROUP, SimulationError
from sim.tasks.actions import (  # the action space is part of this module's API: re-exported
    ACTION_XY_LIMIT,
    ACTION_Z_RANGE,
    INVALID_ACTION,
    MAX_SETUP_ATTEMPTS,
    MIN_QUAT_NORM,
    MIN_WIDTH,
    action_from_grasp,
    grasp_from_action,
)
from sim.tasks.clutter_env import ClutterGraspEnv
from sim.tasks.protocols import protocol_settings
from sim.tasks.task import CLOUD_LIMIT, DEPTH_LIMIT, Task, grasp_task
from sim.tasks.trials import TrialConfig, TrialSetup, TrialWorld, with_occluders
from tooling.files import json_safe

ENV_ID = "hgac/YCBGrasp-v0"

__all__ = ["ACTION_XY_LIMIT", "ACTION_Z_RANGE", "ENV_ID", "INVALID_ACTION", "MAX_SETUP_ATTEMPTS", "MIN_QUAT_NORM",
           "MIN_WIDTH", "YCBGraspEnv", "action_from_grasp", "grasp_from_action"]

RENDER_LOOKAT = (0.0, 0.0, 0.12)
"""Look-at point of the third-person render camera (world, metres): the table centre, raised so a lifted
object stays in the frame."""
RENDER_DISTANCE, RENDER_AZIMUTH_DEG, RENDER_ELEVATION_DEG = 0.75, 135.0, -20.0


class YCBGraspEnv(gym.Env):
    """Single-shot grasping of a settled YCB object from one RGB-D view (``hgac/YCBGrasp-v0``).

    **Observation** (``spaces.Dict``; ``H, W`` = ``camera_size``; every array a fresh copy):

    * ``rgb``: (H, W, 3) uint8 colour image of the observer camera.
    * ``depth``: (H, W) float32 metres along the camera's optical axis (OpenCV z). Background reads the
      far plane (5 m); with ``depth_noise="realsense"`` lost pixels read 0. Clipped to [0, 10] m.
    * ``segmentation``: (H, W) int32 labels, same pixels as ``depth``: 0 background, 1 table, 2 target,
      3 occluder, 4 gripper (the gripper is out of view when the picture is taken, so 4 never occurs in
      practice).
    * ``partial_cloud``: (n_points, 3) float32 world frame, metres: the target's visible depth pixels
      back-projected, resampled to ``config.n_points`` (duplicates when fewer were seen; see
      ``info["partial_unique"]``).
    * ``camera_intrinsics``: (3, 3) float32 OpenCV ``K`` of ``rgb``, ``depth`` and ``segmentation``
      (pixels; pixel (row i, column j) has centre (j + 0.5, i + 0.5)).
    * ``camera_pose``: (4, 4) float32 ``T_world_camera``, the OpenCV camera frame (x right, y down, z
      forward) in the world frame, metres: ``p_world = R p_cam + t``.

    **Action** (``spaces.Box`` (8,) float32): ``[x, y, z, qw, qx, qy, qz, width]``. The tool centre point
    (midway between the pads at the grasp) in the world frame, metres, within +-:data:`ACTION_XY_LIMIT` in
    x and y and :data:`ACTION_Z_RANGE` in z; the hand's orientation as a quaternion (w, x, y, z) whose
    rotation's columns are the hand's closing axis, its y axis and its approach direction (see
    :class:`~sim.planning.grasp.Grasp`), normalised here; the opening the hand takes before approaching,
    metres in [0, ``config.gripper.max_opening``]. Positions and widths outside the bounds are clipped. A
    non-finite action or a quaternion shorter than :data:`MIN_QUAT_NORM` is invalid: reward 0, the episode
    ends, ``info["failure_mode"] == "invalid_action"``; no exception. :func:`action_from_grasp` and
    :func:`grasp_from_action` convert to and from planner output.

    **Episode**: :meth:`reset` draws the object and a trial index from the seeded ``np_random`` (or takes
    them from ``options={"object": key, "trial_index": i}``) and sets the trial up; the trial is fully
    determined by ``(config.seed, object, trial_index)``. :meth:`step` restores the settled state, executes
    the grasp and returns reward 1.0 on success else 0.0, ``terminated=True``, ``truncated=False`` and the
    episode's observation again. Calling :meth:`step` before :meth:`reset` or after the episode ended
    raises :class:`gymnasium.error.ResetNeeded`.

    **Reset info**: ``object`` (catalog key), ``class_index``, ``trial_index``, ``upright`` (dropped upright
    or in a random orientation, see ``TrialConfig.upright_probability``), ``occlusion_ratio``
    (fraction of the target's silhouette hidden by the occluder), ``occluder`` (its kind or None),
    ``partial_unique``, ``rgb_crop`` / ``rgb_crop_intrinsics`` (the object-centred crop a completion model
    sees and its K), and ``privileged``: ground truth that is **not part of the observation** (for oracles,
    evaluation and debugging only): ``complete_cloud`` ((n_points, 3) float32 surface points of the settled
    object, world frame, metres), ``T_world_object`` ((4, 4) float64 pose of the object's OBJ frame) and
    ``object_com`` ((3,) float64 centre of mass, world frame, metres).

    **Step info**: ``object``, ``trial_index``, ``success``, ``failure_mode`` (a
    :class:`~sim.tasks.execution.FailureMode` value or ``"invalid_action"``), ``detail``, ``grasp`` (the grasp
    executed, after clipping and normalisation, as ``Grasp.to_dict()``, or None) and ``outcome``
    (``GraspOutcome.to_dict()`` without the wall time, or None). NaN values read None in both, so the same
    seed and action give equal infos.

    **Rendering**: ``render_mode="rgb_array"`` makes :meth:`render` return an (H, W, 3) uint8 frame from a
    fixed third-person camera looking at the table centre (the current state: the settled object after
    reset, the end of the grasp after step; no shadows).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __new__(cls, *args, scene: str = "single", **kwargs):
        """``scene="packed"`` or ``"pile"`` makes the clutter-removal environment instead
        (:class:`sim.tasks.clutter_env.ClutterGraspEnv`, with its own arguments); ``"single"`` (the default) this
        one."""
        if scene != "single":
            return ClutterGraspEnv(scene, *args, **kwargs)
        return super().__new__(cls)

    def __init__(self, objects: Sequence[str] | None = None, config: TrialConfig | None = None,
                 occluder_probability: float | None = None, depth_noise: str | None = None,
                 render_mode: str | None = None, camera_size: tuple[int, int] | None = None,
                 protocol: str | None = None, scene: str = "single"):
        """
        Args:
            scene: ``single`` (this environment: one object, one grasp); ``packed`` or ``pile`` give the clutter
                removal environment (:mod:`sim.tasks.clutter_env`: an episode is a benchmark round).
            objects: catalog keys (or bare names/ids) of the objects episodes draw from; all 21 when None (the
                protocol's with ``protocol``).
            config: trial settings (seed of the trials, image size, cloud size, physics, gripper, execution);
                ``TrialConfig()`` when None.
            protocol: a grasp-benchmark protocol (:mod:`sim.tasks.protocols`: ``default``, ``full``, ``clean``)
                instead of ``config``: its trial settings, and its objects where ``objects`` is None. An episode
                pinned to ``options={"object": key, "trial_index": i}`` is then the benchmark's trial ``key:i``
                (the same setup, observation and verdict, seed 0 as the benchmark's default ``--seed``).
            occluder_probability: overrides ``config.view.occluder_probability`` (0 by default in
                ``TrialConfig``).
            depth_noise: overrides ``config.depth_noise`` (``"none"`` or ``"realsense"``).
            render_mode: None or ``"rgb_array"``.
            camera_size: (height, width) of the observation images in pixels; overrides the config's.
        """
        if protocol is not None:
            if config is not None:
                raise ValueError("give protocol= (a benchmark protocol's trial settings) or config=, not both")
            settings = protocol_settings(protocol)
            config = settings["trial"]
            objects = settings["objects"] if objects is None else objects
        config = TrialConfig() if config is None else config
        if isinstance(objects, str):
            objects = [objects]  # one key, not its characters
        if camera_size is not None:
            if len(camera_size) != 2 or not all(isinstance(v, (int, np.integer)) and v >= 16 for v in camera_size):
                raise ValueError(f"camera_size must be (height, width), two ints >= 16 pixels, got {camera_size!r}")
            h, w = (int(v) for v in camera_size)
            config = replace(config, camera_height=h, camera_width=w)
        if depth_noise is not None:
            config = replace(config, depth_noise=depth_noise)
        if occluder_probability is not None:
            config = with_occluders(config, float(occluder_probability))  # which checks it is in [0, 1]
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if objects is not None and len(objects) == 0:
            raise ValueError("objects is empty: pass None for all catalog objects")
        self.objects: tuple[str, ...] = tuple(e.key for e in load_catalog().resolve(None if objects is None
                                                                                    else list(objects)))
        require_installed(list(self.objects))
        self.config = config
        self.task: Task = grasp_task(config)
        """The task whose episodes this environment runs (:mod:`sim.tasks.task`), as the benchmark's."""
        self.render_mode = render_mode

        H, W, n = config.camera_height, config.camera_width, config.n_points
        f = 0.5 * H / math.tan(math.radians(config.camera_fovy_deg) / 2)
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
            "depth": spaces.Box(0.0, DEPTH_LIMIT, (H, W), np.float32),
            "segmentation": spaces.Box(0, 4, (H, W), np.int32),
            "partial_cloud": spaces.Box(-CLOUD_LIMIT, CLOUD_LIMIT, (n, 3), np.float32),
            "camera_intrinsics": spaces.Box(0.0, 2.0 * max(f, H, W), (3, 3), np.float32),
            "camera_pose": spaces.Box(-CLOUD_LIMIT, CLOUD_LIMIT, (4, 4), np.float32),
        })
        max_opening = config.gripper.max_opening
        self.action_space = spaces.Box(
            low=np.array([-ACTION_XY_LIMIT, -ACTION_XY_LIMIT, ACTION_Z_RANGE[0], -1, -1, -1, -1, 0.0], np.float32),
            high=np.array([ACTION_XY_LIMIT, ACTION_XY_LIMIT, ACTION_Z_RANGE[1], 1, 1, 1, 1, max_opening], np.float32),
            dtype=np.float32,
        )
        self._worlds: dict[str, TrialWorld] = {}
        self._render_renderers: dict[str, mujoco.Renderer] = {}
        self._world: TrialWorld | None = None
        self._setup: TrialSetup | None = None
        self._obs: dict[str, np.ndarray] | None = None
        self._done = True
        self.last_reset_seconds = float("nan")
        """Wall time of the last :meth:`reset` (seconds; kept out of ``info`` so infos stay deterministic)."""
        self.last_step_seconds = float("nan")
        """Wall time of the last :meth:`step` (seconds)."""

    # ------------------------------------------------------------------ worlds
    def world(self, key: str) -> TrialWorld:
        """The (cached) :class:`TrialWorld` of one object, built on first use (a scene compile, ~0.1-1 s)."""
        if key not in self._worlds:
            self._worlds[key] = self.task.build_world(key)
        return self._worlds[key]

    @property
    def setup(self) -> TrialSetup | None:
        """The current episode's :class:`~sim.tasks.trials.TrialSetup` (None before the first reset)."""
        return self._setup

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. ``options`` may pin ``object`` (a key of ``objects``) and ``trial_index`` (int >= 0);
        what is not pinned is drawn from ``np_random``. Raises :class:`~sim.physics.scene.SimulationError` if
        :data:`MAX_SETUP_ATTEMPTS` trials of the object have no acceptable view (or the pinned one has none)."""
        super().reset(seed=seed)
        t0 = time.perf_counter()
        options = dict(options or {})
        unknown = set(options) - {"object", "trial_index"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: object, trial_index")
        rng = self.np_random
        if options.get("object") is not None:
            key = load_catalog().get(str(options["object"])).key
            if key not in self.objects:
                raise ValueError(f"object {key} is not one of this environment's objects {self.objects}")
        else:
            key = self.objects[int(rng.integers(len(self.objects)))]
        pinned = options.get("trial_index")
        if pinned is not None and (isinstance(pinned, bool) or not isinstance(pinned, (int, np.integer))
                                   or pinned < 0):
            raise ValueError(f"trial_index must be an int >= 0, got {pinned!r}")
        world = self.world(key)
        self._done, self._world, self._setup, self._obs = True, world, None, None
        setup = None
        for attempt in range(1 if pinned is not None else MAX_SETUP_ATTEMPTS):
            index = int(pinned) if pinned is not None else int(rng.integers(2**31 - 1))
            try:
                setup = self.task.initialize_episode(world, index)
                break
            except SimulationError:
                if pinned is not None or attempt == MAX_SETUP_ATTEMPTS - 1:
                    raise
        assert setup is not None
        world.scene.set_state(setup.state)
        obs = setup.view.observation
        self._setup, self._done = setup, False
        self._obs = self.task.get_observation(setup)
        info = {
            "object": key,
            "class_index": setup.class_index,
            "trial_index": setup.index,
            "upright": bool(setup.upright),
            "occlusion_ratio": float(obs.occlusion_ratio),
            "occluder": setup.view.occluder_key,
            "partial_unique": int(setup.partial_unique),
            "rgb_crop": setup.rgb_crop.copy(),
            "rgb_crop_intrinsics": setup.K_crop.copy(),
            "privileged": {
                "complete_cloud": setup.complete.copy(),
                "T_world_object": obs.T_world_object.copy(),
                "object_com": world.scene.target_com(),
            },
        }
        self.last_reset_seconds = time.perf_counter() - t0
        return self._observation(), info

    def _observation(self) -> dict[str, np.ndarray]:
        assert self._obs is not None
        return {k: v.copy() for k, v in self._obs.items()}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Execute one grasp (see the class docstring); the episode always ends."""
        if self._done or self._setup is None or self._world is None:
            raise gym.error.ResetNeeded("call reset() before step(): each episode is a single grasp")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"an action is 8 numbers (x, y, z, qw, qx, qy, qz, width), got {action!r}") from exc
        if a.shape != (8,):  # checked before the episode is used up: a malformed call can be retried
            raise ValueError(f"an action has shape (8,) (x, y, z, qw, qx, qy, qz, width), got {a.shape}")
        t0 = time.perf_counter()
        self._done = True
        world, setup = self._world, self._setup
        info: dict[str, Any] = {"object": setup.key, "trial_index": setup.index}
        grasp = None
        if np.isfinite(a).all() and np.linalg.norm(a[3:7]) >= MIN_QUAT_NORM:
            a = a.copy()
            lo, hi = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
            a[:3] = np.clip(a[:3], lo[:3], hi[:3])
            a[7] = np.clip(a[7], max(MIN_WIDTH, lo[7]), hi[7])
            grasp = grasp_from_action(a)
        if grasp is None:
            world.scene.set_state(setup.state)
            info.update(success=False, failure_mode=INVALID_ACTION, grasp=None, outcome=None,
                        detail="non-finite action or a quaternion too short to normalise")
            reward = 0.0
        else:
            outcome = self.task.judge(world, setup, grasp)  # the trial's verdict, as the benchmark judges it
            info.update(success=bool(outcome.success), failure_mode=outcome.failure_mode.value,
                        detail=outcome.detail, grasp=json_safe(grasp.to_dict()),
                        outcome=outcome.to_dict(wall_time=False))
            reward = self.task.get_reward(outcome)
        self.last_step_seconds = time.perf_counter() - t0
        return self._observation(), reward, True, False, info

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8 frame of the fixed third-person camera with ``render_mode="rgb_array"``; None (with
        a warning) without a render mode. Raises :class:`gymnasium.error.ResetNeeded` before the first reset."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None: pass render_mode='rgb_array' to the constructor")
            return None
        if self._world is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        world = self._world
        r = self._render_renderers.get(world.key)
        if r is None:
            r = mujoco.Renderer(world.scene.model, self.config.camera_height, self.config.camera_width)
            self._render_renderers[world.key] = r
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = RENDER_LOOKAT
        cam.distance, cam.azimuth, cam.elevation = RENDER_DISTANCE, RENDER_AZIMUTH_DEG, RENDER_ELEVATION_DEG
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 1
        opt.geomgroup[COLLISION_GROUP] = 0
        opt.geomgroup[5] = 0  # the mocap marker and the TCP site
        opt.sitegroup[5] = 0
        r.update_scene(world.scene.data, camera=cam, scene_option=opt)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return r.render().copy()

    def close(self) -> None:
        """Free every renderer and scene; safe to call twice. A later reset builds the worlds again."""
        for r in self._render_renderers.values():
            r.close()
        self._render_renderers.clear()
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()
        self._world, self._setup, self._obs, self._done = None, None, None, True
        super().close()


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sim.tasks.env:YCBGraspEnv", nondeterministic=False)

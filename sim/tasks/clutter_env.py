"""The Gymnasium environment of clutter removal: ``gymnasium.make("hgac/YCBGrasp-v0", scene="packed"|"pile")``.

An episode is one round of :mod:`sim.tasks.clutter` (the benchmark's ``--scene packed|pile``): a seeded scene of
``n_objects`` objects in the 30 cm workspace; at each step the agent sees the side view with the perfect
segmenter's instance masks and every visible object's partial cloud (occluded by its neighbours), and answers with
one grasp on one object. The grasp is judged by the benchmark's grasp protocol (:meth:`ClutterTask.judge`); a held
object is removed, the scene settles, objects that left the workspace are removed. The round ends as the
benchmark's does: the workspace empty, ``max_failures`` failures in a row, no object seen (terminated), or after
``2 N + 2`` steps (truncated). Frames and units: world frame z up, table top at z = 0, metres, quaternions
(w, x, y, z). ``scene="single"`` is :class:`sim.tasks.env.YCBGraspEnv`, unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim.assets import load_catalog, require_installed
from sim.physics.clutter import SCENE_KINDS, SceneError
from sim.planning.grasp import Grasp
from sim.sensors.instances import LABEL_INSTANCE0
from sim.tasks.actions import (
    ACTION_XY_LIMIT,
    ACTION_Z_RANGE,
    INVALID_ACTION,
    MAX_SETUP_ATTEMPTS,
    MIN_QUAT_NORM,
    MIN_WIDTH,
    grasp_from_action,
)
from sim.tasks.clutter import ClutterConfig, ClutterTask
from sim.tasks.execution import FailureMode
from sim.tasks.task import CLOUD_LIMIT, DEPTH_LIMIT
from tooling.files import json_safe

NOT_SEEN = "object_not_seen"
"""``info["failure_mode"]`` of a grasp on an object that is not among this step's visible ones."""


class ClutterGraspEnv(gym.Env):
    """Clutter removal in rounds (module notes); made by ``YCBGraspEnv(scene="packed"|"pile", ...)``.

    **Observation** (``spaces.Dict``; ``H, W`` = ``camera_size``, ``N`` = ``n_objects``, ``n`` = ``n_points``):

    * ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (0: no reading, clipped to [0, 10] m): the side
      view (:data:`sim.sensors.instances.SIDE_VIEW`), the config's depth noise.
    * ``instances`` (H, W) int32: the perfect segmenter's labels, ``LABEL_INSTANCE0 + i`` (10 + i) on object
      ``i``'s pixels, 0 background, 1 table, 4 gripper: object ``i``'s mask is ``instances == 10 + i``.
    * ``clouds`` (N, n, 3) float32 world metres: object ``i``'s partial cloud (its visible depth pixels, resampled
      to ``n``), zeros where ``visible[i]`` is 0.
    * ``visible`` (N,) int8: 1 for an object present with at least ``config.min_points`` observed points (the
      ones a grasp may target).
    * ``camera_intrinsics`` (3, 3) float32 and ``camera_pose`` (4, 4) float32 ``T_world_camera`` (OpenCV frame).

    **Action** (``spaces.Dict``): ``object`` (``Discrete(N)``, the object to grasp) and ``grasp`` ((8,) float32
    ``[x, y, z, qw, qx, qy, qz, width]``, as in :class:`~sim.tasks.env.YCBGraspEnv`, clipped the same way). A
    non-finite grasp or a quaternion shorter than :data:`MIN_QUAT_NORM` (``invalid_action``) or an object not
    visible (``object_not_seen``) is not executed: reward 0, it counts as a failure, the scene stays.

    **Reward**: 1.0 when the object is lifted and held through the shake (the benchmark's verdict), else 0.0.
    **Reset**: ``options={"round": r}`` pins the round (the benchmark's round ``r`` for the same config); else it
    is drawn from ``np_random``. **Infos**: reset gives ``round``, ``objects`` (keys in body order), ``present``,
    ``privileged`` (``complete_clouds`` (N, n, 3), ``object_poses`` (N, 7): ground truth, not observation); step
    gives ``object``, ``object_index``, ``success``, ``lenient_success`` (VGN's test), ``failure_mode``,
    ``detail``, ``grasp``, ``outcome``, ``removed`` (objects removed so far) and, at the end, ``end`` (the
    benchmark's round end: ``cleared``, ``failures``, ``nothing_seen``, ``physics_unstable``, ``max_steps``).
    """

    metadata = {"render_modes": [], "render_fps": 30}

    def __init__(self, scene: str = "packed", objects: Sequence[str] | None = None,
                 config: ClutterConfig | None = None, scene_objects: int | None = None,
                 depth_noise: str | None = None, camera_size: tuple[int, int] | None = None,
                 render_mode: str | None = None, view: str | None = None):
        if scene not in SCENE_KINDS:
            raise ValueError(f"scene must be single, {' or '.join(SCENE_KINDS)}, got {scene!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode must be None with scene={scene!r} (no third-person render yet)")
        config = replace(config or ClutterConfig(), scene=scene)
        if isinstance(objects, str):
            objects = [objects]
        if objects is not None:
            if len(objects) == 0:
                raise ValueError("objects is empty: pass None for all catalog objects")
            config = replace(config, pool=tuple(e.key for e in load_catalog().resolve(list(objects))))
        if scene_objects is not None:
            config = replace(config, n_objects=int(scene_objects))
        if depth_noise is not None:
            config = replace(config, depth_noise=depth_noise)
        if view is not None:  # side or vgn (ClutterConfig.view)
            config = replace(config, view=view)
        if camera_size is not None:
            if len(camera_size) != 2 or not all(isinstance(v, (int, np.integer)) and v >= 16 for v in camera_size):
                raise ValueError(f"camera_size must be (height, width), two ints >= 16 pixels, got {camera_size!r}")
            config = replace(config, camera_height=int(camera_size[0]), camera_width=int(camera_size[1]))
        config.check()  # a pool too small, an object too large: a SceneError naming it
        require_installed(sorted(config.objects))
        self.config, self.render_mode = config, None
        N, n, H, W = config.n_objects, config.n_points, config.camera_height, config.camera_width
        f = 0.5 * H / math.tan(math.radians(config.camera_fovy_deg) / 2)
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
            "depth": spaces.Box(0.0, DEPTH_LIMIT, (H, W), np.float32),
            "instances": spaces.Box(0, LABEL_INSTANCE0 + N - 1, (H, W), np.int32),
            "clouds": spaces.Box(-CLOUD_LIMIT, CLOUD_LIMIT, (N, n, 3), np.float32),
            "visible": spaces.MultiBinary(N),
            "camera_intrinsics": spaces.Box(0.0, 2.0 * max(f, H, W), (3, 3), np.float32),
            "camera_pose": spaces.Box(-CLOUD_LIMIT, CLOUD_LIMIT, (4, 4), np.float32),
        })
        self.grasp_space = spaces.Box(
            low=np.array([-ACTION_XY_LIMIT, -ACTION_XY_LIMIT, ACTION_Z_RANGE[0], -1, -1, -1, -1, 0.0], np.float32),
            high=np.array([ACTION_XY_LIMIT, ACTION_XY_LIMIT, ACTION_Z_RANGE[1], 1, 1, 1, 1,
                           config.gripper.max_opening], np.float32), dtype=np.float32)
        self.action_space = spaces.Dict({"object": spaces.Discrete(N), "grasp": self.grasp_space})
        self.task = ClutterTask(config)
        self._done = True
        self._step = self._failures = self._removed = 0
        self._visible: dict[int, Any] = {}
        self._obs: dict[str, np.ndarray] | None = None
        self.last_reset_seconds = self.last_step_seconds = float("nan")

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start a round: ``options={"round": r}`` pins it, else it is drawn from ``np_random``. A packed scene
        that cannot be placed raises :class:`~sim.physics.clutter.SceneError` when pinned; else another round is
        drawn, up to :data:`MAX_SETUP_ATTEMPTS`."""
        super().reset(seed=seed)
        t0 = time.perf_counter()
        options = dict(options or {})
        if unknown := set(options) - {"round"}:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: round")
        pinned = options.get("round")
        if pinned is not None and (isinstance(pinned, bool) or not isinstance(pinned, (int, np.integer))
                                   or pinned < 0):
            raise ValueError(f"round must be an int >= 0, got {pinned!r}")
        self._done = True
        for attempt in range(1 if pinned is not None else MAX_SETUP_ATTEMPTS):
            r = int(pinned) if pinned is not None else int(self.np_random.integers(2**31 - 1))
            try:
                start = self.task.initialize_episode(r)
                break
            except SceneError:
                if pinned is not None or attempt == MAX_SETUP_ATTEMPTS - 1:
                    raise
        self._step = self._failures = self._removed = 0
        self._observe()
        self._done = False
        info = {"round": start.round, "objects": list(start.objects), "present": list(start.present),
                "privileged": self._privileged()}
        self.last_reset_seconds = time.perf_counter() - t0
        return self._observation(), info

    def step(self, action: dict) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Execute one grasp on one object (see the class docstring)."""
        if self._done or self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step(), and again after the round ended")
        if not isinstance(action, dict) or set(action) != {"object", "grasp"}:
            raise ValueError(f"an action is {{'object': index, 'grasp': 8 numbers}}, got {action!r}")
        a = np.asarray(action["grasp"], dtype=np.float64)
        if a.shape != (8,):
            raise ValueError(f"a grasp has shape (8,) (x, y, z, qw, qx, qy, qz, width), got {a.shape}")
        t0 = time.perf_counter()
        task, start = self.task, self.task.start
        i = int(action["object"])
        info: dict[str, Any] = {"object": start.objects[i] if 0 <= i < len(start.objects) else None,
                                "object_index": i, "step": self._step}
        grasp = self._grasp(a)
        reward, terminated, end = 0.0, False, None
        if grasp is None or i not in self._visible:
            mode = INVALID_ACTION if grasp is None else NOT_SEEN
            info.update(success=False, lenient_success=False, failure_mode=mode, grasp=None, outcome=None,
                        detail="non-finite grasp or a quaternion too short to normalise" if grasp is None else
                        f"object {i} is not visible at this step")
            self._failures += 1
        else:
            outcome, lenient = task.judge(i, grasp)
            info.update(success=bool(outcome.success), lenient_success=bool(lenient),
                        failure_mode=outcome.failure_mode.value, detail=outcome.detail,
                        grasp=json_safe(grasp.to_dict()), outcome=outcome.to_dict(wall_time=False))
            if outcome.success:
                reward, self._failures, self._removed = 1.0, 0, self._removed + 1
            else:
                self._failures += 1
            if outcome.failure_mode == FailureMode.PHYSICS_UNSTABLE:
                terminated, end = True, "physics_unstable"
            else:
                task.tidy(i if outcome.success else None)
        self._step += 1
        truncated = False
        if end is None:
            if not task.scene.present():
                terminated, end = True, "cleared"
            elif self._failures >= self.config.max_failures:
                terminated, end = True, "failures"
            else:
                self._observe()
                if not self._visible:
                    terminated, end = True, "nothing_seen"
                elif self._step >= 2 * len(start.present) + 2:
                    truncated, end = True, "max_steps"
        info["removed"] = self._removed
        if end is not None:
            info["end"] = end
            self._done = True
        self.last_step_seconds = time.perf_counter() - t0
        return self._observation(), reward, terminated, truncated, info

    def close(self) -> None:
        self.task.close()
        self._obs, self._done = None, True
        super().close()

    # ------------------------------------------------------------------ parts
    def _grasp(self, a: np.ndarray) -> Grasp | None:
        """The action's grasp, clipped to the grasp space (None for a non-finite one or a near-zero quaternion)."""
        if not np.isfinite(a).all() or np.linalg.norm(a[3:7]) < MIN_QUAT_NORM:
            return None
        a = a.copy()
        lo, hi = self.grasp_space.low.astype(np.float64), self.grasp_space.high.astype(np.float64)
        a[:3] = np.clip(a[:3], lo[:3], hi[:3])
        a[7] = np.clip(a[7], max(MIN_WIDTH, lo[7]), hi[7])
        return grasp_from_action(a)

    def _observe(self) -> None:
        """The step's view (as the benchmark's round observes it: the same seeds)."""
        task, c = self.task, self.config
        setups = task.get_observation(self._step, 1000 * task.start.round + self._step)
        self._visible = dict(setups)
        frame = task.frame
        N = c.n_objects
        clouds = np.zeros((N, c.n_points, 3), np.float32)
        visible = np.zeros(N, np.int8)
        for i, s in setups:
            clouds[i] = np.clip(s.partial, -CLOUD_LIMIT, CLOUD_LIMIT)
            visible[i] = 1
        self._obs = {"rgb": frame.rgb.astype(np.uint8),
                     "depth": np.clip(frame.depth, 0.0, DEPTH_LIMIT).astype(np.float32),
                     "instances": frame.instances.astype(np.int32), "clouds": clouds, "visible": visible,
                     "camera_intrinsics": frame.K_depth.astype(np.float32),
                     "camera_pose": frame.T_world_camera.astype(np.float32)}

    def _privileged(self) -> dict[str, np.ndarray]:
        c, scene = self.config, self.task.scene
        complete = np.zeros((c.n_objects, c.n_points, 3), np.float32)
        for i, s in self._visible.items():
            complete[i] = s.complete
        return {"complete_clouds": complete, "object_poses": scene.object_poses()}

    def _observation(self) -> dict[str, np.ndarray]:
        assert self._obs is not None
        return {k: v.copy() for k, v in self._obs.items()}

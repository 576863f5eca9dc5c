"""Clutter removal in rounds: the grasp task on a packed or piled scene of several objects.

A **round** starts from a seeded scene (:mod:`sim.physics.clutter`), saved once: every condition starts the round
from that same state. Then, step by step:

1. observe: one side view (:data:`sim.sensors.instances.SIDE_VIEW`, the depth noise of the config; or VGN's six,
   ``view="vgn"``, each object's points united over them), the instance masks of a perfect segmenter (the
   renderer's own: :mod:`sim.sensors.instances`);
2. each visible object's partial cloud, occluded by its neighbours, as a single-object
   :class:`~sim.tasks.trials.TrialSetup` (the same type the single-object trials hand to cloud sources, so every
   source works unchanged: its ``complete`` is that object's ground-truth cloud, what the oracle plans on);
3. each object's cloud from the condition's source (``cloud_of``: partial, oracle or a completion);
4. plan on every object with every *other* object's cloud of the same source as obstacles (the swept hand may hold
   none of their points, and none may lie between the pads), and take the best-scoring grasp over all objects;
5. execute it with the benchmark's grasp protocol (:func:`sim.tasks.execution.execute_grasp`: approach, close,
   lift, hold, shake) on that object; a held object is removed, then the gripper is parked, the scene settles and
   objects that left the workspace are removed.

A round ends when the workspace is empty, after ``max_failures`` failures in a row, when no grasp is found on any
object or no object is seen, or after ``2 N + 2`` steps. Metrics: grasp success rate (successes / attempts) and
declutter rate (objects removed by successful grasps / objects in the scene at the start). Each attempt also
records VGN's lenient test beside ours (:class:`LenientCheck`).

The interface follows dm_control's task (as the single-object trial of :mod:`sim.tasks.trials`):
:meth:`ClutterTask.initialize_episode` makes a round's scene, :meth:`ClutterTask.get_observation` one step's
per-object setups, :meth:`ClutterTask.judge` the verdict on one grasp, and :meth:`ClutterTask.run_round` runs the
round of one condition with them.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim.assets import load_catalog
from sim.geometry.camera import object_crop, transform_points
from sim.physics.clutter import SCENE_KINDS, ClutterScene, ClutterSceneConfig, SceneError, check_pool, generate
from sim.physics.gripper import GripperConfig
from sim.physics.scene import SimulationError
from sim.physics.settings import PhysicsConfig
from sim.planning.base import plan_options
from sim.planning.grasp import Grasp
from sim.sensors.instances import (
    SIDE_VIEW,
    VGN_VIEWS,
    VIEWS,
    ClutterObservation,
    InstanceRenderer,
    observe_clutter,
)
from sim.sensors.noise import DepthNoiseConfig
from sim.sensors.observe import object_cloud, resample_to
from sim.sensors.render import RenderConfig
from sim.sensors.views import View
from sim.tasks.execution import ExecutionConfig, FailureMode, GraspOutcome, execute_grasp
from sim.tasks.trials import TrialSetup
from tooling.files import config_from_dict

LENIENT_LIFT = 0.10
"""VGN's success test: after the hand has retreated 10 cm ..."""
LENIENT_OPENING = 0.008
"""... the fingers still touch the object and their gap is over 8 mm (0.1 of the Panda hand's 0.08 m)."""
OBJECT_DRAWS = 4
"""Object sets drawn for one round before its scene is refused (a packed set that cannot be placed is redrawn)."""


@dataclass(frozen=True, kw_only=True)
class ClutterConfig:
    """How clutter rounds are drawn and run. Metres, pixels, seconds."""

    scene: str = "packed"
    """``packed`` or ``pile`` (:mod:`sim.physics.clutter`)."""
    n_objects: int = 5
    pool: tuple[str, ...] = ()
    """Catalog keys the scene's objects are drawn from (empty: the 21 shipped objects)."""
    seed: int = 0
    n_points: int = 2048
    rgb_size: int = 224
    camera_height: int = 480
    camera_width: int = 640
    camera_fovy_deg: float = 45.0
    depth_noise: str = "realsense"
    """``realsense`` (the full protocol's noise) or ``none``."""
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    view: str = "side"
    """``side``: GIGA's one side view (:data:`sim.sensors.instances.SIDE_VIEW`); ``vgn``: VGN's six views fused
    (:data:`sim.sensors.instances.VGN_VIEWS`: each object's cloud the union of its points in them)."""
    min_points: int = 32
    """Objects with fewer distinct observed points are not planned on (too little of them is seen)."""
    max_failures: int = 2
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        if self.scene not in SCENE_KINDS:
            raise ValueError(f"scene must be {' or '.join(SCENE_KINDS)}, got {self.scene!r}")
        if self.view not in VIEWS:
            raise ValueError(f"view must be {' or '.join(VIEWS)}, got {self.view!r}")
        if self.depth_noise not in ("none", "realsense"):
            raise ValueError(f"depth_noise must be none or realsense, got {self.depth_noise!r}")
        if self.max_failures < 1:
            raise ValueError(f"max_failures must be >= 1, got {self.max_failures}")

    @property
    def objects(self) -> tuple[str, ...]:
        return tuple(self.pool) or tuple(load_catalog().shipped_keys)

    def check(self) -> None:
        """Refuse a pool that cannot make the scenes (:func:`sim.physics.clutter.check_pool`): a ``SceneError``."""
        check_pool(self.objects, self.n_objects)


def clutter_config_from_dict(data: dict) -> ClutterConfig:
    """The :class:`ClutterConfig` whose ``dataclasses.asdict`` (through JSON) is ``data`` (a run's ``run.json``)."""
    return config_from_dict(ClutterConfig, data)


@dataclass
class RoundStart:
    """A round's scene, as every condition starts it."""

    round: int
    objects: tuple[str, ...]
    """The drawn objects, in body order."""
    present: tuple[int, ...]
    """Indices of the objects in the workspace at the start (the others left it while the scene settled)."""
    state: np.ndarray
    poses: np.ndarray
    """(N, 7) OBJ-frame position and quaternion wxyz of every object at the start."""
    object_draws: int
    seconds: float


class LenientCheck:
    """VGN's success test on our trajectory: when the hand has risen ``LENIENT_LIFT`` above where it closed, do the
    fingers touch the object and is their gap over ``LENIENT_OPENING``? (VGN retreats 10 cm and tests that; it has
    no hold and no shake.) A step callback of :func:`execute_grasp`; ``result`` is False when the lift never got
    there (a failed approach or an empty close)."""

    def __init__(self, scene: ClutterScene):
        self.scene, self.z0, self.result = scene, None, False
        self.decided = False

    def __call__(self, t: float, phase: str) -> None:
        g = self.scene.gripper
        if phase == "close":
            self.z0 = float(g.hand_pose()[0][2])
        elif phase == "lift" and not self.decided and self.z0 is not None:
            if float(g.hand_pose()[0][2]) - self.z0 >= LENIENT_LIFT:
                self.decided = True
                touching = sum(g.finger_contacts(self.scene.target_body)) > 0
                self.result = bool(touching and g.opening() > LENIENT_OPENING)


CloudOf = Callable[[TrialSetup], tuple[np.ndarray, "np.ndarray | None"]]
"""A condition's cloud source: ``cloud_of(setup) -> (cloud (M, 3) world metres, viewpoint or None)``."""


class ClutterTask:
    """Clutter removal rounds (module notes). One scene (and renderer) per round, compiled by
    :meth:`initialize_episode`; ``close()`` frees the renderer."""

    def __init__(self, config: ClutterConfig = ClutterConfig()):  # noqa: B008
        config.check()
        self.config = config
        self.catalog = load_catalog()
        self.scene: ClutterScene | None = None
        self.renderer: InstanceRenderer | None = None
        self.start: RoundStart | None = None
        self.frame: ClutterObservation | None = None
        """The last frame :meth:`get_observation` observed (RGB-D and instance masks)."""

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self) -> ClutterTask:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ episode
    def draw_objects(self, round_index: int, draw: int) -> tuple[str, ...]:
        """The objects of draw ``draw`` of round ``round_index``, in pool order."""
        c = self.config
        pool = c.objects
        rng = np.random.default_rng([c.seed, round_index, draw, zlib.crc32(c.scene.encode())])
        return tuple(pool[i] for i in sorted(rng.choice(len(pool), size=c.n_objects, replace=False)))

    def initialize_episode(self, round_index: int) -> RoundStart:
        """Make round ``round_index``'s scene (seeded by the config's seed, the round and the scene kind) and save
        its state. A packed object set that cannot be placed is drawn again, up to ``OBJECT_DRAWS`` sets; then
        :class:`SceneError` names the object that found no place."""
        c = self.config
        t0 = time.perf_counter()
        error: SceneError | None = None
        for draw in range(OBJECT_DRAWS):
            keys = self.draw_objects(round_index, draw)
            self.close()
            scene = ClutterScene(ClutterSceneConfig(keys, physics=c.physics, camera_fovy_deg=c.camera_fovy_deg,
                                                    max_image_size=max(c.camera_height, c.camera_width),
                                                    gripper=c.gripper, box=c.scene == "pile"))
            rng = np.random.default_rng([c.seed, round_index, draw, zlib.crc32(c.scene.encode()), 1])
            try:
                generate(scene, c.scene, rng)
            except SceneError as exc:
                error = exc
                continue
            size = (c.camera_height, c.camera_width)
            self.scene = scene
            self.renderer = InstanceRenderer(scene, RenderConfig(rgb_size=size, depth_size=size))
            self.start = RoundStart(round_index, keys, scene.present(), scene.get_state(), scene.object_poses(),
                                    draw + 1, time.perf_counter() - t0)
            self._clouds: dict[int, np.ndarray] = {}
            return self.start
        raise SceneError(f"round {round_index}: {error} ({OBJECT_DRAWS} object sets drawn)")

    def get_observation(self, step: int, setup_index: int) -> list[tuple[int, TrialSetup]]:
        """Observe the scene as it is now and cut each visible object's :class:`TrialSetup` out of the frame:
        ``(object index, setup)`` for every present object with at least ``min_points`` distinct observed points.
        ``setup_index`` is the setups' ``index`` (what seeds a completer, with the object's class index)."""
        c, scene, start = self.config, self.scene, self.start
        assert scene is not None and start is not None
        rng = np.random.default_rng([c.seed, start.round, step, 7])
        noise = c.noise if c.depth_noise == "realsense" else None
        cameras = (SIDE_VIEW,) if c.view == "side" else VGN_VIEWS
        frames = [observe_clutter(scene, self.renderer, camera, noise, rng) for camera in cameras]
        self.frame = frames[0]  # the step's (first) whole frame, for recordings
        state = scene.get_state()
        out = []
        for i in scene.present():
            seen = [f.object_observation(scene, i) for f in frames]
            points = seen[0].partial_world if len(seen) == 1 else np.concatenate([o.partial_world for o in seen])
            if len(points) < c.min_points:
                continue
            best = int(np.argmax([o.visible_pixels for o in seen]))  # the image and camera a completer is given
            obs = seen[best]
            key = start.objects[i]
            partial = resample_to(points, c.n_points, rng).astype(np.float32)
            complete = transform_points(scene.object_transform(i), self._object_cloud(i)).astype(np.float32)
            crop, K_crop, _ = object_crop(obs.rgb, obs.target_mask, obs.K_rgb, out_size=c.rgb_size)
            view = View(obs, cameras[best], None, None, 0.0)
            out.append((i, TrialSetup(key, self.catalog.index(key), setup_index, view, partial,
                                      min(len(points), c.n_points), complete, crop, K_crop, state, 0.0, 0.0)))
        return out

    def _object_cloud(self, index: int) -> np.ndarray:
        """Object ``index``'s ground-truth cloud in its OBJ frame (:func:`sim.sensors.observe.object_cloud`), drawn
        once per round from its own seed and posed at every step: the oracle's cloud moves with the object."""
        start = self.start
        if index not in self._clouds:
            rng = np.random.default_rng([self.config.seed, start.round, index, 11])
            self._clouds[index] = object_cloud(self.scene.object_assets[index], self.config.n_points, rng)
        return self._clouds[index]

    # ------------------------------------------------------------------ a round of one condition
    def run_round(self, condition: str, cloud_of: CloudOf, planner, callback=None) -> dict:
        """Run the round from its saved start with ``cloud_of`` and ``planner``; its record (JSON-ready).

        ``callback(step, setups, clouds, object_index, grasp)`` (optional) sees every step before its grasp runs
        (for recordings); a step where no grasp was found passes ``None, None``."""
        c, scene, start = self.config, self.scene, self.start
        assert scene is not None and start is not None, "initialize_episode first"
        scene.set_state(start.state)
        steps: list[dict] = []
        failures, removed, end = 0, 0, "max_steps"
        t_round = time.perf_counter()
        for step in range(2 * len(start.present) + 2):
            if not scene.present():
                end = "cleared"
                break
            t0 = time.perf_counter()
            setups = self.get_observation(step, 1000 * start.round + step)
            t_obs = time.perf_counter() - t0
            if not setups:
                end = "nothing_seen"
                break
            t0 = time.perf_counter()
            clouds = [cloud_of(s) for _, s in setups]
            t_cloud = time.perf_counter() - t0
            t0 = time.perf_counter()
            best = self._plan(condition, start.round, step, setups, clouds, planner)
            t_plan = time.perf_counter() - t0
            if best is None:
                if callback is not None:
                    callback(step, setups, clouds, None, None)
                end = "no_grasp_found"
                steps.append({"step": step, "object": None, "outcome": FailureMode.NO_GRASP.value,
                              "seen": [s.key for _, s in setups], "seconds": {"observe": t_obs, "cloud": t_cloud,
                                                                               "plan": t_plan}})
                break
            i, grasp, n_grasps = best
            if callback is not None:
                callback(step, setups, clouds, i, grasp)
            t0 = time.perf_counter()
            outcome, lenient = self.judge(i, grasp)
            t_exec = time.perf_counter() - t0
            steps.append({"step": step, "object": start.objects[i], "object_index": i,
                          "seen": [s.key for _, s in setups], "n_grasps": n_grasps, "grasp": grasp.to_dict(),
                          "success": outcome.success, "outcome": outcome.failure_mode.value,
                          "lenient_success": lenient, "result": outcome.to_dict(wall_time=False),
                          "seconds": {"observe": t_obs, "cloud": t_cloud, "plan": t_plan, "execute": t_exec}})
            if outcome.failure_mode == FailureMode.PHYSICS_UNSTABLE:
                end = "physics_unstable"
                break
            if outcome.success:
                removed += 1
                failures = 0
            else:
                failures += 1
            try:
                self.tidy(i if outcome.success else None)
            except SimulationError as exc:
                steps[-1]["after"] = str(exc)
                end = "physics_unstable"
                break
            if failures >= c.max_failures:
                end = "failures"
                break
        attempts = sum(1 for s in steps if "success" in s)
        successes = sum(1 for s in steps if s.get("success"))
        return {"condition": condition, "steps": steps, "attempts": attempts, "successes": successes,
                "lenient_successes": sum(1 for s in steps if s.get("lenient_success")), "removed": removed,
                "objects": len(start.present), "end": end, "wall_s": time.perf_counter() - t_round}

    def _plan(self, condition: str, round_index: int, step: int, setups, clouds, planner
              ) -> tuple[int, Grasp, int] | None:
        """The best grasp over all objects, each planned with the other objects' clouds as obstacles."""
        options = plan_options(planner)
        best, total = None, 0
        for k, ((i, _setup), (cloud, viewpoint)) in enumerate(zip(setups, clouds, strict=True)):
            others = [np.asarray(cl, dtype=np.float64) for j, (cl, _) in enumerate(clouds) if j != k]
            obstacles = np.concatenate(others) if others else None
            rng = np.random.default_rng([self.config.seed, round_index, step, i, zlib.crc32(condition.encode())])
            extra = {"obstacles": obstacles} if "obstacles" in options else {}
            grasps = planner.plan(np.asarray(cloud, dtype=np.float64), rng, viewpoint=viewpoint, table_height=0.0,
                                  **extra)
            if obstacles is not None and "obstacles" not in options:  # a planner of your own: filter afterwards
                grasps = [g for g in grasps if _clear_of(planner, g, obstacles)]
            total += len(grasps)
            if grasps and (best is None or grasps[0].score > best[1].score):
                best = (i, grasps[0])
        return None if best is None else (best[0], best[1], total)

    def judge(self, index: int, grasp: Grasp) -> tuple[GraspOutcome, bool]:
        """The verdict on ``grasp`` of object ``index`` from the scene's current state: the grasp protocol's outcome
        (:func:`sim.tasks.execution.execute_grasp`) and VGN's lenient success (:class:`LenientCheck`) on the same
        trajectory. The scene is left as the grasp leaves it."""
        scene = self.scene
        scene.select(index)
        check = LenientCheck(scene)
        outcome = execute_grasp(scene, grasp, self.config.execution, check)
        return outcome, check.result

    def tidy(self, held: int | None) -> None:
        """After a grasp: remove the held object, park the gripper, settle, remove objects outside the workspace."""
        scene = self.scene
        if held is not None:
            scene.remove_object(held)
        scene.gripper.park()
        scene.forward()
        scene.settle()
        scene.remove_outside()


def _clear_of(planner, grasp: Grasp, obstacles: np.ndarray) -> bool:
    """Whether ``grasp``'s swept hand holds no obstacle point and none lies between its pads (for planners that do
    not take ``obstacles``; needs the planner's hand model, ``planner.hand``; without one the grasp is kept)."""
    hand = getattr(planner, "hand", None)
    if hand is None:
        return True
    free, between, _ = hand.check_cloud(obstacles, grasp.rotation[None], grasp.position[None],
                                        np.array([grasp.width]))
    return bool(free[0] and between[0] == 0)


def round_summary(record: dict) -> dict:
    """GSR and DR of one condition's round record (NaN GSR without attempts)."""
    a = record["attempts"]
    return {"gsr": record["successes"] / a if a else float("nan"),
            "dr": record["removed"] / record["objects"] if record["objects"] else float("nan")}

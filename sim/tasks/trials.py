"""Seeded grasp trials: one settled pose of one object, one observation, then grasps planned on
several clouds of it (partial, completed, ground truth) executed from the *same* physics state.

A trial is addressed by (object, trial index) and drawn from its own seed
``(config.seed, class index, trial index)``, so trials can be split over workers, resumed and
replayed one by one with the same outcome bit for bit (on one machine and MuJoCo build).

Occluders only hide the object from the camera: they are parked before the gripper moves, so a
failure is always about the grasp and never about an obstacle the planner was not shown.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from sim.assets import load_catalog
from sim.geometry.camera import object_crop
from sim.physics.gripper import GripperConfig
from sim.physics.scene import OccluderPlacement
from sim.planning.base import plan_options
from sim.planning.grasp import Grasp
from sim.sensors.config import ObservationConfig, build_world
from sim.sensors.observe import complete_cloud, resample_to
from sim.sensors.views import View, ViewDistribution, random_rotation, sample_view, upright_rotation, ycb_occluder_pool
from sim.tasks.execution import ExecutionConfig, GraspOutcome, StepCallback, execute_grasp
from tooling.files import config_from_dict

if TYPE_CHECKING:
    from sim.physics.scene import Scene


@dataclass(frozen=True, kw_only=True)
class TrialConfig(ObservationConfig):
    """How trials are drawn and run: what the camera sees (:class:`ObservationConfig`; by default clean views,
    no occluders, noise-free depth) and the grasp itself. Metres, degrees, seconds."""

    seed: int = 0
    upright_probability: float = 0.5
    """Chance a trial drops the object upright (its canonical OBJ z up, random yaw) rather than in a uniformly
    random orientation. Random drops mostly leave boxes lying flat, which an 8 cm gripper cannot grasp at all;
    upright drops are the poses a person sets objects down in. Each trial records which it drew."""
    view: ViewDistribution = field(default_factory=lambda: ViewDistribution(occluder_probability=0.0))
    gripper: GripperConfig = field(default_factory=GripperConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not 0.0 <= self.upright_probability <= 1.0:
            raise ValueError(f"upright_probability must be in [0, 1], got {self.upright_probability}")


@dataclass
class TrialSetup:
    """Everything a condition of one trial starts from."""

    key: str
    class_index: int
    index: int
    view: View
    partial: np.ndarray
    """(n_points, 3) float32 partial cloud, world frame (resampled: duplicates when fewer were seen)."""
    partial_unique: int
    """How many leading points of ``partial`` are distinct observations."""
    complete: np.ndarray
    """(n_points, 3) float32 ground-truth surface cloud at the settled pose, world frame."""
    rgb_crop: np.ndarray
    """(rgb_size, rgb_size, 3) uint8 object-centred crop of the RGB image."""
    K_crop: np.ndarray
    """(3, 3) intrinsics of the crop."""
    state: np.ndarray
    """MuJoCo state (``Scene.get_state``) after settling, occluders parked: every condition starts here."""
    setup_seconds: float
    render_seconds: float
    upright: bool = False
    """Whether the object was dropped upright (else in a uniformly random orientation)."""
    settle_seconds: float = 0.0
    """Wall-clock seconds of the drops' settling (part of ``setup_seconds``, as ``render_seconds`` is)."""
    occluder: OccluderPlacement | None = None
    """The occluder as the camera saw it (None without one); it is parked in ``state``."""

    @property
    def camera_position(self) -> np.ndarray:
        return self.view.observation.T_world_camera[:3, 3].copy()


@dataclass
class ConditionResult:
    condition: str
    planner: str
    n_grasps: int
    grasp: Grasp | None
    outcome: GraspOutcome
    plan_seconds: float
    rejections: dict | None = None
    """The planner's rejection counts of this call (``plan(..., stats=)``; None for a planner that does not count)."""

    def to_dict(self) -> dict:
        out = {"condition": self.condition, "planner": self.planner, "n_grasps": self.n_grasps,
               "grasp": None if self.grasp is None else self.grasp.to_dict(), "outcome": self.outcome.to_dict(),
               "plan_seconds": self.plan_seconds}
        if self.rejections is not None:
            out["rejections"] = dict(self.rejections)
        return out


def condition_rng(config: TrialConfig, class_index: int, index: int, condition: str) -> np.random.Generator:
    """The planner's generator for one condition of one trial (stable across runs and processes)."""
    return np.random.default_rng([config.seed, class_index, index, zlib.crc32(condition.encode())])


class TrialWorld:
    """One object's scene (with the gripper) and renderer, reused for all of its trials: the physics that the
    grasp task (:class:`sim.tasks.task.SingleObjectGrasp`, which the benchmark and the Gymnasium environment both
    run) sets up, observes and judges.

    * :meth:`setup`: trial ``index`` drops and settles the object, places the camera (and maybe an occluder) and
      observes (:class:`TrialSetup`: the RGB-D observation, its clouds and crop);
    * :meth:`plan`: a planner's grasps on a cloud, with the condition's own generator;
    * :meth:`execute`: a grasp executed by the protocol (``config.execution``) from the trial's settled state.

    The trial settings of the benchmark's protocols are :mod:`sim.tasks.protocols`."""

    def __init__(self, key: str, config: TrialConfig = TrialConfig()):
        self.key, self.config = key, config
        self.class_index = load_catalog().index(key)
        self.occluders = trial_occluders(config, key)
        self.scene, self.renderer = build_world(config, key, self.occluders, gripper=config.gripper)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self) -> TrialWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def setup(self, index: int) -> TrialSetup:
        """Draw trial ``index``: drop and settle the object, place the camera (and maybe an occluder), observe.

        Raises :class:`sim.physics.scene.SimulationError` when no acceptable view is found.
        """
        c = self.config
        rng = np.random.default_rng([c.seed, self.class_index, index])
        t0 = time.perf_counter()
        r0, s0 = self.renderer.seconds, self.scene.settle_seconds
        upright = bool(rng.random() < c.upright_probability)
        view = sample_view(self.scene, self.renderer, c.view, rng,
                           noise=c.depth_noise_model,
                           rotation=upright_rotation if upright else random_rotation)
        obs = view.observation
        partial = resample_to(obs.partial_world, c.n_points, rng).astype(np.float32)
        complete = complete_cloud(self.scene, c.n_points, rng)
        rgb_crop, K_crop, _ = object_crop(obs.rgb, obs.target_mask, obs.K_rgb, out_size=c.rgb_size)
        occluder = next((self.scene.occluder_placement(o) for o in self.scene.occluders if o.name == view.occluder),
                        None)
        self.scene.park_all()
        self.scene.forward()
        return TrialSetup(self.key, self.class_index, index, view, partial, min(len(obs.partial_world), c.n_points),
                          complete, rgb_crop, K_crop, self.scene.get_state(), time.perf_counter() - t0,
                          self.renderer.seconds - r0, upright, self.scene.settle_seconds - s0, occluder)

    def plan(self, setup: TrialSetup, condition: str, cloud: np.ndarray, planner,
             viewpoint: np.ndarray | None = None, context=None, stats: dict | None = None
             ) -> tuple[list[Grasp], float]:
        """The grasps ``planner`` finds on ``cloud`` with the condition's own generator, and the seconds it took.

        ``context`` and ``stats`` (:data:`sim.planning.base.PLAN_OPTIONS`) go only to a planner whose ``plan``
        takes them; a planner of your own that follows the bare protocol is called as before.
        """
        rng = condition_rng(self.config, self.class_index, setup.index, condition)
        options = plan_options(planner)
        extra = {}
        if context is not None and "context" in options:
            extra["context"] = context
        if stats is not None and "stats" in options:
            extra["stats"] = stats
        t0 = time.perf_counter()
        grasps = planner.plan(np.asarray(cloud, dtype=np.float64), rng, viewpoint=viewpoint, table_height=0.0,
                              **extra)
        return grasps, time.perf_counter() - t0

    def execute(self, setup: TrialSetup, grasp: Grasp, callback: StepCallback | None = None,
                execution: ExecutionConfig | None = None, scene: Scene | None = None) -> GraspOutcome:
        """Execute ``grasp`` from the trial's saved state (``execution``: default the trial config's) on
        ``scene`` (default this world's; or a fork of it, ``world.scene.fork()``, for grasps of one trial run side
        by side from threads: the outcome is the same)."""
        scene = self.scene if scene is None else scene
        scene.set_state(setup.state)
        return execute_grasp(scene, grasp, execution or self.config.execution, callback)


def trial_occluders(config: TrialConfig, key: str) -> tuple[str, ...]:
    """The YCB objects in ``key``'s trial scene as possible occluders (``config.n_ycb_occluders`` of them)."""
    catalog = load_catalog()
    return ycb_occluder_pool(config.seed, catalog.index(key), catalog.get(key).key, catalog.shipped_keys,
                             config.n_ycb_occluders)


def with_occluders(config: TrialConfig, probability: float) -> TrialConfig:
    """``config`` with occluders placed in front of the object with ``probability`` (in [0, 1])."""
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"occluder_probability must be in [0, 1], got {probability}")
    return replace(config, view=replace(config.view, occluder_probability=float(probability)))


def trial_config_from_dict(data: dict) -> TrialConfig:
    """The :class:`TrialConfig` whose ``dataclasses.asdict`` (through JSON) is ``data``."""
    return config_from_dict(TrialConfig, data)

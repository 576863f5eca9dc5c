"""Executing a grasp in MuJoCo and deciding, honestly, whether it held.

The protocol (every duration in simulated seconds, every distance in metres, world frame):

1. *Pre-grasp*: the hand is put at rest ``pregrasp_distance`` behind the grasp along its
   approach axis, fingers at the grasp's opening. A hand that starts in contact with anything is
   a ``collision_on_approach``.
2. *Approach* along the approach axis to the grasp pose. Pushing the object by more than
   ``approach_push_tolerance``, touching the table, or the hand lagging its target by more than
   ``tracking_tolerance`` (it is blocked) is a ``collision_on_approach``.
3. *Close* with the bounded grip force. Without contacts on both fingers: ``empty_close``.
4. *Lift* ``lift_height`` and *hold* ``hold_time``. The object's centre of mass must rise by at
   least ``success_height`` with both fingers still touching it, else ``slip_during_lift``.
5. *Disturb*: short tugs of the hand along +-x, +-y, +-z of the world and twists about the
   closing axis through the TCP (out and back, a smooth sin^2 profile), as a robot shaking an object would. The
   same lift and contact test afterwards, else ``dropped_during_shake``.

Physics is watched throughout: a non-finite state, a body moving faster than
``max_speed``, a penetration deeper than ``max_penetration`` or a MuJoCo warning ends the trial
as ``physics_unstable``; it is never counted as a success.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from enum import Enum

import mujoco
import numpy as np

from sim.planning.grasp import Grasp
from sim.scene import Scene


class FailureMode(str, Enum):
    """Outcome of one grasp trial. ``SUCCESS`` is listed so every trial has exactly one mode."""

    SUCCESS = "success"
    NO_GRASP = "no_grasp_found"
    COLLISION_ON_APPROACH = "collision_on_approach"
    EMPTY_CLOSE = "empty_close"
    SLIP_DURING_LIFT = "slip_during_lift"
    DROPPED_DURING_SHAKE = "dropped_during_shake"
    PHYSICS_UNSTABLE = "physics_unstable"


@dataclass(frozen=True)
class ExecutionConfig:
    pregrasp_distance: float = 0.10
    """Start of the approach, behind the grasp along its approach axis (the planners sweep-check the same)."""
    approach_time: float = 0.6
    close_time: float = 0.6
    lift_height: float = 0.15
    lift_time: float = 1.0
    hold_time: float = 1.0
    success_height: float = 0.12
    """The object's COM must end at least this much above where it started."""
    tug_distance: float = 0.02
    """Amplitude of each translational tug of the hand."""
    tug_time: float = 0.5
    """Duration of one tug, out and back (0.5 s, as GraspDataGen's tugs): peak acceleration 2 pi^2 d / T^2 =
    1.6 m/s^2 for the translations and 28 rad/s^2 for the twists at the defaults."""
    twist_angle_deg: float = 20.0
    """Amplitude of the twists about the closing axis."""
    shake: bool = True
    approach_push_tolerance: float = 0.01
    tracking_tolerance: float = 0.01
    max_speed: float = 10.0
    """m/s; faster than this is a physics blow-up, not a grasp."""
    max_penetration: float = 0.015
    watch_every: int = 10
    """Steps between stability checks."""

    def __post_init__(self) -> None:
        if self.success_height > self.lift_height:
            raise ValueError(f"success_height {self.success_height} m exceeds lift_height {self.lift_height} m")
        for name in ("approach_time", "close_time", "lift_time", "tug_time"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0 s")


@dataclass
class GraspOutcome:
    success: bool
    failure_mode: FailureMode
    lift: float = float("nan")
    """Rise of the object's COM at the end (metres)."""
    lift_before_shake: float = float("nan")
    approach_push: float = float("nan")
    """How far the approach moved the object (metres)."""
    finger_contacts: tuple[int, int] = (0, 0)
    """Contacts of the left/right finger with the object at the end."""
    closed_opening: float = float("nan")
    """Pad distance after closing (metres)."""
    detail: str = ""
    """Human-readable reason of a failure."""
    sim_time: float = 0.0
    steps: int = 0
    wall_time: float = 0.0
    phase_times: dict[str, float] = field(default_factory=dict)
    """Simulated time at the end of each phase (seconds)."""

    def to_dict(self, wall_time: bool = True) -> dict:
        """JSON-ready (strict JSON: an unmeasured value, NaN here, is None there). ``wall_time=False`` leaves out
        the one field that differs between identical runs."""
        d = asdict(self)
        d["failure_mode"] = self.failure_mode.value
        d["finger_contacts"] = list(self.finger_contacts)
        for k, v in d.items():
            if isinstance(v, float) and not np.isfinite(v):
                d[k] = None
        if not wall_time:
            d.pop("wall_time")
        return d


class _Unstable(Exception):
    pass


StepCallback = Callable[[float, str], None]
"""Called as ``callback(sim_time_seconds, phase)`` every ``ExecutionConfig.watch_every`` steps."""


class _Runner:
    """Steps the scene through the phases, watching stability, calling back for recordings."""

    def __init__(self, scene: Scene, config: ExecutionConfig, callback: StepCallback | None):
        self.scene, self.config, self.callback = scene, config, callback
        self.m, self.d = scene.model, scene.data
        self.steps = 0
        self.t0 = float(self.d.time)
        for i in range(int(mujoco.mjtWarning.mjNWARNING)):  # counts survive set_state: a blow-up of an
            self.d.warning[i].number = 0                     # earlier grasp must not hide this one's
        self.warnings0 = self._warning_counts()

    def _warning_counts(self) -> np.ndarray:
        return np.array([self.d.warning[i].number for i in range(int(mujoco.mjtWarning.mjNWARNING))])

    def run(self, seconds: float, phase: str, profile: Callable[[float], None] | None = None) -> None:
        n = max(1, int(round(seconds / self.m.opt.timestep)))
        every = self.config.watch_every
        for k in range(n):
            if profile is not None:
                profile((k + 1) / n)
            mujoco.mj_step(self.m, self.d)
            self.steps += 1
            if self.steps % every == 0 or k == n - 1:
                self.watch()
                if self.callback is not None:
                    self.callback(float(self.d.time), phase)

    def watch(self) -> None:
        d, c = self.d, self.config
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            raise _Unstable("non-finite state")
        new = np.nonzero(self._warning_counts() > self.warnings0)[0]
        if len(new):  # MuJoCo resets a diverged state itself and only leaves a warning behind
            names = ", ".join(mujoco.mjtWarning(int(i)).name for i in new)
            raise _Unstable(f"MuJoCo warning {names} (non-finite or huge state, or contact overflow)")
        speed = np.linalg.norm(d.cvel[:, 3:], axis=1).max() if self.m.nbody > 1 else 0.0
        if speed > c.max_speed:
            raise _Unstable(f"a body moves at {speed:.1f} m/s")
        if d.ncon and d.contact.dist[: d.ncon].min() < -c.max_penetration:
            raise _Unstable(f"penetration of {-d.contact.dist[: d.ncon].min() * 1000:.1f} mm")

    @property
    def sim_time(self) -> float:
        return float(self.d.time) - self.t0


def _tug_profiles(config: ExecutionConfig, closing_axis: np.ndarray):
    """(name, translation(3,) amplitude, rotation-vector(3,) amplitude) of each disturbance."""
    tugs = []
    for i, axis in enumerate("xyz"):
        for sign in (1.0, -1.0):
            v = np.zeros(3)
            v[i] = sign * config.tug_distance
            tugs.append((f"tug_{'+' if sign > 0 else '-'}{axis}", v, np.zeros(3)))
    angle = np.deg2rad(config.twist_angle_deg)
    for sign in (1.0, -1.0):
        tugs.append((f"twist_{'+' if sign > 0 else '-'}", np.zeros(3), sign * angle * closing_axis))
    return tugs


def _rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0, 0, 0])
    mujoco.mju_axisAngle2Quat(q, v / angle, angle)
    return q


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, a, b)
    return q


def execute_grasp(scene: Scene, grasp: Grasp, config: ExecutionConfig = ExecutionConfig(),
                  callback: StepCallback | None = None) -> GraspOutcome:
    """Run the protocol of this module on ``scene`` (which must have a gripper) from its current state.

    The scene's state is changed; restore it with :meth:`Scene.set_state` to try another grasp
    on the same pose. Deterministic: the same state and grasp give the same outcome bit for bit.
    """
    gripper = scene.gripper
    if gripper is None:
        raise ValueError("the scene has no gripper: build it with SceneConfig(gripper=GripperConfig())")
    wall0 = time.perf_counter()
    runner = _Runner(scene, config, callback)
    outcome = GraspOutcome(success=False, failure_mode=FailureMode.PHYSICS_UNSTABLE)
    try:
        _execute(scene, grasp, config, runner, outcome)
    except _Unstable as e:
        outcome.success, outcome.failure_mode, outcome.detail = False, FailureMode.PHYSICS_UNSTABLE, str(e)
    outcome.sim_time, outcome.steps = runner.sim_time, runner.steps
    outcome.wall_time = time.perf_counter() - wall0
    return outcome


def _fail(outcome: GraspOutcome, mode: FailureMode, detail: str) -> GraspOutcome:
    outcome.success, outcome.failure_mode, outcome.detail = False, mode, detail
    return outcome


def _execute(scene: Scene, grasp: Grasp, c: ExecutionConfig, runner: _Runner, outcome: GraspOutcome) -> None:
    gripper, d = scene.gripper, scene.data
    target = scene.target_body
    others = [scene.model.geom("table").id]
    table_body = int(scene.model.geom_bodyid[others[0]])
    origin = grasp.hand_origin(gripper.config.tcp_offset)
    approach = grasp.approach
    pre = origin - c.pregrasp_distance * approach
    quat = grasp.quat_wxyz()

    gripper.teleport(pre, grasp.rotation, grasp.width)
    mujoco.mj_forward(scene.model, d)
    if gripper.touches(set(range(scene.model.nbody)) - {gripper.hand_body, *gripper.finger_bodies}):
        return _fail(outcome, FailureMode.COLLISION_ON_APPROACH, "the hand starts in contact at the pre-grasp pose")
    com0 = scene.target_com()

    def approach_profile(s: float) -> None:
        gripper.move_target(pre + s * (origin - pre), quat)

    runner.run(c.approach_time, "approach", approach_profile)
    runner.run(0.05, "approach")  # let the weld catch up with the last target
    outcome.phase_times["approach"] = runner.sim_time
    outcome.approach_push = float(np.linalg.norm(scene.target_com() - com0))
    lag = float(np.linalg.norm(gripper.hand_pose()[0] - origin))
    if gripper.touches([table_body]):
        return _fail(outcome, FailureMode.COLLISION_ON_APPROACH, "the hand touches the table")
    if outcome.approach_push > c.approach_push_tolerance:
        return _fail(outcome, FailureMode.COLLISION_ON_APPROACH,
                     f"the approach pushed the object {outcome.approach_push * 1000:.0f} mm")
    if lag > c.tracking_tolerance:
        return _fail(outcome, FailureMode.COLLISION_ON_APPROACH, f"the hand is blocked {lag * 1000:.0f} mm short")

    gripper.command_opening(0.0)
    runner.run(c.close_time, "close")
    outcome.phase_times["close"] = runner.sim_time
    outcome.closed_opening = gripper.opening()
    contacts = gripper.finger_contacts(target)
    if min(contacts) == 0:
        outcome.finger_contacts = contacts
        return _fail(outcome, FailureMode.EMPTY_CLOSE, f"finger contacts after closing: {contacts}")

    z0 = float(com0[2])
    start = d.mocap_pos[gripper.mocap_id].copy()

    def lift_profile(s: float) -> None:
        gripper.move_target(start + [0.0, 0.0, c.lift_height * 0.5 * (1 - np.cos(np.pi * s))])

    runner.run(c.lift_time, "lift", lift_profile)
    runner.run(c.hold_time, "hold")
    outcome.phase_times["hold"] = runner.sim_time
    outcome.lift_before_shake = outcome.lift = float(scene.target_com()[2] - z0)
    outcome.finger_contacts = gripper.finger_contacts(target)
    if outcome.lift < c.success_height or min(outcome.finger_contacts) == 0:
        return _fail(outcome, FailureMode.SLIP_DURING_LIFT,
                     f"lifted {outcome.lift * 100:.1f} cm, finger contacts {outcome.finger_contacts}")

    if c.shake:
        top = d.mocap_pos[gripper.mocap_id].copy()
        q_top = d.mocap_quat[gripper.mocap_id].copy()
        rot_top = np.zeros(9)
        mujoco.mju_quat2Mat(rot_top, q_top)
        tcp_arm = gripper.config.tcp_offset * rot_top.reshape(3, 3)[:, 2]  # hand origin -> TCP, world
        for name, shift, rotvec in _tug_profiles(c, grasp.closing_axis):
            def tug(s: float, shift=shift, rotvec=rotvec) -> None:
                a = np.sin(np.pi * s) ** 2
                q = _rotvec_to_quat(a * rotvec)
                turned = np.zeros(3)
                mujoco.mju_rotVecQuat(turned, -tcp_arm, q)
                # twists turn about the closing axis through the TCP (between the pads), not the palm
                gripper.move_target(top + tcp_arm + turned + a * shift, _quat_mul(q, q_top))

            runner.run(c.tug_time, name, tug)
        runner.run(0.1, "shake")
        outcome.phase_times["shake"] = runner.sim_time
        outcome.lift = float(scene.target_com()[2] - z0)
        outcome.finger_contacts = gripper.finger_contacts(target)
        if outcome.lift < c.success_height or min(outcome.finger_contacts) == 0:
            return _fail(outcome, FailureMode.DROPPED_DURING_SHAKE,
                         f"after the shake: lifted {outcome.lift * 100:.1f} cm, finger contacts "
                         f"{outcome.finger_contacts}")
    outcome.success, outcome.failure_mode = True, FailureMode.SUCCESS

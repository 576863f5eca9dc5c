"""A floating parallel-jaw gripper sized like a Franka Panda hand, added to a scene's ``MjSpec``.

Hand frame (the ``hand`` body): origin at the centre of the palm's inner face; +z is the
approach direction (palm towards fingertips); +x is the closing axis (the *left* finger sits at
+x, the right one at -x); +y = z x x. The tool centre point (TCP) lies on +z at
``GripperConfig.tcp_offset``, midway between the pad centres. Metres, newtons, seconds.

The hand is a free body with gravity compensation, pulled to a kinematic mocap body
(``hand_mocap``) by a weld equality, so a controller moves it by writing a mocap pose. The two
fingers slide on prismatic joints coupled by a joint equality; one position actuator on a
tendon (the half-opening, i.e. the mean of the two slide positions) drives them, with its force
bounded so each finger presses with at most ``grip_force`` newtons.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from sim.geometry.camera import rotation_to_quat_wxyz
from sim.physics.settings import PhysicsConfig

GRIPPER_GROUP = 1
HAND_PARK_POSITION = (-20.0, 0.0, 1.0)
"""Where the hand waits while it is not in use: far outside the camera's range."""


@dataclass(frozen=True)
class GripperConfig:
    """Geometry and drive of the gripper. Lengths in metres, forces in newtons."""

    max_opening: float = 0.08
    """Largest distance between the two pad faces."""
    finger_length: float = 0.05
    """From the palm face to the fingertip, along the approach axis."""
    finger_thickness: float = 0.012
    """Finger link size along the closing axis (behind the pad)."""
    finger_width: float = 0.022
    """Finger link size along the hand's y axis."""
    pad_size: float = 0.02
    """Pads are square, ``pad_size`` along y and along the approach axis, centred on the TCP."""
    pad_thickness: float = 0.003
    palm_size: tuple[float, float, float] = (0.2, 0.06, 0.04)
    """Palm box (x along the closing axis, y, thickness along the approach axis), behind z = 0."""
    hand_mass: float = 0.6
    finger_mass: float = 0.06
    grip_force: float = 30.0
    """Largest squeezing force of each finger."""
    grip_stiffness: float = 2000.0
    """Position gain of the finger actuator, N per metre of half-opening."""
    grip_damping: float = 20.0
    finger_damping: float = 5.0
    weld_solref: tuple[float, float] = (0.005, 1.0)
    """Stiffness of the mocap weld (time constant s, damping ratio): how tightly the hand follows."""

    def __post_init__(self) -> None:
        if not 0.01 <= self.max_opening <= 0.3:
            raise ValueError(f"max_opening must be in [0.01, 0.3] m, got {self.max_opening}")
        if self.grip_force <= 0:
            raise ValueError(f"grip_force must be > 0 N, got {self.grip_force}")
        if self.pad_size > self.finger_length:
            raise ValueError("pad_size cannot exceed finger_length")

    @property
    def tcp_offset(self) -> float:
        """Distance of the TCP (pad centre) from the palm face along the approach axis."""
        return self.finger_length - self.pad_size / 2

    def collision_boxes(self, opening: float) -> np.ndarray:
        """Boxes of the hand with the fingers at ``opening``, hand frame: (3, 2, 3) array of
        (min corner, max corner) for the palm, the left finger and the right finger (pads included)."""
        h = min(opening, self.max_opening) / 2
        px, py, pz = self.palm_size
        fy = self.finger_width / 2
        t = self.finger_thickness + self.pad_thickness
        return np.array([
            [[-px / 2, -py / 2, -pz], [px / 2, py / 2, 0.0]],
            [[h, -fy, 0.0], [h + t, fy, self.finger_length]],
            [[-h - t, -fy, 0.0], [-h, fy, self.finger_length]],
        ])


def add_gripper(spec: mujoco.MjSpec, config: GripperConfig, physics: PhysicsConfig) -> None:
    """Add the hand, its mocap target, fingers, coupling, tendon and actuator to ``spec``."""
    world = spec.worldbody
    mocap = world.add_body(name="hand_mocap", mocap=True, pos=list(HAND_PARK_POSITION))
    mocap.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.005, 0, 0], contype=0, conaffinity=0, group=5,
                   rgba=[0, 1, 0, 0.3])
    hand = world.add_body(name="hand", pos=list(HAND_PARK_POSITION))
    hand.add_freejoint(name="hand_free")
    hand.gravcomp = 1.0
    grey, dark = [0.85, 0.85, 0.9, 1], [0.2, 0.2, 0.2, 1]
    px, py, pz = config.palm_size
    hand.add_geom(name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[px / 2, py / 2, pz / 2], pos=[0, 0, -pz / 2],
                  mass=config.hand_mass, rgba=grey, group=GRIPPER_GROUP, **physics.contact_kwargs())
    hand.add_site(name="tcp", pos=[0, 0, config.tcp_offset], size=[0.003, 0, 0], group=5)
    half_open = config.max_opening / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(name=f"{side}_finger")
        finger.gravcomp = 1.0
        finger.add_joint(name=f"{side}_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[sign, 0, 0],
                         range=[0, half_open], damping=config.finger_damping, armature=0.01)
        # joint position q puts the pad face at x = sign * q
        t, pt = config.finger_thickness, config.pad_thickness
        finger.add_geom(name=f"{side}_link", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[t / 2, config.finger_width / 2, config.finger_length / 2],
                        pos=[sign * (pt + t / 2), 0, config.finger_length / 2], mass=config.finger_mass * 0.8,
                        rgba=grey, group=GRIPPER_GROUP, **physics.contact_kwargs())
        finger.add_geom(name=f"{side}_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[pt / 2, config.pad_size / 2, config.pad_size / 2],
                        pos=[sign * pt / 2, 0, config.tcp_offset], mass=config.finger_mass * 0.2,
                        rgba=dark, group=GRIPPER_GROUP, **physics.pad_contact_kwargs())
    weld = np.zeros(mujoco.mjNEQDATA)
    weld[6] = 1.0   # relative orientation quaternion (wxyz) = identity
    weld[10] = 1.0  # torque scale
    spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1="hand_mocap", name2="hand", objtype=mujoco.mjtObj.mjOBJ_BODY,
                      solref=list(config.weld_solref), data=weld.tolist())
    couple = np.zeros(mujoco.mjNEQDATA)
    couple[1] = 1.0  # right = 0 + 1 * left
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="left_slide", name2="right_slide",
                      solref=[0.005, 1.0], data=couple.tolist())
    tendon = spec.add_tendon(name="grip")
    tendon.wrap_joint("left_slide", 0.5)
    tendon.wrap_joint("right_slide", 0.5)
    act = spec.add_actuator(name="grip", target="grip", trntype=mujoco.mjtTrn.mjTRN_TENDON)
    act.set_to_position(kp=config.grip_stiffness, kv=config.grip_damping)
    act.ctrlrange = [0, half_open]
    act.ctrllimited = True
    # the tendon is the mean of the slides: a tendon force F puts F / 2 on each finger
    act.forcerange = [-2 * config.grip_force, 2 * config.grip_force]
    act.forcelimited = True
    spec.add_exclude(bodyname1="hand", bodyname2="left_finger")
    spec.add_exclude(bodyname1="hand", bodyname2="right_finger")


class Gripper:
    """Run-time handle of the gripper in a compiled model: poses, finger command, contact readout."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, config: GripperConfig):
        self.model, self.data, self.config = model, data, config
        self.hand_body = model.body("hand").id
        self.mocap_id = int(model.body_mocapid[model.body("hand_mocap").id])
        self.hand_qpos = int(model.joint("hand_free").qposadr[0])
        self.hand_dof = int(model.joint("hand_free").dofadr[0])
        self.slide_qpos = (int(model.joint("left_slide").qposadr[0]), int(model.joint("right_slide").qposadr[0]))
        self.slide_dof = (int(model.joint("left_slide").dofadr[0]), int(model.joint("right_slide").dofadr[0]))
        self.actuator = model.actuator("grip").id
        self.finger_bodies = (model.body("left_finger").id, model.body("right_finger").id)
        self.geoms = tuple(int(g) for g in np.nonzero(np.isin(model.geom_bodyid, (self.hand_body,
                                                                                  *self.finger_bodies)))[0])

    def teleport(self, origin: np.ndarray, rotation: np.ndarray, opening: float | None = None) -> None:
        """Put the hand (palm-face origin, world) and its mocap target at a pose, at rest; optionally
        set the fingers to ``opening`` (distance between pads, metres) and command them to hold it."""
        q = rotation_to_quat_wxyz(np.asarray(rotation, dtype=np.float64))
        d = self.data
        d.qpos[self.hand_qpos:self.hand_qpos + 3] = origin
        d.qpos[self.hand_qpos + 3:self.hand_qpos + 7] = q
        d.qvel[self.hand_dof:self.hand_dof + 6] = 0.0
        d.mocap_pos[self.mocap_id] = origin
        d.mocap_quat[self.mocap_id] = q
        if opening is not None:
            half = float(np.clip(opening, 0.0, self.config.max_opening)) / 2
            for adr in self.slide_qpos:
                d.qpos[adr] = half
            for adr in self.slide_dof:
                d.qvel[adr] = 0.0
            d.ctrl[self.actuator] = half

    def park(self) -> None:
        """Move the hand out of the way (and out of view), fingers open."""
        self.teleport(np.array(HAND_PARK_POSITION), np.eye(3), self.config.max_opening)

    def move_target(self, origin: np.ndarray, quat_wxyz: np.ndarray | None = None) -> None:
        """Set the mocap target the hand follows (world frame)."""
        self.data.mocap_pos[self.mocap_id] = origin
        if quat_wxyz is not None:
            self.data.mocap_quat[self.mocap_id] = quat_wxyz

    def command_opening(self, opening: float) -> None:
        """Ask the fingers for a pad distance (metres); 0 closes them as far as the grip force allows."""
        self.data.ctrl[self.actuator] = float(np.clip(opening, 0.0, self.config.max_opening)) / 2

    def opening(self) -> float:
        """Current distance between the pad faces (metres)."""
        return float(self.data.qpos[self.slide_qpos[0]] + self.data.qpos[self.slide_qpos[1]])

    def hand_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position of the hand origin (3,) and its rotation (3, 3)."""
        return self.data.xpos[self.hand_body].copy(), self.data.xmat[self.hand_body].reshape(3, 3).copy()

    def finger_contacts(self, body_id: int) -> tuple[int, int]:
        """Number of active contacts between each finger (left, right) and ``body_id``."""
        m, d = self.model, self.data
        if d.ncon == 0:
            return 0, 0
        g = d.contact.geom[: d.ncon]
        b = m.geom_bodyid[g]
        counts = []
        for finger in self.finger_bodies:
            hit = ((b[:, 0] == finger) & (b[:, 1] == body_id)) | ((b[:, 1] == finger) & (b[:, 0] == body_id))
            counts.append(int(hit.sum()))
        return counts[0], counts[1]

    def touches(self, body_ids) -> bool:
        """Whether any gripper geom is in contact with any of ``body_ids``."""
        m, d = self.model, self.data
        if d.ncon == 0:
            return False
        g = d.contact.geom[: d.ncon]
        mine = np.isin(g, self.geoms)
        other = np.isin(m.geom_bodyid[g], list(body_ids))
        return bool(((mine[:, 0] & other[:, 1]) | (mine[:, 1] & other[:, 0])).any())

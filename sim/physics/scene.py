"""MuJoCo scenes built programmatically with ``mujoco.MjSpec`` from installed YCB assets.

A scene holds a table (the plane z = 0), one *target* object as a free body, optional
*occluders* and a free-standing observer camera. It is built once per target and then
re-configured at run time (object pose, camera pose, occluder placement and size), so many
observations cost one compile.

Bodies and geom groups (MuJoCo's ``geomgroup`` visibility flags):

* group 0: table; group 2: target visual mesh; group 3: collision parts (never rendered);
  group 4: occluder visuals (hidden to render the unoccluded view).
* Occluder slots: one box and one cylinder (kinematic mocap bodies standing on the table) and
  one free body per YCB occluder object. Unused occluders are parked 20 m away, beyond the
  camera's far plane.

World frame: z up, metres, table top at z = 0. Body frames of YCB objects are their OBJ frames.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.assets import ObjectAsset, load_object
from sim.geometry.camera import CameraPose, rotation_to_quat_wxyz
from sim.physics.gripper import Gripper, GripperConfig, add_gripper
from sim.physics.settings import PhysicsConfig

TABLE_GROUP, TARGET_GROUP, COLLISION_GROUP, OCCLUDER_GROUP = 0, 2, 3, 4
PARKING_DISTANCE = 20.0
PRIMITIVE_MAX_HALF_EXTENT = 0.08
PRIMITIVE_MAX_HALF_HEIGHT = 0.15
CAMERA_NAME = "observer"


class SimulationError(RuntimeError):
    """Physics became unstable (NaN state, the target below the table) or never came to rest."""


@dataclass(frozen=True)
class SceneConfig:
    target: str
    """Catalog key of the target object, e.g. ``025_mug``."""
    occluder_objects: tuple[str, ...] = ()
    """YCB objects compiled in as possible occluders (each costs one more mesh in the model)."""
    primitive_occluders: bool = True
    """Add a box and a cylinder occluder slot."""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    camera_fovy_deg: float = 45.0
    max_image_size: int = 1024
    """Offscreen framebuffer size; rendered images must not exceed it."""
    gripper: GripperConfig | None = None
    """Add the floating parallel-jaw gripper (see :mod:`sim.physics.gripper`); parked out of view until used."""


def add_object(spec: mujoco.MjSpec, asset: ObjectAsset, name: str, visual_group: int, physics: PhysicsConfig,
                rgba=(1, 1, 1, 1)) -> mujoco.MjsBody:
    """Add ``asset`` to ``spec`` as a free body ``name`` (parked 20 m away): its textured visual mesh in
    ``visual_group``, its convex collision parts in the collision group, its mass properties from the closed mesh."""
    tex = spec.add_texture(name=f"{name}_texture", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           file=str(asset.texture_path))
    mat = spec.add_material(name=f"{name}_material")
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    spec.add_mesh(name=f"{name}_visual", file=str(asset.visual_mesh_path))
    body = spec.worldbody.add_body(name=name, pos=[PARKING_DISTANCE, 0, 0.5])
    body.add_freejoint(name=f"{name}_free")
    # explicit mass properties from the closed mesh: MuJoCo's legacy mesh inertia is wrong for non-convex scans
    body.explicitinertial = True
    body.mass = asset.mass
    body.ipos = asset.com.tolist()
    I = asset.inertia
    body.fullinertia = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
    body.add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_visual",
                  material=mat.name, contype=0, conaffinity=0, group=visual_group, density=0, rgba=list(rgba))
    for i, (v, f) in enumerate(asset.hulls):
        spec.add_mesh(name=f"{name}_hull{i}", uservert=v.reshape(-1).tolist(), userface=f.reshape(-1).tolist())
        body.add_geom(name=f"{name}_collision{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_hull{i}",
                      group=COLLISION_GROUP, density=0, rgba=[0.8, 0.3, 0.3, 1], **physics.contact_kwargs())
    return body


def stage_spec(name: str, physics: PhysicsConfig, camera_fovy_deg: float, max_image_size: int) -> mujoco.MjSpec:
    """An ``MjSpec`` holding what every scene shares: physics options, the visual settings, the table (the plane
    z = 0), the lights and the observer camera; objects are added to it."""
    spec = mujoco.MjSpec()
    spec.modelname = name
    physics.apply(spec)
    spec.stat.extent = 1.0  # so znear/zfar below are metres
    spec.stat.center = [0, 0, 0.1]
    spec.visual.map.znear = 0.01
    spec.visual.map.zfar = 5.0
    spec.visual.global_.offwidth = max_image_size
    spec.visual.global_.offheight = max_image_size
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]

    checker = spec.add_texture(name="table_texture", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                               rgb1=[0.55, 0.45, 0.35], rgb2=[0.5, 0.4, 0.3], width=256, height=256)
    table_mat = spec.add_material(name="table_material", texrepeat=[8, 8])
    table_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = checker.name
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.05],
                            material=table_mat.name, group=TABLE_GROUP, **physics.contact_kwargs())
    spec.worldbody.add_light(name="key_light", pos=[0.3, -0.3, 1.2], dir=[-0.3, 0.3, -1.2],
                             diffuse=[0.7, 0.7, 0.7], castshadow=True)
    spec.worldbody.add_light(name="fill_light", pos=[-0.5, 0.5, 1.0], dir=[0.5, -0.5, -1.0],
                             diffuse=[0.3, 0.3, 0.3], castshadow=False)
    spec.worldbody.add_camera(name=CAMERA_NAME, pos=[0.6, 0, 0.4], fovy=camera_fovy_deg)
    return spec


def build_spec(config: SceneConfig, assets: dict[str, ObjectAsset] | None = None) -> mujoco.MjSpec:
    """The scene as an ``MjSpec`` (callers may add a gripper before compiling)."""
    assets = dict(assets or {})
    for key in (config.target, *config.occluder_objects):
        if key not in assets:
            assets[key] = load_object(key)
    spec = stage_spec(f"hgac_{assets[config.target].key}", config.physics, config.camera_fovy_deg,
                      config.max_image_size)
    add_object(spec, assets[config.target], "target", TARGET_GROUP, config.physics)
    for i, key in enumerate(config.occluder_objects):
        add_object(spec, assets[key], f"occluder_ycb{i}", OCCLUDER_GROUP, config.physics)
    if config.primitive_occluders:
        for kind, gtype, size in (
            ("box", mujoco.mjtGeom.mjGEOM_BOX,
             [PRIMITIVE_MAX_HALF_EXTENT, PRIMITIVE_MAX_HALF_EXTENT, PRIMITIVE_MAX_HALF_HEIGHT]),
            ("cylinder", mujoco.mjtGeom.mjGEOM_CYLINDER, [PRIMITIVE_MAX_HALF_EXTENT, PRIMITIVE_MAX_HALF_HEIGHT, 0]),
        ):
            b = spec.worldbody.add_body(name=f"occluder_{kind}", mocap=True, pos=[PARKING_DISTANCE, 2, 0])
            # compiled at the largest size: shrinking at run time keeps the collision bounds conservative
            b.add_geom(name=f"occluder_{kind}", type=gtype, size=size, group=OCCLUDER_GROUP,
                       rgba=[0.2, 0.4, 0.8, 1], **config.physics.contact_kwargs())
    if config.gripper is not None:
        add_gripper(spec, config.gripper, config.physics)
    return spec


@dataclass
class Occluder:
    """One occluder slot of a compiled scene."""

    name: str
    kind: str
    """``box``, ``cylinder`` or ``ycb``."""
    body_id: int
    geom_ids: tuple[int, ...]
    asset: ObjectAsset | None = None


@dataclass(frozen=True)
class OccluderPlacement:
    """Where an occluder stands and what it is, read off a scene: world frame, metres."""

    kind: str
    """``box``, ``cylinder`` or ``ycb``."""
    position: tuple[float, float, float]
    """The body's origin (a primitive's centre; a YCB scan's OBJ origin)."""
    rotation: tuple[tuple[float, float, float], ...]
    """3x3 rotation, body frame to world."""
    half_size: tuple[float, ...] = ()
    """A box's half extents (x, y, z); a cylinder's (radius, half height), its axis body z; empty for YCB."""
    key: str | None = None
    """A YCB occluder's catalog key."""


class Scene:
    """A compiled scene and its live state. Poses are world frame, metres, quaternions wxyz."""

    def __init__(self, config: SceneConfig, assets: dict[str, ObjectAsset] | None = None,
                 spec: mujoco.MjSpec | None = None):
        self.config = config
        self.assets = dict(assets or {})
        for key in (config.target, *config.occluder_objects):
            if key not in self.assets:
                self.assets[key] = load_object(key)
        self.spec = spec if spec is not None else build_spec(config, self.assets)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.target_asset = self.assets[config.target]
        self.target_body = m.body("target").id
        self.target_qpos = int(m.joint("target_free").qposadr[0])
        self.target_dof = int(m.joint("target_free").dofadr[0])
        self.camera_id = m.camera(CAMERA_NAME).id
        self.occluders: list[Occluder] = []
        for i, key in enumerate(config.occluder_objects):
            name = f"occluder_ycb{i}"
            bid = m.body(name).id
            self.occluders.append(Occluder(name, "ycb", bid, self._body_geoms(bid), self.assets[key]))
        if config.primitive_occluders:
            for kind in ("box", "cylinder"):
                bid = m.body(f"occluder_{kind}").id
                self.occluders.append(Occluder(f"occluder_{kind}", kind, bid, self._body_geoms(bid)))
        self._primitive_size0 = {o.name: m.geom_size[o.geom_ids[0]].copy() for o in self.occluders
                                 if o.kind != "ycb"}
        self._camera0 = (m.cam_pos[self.camera_id].copy(), m.cam_quat[self.camera_id].copy())
        self.gripper = Gripper(m, self.data, config.gripper) if config.gripper is not None else None
        self.settle_seconds = 0.0
        """Wall-clock seconds spent in :meth:`settle` so far (for timings; it changes nothing)."""
        self.reset()

    def fork(self) -> Scene:
        """Another live state of the same compiled scene, starting as a copy of this one's.

        The fork has its own ``MjData`` (and gripper handle on it) and shares everything else: the
        ``MjModel``, spec, assets and occluder slots. Edits to the model (occluder sizes, the camera)
        therefore show in both; only data (poses, velocities, controls) is the fork's own. Forks let
        several grasps run at once from threads (MuJoCo releases the GIL while it steps); stepping a
        fork from the same state gives the same result bit for bit as stepping this scene.
        """
        other = copy.copy(self)
        other.data = copy.copy(self.data)  # mj_copyData: the whole state, warm start included
        other.gripper = Gripper(other.model, other.data, self.config.gripper) if self.gripper is not None else None
        other.settle_seconds = 0.0
        return other

    def _body_geoms(self, body_id: int) -> tuple[int, ...]:
        return tuple(int(g) for g in np.nonzero(self.model.geom_bodyid == body_id)[0])

    @property
    def target_geoms(self) -> tuple[int, ...]:
        return self._body_geoms(self.target_body)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the compiled state: every object and occluder parked, nothing moving, the
        primitive occluders at their compiled size and the camera where it was compiled."""
        mujoco.mj_resetData(self.model, self.data)
        self.restore_primitive_sizes()
        self.model.cam_pos[self.camera_id], self.model.cam_quat[self.camera_id] = self._camera0
        self.park_all()
        mujoco.mj_forward(self.model, self.data)

    def park_all(self) -> None:
        """Park every occluder and the gripper."""
        for occ in self.occluders:
            self.park(occ)
        if self.gripper is not None:
            self.gripper.park()

    def park(self, occ: Occluder) -> None:
        """Move an occluder to its own parking spot, out of the camera's range."""
        slot = 1 + self.occluders.index(occ)
        pos = np.array([PARKING_DISTANCE, 2.0 * slot, 0.0])
        if occ.kind == "ycb":
            self._set_free_pose(occ.body_id, pos + [0, 0, self._rest_height(occ.asset, np.eye(3))], [1, 0, 0, 0])
        else:
            mid = self.model.body_mocapid[occ.body_id]
            self.data.mocap_pos[mid] = pos
            self.data.mocap_quat[mid] = [1, 0, 0, 0]

    @staticmethod
    def _rest_height(asset: ObjectAsset, rot: np.ndarray) -> float:
        """Height of the body origin that puts the lowest hull vertex on the table."""
        lowest = min(float((v @ rot.T)[:, 2].min()) for v, _ in asset.hulls)
        return -lowest

    def _free_joint_qpos(self, body_id: int) -> int:
        jid = self.model.body_jntadr[body_id]
        return int(self.model.jnt_qposadr[jid])

    def _set_free_pose(self, body_id: int, pos, quat_wxyz) -> None:
        adr = self._free_joint_qpos(body_id)
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = np.asarray(quat_wxyz) / np.linalg.norm(quat_wxyz)
        dof = self.model.jnt_dofadr[self.model.body_jntadr[body_id]]
        self.data.qvel[dof:dof + 6] = 0.0

    def drop_target(self, rotation: np.ndarray, xy=(0.0, 0.0), clearance: float = 0.005) -> None:
        """Place the target with ``rotation`` (3x3, OBJ -> world) just above the table at ``xy``."""
        z = self._rest_height(self.target_asset, rotation) + clearance
        self._set_free_pose(self.target_body, [xy[0], xy[1], z], rotation_to_quat_wxyz(rotation))
        mujoco.mj_forward(self.model, self.data)

    def place_ycb_occluder(self, occ: Occluder, xy, yaw: float, clearance: float = 0.003) -> None:
        """Stand a YCB occluder upright (its OBJ frame z up), ``yaw`` radians about z, with its
        centre of mass above ``xy`` (the OBJ origin of a scan is not its COM)."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        origin_xy = np.asarray(xy, dtype=np.float64) - (rot @ occ.asset.com)[:2]
        z = self._rest_height(occ.asset, rot) + clearance
        self._set_free_pose(occ.body_id, [origin_xy[0], origin_xy[1], z], rotation_to_quat_wxyz(rot))

    def place_primitive_occluder(self, occ: Occluder, xy, yaw: float, half_extent: float,
                                 half_height: float) -> None:
        """Stand a box (square footprint) or cylinder of the given half sizes on the table."""
        half_extent = min(half_extent, PRIMITIVE_MAX_HALF_EXTENT)
        half_height = min(half_height, PRIMITIVE_MAX_HALF_HEIGHT)
        g = occ.geom_ids[0]
        if occ.kind == "box":
            self.model.geom_size[g] = [half_extent, half_extent, half_height]
        else:
            self.model.geom_size[g] = [half_extent, half_height, 0.0]
        mid = self.model.body_mocapid[occ.body_id]
        self.data.mocap_pos[mid] = [xy[0], xy[1], half_height]
        self.data.mocap_quat[mid] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

    def restore_primitive_sizes(self) -> None:
        for o in self.occluders:
            if o.kind != "ycb":
                self.model.geom_size[o.geom_ids[0]] = self._primitive_size0[o.name]

    def occluder_placement(self, occ: Occluder) -> OccluderPlacement:
        """Where ``occ`` stands now (after ``forward``) and its size."""
        pos = tuple(float(v) for v in self.data.xpos[occ.body_id])
        rot = tuple(tuple(float(v) for v in row) for row in self.data.xmat[occ.body_id].reshape(3, 3))
        if occ.kind == "ycb":
            return OccluderPlacement("ycb", pos, rot, key=occ.asset.key)
        size = self.model.geom_size[occ.geom_ids[0]]
        half = (size[0], size[1], size[2]) if occ.kind == "box" else (size[0], size[1])
        return OccluderPlacement(occ.kind, pos, rot, tuple(float(v) for v in half))

    def is_parked(self, occ: Occluder) -> bool:
        """Whether an occluder is in its parking spot (read from the state, valid before mj_forward)."""
        if occ.kind == "ycb":
            x = self.data.qpos[self._free_joint_qpos(occ.body_id)]
        else:
            x = self.data.mocap_pos[self.model.body_mocapid[occ.body_id]][0]
        return bool(x > PARKING_DISTANCE / 2)

    def get_state(self) -> np.ndarray:
        """The full physics state (for :meth:`set_state`), e.g. to undo a trial placement."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    def forward(self) -> None:
        """Recompute derived quantities (poses, camera frames) after editing state by hand."""
        mujoco.mj_forward(self.model, self.data)

    def set_camera(self, pose: CameraPose) -> None:
        self.model.cam_pos[self.camera_id] = pose.position()
        self.model.cam_quat[self.camera_id] = rotation_to_quat_wxyz(pose.mujoco_rotation())
        mujoco.mj_forward(self.model, self.data)

    def settle(self, max_seconds: float = 4.0, window_seconds: float = 0.1, max_shift: float = 5e-4,
               max_turn: float = 1e-2, bodies: tuple[int, ...] | None = None) -> float:
        """Step until none of ``bodies`` (default: the target and every occluder in view) moves
        more than ``max_shift`` metres or turns more than ``max_turn`` radians over a
        ``window_seconds`` window; returns the simulated time.

        Judging rest by displacement over a window, not by instantaneous velocity, ignores the
        contact chatter of light objects. Raises :class:`SimulationError` on NaN, the target
        below the table, or no rest within ``max_seconds``.
        """
        wall0 = time.perf_counter()
        try:
            return self._settle(max_seconds, window_seconds, max_shift, max_turn, bodies)
        finally:
            self.settle_seconds += time.perf_counter() - wall0

    def _settle(self, max_seconds: float, window_seconds: float, max_shift: float, max_turn: float,
                bodies: tuple[int, ...] | None) -> float:
        m, d = self.model, self.data
        if bodies is None:
            bodies = (self.target_body, *(o.body_id for o in self.occluders
                                          if o.kind == "ycb" and not self.is_parked(o)))
        adr = np.array([self._free_joint_qpos(b) for b in bodies], dtype=int)
        window = max(1, int(round(window_seconds / m.opt.timestep)))
        n_windows = max(1, int(np.ceil(max_seconds / (window * m.opt.timestep))))

        def poses():
            return d.qpos[adr[:, None] + np.arange(7)].copy() if len(adr) else np.zeros((0, 7))

        before = poses()
        for w in range(n_windows):
            mujoco.mj_step(m, d, window)  # MuJoCo's own loop: the same steps as one call each, less Python
            after = poses()
            if not np.isfinite(after).all():
                raise SimulationError(f"physics diverged (NaN state) after {(w + 1) * window} steps")
            shift = np.linalg.norm(after[:, :3] - before[:, :3], axis=1)
            dot = np.abs(np.sum(after[:, 3:] * before[:, 3:], axis=1)).clip(0, 1)
            turn = 2 * np.arccos(dot)
            before = after
            if (shift <= max_shift).all() and (turn <= max_turn).all():
                break
        else:
            raise SimulationError(f"objects did not come to rest within {max_seconds} s")
        if self.target_com()[2] < -0.01:
            raise SimulationError("target fell through the table")
        mujoco.mj_forward(m, d)
        return (w + 1) * window * m.opt.timestep

    # ------------------------------------------------------------------ readout
    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and quaternion wxyz (4,) of the target's OBJ frame."""
        return self.data.xpos[self.target_body].copy(), self.data.xquat[self.target_body].copy()

    def target_transform(self) -> np.ndarray:
        """4x4 ``T_world_object`` (OBJ frame to world)."""
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self.target_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self.target_body]
        return T

    def target_com(self) -> np.ndarray:
        return self.data.xipos[self.target_body].copy()

    def body_transform(self, body_id: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[body_id].reshape(3, 3)
        T[:3, 3] = self.data.xpos[body_id]
        return T

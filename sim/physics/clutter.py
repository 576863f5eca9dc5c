"""Clutter scenes: several YCB objects on the table in a 30 cm square workspace, built with ``MjSpec``.

Two kinds, after VGN's simulation protocol (Breyer et al. 2020, ``ethz-asl/vgn``, ``src/vgn/simulation.py``; the
same in GIGA), at the objects' real size (YCB objects are real objects: no random rescale):

* ``packed``: each object upright (its OBJ z up, as the scans stand) with a random yaw, its centre of mass at a
  uniform xy in the central ``PACKED_XY`` square, resting on the table; a placement that touches an object placed
  before is drawn again, at most ``PLACE_ATTEMPTS`` times per object, then the scene is refused naming the object.
* ``pile``: a box of four walls (inner half side ``BOX_HALF_SIDE``) stands in the workspace; each object, in a
  uniformly random orientation, its centre of mass at a uniform xy in the central ``PILE_XY`` square, is dropped
  from ``DROP_HEIGHT`` above the table (higher if the pile below reaches it) and the scene settles after each; the
  box is then removed and the pile settles again.

In both, objects whose centre of mass lies outside the workspace once the scene is at rest are removed (parked
20 m away, as removed objects are for the rest of a round).

World frame: z up, metres, the table top at z = 0, the workspace ``[-WORKSPACE_HALF, WORKSPACE_HALF]^2`` about the
origin (VGN's workspace is ``[0, 0.3]^2``: the same square, shifted). Bodies: ``object0`` ... ``object{N-1}``
(free), the box walls ``box_wall0`` ... ``box_wall3`` (mocap, parked when not in use), the gripper when asked for.
Geom groups are those of :mod:`sim.physics.scene` (objects' visual meshes in the target group).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from sim.assets import ObjectAsset, load_object
from sim.physics.gripper import Gripper, GripperConfig, add_gripper
from sim.physics.scene import (
    CAMERA_NAME,
    PARKING_DISTANCE,
    TARGET_GROUP,
    Scene,
    SimulationError,
    add_object,
    stage_spec,
)
from sim.physics.settings import PhysicsConfig

SCENE_KINDS = ("packed", "pile")
WORKSPACE_HALF = 0.15
"""Half side of the square workspace (metres): VGN's 0.30 m."""
PACKED_XY = 0.14
"""Packed: centres of mass drawn uniformly in [-PACKED_XY, PACKED_XY]^2. VGN draws in [0.08, 0.22] of its 0.30 m
square (+-0.07) objects scaled by 0.7-0.9. At real size, of 30 seeded sets of five of the 21 YCB objects, none
packed in +-0.07 (one packing, 12 attempts per object); with up to 10 packings 10 of 30 fit in +-0.10, 23 in +-0.12,
29 in +-0.14: hgac's packed scenes are less tight than VGN's."""
PACK_RESTARTS = 10
"""Packed: when an object finds no place, the whole placement starts again (the same objects), this many times."""
PILE_XY = 0.05
"""Pile: drop positions in [-PILE_XY, PILE_XY]^2 (VGN: the middle third of the workspace)."""
DROP_HEIGHT = 0.2
"""Pile: the height above the table each object is dropped from (its centre of mass), metres."""
PLACE_ATTEMPTS = 12
"""Packed: placements drawn per object before the scene is refused (VGN's 12)."""
BOX_HALF_SIDE = 0.13
BOX_WALL_HALF_HEIGHT = 0.08
BOX_WALL_HALF_THICKNESS = 0.01
PLACE_CLEARANCE = 0.002
"""Packed: the lowest point of an object starts this far above the table."""
SETTLE_SECONDS = 6.0


class SceneError(ValueError):
    """A clutter scene that cannot be built as asked: too few objects in the pool, an object too large for the
    workspace, or an object that could not be placed in the attempts allowed. The message names what."""


@dataclass(frozen=True)
class ClutterSceneConfig:
    objects: tuple[str, ...]
    """Catalog keys of the scene's objects, in body order (``object0`` first)."""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    camera_fovy_deg: float = 45.0
    max_image_size: int = 1024
    gripper: GripperConfig | None = None
    box: bool = True
    """Compile in the pile's box walls (parked when unused)."""


def too_large(asset: ObjectAsset) -> bool:
    """Whether an object cannot stand in the workspace: the longest side of its bounding box (OBJ frame) is longer
    than the workspace's side."""
    return float((asset.bounds[1] - asset.bounds[0]).max()) > 2 * WORKSPACE_HALF


def check_pool(pool: tuple[str, ...] | list[str], n_objects: int) -> None:
    """Refuse, with :class:`SceneError`, a pool that cannot make scenes of ``n_objects``: fewer objects than that,
    a repeated key, or an object too large for the workspace (checked on every object of the pool)."""
    pool = tuple(pool)
    if n_objects < 1:
        raise SceneError(f"--scene-objects must be >= 1, got {n_objects}")
    if len(set(pool)) != len(pool):
        raise SceneError(f"the object pool repeats objects: {sorted(k for k in set(pool) if pool.count(k) > 1)}")
    if len(pool) < n_objects:
        raise SceneError(f"the object pool holds {len(pool)} objects, fewer than the {n_objects} a scene needs "
                         "(--scene-objects)")
    for key in pool:
        asset = load_object(key)
        if too_large(asset):
            side = float((asset.bounds[1] - asset.bounds[0]).max())
            raise SceneError(f"{key} is too large for the workspace: its longest side is {side * 100:.1f} cm, the "
                             f"workspace's {2 * WORKSPACE_HALF * 100:.0f} cm")


def build_clutter_spec(config: ClutterSceneConfig, assets: dict[str, ObjectAsset]) -> mujoco.MjSpec:
    """The clutter scene as an ``MjSpec``: the shared stage, one free body per object, the box walls, the gripper."""
    spec = stage_spec("hgac_clutter", config.physics, config.camera_fovy_deg, config.max_image_size)
    for i, key in enumerate(config.objects):
        add_object(spec, assets[key], f"object{i}", TARGET_GROUP, config.physics)
    if config.box:
        for i in range(4):
            b = spec.worldbody.add_body(name=f"box_wall{i}", mocap=True, pos=[PARKING_DISTANCE, -2.0 * (i + 1), 0])
            b.add_geom(name=f"box_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=[BOX_HALF_SIDE + 2 * BOX_WALL_HALF_THICKNESS, BOX_WALL_HALF_THICKNESS,
                             BOX_WALL_HALF_HEIGHT], group=4, rgba=[0.6, 0.6, 0.6, 1], **config.physics.contact_kwargs())
    if config.gripper is not None:
        add_gripper(spec, config.gripper, config.physics)
    return spec


class ClutterScene(Scene):
    """A compiled clutter scene and its live state (world frame, metres, quaternions wxyz).

    It is a :class:`~sim.physics.scene.Scene` whose *target* is the object selected with :meth:`select`: what the
    grasp protocol (:func:`sim.tasks.execution.execute_grasp`) lifts and judges. It has no occluder slots: the
    objects occlude each other.
    """

    def __init__(self, config: ClutterSceneConfig, assets: dict[str, ObjectAsset] | None = None):
        if not config.objects:
            raise SceneError("a clutter scene needs at least one object")
        self.config = config
        self.assets = dict(assets or {})
        for key in config.objects:
            if key not in self.assets:
                self.assets[key] = load_object(key)
        self.spec = build_clutter_spec(config, self.assets)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.object_bodies = tuple(int(m.body(f"object{i}").id) for i in range(len(config.objects)))
        self.object_assets = tuple(self.assets[k] for k in config.objects)
        self.wall_bodies = tuple(int(m.body(f"box_wall{i}").id) for i in range(4)) if config.box else ()
        self.camera_id = m.camera(CAMERA_NAME).id
        self.occluders = []
        self._primitive_size0 = {}
        self._camera0 = (m.cam_pos[self.camera_id].copy(), m.cam_quat[self.camera_id].copy())
        self.gripper = Gripper(m, self.data, config.gripper) if config.gripper is not None else None
        self.settle_seconds = 0.0
        self.select(0)
        self.reset()

    @property
    def n_objects(self) -> int:
        return len(self.object_bodies)

    def select(self, index: int) -> None:
        """Make object ``index`` the target (what :meth:`target_pose`, :meth:`target_com` and a grasp judge)."""
        if not 0 <= index < self.n_objects:
            raise IndexError(f"object index {index} out of range for {self.n_objects} objects")
        self.target_index = index
        self.target_body = self.object_bodies[index]
        self.target_asset = self.object_assets[index]
        self.target_qpos = self._free_joint_qpos(self.target_body)
        self.target_dof = int(self.model.jnt_dofadr[self.model.body_jntadr[self.target_body]])

    # ------------------------------------------------------------------ state
    def park_all(self) -> None:
        """Park every object, the box walls and the gripper."""
        for i in range(self.n_objects):
            self.remove_object(i)
        self.remove_box()
        if self.gripper is not None:
            self.gripper.park()

    def remove_object(self, index: int) -> None:
        """Take object ``index`` off the table: park it at its own spot, 20 m away, at rest."""
        asset = self.object_assets[index]
        pos = [PARKING_DISTANCE, 2.0 * (index + 1), self._rest_height(asset, np.eye(3)) + 0.001]
        self._set_free_pose(self.object_bodies[index], pos, [1, 0, 0, 0])

    def remove_box(self) -> None:
        for i, body in enumerate(self.wall_bodies):
            mid = self.model.body_mocapid[body]
            self.data.mocap_pos[mid] = [PARKING_DISTANCE, -2.0 * (i + 1), 0.0]
            self.data.mocap_quat[mid] = [1, 0, 0, 0]

    def place_box(self) -> None:
        """Stand the box's four walls around the workspace's centre."""
        if not self.wall_bodies:
            raise SceneError("this scene was built without the box (ClutterSceneConfig.box)")
        for i, body in enumerate(self.wall_bodies):
            angle = 0.5 * np.pi * i
            centre = (BOX_HALF_SIDE + BOX_WALL_HALF_THICKNESS) * np.array([np.cos(angle), np.sin(angle)])
            yaw = angle + 0.5 * np.pi  # the wall's long side (its x) tangent to the square
            mid = self.model.body_mocapid[body]
            self.data.mocap_pos[mid] = [centre[0], centre[1], BOX_WALL_HALF_HEIGHT]
            self.data.mocap_quat[mid] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]

    def is_present(self, index: int) -> bool:
        """Whether object ``index`` is in the scene (not parked)."""
        return bool(self.data.qpos[self._free_joint_qpos(self.object_bodies[index])] < PARKING_DISTANCE / 2)

    def present(self) -> tuple[int, ...]:
        """Indices of the objects in the scene."""
        return tuple(i for i in range(self.n_objects) if self.is_present(i))

    def object_com(self, index: int) -> np.ndarray:
        return self.data.xipos[self.object_bodies[index]].copy()

    def object_transform(self, index: int) -> np.ndarray:
        """4x4 ``T_world_object`` of object ``index`` (OBJ frame to world)."""
        return self.body_transform(self.object_bodies[index])

    def object_poses(self) -> np.ndarray:
        """(N, 7) position and quaternion wxyz of every object's OBJ frame (parked ones included)."""
        return np.stack([np.concatenate([self.data.xpos[b], self.data.xquat[b]]) for b in self.object_bodies])

    def in_workspace(self, index: int) -> bool:
        """Whether object ``index``'s centre of mass lies above the workspace and not below the table."""
        com = self.object_com(index)
        return bool(np.all(np.abs(com[:2]) <= WORKSPACE_HALF) and com[2] > -0.01)

    def remove_outside(self) -> tuple[int, ...]:
        """Remove the present objects outside the workspace; their indices."""
        gone = tuple(i for i in self.present() if not self.in_workspace(i))
        for i in gone:
            self.remove_object(i)
        if gone:
            mujoco.mj_forward(self.model, self.data)
        return gone

    def object_contacts(self, index: int) -> set[int]:
        """Indices of the objects object ``index`` touches or penetrates now (after ``forward``)."""
        d, m = self.data, self.model
        mine = self.object_bodies[index]
        index_of = {b: i for i, b in enumerate(self.object_bodies)}
        out = set()
        for k in range(d.ncon):
            c = d.contact[k]
            if c.dist > 0:
                continue
            b1, b2 = int(m.geom_bodyid[c.geom[0]]), int(m.geom_bodyid[c.geom[1]])
            if mine in (b1, b2):
                other = b2 if b1 == mine else b1
                if other in index_of:
                    out.add(index_of[other])
        return out

    def settle(self, max_seconds: float = SETTLE_SECONDS, window_seconds: float = 0.1, max_shift: float = 5e-4,
               max_turn: float = 1e-2, bodies: tuple[int, ...] | None = None) -> float:
        """:meth:`Scene.settle` over the present objects (default)."""
        if bodies is None:
            bodies = tuple(self.object_bodies[i] for i in self.present())
        return super().settle(max_seconds, window_seconds, max_shift, max_turn, bodies)

    def _settle(self, max_seconds, window_seconds, max_shift, max_turn, bodies):
        if not bodies:
            mujoco.mj_forward(self.model, self.data)
            return 0.0
        return super()._settle(max_seconds, window_seconds, max_shift, max_turn, bodies)

    def target_com(self) -> np.ndarray:
        return self.object_com(self.target_index)


def _yaw(rng: np.random.Generator) -> np.ndarray:
    yaw = float(rng.uniform(-np.pi, np.pi))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _place(scene: ClutterScene, index: int, rotation: np.ndarray, com_xy: np.ndarray, lowest: float) -> None:
    """Put object ``index`` with ``rotation`` (OBJ -> world), its COM above ``com_xy``, its lowest hull point at
    height ``lowest``."""
    asset = scene.object_assets[index]
    origin_xy = com_xy - (rotation @ asset.com)[:2]
    z = scene._rest_height(asset, rotation) + lowest
    scene._set_free_pose(scene.object_bodies[index], [origin_xy[0], origin_xy[1], z],
                         Rotation.from_matrix(rotation).as_quat(scalar_first=True))


def generate_packed(scene: ClutterScene, rng: np.random.Generator) -> None:
    """Place the scene's objects packed (module notes), then settle and remove those outside the workspace.

    Raises :class:`SceneError` naming the object that found no free placement in ``PLACE_ATTEMPTS`` in any of
    ``PACK_RESTARTS`` packings.
    """
    for _ in range(PACK_RESTARTS):
        failed = _pack_once(scene, rng)
        if failed is None:
            break
    else:
        raise SceneError(f"cannot place {scene.object_assets[failed].key} in the packed scene of "
                         f"{', '.join(scene.config.objects)}: in each of {PACK_RESTARTS} packings all "
                         f"{PLACE_ATTEMPTS} of its placements touched an object placed before (fewer or smaller "
                         "objects: --scene-objects, --objects)")
    scene.forward()
    scene.settle()
    scene.remove_outside()


def _pack_once(scene: ClutterScene, rng: np.random.Generator) -> int | None:
    """One packing: every object placed in turn, each with up to ``PLACE_ATTEMPTS`` draws; None, or the index
    of the first object that found no place."""
    scene.reset()
    for i in range(scene.n_objects):
        for _ in range(PLACE_ATTEMPTS):
            _place(scene, i, _yaw(rng), rng.uniform(-PACKED_XY, PACKED_XY, size=2), PLACE_CLEARANCE)
            scene.forward()
            if not scene.object_contacts(i):
                break
            scene.remove_object(i)
        else:
            return i
    return None


def generate_pile(scene: ClutterScene, rng: np.random.Generator) -> None:
    """Drop the scene's objects into the box (module notes), remove the box, settle, remove those outside."""
    scene.reset()
    scene.place_box()
    for i in range(scene.n_objects):
        rot = Rotation.random(random_state=rng).as_matrix()
        xy = rng.uniform(-PILE_XY, PILE_XY, size=2)
        asset = scene.object_assets[i]
        lowest = DROP_HEIGHT - scene._rest_height(asset, rot) - float((rot @ asset.com)[2])  # COM at DROP_HEIGHT
        top = max((_top(scene, j) for j in scene.present()), default=0.0)
        _place(scene, i, rot, xy, max(lowest, top + 0.01))
        scene.forward()
        scene.settle()
    scene.remove_box()
    scene.forward()
    scene.settle()
    scene.remove_outside()


def _top(scene: ClutterScene, index: int) -> float:
    """Highest world z of object ``index``'s collision hulls."""
    T = scene.object_transform(index)
    verts = np.concatenate([v for v, _ in scene.object_assets[index].hulls])
    return float((verts @ T[:3, :3].T + T[:3, 3])[:, 2].max())


def generate(scene: ClutterScene, kind: str, rng: np.random.Generator) -> None:
    """Make a ``kind`` scene (``packed`` or ``pile``) with ``rng``; the scene is left at rest."""
    if kind == "packed":
        generate_packed(scene, rng)
    elif kind == "pile":
        generate_pile(scene, rng)
    else:
        raise SceneError(f"unknown scene kind {kind!r}; choose from {', '.join(SCENE_KINDS)}")
    if not scene.present():
        raise SimulationError(f"no object of the {kind} scene of {', '.join(scene.config.objects)} stayed in the "
                              "workspace")

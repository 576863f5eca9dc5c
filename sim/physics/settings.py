"""Physics settings of every hgac scene, fixed and documented in one place.

Measured on MuJoCo 4.0 with YCB scans (see docs/assets.md): grasps only hold with an elliptic
friction cone and ``impratio`` about 10; a 2 ms implicit-fast step keeps contact with convex
CoACD parts stable. Objects, the table and the gripper's links share one contact model; the
gripper's pads have their own, grippier one (higher friction, torsional and rolling friction
through condim 6, and priority so their friction is used in pad-object contacts).

With MuJoCo's defaults instead (:meth:`PhysicsConfig.mujoco_defaults`: pyramidal cone,
impratio 1, condim 3, default solref/solimp) most grasps slip; ``tests/test_grasp_execution.py``
pins that difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco


@dataclass(frozen=True)
class PhysicsConfig:
    timestep: float = 0.002
    """Seconds per physics step."""
    integrator: int = int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)
    cone: int = int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    impratio: float = 10.0
    object_friction: tuple[float, float, float] = (1.0, 0.01, 1e-4)
    """Sliding, torsional (m), rolling (m) friction of objects and the table (rolling acts only with condim 6)."""
    object_condim: int = 4
    contact_solref: tuple[float, float] = (0.01, 1.0)
    """Contact time constant (s) and damping ratio."""
    contact_solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    pad_friction: tuple[float, float, float] = (1.5, 0.02, 1e-4)
    """Sliding, torsional (m), rolling (m) friction of the gripper pads."""
    pad_condim: int = 6
    pad_priority: int = 1
    """Contacts take the friction of the geom with the higher priority: the pad's, not the object's."""

    @classmethod
    def mujoco_defaults(cls) -> PhysicsConfig:
        """MuJoCo's own defaults for every setting above (for ablations: grasps mostly fail with them)."""
        return cls(
            integrator=int(mujoco.mjtIntegrator.mjINT_EULER), cone=int(mujoco.mjtCone.mjCONE_PYRAMIDAL), impratio=1.0,
            object_friction=(1.0, 0.005, 1e-4), object_condim=3, contact_solref=(0.02, 1.0),
            contact_solimp=(0.9, 0.95, 0.001, 0.5, 2.0), pad_friction=(1.0, 0.005, 1e-4), pad_condim=3, pad_priority=0,
        )

    def apply(self, spec: mujoco.MjSpec) -> None:
        """Write the global options into ``spec``."""
        o = spec.option
        o.timestep = self.timestep
        o.integrator = self.integrator
        o.cone = self.cone
        o.impratio = self.impratio
        o.gravity = list(self.gravity)

    def contact_kwargs(self) -> dict:
        """Geom attributes shared by objects, the table and the gripper's links."""
        return dict(
            condim=self.object_condim,
            friction=list(self.object_friction),
            solref=list(self.contact_solref),
            solimp=list(self.contact_solimp),
        )

    def pad_contact_kwargs(self) -> dict:
        """Geom attributes of the gripper pads."""
        return dict(
            condim=self.pad_condim,
            friction=list(self.pad_friction),
            priority=self.pad_priority,
            solref=list(self.contact_solref),
            solimp=list(self.contact_solimp),
        )

"""Physics settings of every hgac scene, fixed and documented in one place.

Measured on MuJoCo 4.0 with YCB scans (see docs/assets.md): grasps only hold with an elliptic
friction cone and ``impratio`` about 10; a 2 ms implicit-fast step keeps contact with convex
CoACD parts stable. Objects and the table share one contact model; the gripper (later) adds
its own pad settings on top.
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

    def apply(self, spec: mujoco.MjSpec) -> None:
        """Write the global options into ``spec``."""
        o = spec.option
        o.timestep = self.timestep
        o.integrator = self.integrator
        o.cone = self.cone
        o.impratio = self.impratio
        o.gravity = list(self.gravity)

    def contact_kwargs(self) -> dict:
        """Geom attributes shared by objects and the table."""
        return dict(
            condim=self.object_condim,
            friction=list(self.object_friction),
            solref=list(self.contact_solref),
            solimp=list(self.contact_solimp),
        )

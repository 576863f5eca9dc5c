"""The grasp a planner proposes and the executor carries out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.camera import rotation_to_quat_wxyz

_EYE = np.eye(3)
_ORTHONORMAL_TOL = 1e-5 + 1e-5 * _EYE
"""np.allclose's bound for ``r.T @ r`` against the identity: atol 1e-5 plus rtol 1e-5 times |identity|."""


@dataclass(frozen=True)
class Grasp:
    """A 6-DoF parallel-jaw grasp in the world frame (metres).

    ``rotation``'s columns are the hand axes in the world (see :mod:`sim.gripper`): x the
    closing axis, y = z x x, z the approach direction (palm towards fingertips). ``position`` is
    the tool centre point: the midpoint between the pad centres when the hand is at the grasp.
    """

    position: np.ndarray
    """(3,) TCP, world frame, metres."""
    rotation: np.ndarray
    """(3, 3) hand frame to world."""
    width: float
    """Opening (distance between the pads, metres) the hand takes before it approaches."""
    score: float = 0.0
    """Planner-specific ranking score, higher is better."""
    contact_width: float = float("nan")
    """The object's width between the pads as the planner estimated it (metres), NaN if unknown."""
    planner: str = ""
    details: dict = field(default_factory=dict)
    """Planner-specific terms of the score (JSON-ready floats)."""

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        r = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not (np.isfinite(p).all() and np.isfinite(r).all()):
            raise ValueError("grasp pose has non-finite values")
        # np.allclose(r.T @ r, I, atol=1e-5) and det(r) >= 0, without their overhead (a planner builds 20 per call)
        gram = r.T @ r - _EYE
        det = float(np.dot(r[0], np.cross(r[1], r[2])))
        if not (np.abs(gram) <= _ORTHONORMAL_TOL).all() or det < 0:
            raise ValueError("grasp rotation must be a proper rotation matrix (orthonormal, det +1)")
        if not self.width > 0:
            raise ValueError(f"grasp width must be > 0 m, got {self.width}")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "rotation", r)

    @property
    def closing_axis(self) -> np.ndarray:
        return self.rotation[:, 0]

    @property
    def approach(self) -> np.ndarray:
        return self.rotation[:, 2]

    def hand_origin(self, tcp_offset: float) -> np.ndarray:
        """World position of the hand frame's origin (palm face centre) for a TCP ``tcp_offset`` ahead of it."""
        return self.position - tcp_offset * self.approach

    def quat_wxyz(self) -> np.ndarray:
        return rotation_to_quat_wxyz(self.rotation)

    def to_dict(self) -> dict:
        return {
            "position": self.position.tolist(), "rotation": self.rotation.tolist(), "width": float(self.width),
            "score": float(self.score),
            "contact_width": float(self.contact_width) if np.isfinite(self.contact_width) else None,
            "planner": self.planner,
            "details": dict(self.details),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Grasp:
        return cls(np.array(d["position"]), np.array(d["rotation"]), float(d["width"]), float(d["score"]),
                   float(d.get("contact_width") if d.get("contact_width") is not None else float("nan")),
                   d.get("planner", ""), dict(d.get("details", {})))

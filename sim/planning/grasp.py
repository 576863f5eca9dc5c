"""The grasp a planner proposes and the executor carries out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.geometry.camera import rotation_to_quat_wxyz


def _proper_rotation(r: list[list[float]]) -> bool:
    """``np.allclose(r.T @ r, I, atol=1e-5)`` and ``det(r) >= 0`` for a finite 3 x 3 nested list, in plain
    Python (numpy's per-call overhead made this a tenth of a planner call: it builds 20 grasps)."""
    for a in range(3):
        for b in range(a, 3):
            dot = r[0][a] * r[0][b] + r[1][a] * r[1][b] + r[2][a] * r[2][b]
            if abs(dot - (a == b)) > (2e-5 if a == b else 1e-5):  # atol 1e-5 + rtol 1e-5 * |I|
                return False
    det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
           + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
    return det >= 0


@dataclass(frozen=True)
class Grasp:
    """A 6-DoF parallel-jaw grasp in the world frame (metres).

    ``rotation``'s columns are the hand axes in the world (see :mod:`sim.physics.gripper`): x the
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
        if not _proper_rotation(r.tolist()):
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

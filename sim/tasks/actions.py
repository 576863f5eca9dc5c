"""The grasp action of the Gymnasium environments (:mod:`sim.tasks.env`, :mod:`sim.tasks.clutter_env`): an (8,)
vector ``[x, y, z, qw, qx, qy, qz, width]``, the TCP in the world frame (metres, z up, table top at z = 0), the hand's
orientation as a unit quaternion, the opening in metres; its bounds and its conversion from and to a
:class:`~sim.planning.grasp.Grasp`."""

from __future__ import annotations

import mujoco
import numpy as np

from sim.planning.grasp import Grasp

ACTION_XY_LIMIT = 0.3
"""The TCP's x and y are bounded to [-0.3, 0.3] m around the table centre (targets land within 3 cm of it)."""
ACTION_Z_RANGE = (0.0, 0.5)
"""Bounds of the TCP's height above the table top, metres."""
MIN_QUAT_NORM = 1e-3
"""Quaternions shorter than this have no direction worth normalising: the action is invalid."""
MIN_WIDTH = 1e-4
"""Openings below this (metres) are raised to it: a :class:`Grasp` needs a positive width."""
MAX_SETUP_ATTEMPTS = 5
"""Trial indices drawn per reset before giving up on an object that has no acceptable view."""
INVALID_ACTION = "invalid_action"
"""``info["failure_mode"]`` of an action that is no grasp (non-finite, or a quaternion near zero)."""


def action_from_grasp(grasp: Grasp) -> np.ndarray:
    """The (8,) float32 action ``[x, y, z, qw, qx, qy, qz, width]`` of a grasp (TCP in the world frame, metres;
    hand orientation as a unit quaternion with ``qw >= 0``; opening in metres). Not clipped to the action
    space: :meth:`YCBGraspEnv.step` clips the position and the width."""
    q = grasp.quat_wxyz()
    if q[0] < 0:
        q = -q
    return np.concatenate([grasp.position, q, [grasp.width]]).astype(np.float32)


def grasp_from_action(action: np.ndarray) -> Grasp:
    """The :class:`Grasp` of an (8,) action (see :func:`action_from_grasp`); the quaternion is normalised.

    Raises ``ValueError`` for a non-finite action, a quaternion shorter than :data:`MIN_QUAT_NORM` or a
    width <= 0 m. No clipping happens here.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (8,):
        raise ValueError(f"a grasp action has shape (8,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("the action has non-finite values")
    q = a[3:7]
    norm = float(np.linalg.norm(q))
    if norm < MIN_QUAT_NORM:
        raise ValueError(f"the orientation quaternion has norm {norm:.2e} < {MIN_QUAT_NORM}: no orientation")
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, q / norm)
    return Grasp(a[:3].copy(), rot.reshape(3, 3), float(a[7]), planner="action")

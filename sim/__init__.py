"""MuJoCo simulation of single-view YCB observations and parallel-jaw grasping.

Rooms, each importing only the ones listed before it (``docs/architecture.md``):

* :mod:`sim.geometry` -- pinhole cameras, frames and triangle meshes on numpy arrays;
* :mod:`sim.assets` -- the YCB objects: import, validation, convex decomposition, the cache;
* :mod:`sim.physics` -- the MuJoCo world (scene with table, object, occluders, camera) and the gripper;
* :mod:`sim.sensors` -- rendering, depth noise, one RGB-D observation and its clouds, view sampling;
* :mod:`sim.planning` -- grasp planners on point clouds (the agent);
* :mod:`sim.tasks` -- trials, grasp execution and its success checks, feasibility, the Gymnasium env.

Commands at the top level: ``python -m sim.generate`` (a YCB-Complete-style dataset), ``python -m
sim.visualize`` (figures of samples and completions), ``python -m sim.ceiling`` (the resampling ceiling of the
completion metrics) and ``python -m sim.assets``. ``sim`` calls ``hgac``, never the other way round.

Importing ``sim`` selects MuJoCo's EGL backend for headless offscreen rendering unless
``MUJOCO_GL`` is already set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

"""MuJoCo simulation of single-view YCB observations (and, later, grasping).

Importing ``sim`` selects MuJoCo's EGL backend for headless offscreen rendering unless
``MUJOCO_GL`` is already set.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

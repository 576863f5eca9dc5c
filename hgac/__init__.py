"""hgac: HGACNet cross-modal point cloud completion (partial cloud + RGB image -> complete cloud).

Subpackages: ``hgac.ops`` (FPS, kNN, Chamfer, F-Score), ``hgac.data`` (dataset readers).
"""

__version__ = "0.1.0"

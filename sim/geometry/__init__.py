"""Geometry on numpy arrays that every room of ``sim`` shares: pinhole cameras and frames (:mod:`.camera`) and
triangle meshes (:mod:`.mesh`). Metres; it imports nothing of ``sim``."""

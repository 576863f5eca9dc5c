"""hgac: HGACNet cross-modal point cloud completion (partial cloud + RGB image -> complete cloud).

Modules: ``hgac.models`` (HGACNet, ablations, XMFNet baseline, factory), ``hgac.ops`` (FPS, kNN, Chamfer,
F-Score), ``hgac.data`` (dataset readers), ``hgac.train``, ``hgac.evaluate``, ``hgac.features`` (image-feature
cache), ``hgac.completer`` (inference API; ``hgac.complete(...)`` and ``hgac.Completer`` are its re-exports).
"""

__version__ = "0.1.0"


def __getattr__(name: str):  # lazy re-exports: `import hgac` stays light (no torch until used)
    if name in ("complete", "Completer"):
        from hgac import completer

        return getattr(completer, name)
    raise AttributeError(f"module 'hgac' has no attribute {name!r}")

"""Three objects no model has seen, added to the catalog as a user adds their own (split ``novel``).

    python -m devtools.novel_objects [--remove]

Writes three meshes of everyday shapes at real size (metres) into a temporary folder and adds each with
``sim.assets add`` (:func:`sim.assets.user.add_mesh`: the same checks, convex decomposition and cache as the
command): ``novel_mug`` (a 8 cm x 10 cm cylinder with a torus handle, 0.35 kg), ``novel_bottle`` (a 6.6 cm x 15 cm
cylinder with a 2.6 cm x 4 cm neck, 0.5 kg) and ``novel_carton`` (a 7 x 5 x 18 cm box, 0.3 kg). The benchmark then
takes them with ``--objects novel_mug novel_bottle novel_carton`` (docs/planning.md, "Held-out objects").
``--remove`` takes them out of the catalog again. An object already in the catalog is left as it is.
"""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from sim.assets import load_catalog
from sim.assets.user import add_mesh, remove
from tooling.cli import config_from_args, option


def mug() -> trimesh.Trimesh:
    body = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=48)
    handle = trimesh.creation.torus(major_radius=0.025, minor_radius=0.007, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.058, 0, 0])
    return trimesh.util.concatenate([body, handle])


def bottle() -> trimesh.Trimesh:
    body = trimesh.creation.cylinder(radius=0.033, height=0.15, sections=48)
    neck = trimesh.creation.cylinder(radius=0.013, height=0.04, sections=32)
    neck.apply_translation([0, 0, 0.095])  # resting on the body's top face
    return trimesh.util.concatenate([body, neck])


def carton() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(0.07, 0.05, 0.18))


NOVEL_OBJECTS = {"novel_mug": (mug, 0.35), "novel_bottle": (bottle, 0.5), "novel_carton": (carton, 0.3)}
"""Name -> (mesh builder, mass in kg)."""


@dataclass(frozen=True)
class NovelObjectsCommand:
    remove: bool = option(False, "remove the three objects from the catalog instead of adding them")


def main(argv=None) -> int:
    cmd = config_from_args(NovelObjectsCommand, argv, "python -m devtools.novel_objects", __doc__)
    catalog = load_catalog()
    if cmd.remove:
        for name in NOVEL_OBJECTS:
            if name in catalog:
                remove(name)
                print(f"removed {name}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        for name, (build, mass) in NOVEL_OBJECTS.items():
            if name in catalog:
                print(f"{name}: already in the catalog")
                continue
            path = Path(tmp) / f"{name}.stl"
            build().export(path)
            add_mesh(path, name, mass=mass)
            print(f"added {name} ({mass} kg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

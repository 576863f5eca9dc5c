"""The import rules of docs/architecture.md, read from the source with ``ast`` (imports inside functions too):
``benchmarks`` -> ``sim`` -> ``hgac``, and inside ``sim`` each room imports only the rooms below it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# sim's rooms from the bottom up; a room may import itself and the rooms before it
SIM_ROOMS = ("geometry", "assets", "physics", "sensors", "planning", "tasks")
SIM_TOP = ("generate", "visualize", "ceiling", "parallel")  # the commands and the worker pools: may import any room


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def test_the_rules_see_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\ndef f():\n    from sim.physics.scene import Scene\n    import hgac.io\n")
    assert imported_modules(f) == {"os", "sim.physics.scene", "hgac.io"}


@pytest.mark.parametrize("package, forbidden", [("hgac", ("sim", "benchmarks")), ("sim", ("benchmarks",))])
def test_packages_import_downwards_only(package, forbidden):
    bad = [f"{p.relative_to(REPO)} imports {m}" for p in sources(package) for m in sorted(imported_modules(p))
           if m.split(".")[0] in forbidden]
    assert not bad, "\n".join(bad)


def _room(path: Path) -> str:
    rel = path.relative_to(REPO / "sim")
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_sim_rooms_import_only_the_rooms_below_them():
    assert {p.name for p in (REPO / "sim").iterdir() if p.is_dir() and (p / "__init__.py").is_file()} == set(SIM_ROOMS)
    top = {_room(p) for p in sources("sim") if p.parent == REPO / "sim"} - {"__init__"}
    assert top == set(SIM_TOP), "a new module at sim's top level: put it in a room, or list it as a command"
    bad = []
    for path in sources("sim"):
        room = _room(path)
        if room in SIM_TOP or room == "__init__":
            continue
        allowed = set(SIM_ROOMS[: SIM_ROOMS.index(room) + 1])
        for module in sorted(imported_modules(path)):
            parts = module.split(".")
            if parts[0] == "sim" and len(parts) > 1 and parts[1] not in allowed:
                bad.append(f"{path.relative_to(REPO)} ({room}) imports {module}")
    assert not bad, "\n".join(bad)

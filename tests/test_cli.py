"""hgac.cli: command lines generated from config dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hgac.cli import build_parser, config_from_args, config_to_dict, option


@dataclass
class Example:
    data: Path = option(None, "a folder", required=True)
    batch_size: int = option(8, "samples per step")
    rate: float | None = option(None, "a rate")
    mode: str = option("a", "a mode", choices=("a", "b"))
    keys: tuple[str, ...] = option((), "keys")
    sizes: tuple[int, ...] | None = option(None, "sizes")
    overrides: dict = option({}, "JSON overrides")
    progress: bool = option(True, "a bar")


def test_every_field_becomes_a_typed_flag():
    cfg = config_from_args(Example, ["--data", "d", "--batch-size", "3", "--rate", "0.5", "--mode", "b", "--keys",
                                     "x", "y", "--sizes", "1", "2", "--overrides", '{"k": [1]}', "--no-progress"],
                           prog="example")
    assert cfg == Example(Path("d"), 3, 0.5, "b", ("x", "y"), (1, 2), {"k": [1]}, False)
    assert config_from_args(Example, ["--data", "d"], prog="example") == Example(Path("d"))
    assert config_to_dict(cfg) == {"data": "d", "batch_size": 3, "rate": 0.5, "mode": "b", "keys": ["x", "y"],
                                   "sizes": [1, 2], "overrides": {"k": [1]}, "progress": False}
    assert Example(Path("d")).overrides is not Example(Path("d")).overrides  # mutable defaults are not shared


@pytest.mark.parametrize("argv, says", [([], "--data"), (["--data", "d", "--mode", "c"], "invalid choice"),
                                         (["--data", "d", "--batch-size", "x"], "invalid int value"),
                                         (["--data", "d", "--overrides", "{"], "invalid loads value")])
def test_bad_command_lines_are_refused_by_name(argv, says, capsys):
    with pytest.raises(SystemExit) as exc:
        config_from_args(Example, argv, prog="example")
    assert exc.value.code == 2 and says in capsys.readouterr().err


def test_a_field_without_help_is_a_programming_error():
    @dataclass
    class NoHelp:
        x: int = field(default=1)

    with pytest.raises(TypeError, match=r"NoHelp.x has no help"):
        build_parser(NoHelp, "p")

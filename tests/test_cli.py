"""tooling.cli: command lines generated from config dataclasses."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tooling.cli import build_parser, command_from_args, config_from_args, option, parsed_fields
from tooling.files import config_to_dict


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


def test_config_to_dict_takes_nested_configs_and_paths_and_refuses_the_rest():
    @dataclass(frozen=True)
    class Outer:
        inner: Example
        paths: tuple[Path, ...] = (Path("a/b"),)
        name: str = "x"

    d = config_to_dict(Outer(Example(Path("d"), keys=("k",))), skip=("name",))
    assert d == {"inner": {**config_to_dict(Example(Path("d"), keys=("k",)))}, "paths": ["a/b"]}
    assert d["inner"]["data"] == "d" and d["inner"]["keys"] == ["k"]
    with pytest.raises(TypeError, match="type complex has no JSON form"):
        config_to_dict(Example(Path("d"), overrides={"z": 1j}))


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


@dataclass(frozen=True)
class Inner:
    size: tuple[float, float] = (0.1, 0.2)
    steps: int = 3


@dataclass(frozen=True)
class Outer:
    out: Path = option(None, "a folder", positional=True)
    inner: Inner = field(default_factory=lambda: Inner(steps=5))
    other: Inner = field(default_factory=Inner)
    flag: bool = option(False, "a switch")


def test_nested_configs_become_dotted_flags_with_their_instance_defaults():
    parse = lambda argv, **kw: Outer(**parsed_fields(Outer, build_parser(Outer, "p", **kw).parse_args(argv),  # noqa: E731
                                                     skip=kw.get("skip", ())))
    assert parse(["d"]) == Outer(Path("d"), Inner(steps=5), Inner())  # the field's default instance, not Inner()
    cfg = parse(["d", "--inner.size", "1", "2", "--other.steps", "7", "--flag"])
    assert cfg == Outer(Path("d"), Inner((1.0, 2.0), 5), Inner(steps=7), True)
    assert parse(["d", "--steps", "9"], aliases={"inner.steps": ("--steps",)}).inner.steps == 9
    # a skipped nested field keeps its default instance's value, and has no flag
    assert parse(["d"], skip=("inner.steps",)).inner == Inner(steps=5)
    with pytest.raises(SystemExit):
        parse(["d", "--inner.steps", "2"], skip=("inner.steps",))
    with pytest.raises(SystemExit):  # a fixed-length tuple takes exactly its length
        parse(["d", "--inner.size", "1"])


def test_subcommands_each_parse_their_own_config(capsys):
    @dataclass(frozen=True)
    class Remove:
        """remove a thing"""

        key: str = option(None, "which", positional=True)

    assert command_from_args({"remove": Remove, "outer": Outer}, ["remove", "k"], "p") == ("remove", Remove("k"))
    name, cfg = command_from_args({"remove": Remove, "outer": Outer}, ["outer", "d", "--s", "4"], "p",
                                  aliases={"outer": {"other.steps": ("--s",)}})
    assert (name, cfg.other.steps) == ("outer", 4)
    with pytest.raises(SystemExit) as exc:
        command_from_args({"remove": Remove}, ["nothing"], "p")
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_sim_generate_has_a_flag_for_every_setting_and_keeps_its_short_ones():
    import dataclasses

    from sim.generate import CLI_SKIP, GenerateConfig, build_parser, parse_args
    from tooling.cli import _fields

    dests = {a.dest for a in build_parser()._actions}
    paths = {path for path, *_ in _fields(GenerateConfig)}  # every leaf setting, nested ones dotted
    assert len(paths) > 40 and paths - set(CLI_SKIP) <= dests
    cfg = parse_args(["--out", "d", "--objects", "025_mug", "--search-downscale", "1", "--camera-fovy", "50",
                      "--ycb-occluders", "1", "--view.camera-elevation-deg", "30", "60", "--physics.timestep",
                      "0.001", "--no-save-depth"])
    assert cfg == dataclasses.replace(
        GenerateConfig(out=Path("d"), objects=("025_mug",), camera_fovy_deg=50.0, n_ycb_occluders=1),
        view=dataclasses.replace(GenerateConfig(out=Path("d")).view, search_downscale=1,
                                 camera_elevation_deg=(30.0, 60.0)),
        physics=dataclasses.replace(GenerateConfig(out=Path("d")).physics, timestep=0.001))
    assert parse_args(["--out", "d"]) == GenerateConfig(out=Path("d"))  # the defaults are the config's


def test_the_grasp_command_stands_for_its_protocol():
    from benchmarks.grasp.__main__ import build_parser, conditions_for, config_from_args
    from benchmarks.grasp.config import BenchmarkConfig
    from sim.tasks.protocols import protocol_settings

    proto = protocol_settings("default")
    expected = BenchmarkConfig(conditions=conditions_for("hgacnet", ("antipodal", "one-sided")),
                               objects=tuple(proto["objects"]), trials_per_object=proto["trials_per_object"],
                               trial=proto["trial"], out=Path("runs/grasp/hgacnet-default"),
                               rerun=Path("runs/grasp/hgacnet-default/recording.rrd"))
    assert config_from_args(build_parser().parse_args([])) == expected
    assert [c.label for c in expected.conditions] == ["partial/antipodal", "hgacnet/antipodal", "oracle/antipodal",
                                                      "partial/one-sided", "hgacnet/one-sided", "oracle/one-sided"]
    no_rerun = config_from_args(build_parser().parse_args(["--no-rerun", "--planners", "one-sided",
                                                           "--backend", "local", "--seed", "3"]))
    assert (no_rerun.rerun, no_rerun.trial.seed, [c.label for c in no_rerun.conditions]) == (
        None, 3, ["partial/one-sided", "hgacnet/one-sided", "oracle/one-sided"])


def test_a_percent_sign_in_a_fields_help_is_shown_as_written(capsys):
    """argparse %-formats help texts; a field's help is plain text ("20% of the frames")."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Share:
        share: float = option(0.2, "the test split: 20% of the frames")

    with pytest.raises(SystemExit):
        config_from_args(Share, ["--help"], prog="share")
    assert "20% of the frames" in capsys.readouterr().out


def test_help_states_a_default_once(capsys):
    """A flag's default is added to its help, unless the help already says what the default is."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Versioned:
        version: str | None = option(None, "the plugin's version (default: its version attribute)")
        seed: int = option(3, "the seed")

    with pytest.raises(SystemExit):
        config_from_args(Versioned, ["--help"], prog="versioned")
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: its version attribute)" in text and "(default: None)" not in text
    assert "the seed (default: 3)" in text

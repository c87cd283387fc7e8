"""Flags generated from config dataclasses (``vrirl.cli.options``): the round trip
dataclass -> parser -> namespace -> dataclass, errors that name the flag, and the shared
groups declared once."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from vrirl.cli.common import Parser
from vrirl.cli.options import add_options, dest, flag, from_args, option_values, spelled
from vrirl.envs import ObjectGrid
from vrirl.experiments.config import (
    ACTIVATIONS,
    GridProblem,
    Network,
    int_tuple,
    option,
    positive_int,
    softmax_level,
)
from vrirl.experiments.fit import FitConfig
from vrirl.experiments.grid import GridConfig
from vrirl.experiments.sweep import SweepConfig
from vrirl.vr import VRModel


@dataclass
class Toy:
    """A config with one field of each kind the mechanism supports."""

    size: int = field(default=3, metadata=option("cells", parse=positive_int))
    hidden: tuple[int, ...] = field(default=(8, 8), metadata=option("widths", parse=int_tuple))
    mode: str = field(default="irl", metadata=option("what to fit", choices=("irl", "rl")))
    quick: bool = field(default=False, metadata=option("a small problem"))
    n_things: int = field(default=2, metadata=option("things", flag="--things", parse=int))
    root: Path | None = field(default=None, metadata=option("a folder", parse=Path, metavar="DIR"))
    k: float | str = field(default="anneal", metadata=option("level", parse=softmax_level))
    notes: list[str] = field(default_factory=list)
    """Not an option: no metadata."""


def _parser(cls: type = Toy, **kwargs: object) -> argparse.ArgumentParser:
    parser = Parser(prog="toy")
    add_options(parser, cls, **kwargs)  # type: ignore[arg-type]
    return parser


def test_round_trip_dataclass_parser_namespace_dataclass() -> None:
    parser = _parser()
    argv = "--size 5 --hidden 16,4 --mode rl --quick --things 7 --root data --k 2.5"
    args = parser.parse_args(argv.split())
    cfg = from_args(Toy, args, notes=["x"])
    assert cfg == Toy(
        size=5, hidden=(16, 4), mode="rl", quick=True, n_things=7, root=Path("data"), k=2.5,
        notes=["x"],
    )  # fmt: skip
    # Nothing given: the dataclass's defaults, field for field.
    assert from_args(Toy, parser.parse_args([])) == Toy()
    assert from_args(Toy, parser.parse_args(["--hidden", "linear"])).hidden == ()


def test_flags_take_the_field_spelling_unless_told() -> None:
    parser = _parser()
    spelled = {a.dest: a.option_strings for a in parser._actions if a.dest != "help"}
    assert spelled == {
        "size": ["--size"],
        "hidden": ["--hidden"],
        "mode": ["--mode"],
        "quick": ["--quick"],
        "things": ["--things"],
        "root": ["--root"],
        "k": ["--k"],
    }
    assert flag(Toy, "n_things") == "--things" and dest(Toy, "n_things") == "things"
    with pytest.raises(KeyError, match="notes"):
        flag(Toy, "notes")
    actions = {a.dest: a for a in parser._actions}
    assert isinstance(actions["quick"], argparse._StoreTrueAction)
    assert actions["mode"].choices == ("irl", "rl") and actions["root"].metavar == "DIR"


def test_help_carries_the_dataclass_default() -> None:
    text = _parser().format_help()
    assert "cells (default 3)" in text
    assert "widths (default 8,8)" in text
    assert "what to fit (default irl)" in text
    assert "a small problem\n" in text  # a flag: no default to print
    assert "a folder\n" in text  # None: no default to print


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--size", "0"], "argument --size: expected a positive integer, got '0'"),
        (["--hidden", "8,-1"], "argument --hidden: expected comma-separated positive widths"),
        (["--mode", "bc"], "argument --mode: invalid choice: 'bc'"),
        (["--things", "x"], "argument --things: invalid int value: 'x'"),
        (["--k", "0"], "argument --k: expected a positive number or 'anneal', got '0'"),
        (["--quick", "yes"], "unrecognized arguments: yes"),
    ],
)
def test_a_bad_value_is_one_line_naming_the_flag(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err


def test_a_message_that_quotes_the_word_does_not_quote_it_twice(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        _parser().parse_args(["--hidden", "4,,4"])
    err = capsys.readouterr().err.strip()
    assert err.endswith("argument --hidden: expected comma-separated positive widths (or "
                        "'linear'), got '4,,4'"), err  # fmt: skip
    # A message that does not quote it gets the word once; int()'s words are not shown.
    with pytest.raises(SystemExit):
        _parser().parse_args(["--size", "x"])
    err = capsys.readouterr().err.strip()
    assert err.endswith("argument --size: expected a positive integer, got 'x'"), err


def test_unset_fields_default_to_none_and_leave_the_dataclass_default() -> None:
    parser = _parser(unset=("size", "mode"))
    args = parser.parse_args(["--hidden", "4"])
    assert args.size is None and args.mode is None
    assert option_values(Toy, args) == {
        "hidden": (4,),
        "quick": False,
        "n_things": 2,
        "k": "anneal",
    }
    assert from_args(Toy, args) == Toy(hidden=(4,))
    assert "cells (default 3)" in parser.format_help()  # the dataclass's, not None


def _names(text: str) -> tuple[str, ...]:
    return tuple(t for t in text.split(",") if t)


@dataclass
class Schemes:
    """A tuple field whose flag's default, as scripts know it, is the typed word."""

    schemes: tuple[str, ...] = field(default=("a", "b"), metadata=option("schemes", parse=_names))


def test_as_typed_defaults_to_the_word_and_parses_it_like_a_typed_one() -> None:
    parser = _parser(Schemes, as_typed=("schemes",))
    (action,) = [a for a in parser._actions if a.dest == "schemes"]
    assert action.default == "a,b"  # what a script reading the parser's defaults sees
    assert parser.parse_args([]).schemes == ("a", "b")  # the namespace holds the value
    assert parser.parse_args(["--schemes", "c"]).schemes == ("c",)
    assert from_args(Schemes, parser.parse_args([])) == Schemes()
    assert "schemes (default a,b)" in parser.format_help()
    # A word that its parse does not read back as the default is refused when declared.
    with pytest.raises(TypeError, match=r"Toy\.mode: its parse does not read 'irl'"):
        _parser(Toy, as_typed=("mode",))  # no parse at all

    @dataclass
    class Misread:
        size: int = field(default=3, metadata=option("cells", parse=lambda t: int(t) + 1))

    with pytest.raises(TypeError, match="does not read '3' as its default"):
        _parser(Misread, as_typed=("size",))


def test_spelled_writes_field_values_as_their_flags() -> None:
    assert spelled(Toy, {"size": 4, "hidden": (8, 2), "n_things": 1}) == (
        "--size 4 --hidden 8,2 --things 1"
    )
    assert spelled(Toy, {"hidden": ()}) == "--hidden ()"
    assert spelled(Toy, {}) == ""


def test_only_skip_groups_and_nested_subcommands() -> None:
    parser = Parser(prog="top")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    one = sub.add_parser("one")
    add_options(one, Toy, only=("size", "quick"))
    two = sub.add_parser("two")
    group = two.add_mutually_exclusive_group()
    add_options(group, Toy, only=("quick", "root"))
    add_options(two, Toy, skip=("quick", "root"))
    args = parser.parse_args(["one", "--size", "4", "--quick"])
    assert (args.size, args.quick) == (4, True) and not hasattr(args, "hidden")
    assert from_args(Toy, parser.parse_args(["two", "--root", "r", "--k", "3"])) == Toy(
        root=Path("r"), k=3.0
    )
    with pytest.raises(SystemExit):
        parser.parse_args(["two", "--quick", "--root", "r"])


def test_a_field_without_default_is_a_required_flag(capsys: pytest.CaptureFixture[str]) -> None:
    @dataclass
    class Needs:
        model: Path = field(metadata=option("saved model folder", parse=Path))

    parser = _parser(Needs)
    assert from_args(Needs, parser.parse_args(["--model", "m"])) == Needs(Path("m"))
    with pytest.raises(SystemExit):
        parser.parse_args([])
    assert "the following arguments are required: --model" in capsys.readouterr().err


def test_a_boolean_flag_must_default_to_false() -> None:
    @dataclass
    class On:
        fast: bool = field(default=True, metadata=option("go fast"))

    with pytest.raises(TypeError, match="store_true"):
        _parser(On)


def test_the_grid_fields_are_declared_once_and_shared() -> None:
    grid = {f.name for f in dataclasses.fields(GridProblem)}
    for cfg in (GridConfig, SweepConfig):
        assert issubclass(cfg, GridProblem)
        own = inspect.get_annotations(cfg)  # the fields its own body declares
        assert not grid & set(own), f"{cfg.__name__} re-declares grid fields"
    assert issubclass(GridConfig, Network) and issubclass(FitConfig, Network)
    assert flag(GridConfig, "n_objects") == flag(SweepConfig, "n_objects") == "--objects"
    # asdict stays flat: the reports' saved config keys are the field names.
    assert {"dims", "n_objects", "beta", "hidden", "activation"} <= set(
        dataclasses.asdict(GridConfig())
    )


def test_every_option_has_help_and_the_activations_are_the_models() -> None:
    for cfg in (GridConfig, SweepConfig, FitConfig):
        parser = _parser(cfg)
        for action in parser._actions:
            assert action.help, f"{cfg.__name__}: {action.option_strings} has no help"
    mdp = ObjectGrid(2, 3, 1, seed=0).mdp
    for name in ACTIVATIONS:  # every choice offered is one the model accepts
        VRModel(mdp, hidden=(2,), activation=name, device="cpu")
    assert ACTIVATIONS[0] == Network().activation

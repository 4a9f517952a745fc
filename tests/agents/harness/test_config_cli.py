"""``agents.harness.config_cli``: options generated from a frozen dataclass, known answers."""

# No ``from __future__ import annotations``: the config classes below keep real annotation objects,
# so resolving them does not depend on how pytest registers this module.

import argparse
import dataclasses
from typing import Any, Literal

import pytest

from agents.harness.config_cli import (
    add_config_arguments,
    config_from_args,
    docstring_attributes,
    parse_config,
    script_command,
)


@dataclasses.dataclass(frozen=True)
class _Config:
    """A config with one field of every supported kind.

    Attributes:
        steps: How many steps; required.
        rate: Learning rate, > 0. Continued on
            a second line, with 100 % of a percent sign.
        name: A name.
        verbose: Print more.
        quiet: Print less (default on).
        mode: ``"fast"`` or ``"slow"``.
        weights: Per-input weights, or none for the identity.
        pair: Two ints.
        level (int): Literal ints with a typed entry.
        limit: An optional float.
        extra: Not an option type (a dict).
        tags: Strings, e.g. ``FIELD=VALUE`` pairs whose values may hold commas in brackets.

    Raises:
        ValueError: rate <= 0.
    """

    steps: int
    rate: float = 0.5
    name: str = "run"
    verbose: bool = False
    quiet: bool = True
    mode: Literal["fast", "slow"] = "fast"
    weights: tuple[float, ...] | None = None
    pair: tuple[int, int] = (1, 2)
    level: Literal[1, 2, 3] = 2
    limit: float | None = 3.0
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate!r}")


def _parser(**kwargs: Any) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prog")
    add_config_arguments(parser, _Config, exclude=("extra",), **kwargs)
    return parser


def _parse(argv: list[str], **kwargs: Any) -> _Config:
    parser = _parser(**kwargs)
    cfg = config_from_args(_Config, parser.parse_args(argv), parser=parser)
    assert isinstance(cfg, _Config)
    return cfg


def _exit_message(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        _parse(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err


def test_defaults_are_the_dataclass_defaults() -> None:
    assert _parse(["--steps", "7"]) == _Config(steps=7)


def test_values_get_the_annotated_types() -> None:
    argv = ["--steps", "3", "--rate", "2", "--name", "x", "--mode", "slow", "--weights", "1, 2.5,4"]
    cfg = _parse([*argv, "--pair", "5,6", "--level", "3", "--limit", "none"])
    assert cfg == _Config(3, 2.0, "x", False, True, "slow", (1.0, 2.5, 4.0), (5, 6), 3, None)
    assert type(cfg.rate) is float and type(cfg.steps) is int and all(type(w) is float for w in cfg.weights or ())
    assert _parse(["--steps", "1", "--weights", "NONE", "--limit", "1e-3"]).limit == 1e-3
    assert _parse(["--steps", "1", "--weights", ""]).weights == ()


def test_bool_fields_are_flag_pairs() -> None:
    assert _parse(["--steps", "1", "--verbose", "--no-quiet"]).verbose is True
    assert _parse(["--steps", "1", "--verbose", "--no-quiet"]).quiet is False
    assert _parse(["--steps", "1", "--no-verbose", "--quiet"]) == _Config(1)


def test_tuples_split_at_the_commas_outside_brackets_and_quotes() -> None:
    cfg = _parse(["--steps", "1", "--tags", "steps=(1.0, 0.5),mode='a,b',x=[1, {2: 3}],n=4"])
    assert cfg.tags == ("steps=(1.0, 0.5)", "mode='a,b'", "x=[1, {2: 3}]", "n=4")
    # Inside quotes a bracket is text, and a backslash escapes the quote.
    cfg = _parse(["--steps", "1", "--tags", "a=\"(,\",b='it\\'s, ok',c=1"])
    assert cfg.tags == ("a=\"(,\"", "b='it\\'s, ok'", "c=1")
    assert _parse(["--steps", "1", "--weights", "1,2"]).weights == (1.0, 2.0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--tags", "a=(1,2"], "argument --tags: unclosed '(' in 'a=(1,2'"),
        (["--tags", "a=1,2)"], "argument --tags: unbalanced ')' in 'a=1,2)'"),
        (["--tags", "a=(1,2]"], "argument --tags: unbalanced ']' in 'a=(1,2]'"),
        (["--tags", "a='1,2"], "argument --tags: unclosed quote ' in"),
        (["--mode", "medium"], "argument --mode: invalid choice: 'medium'"),
        (["--level", "4"], "argument --level: invalid choice: 4"),
        (["--steps", "1.5"], "argument --steps: invalid int value: '1.5'"),
        (["--weights", "1,x"], "argument --weights: invalid float value: 'x'"),
        (["--pair", "1,2,3"], "argument --pair: expected 2 comma-separated values, got 3"),
        (["--rate", "0"], "argument --rate: rate must be > 0, got 0.0"),  # from __post_init__
    ],
)
def test_bad_values_exit_2_naming_the_option(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = argv if "--steps" in argv else ["--steps", "1", *argv]
    assert message in _exit_message(argv, capsys)


def test_a_field_without_default_is_required(capsys: pytest.CaptureFixture[str]) -> None:
    assert "the following arguments are required: --steps" in _exit_message([], capsys)


def test_help_is_the_docstring_entry_with_the_default() -> None:
    actions = {a.dest: a for a in _parser()._actions}
    assert actions["rate"].help == (
        "Learning rate, > 0. Continued on a second line, with 100 %% of a percent sign. (default: 0.5)"
    )
    assert actions["mode"].help == '"fast" or "slow". (default: fast)'
    assert actions["weights"].help == "Per-input weights, or none for the identity. (default: none)"
    assert actions["quiet"].help == "Print less (default on). (default: True)"
    assert actions["level"].help == "Literal ints with a typed entry. (default: 2)"
    assert actions["steps"].help == "How many steps; required."
    assert actions["mode"].choices == ["fast", "slow"]
    assert actions["weights"].metavar == "FLOAT,..." and actions["pair"].metavar == "INT,INT"
    text = _parser().format_help()  # renders: the escaped percent sign shows once
    assert "100 % of a percent sign" in " ".join(text.split())
    assert "extra" not in text


def test_docstring_attributes_stop_at_the_next_section() -> None:
    docs = docstring_attributes(_Config)
    assert list(docs)[:3] == ["steps", "rate", "name"] and "ValueError" not in docs
    assert docs["extra"] == "Not an option type (a dict)."


def test_flags_choices_positional_and_values() -> None:
    parser = argparse.ArgumentParser()
    add_config_arguments(
        parser,
        _Config,
        exclude=("extra", "rate"),
        positional=("steps",),
        flags={"name": ("--run-name", "-n")},
        choices={"name": ("a", "b")},
    )
    args = parser.parse_args(["4", "-n", "b"])
    cfg = config_from_args(_Config, args, parser=parser, rate=0.25, extra={"k": 1})
    assert cfg == _Config(steps=4, rate=0.25, name="b", extra={"k": 1})
    with pytest.raises(SystemExit):
        parser.parse_args(["4", "--run-name", "c"])


def test_without_a_parser_the_constructor_error_raises() -> None:
    with pytest.raises(ValueError, match="rate must be > 0"):
        config_from_args(_Config, argparse.Namespace(steps=1, rate=-1.0))
    with pytest.raises(TypeError, match="nope"):
        config_from_args(_Config, argparse.Namespace(steps=1), nope=1)


def test_unsupported_fields_and_unknown_names_are_refused() -> None:
    with pytest.raises(TypeError, match="'extra'"):
        add_config_arguments(argparse.ArgumentParser(), _Config)
    with pytest.raises(ValueError, match="unknown _Config fields \\['typo'\\]"):
        add_config_arguments(argparse.ArgumentParser(), _Config, exclude=("extra", "typo"))
    with pytest.raises(ValueError, match="bool field 'verbose'"):
        add_config_arguments(argparse.ArgumentParser(), _Config, exclude=("extra",), positional=("verbose",))
    with pytest.raises(TypeError, match="dataclass"):
        add_config_arguments(argparse.ArgumentParser(), dict)


@dataclasses.dataclass(frozen=True)
class _ScriptConfig:
    """A script's config.

    Attributes:
        steps: How many steps, >= 1.
        name: A name.
    """

    steps: int = 3
    name: str = "run"

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps!r}")


def test_parse_config_is_a_whole_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    """One call: the doc's first paragraph is ``--help``'s description, fields are options, errors exit 2."""
    doc = "Run the thing.\n\nMore detail that --help leaves out."
    assert parse_config(_ScriptConfig, ["--steps", "5"], doc=doc) == _ScriptConfig(steps=5)
    assert parse_config(_ScriptConfig, [], doc=None) == _ScriptConfig()
    with pytest.raises(SystemExit) as exit_:
        parse_config(_ScriptConfig, ["--help"], doc=doc)
    assert exit_.value.code == 0
    shown = capsys.readouterr().out
    assert "Run the thing." in shown and "More detail" not in shown and "--steps" in shown
    with pytest.raises(SystemExit) as exit_:
        parse_config(_ScriptConfig, ["--steps", "0"], doc=doc)
    assert exit_.value.code == 2
    assert "argument --steps: steps must be >= 1" in capsys.readouterr().err


def test_script_command_reruns_the_script_quoted() -> None:
    assert script_command("scripts/x.py", ["--out", "a b", "--n", "3"]) == "python scripts/x.py --out 'a b' --n 3"
    assert script_command("scripts/x.py", []) == "python scripts/x.py"

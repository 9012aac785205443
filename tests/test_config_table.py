"""The one config loader: types by the field's default, ranges and choices on the field."""

from dataclasses import dataclass

import pytest

from bptdata.config_table import ConfigError, bounded, choice, from_table


@dataclass(frozen=True)
class Loop:
    lr: float = bounded(1e-4, low=0, above=True)
    beta: float = bounded(0.9, high=1, below=True)
    steps: int = bounded(10, low=1)
    offset: int = bounded(0, low=None)
    warmup: int = 5
    mode: str = choice("auto", ("auto", "fp32"))
    on: bool = False
    names: tuple[str, ...] = ("a",)


def test_values_are_converted_and_defaults_kept():
    got = from_table(Loop, {"lr": 1, "steps": 3.0, "offset": -4, "names": ["x", "y"]}, "t.toml")
    assert got == Loop(lr=1.0, steps=3, offset=-4, names=("x", "y"))
    assert type(got.lr) is float and type(got.steps) is int


@pytest.mark.parametrize(
    "values, match",
    [
        ({"lr": "x"}, r"t.toml: \[loop\] lr must be a number"),
        ({"lr": 0}, r"lr must be > 0, not 0"),
        ({"lr": float("nan")}, r"lr must be a finite number"),
        ({"beta": 1.0}, r"beta must be >= 0 and < 1, not 1.0"),
        ({"steps": 2.5}, r"steps must be a whole number"),
        ({"steps": True}, r"steps must be a number"),
        ({"warmup": -1}, r"warmup must be >= 0"),  # undeclared numbers: >= 0
        ({"mode": "bf17"}, r'mode must be "auto" or "fp32", not "bf17"'),
        ({"on": 1}, r"on must be true or false"),
        ({"names": [1]}, r"names must be a list of strings"),
        ({"lrr": 1}, r"t.toml: unknown key \[loop\] lrr; known: lr, beta, steps"),
    ],
)
def test_bad_values_are_named(values, match):
    with pytest.raises(ConfigError, match=match):
        from_table(Loop, values, "t.toml", "loop")


def test_a_subclass_error_is_raised():
    class Mine(ConfigError):
        pass

    with pytest.raises(Mine):
        from_table(Loop, {"lr": -1}, "x", error=Mine)
    with pytest.raises(ConfigError, match="must be a table"):
        from_table(Loop, [1], "x", "loop")

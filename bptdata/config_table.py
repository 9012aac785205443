"""One typed, range-checked loader from a TOML table (a dict) into a config dataclass.

A field's type is its default's (bool, int, float, str, tuple of str); a number's range and a
string's choices are declared on the field with :func:`bounded` and :func:`choice`. A number
without a declared range must be >= 0. Ingest's pipelines and the trainer's configs load
through :func:`from_table`, so ``lr = "x"`` is refused the way ``timeout_s = "x"`` is.

Example
-------
>>> from dataclasses import dataclass
>>> from bptdata.config_table import bounded, from_table
>>> @dataclass(frozen=True)
... class Loop:
...     lr: float = bounded(1e-4, low=0, above=True)
...     steps: int = 10
>>> from_table(Loop, {"lr": 3e-4}, "run.toml").lr
0.0003
"""

from __future__ import annotations

import dataclasses
import math

_KEY = "config_table"


class ConfigError(ValueError):
    """A config value of the wrong type or out of range, or an unknown key; the message names
    where the table came from and the key."""


def bounded(
    default,
    *,
    low: float | None = 0,
    high: float | None = None,
    above: bool = False,
    below: bool = False,
):
    """A number field whose values lie in ``[low, high]``; ``above`` excludes ``low`` itself,
    ``below`` excludes ``high``. ``low=None`` leaves the number unbounded below, ``high=None``
    above.
    """
    rule = ("range", low, high, above, below)
    return dataclasses.field(default=default, metadata={_KEY: rule})


def choice(default: str, options: tuple[str, ...]):
    """A string field that must be one of ``options``."""
    return dataclasses.field(default=default, metadata={_KEY: ("choice", tuple(options))})


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _check_number(value, low, high, above, below, say, error) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise error(f"{say} must be a finite number, not {value}")
    ok_low = low is None or (value > low if above else value >= low)
    ok_high = high is None or (value < high if below else value <= high)
    if not (ok_low and ok_high):
        parts = [] if low is None else [f"{'>' if above else '>='} {low}"]
        parts += [] if high is None else [f"{'<' if below else '<='} {high}"]
        raise error(f"{say} must be {' and '.join(parts)}, not {value}")


def check_value(f: dataclasses.Field, value, say: str, error: type[ConfigError] = ConfigError):
    """``value`` checked and converted for field ``f`` (``say`` opens the error message)."""
    default = _default(f)
    rule = f.metadata.get(_KEY, ())
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise error(f"{say} must be a list of strings")
        return tuple(value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise error(f"{say} must be true or false")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise error(f"{say} must be a number")
        whole = isinstance(value, int) or (math.isfinite(value) and value == int(value))
        if isinstance(default, int) and not whole:
            raise error(f"{say} must be a whole number")
        low, high, above, below = rule[1:] if rule and rule[0] == "range" else (0, None, 0, 0)
        _check_number(value, low, high, above, below, say, error)
        return type(default)(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise error(f"{say} must be a string")
        if rule and rule[0] == "choice" and value not in rule[1]:
            want = " or ".join(f'"{o}"' for o in rule[1])
            raise error(f'{say} must be {want}, not "{value}"')
    return value


def from_table(
    cls, values: dict, where: str, table: str | None = None, error: type[ConfigError] = ConfigError
):
    """An instance of dataclass ``cls`` from ``values``, every key checked against its field.

    Parameters
    ----------
    cls : dataclass type
        Every field has a default; the ones ``values`` leaves out keep it.
    values : dict
        The table as TOML gives it (lists for tuples).
    where : str
        What the table came from (a file path, ``"config"``); every message starts with it.
    table : str, optional
        The table's name, written ``[table] key`` in messages.
    error : type
        The :class:`ConfigError` subclass to raise.

    Raises
    ------
    ConfigError
        For an unknown key (the known keys listed), a value of the wrong type, a number out of
        its field's range or not finite, a string not among its field's choices.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    label = f"[{table}] " if table else ""
    if not isinstance(values, dict):
        raise error(f"{where}: {label or 'config '}must be a table")
    out = {}
    for key, value in values.items():
        if key not in fields:
            raise error(f"{where}: unknown key {label}{key}; known: {', '.join(fields)}")
        out[key] = check_value(fields[key], value, f"{where}: {label}{key}", error)
    return cls(**out)

"""Checking configuration values as they arrive from JSON files or the command line,
so that a wrong type or range is one message naming the option, raised before a run
writes anything (a JSON config can say "ten", 10.5, "no" or a list of the wrong length,
and Python would otherwise accept some of them and fail, or misbehave, much later)."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric option (None: unbounded on that side)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False  # low itself excluded
    high_open: bool = False

    def admits(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return False
        return True

    def describe(self) -> str:
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"{'<' if self.high_open else '<='} {self.high:g}")
        return " and ".join(parts)


AT_LEAST_0 = Range(0)
AT_LEAST_1 = Range(1)
POSITIVE = Range(0, low_open=True)
FRACTION = Range(0, 1)


def _describe_type(hint) -> str:
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    return str(hint)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _checked_scalar(name: str, hint, value):
    """``value`` as ``hint`` (an int is a valid float), or ValueError naming ``name``."""
    ok = (
        (hint is bool and isinstance(value, bool))
        or (hint is int and isinstance(value, int) and not isinstance(value, bool))
        or (hint is float and _is_number(value))
        or (hint is str and isinstance(value, str))
    )
    if not ok:
        raise ValueError(f"{name}: expected {_describe_type(hint)}, got {value!r}")
    if hint is float:
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return value


def checked_value(name: str, hint, value):
    """``value`` converted to the field's type ``hint`` (bool, int, float, str or a
    fixed-length tuple of floats), or ValueError saying what was expected."""
    if typing.get_origin(hint) is tuple:
        items = typing.get_args(hint)
        if not isinstance(value, list | tuple) or len(value) != len(items):
            raise ValueError(f"{name}: expected a list of {len(items)} numbers, got {value!r}")
        return tuple(
            _checked_scalar(f"{name}[{i}]", item, v)
            for i, (item, v) in enumerate(zip(items, value, strict=True))
        )
    return _checked_scalar(name, hint, value)


def check_fields(instance, ranges: dict[str, Range], choices: dict[str, tuple]) -> None:
    """Check (and normalize in place: ints to floats, lists to tuples) every field of
    the dataclass ``instance`` against its annotation, ``ranges`` and ``choices``."""
    hints = typing.get_type_hints(type(instance))
    for spec in dataclasses.fields(instance):
        name = spec.name
        value = checked_value(name, hints[name], getattr(instance, name))
        if name in choices and value not in choices[name]:
            allowed = ", ".join(repr(c) for c in choices[name])
            raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
        if name in ranges:
            bound = ranges[name]
            for i, item in enumerate(value if isinstance(value, tuple) else (value,)):
                if not bound.admits(item):
                    label = f"{name}[{i}]" if isinstance(value, tuple) else name
                    raise ValueError(f"{label}: must be {bound.describe()}, got {item!r}")
        object.__setattr__(instance, name, value)

"""Declared ranges of config fields, checked when a config is built.

Every config dataclass of a pipeline table derives from :class:`RangedConfig` and declares
each numeric field's range where the field is declared, as its annotation's metadata::

    steps: Annotated[int, COUNT] = 200_000

Building the config checks them (:func:`check_ranges`), and a value outside its range (or a
NaN or infinite float) raises :class:`ValueError` naming the field, so a pipeline file or a
``--set`` option never starts work with a count of 0, a negative learning rate or a fraction
above 1. The annotation's type is unchanged for everything else (``typing.get_type_hints``
without ``include_extras`` sees ``int``).
"""

from __future__ import annotations

import math
import typing
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, cast


@dataclass(frozen=True)
class Range:
    """An interval ``low ..= high``; ``low_open`` excludes ``low`` itself. Floats must also be
    finite."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def holds(self, value: float) -> bool:
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or value <= self.high

    def __str__(self) -> str:
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"<= {self.high:g}")
        return " and ".join(parts) or "finite"


COUNT = Range(1)  # a number of things or steps: at least one
NONNEGATIVE = Range(0)  # a count where 0 means "none" or "the default"; a seed
POSITIVE = Range(0, low_open=True)  # rates, learning rates, clips, thresholds
FRACTION = Range(0, 1)  # shares, discounts, smoothing factors


_RANGES: dict[type, dict[str, Range]] = {}  # per class: its annotations are read once


def ranges_of(cls: type) -> dict[str, Range]:
    """The declared range of each field of config class ``cls`` (its annotations' metadata,
    base classes included)."""
    if cls in _RANGES:
        return _RANGES[cls]
    try:
        hints = typing.get_type_hints(cls, include_extras=True)
    except NameError as e:  # an annotation naming what the class's module does not define
        raise TypeError(f"{cls.__name__}: cannot read its field annotations ({e})") from None
    out: dict[str, Range] = {}
    for name, hint in hints.items():
        # Annotated[int, COUNT], or inside a union: Annotated[int, COUNT] | None
        for part in (hint, *typing.get_args(hint)):
            if typing.get_origin(part) is typing.Annotated:
                for m in part.__metadata__:
                    if isinstance(m, Range):
                        out[name] = m
    _RANGES[cls] = out
    return out


class RangedConfig:
    """The base of a pipeline table's config dataclass: its fields' declared ranges
    (:func:`ranges_of`) are checked when it is built, and :meth:`to_dict` is what the stage keys
    hash (every field, unless a config says otherwise). A subclass with more checks calls
    ``super().__post_init__()`` first."""

    def __post_init__(self) -> None:
        check_ranges(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(cast(Any, self))


def check_ranges(cfg: Any) -> None:
    """Raise :class:`ValueError` for the first field of ``cfg`` outside its declared range
    (:func:`ranges_of`), and for any float field that is NaN or infinite."""
    check_values({f.name: getattr(cfg, f.name) for f in fields(cfg)}, ranges_of(type(cfg)))


def check_values(
    values: Mapping[str, object], ranges: Mapping[str, Range], prefix: str = ""
) -> None:
    """The same for a mapping of names to values: numbers are checked against ``ranges`` (or
    only for being finite), anything else is left alone."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        rule = ranges.get(name, Range())
        if not rule.holds(value):
            raise ValueError(f"{prefix}{name} must be {rule}, got {value!r}")

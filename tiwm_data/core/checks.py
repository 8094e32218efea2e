"""Validation for configs: type predicates and the checks every frozen config of both packages runs.

Python's bool is an int, and no config field that wants a count or a measurement means True, so the
predicates refuse bools. The `require_*` checks raise `ConfigError` with one message shape,
"{where}: must be {what}, got {value!r}", where `where` names the field (e.g. "TrainConfig.seed").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tiwm_data.core.errors import ConfigError


def is_int(value: Any, numpy: bool = False) -> bool:
    """An int (with `numpy`, also a numpy integer), not a bool."""
    kinds = (int, np.integer) if numpy else int
    return isinstance(value, kinds) and not isinstance(value, bool)


def is_number(value: Any, numpy: bool = False) -> bool:
    """An int or a float (with `numpy`, also a numpy integer or floating), not a bool; NaN and inf count."""
    kinds = (int, float, np.integer, np.floating) if numpy else (int, float)
    return isinstance(value, kinds) and not isinstance(value, bool)


def _bound(minimum: float | None, inclusive: bool) -> str:
    return "" if minimum is None else f" {'>=' if inclusive else '>'} {minimum:g}"


def require_int(where: str, value: Any, minimum: int | None = None, *, none_ok: bool = False,
                numpy: bool = False) -> None:
    """"must be [None or ]an integer[ >= minimum]" unless `value` is one (None too with `none_ok`)."""
    if none_ok and value is None:
        return
    if not is_int(value, numpy) or minimum is not None and value < minimum:
        raise ConfigError(f"{where}: must be {'None or ' if none_ok else ''}an integer{_bound(minimum, True)}, "
                          f"got {value!r}")


def require_int_in(where: str, value: Any, low: int, high: int) -> None:
    """"must be an integer" unless `value` is one, then "must be in [low, high]" unless it lies there."""
    require_int(where, value)
    if not low <= value <= high:
        raise ConfigError(f"{where}: must be in [{low}, {high}], got {value}")


def require_number(where: str, value: Any, minimum: float = 0.0, *, inclusive: bool = True,
                   integer: bool = False) -> None:
    """"must be a finite number >= minimum" (or "> minimum"; "integer" with `integer`) unless it is one."""
    ok = (is_int(value) if integer else is_number(value)) and math.isfinite(value) and (
        value >= minimum if inclusive else value > minimum)
    if not ok:
        raise ConfigError(f"{where}: must be a finite {'integer' if integer else 'number'}"
                          f"{_bound(minimum, inclusive)}, got {value!r}")


def require_fraction(where: str, value: Any) -> None:
    """"must be a number in [0, 1)" unless it is one (a rate, a decay, a dropout probability)."""
    if not is_number(value) or not 0.0 <= value < 1.0:
        raise ConfigError(f"{where}: must be a number in [0, 1), got {value!r}")


def require_bool(where: str, value: Any, numpy: bool = False) -> None:
    """"must be a bool" unless it is one (with `numpy`, a numpy bool too)."""
    if not isinstance(value, (bool, np.bool_) if numpy else bool):
        raise ConfigError(f"{where}: must be a bool, got {value!r}")


def require_int_tuple(where: str, value: Any) -> None:
    """"must be a non-empty tuple of integers >= 1" unless it is one (layer widths, block counts)."""
    if not isinstance(value, tuple) or not value or not all(is_int(v) and v >= 1 for v in value):
        raise ConfigError(f"{where}: must be a non-empty tuple of integers >= 1, got {value!r}")


def require_choice(where: str, value: Any, choices: tuple[str, ...], noun: str = "") -> None:
    """"unknown [noun ]'x'; known: (...)" unless `value` is one of `choices`."""
    if value not in choices:
        raise ConfigError(f"{where}: unknown {noun + ' ' if noun else ''}{value!r}; known: {choices}")

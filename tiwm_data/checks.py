"""Type predicates for validating configs: Python's bool is an int, and no config field that wants a
count or a measurement means True. Every frozen config of both packages uses these, with its own
message (which names the field and what it got)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["is_int", "is_number"]


def is_int(value: Any, numpy: bool = False) -> bool:
    """An int (with `numpy`, also a numpy integer), not a bool."""
    kinds = (int, np.integer) if numpy else int
    return isinstance(value, kinds) and not isinstance(value, bool)


def is_number(value: Any, numpy: bool = False) -> bool:
    """An int or a float (with `numpy`, also a numpy integer or floating), not a bool; NaN and inf count."""
    kinds = (int, float, np.integer, np.floating) if numpy else (int, float)
    return isinstance(value, kinds) and not isinstance(value, bool)

"""The config checks: bool is never an int or a number here, and every refusal has one message shape."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from tiwm_data.core.checks import (
    is_int,
    is_number,
    require_bool,
    require_choice,
    require_fraction,
    require_int,
    require_int_in,
    require_int_tuple,
    require_number,
)
from tiwm_data.core.errors import ConfigError


def test_is_int() -> None:
    assert is_int(3) and is_int(0) and is_int(-2)
    assert not any(is_int(v) for v in (True, False, 3.0, "3", None, np.int64(3)))
    assert is_int(np.int64(3), numpy=True) and not is_int(np.bool_(True), numpy=True)


def test_is_number() -> None:
    assert is_number(3) and is_number(1.5) and is_number(math.inf) and is_number(math.nan)
    assert not any(is_number(v) for v in (True, "1.5", None, np.float32(1.5), [1.0]))
    assert is_number(np.float32(1.5), numpy=True) and is_number(np.int8(2), numpy=True)
    assert not is_number(np.bool_(False), numpy=True)


def _message(check: Callable[..., None], *args: Any, **kwargs: Any) -> str:
    with pytest.raises(ConfigError) as info:
        check(*args, **kwargs)
    return str(info.value)


def test_require_int_bounds_none_and_numpy() -> None:
    require_int("A.n", 1, 1)
    require_int("A.n", None, 1, none_ok=True)
    require_int("A.n", np.int32(4), 1, numpy=True)
    assert _message(require_int, "A.n", 0, 1) == "A.n: must be an integer >= 1, got 0"
    assert _message(require_int, "A.n", True, 0) == "A.n: must be an integer >= 0, got True"
    assert _message(require_int, "A.n", 2.0) == "A.n: must be an integer, got 2.0"
    assert _message(require_int, "A.n", 0, 1, none_ok=True) == "A.n: must be None or an integer >= 1, got 0"
    assert _message(require_int, "A.n", np.int32(4), 1) == "A.n: must be an integer >= 1, got np.int32(4)"


def test_require_number_is_finite_with_an_open_or_closed_bound() -> None:
    require_number("A.x", 0.0)
    require_number("A.x", 2, inclusive=False, integer=True)
    assert _message(require_number, "A.x", 0.0, inclusive=False) == "A.x: must be a finite number > 0, got 0.0"
    assert _message(require_number, "A.x", -1e-9) == "A.x: must be a finite number >= 0, got -1e-09"
    for bad in (math.inf, math.nan, "1", True):
        assert _message(require_number, "A.x", bad).startswith("A.x: must be a finite number >= 0, got ")
    assert _message(require_number, "A.k", 1.0, inclusive=False, integer=True) == \
        "A.k: must be a finite integer > 0, got 1.0"
    assert _message(require_number, "A.x", 0.5, 1.5) == "A.x: must be a finite number >= 1.5, got 0.5"


def test_require_fraction_bool_tuple_and_choice() -> None:
    require_fraction("A.p", 0.0)
    assert _message(require_fraction, "A.p", 1.0) == "A.p: must be a number in [0, 1), got 1.0"
    require_bool("A.b", False)
    require_bool("A.b", np.bool_(True), numpy=True)
    assert _message(require_bool, "A.b", 1) == "A.b: must be a bool, got 1"
    assert _message(require_bool, "A.b", np.bool_(True)) == "A.b: must be a bool, got np.True_"
    require_int_tuple("A.w", (1, 2))
    for bad in ((), [1], (0,), (True,), (1.0,)):
        assert _message(require_int_tuple, "A.w", bad).startswith("A.w: must be a non-empty tuple of integers >= 1")
    require_choice("A.c", "a", ("a", "b"))
    assert _message(require_choice, "A.c", "z", ("a", "b")) == "A.c: unknown 'z'; known: ('a', 'b')"
    assert _message(require_choice, "A.c", "z", ("a",), "mode") == "A.c: unknown mode 'z'; known: ('a',)"


def test_require_int_in_names_the_type_first_then_the_range() -> None:
    require_int_in("workers", 3, 1, 4)
    assert _message(require_int_in, "workers", 2.5, 1, 4) == "workers: must be an integer, got 2.5"
    assert _message(require_int_in, "workers", 9, 1, 4) == "workers: must be in [1, 4], got 9"

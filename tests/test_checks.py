"""The config type predicates: bool is never an int or a number here."""

from __future__ import annotations

import math

import numpy as np

from tiwm_data.checks import is_int, is_number


def test_is_int() -> None:
    assert is_int(3) and is_int(0) and is_int(-2)
    assert not any(is_int(v) for v in (True, False, 3.0, "3", None, np.int64(3)))
    assert is_int(np.int64(3), numpy=True) and not is_int(np.bool_(True), numpy=True)


def test_is_number() -> None:
    assert is_number(3) and is_number(1.5) and is_number(math.inf) and is_number(math.nan)
    assert not any(is_number(v) for v in (True, "1.5", None, np.float32(1.5), [1.0]))
    assert is_number(np.float32(1.5), numpy=True) and is_number(np.int8(2), numpy=True)
    assert not is_number(np.bool_(False), numpy=True)

"""Tasks one after the other in this process (debugging, tiny builds)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

from tiwm_data.executors.base import R


class SequentialExecutor:
    """Runs tasks one after the other in this process (debugging, tiny builds)."""

    name = "sequential"
    workers = 1

    def map_unordered(self, fn: Callable[..., R], tasks: Iterable[tuple[Any, ...]], *,
                      label: Callable[[tuple[Any, ...]], str] | None = None) -> Iterator[R]:
        for args in tasks:
            yield fn(*args)

"""What every executor shares: the `Executor` protocol, the worker count, which task arguments are
shared, and how an error names a task. It imports no implementation (`factory` picks one)."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from itertools import chain
from typing import Any, Final, Protocol, TypeVar

from tiwm_data.core.checks import require_int_in

R = TypeVar("R")

MAX_WORKERS: Final[int] = 1024


class Executor(Protocol):
    """Runs `fn(*args)` for every args tuple and yields the results in completion order.

    If a task raises, the exception propagates from the iterator; closing the iterator (or leaving
    the loop) cancels tasks not yet started and waits for running ones, so no task outlives it. A
    worker that dies (a signal, the OOM killer) is a WorkerDiedError naming the tasks it may have
    been running, each described by `label(args)`.
    """

    name: str

    @property
    def workers(self) -> int:
        """At most this many tasks run at a time."""
        ...

    def map_unordered(self, fn: Callable[..., R], tasks: Iterable[tuple[Any, ...]], *,
                      label: Callable[[tuple[Any, ...]], str] | None = None) -> Iterator[R]:
        ...


def default_workers() -> int:
    """CPUs this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def worth_sharing(value: Any) -> bool:
    """Whether an argument object that several tasks pass is sent once for all of them: anything but
    None, str, bytes and numbers, which pickle in a few bytes and whose copies are interchangeable."""
    return not (value is None or isinstance(value, (str, bytes, int, float, bool)))


def peek_shared(tasks: Iterable[tuple[Any, ...]]) -> tuple[tuple[Any, ...], Iterator[tuple[Any, ...]]]:
    """(the argument objects the tasks share, every task): the objects worth sharing that both of the
    first two tasks pass (the same object) are taken to be shared by all, so an executor sends them once;
    one the first task alone passes (its own list of map features, say) is not. Draws the first two
    tasks early; one task or none share nothing."""
    pending = iter(tasks)
    peeked = [args for args in (next(pending, None), next(pending, None)) if args is not None]
    shared: dict[int, Any] = {}
    if len(peeked) == 2:
        for value in peeked[0]:
            if worth_sharing(value) and any(value is other for other in peeked[1]):
                shared.setdefault(id(value), value)
    return tuple(shared.values()), chain(peeked, pending)


def describe_task(fn: Callable[..., Any], args: tuple[Any, ...],
                  label: Callable[[tuple[Any, ...]], str] | None) -> str:
    """How an error names a task: `label(args)`, else the function and its arguments (shortened)."""
    return label(args) if label is not None else f"{getattr(fn, '__name__', 'task')}{args!r}"[:120]


def validate_workers(workers: int | None) -> int:
    """None -> all usable CPUs; otherwise an int in [1, MAX_WORKERS] or ConfigError."""
    if workers is None:
        return default_workers()
    require_int_in("workers", workers, 1, MAX_WORKERS)
    return workers

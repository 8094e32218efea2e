"""A pool of local worker processes: the default executor of builds, raster caches and exports.

Results must be small (the build returns per-file metadata only), so nothing large reaches the parent process.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Final, NamedTuple

from tiwm_data.core.errors import WorkerDiedError
from tiwm_data.executors.base import R, describe_task, peek_shared, validate_workers

_PR_SET_PDEATHSIG: Final[int] = 1


#: In a pool worker: the argument objects its tasks share, by slot (a spawned worker serves one pool).
_worker_shared: dict[int, Any] = {}


def _init_worker(parent_pid: int, shared: tuple[Any, ...] = ()) -> None:
    """Worker start-up: leave Ctrl-C to the parent, and die with it (Linux) instead of lingering;
    keep the pool's shared argument objects for `_call_with_shared`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent died before prctl took effect
    _worker_shared.clear()
    _worker_shared.update(enumerate(shared))


class _SharedArg(NamedTuple):
    """Stands in a task's arguments for the shared object in `slot` (a few dozen bytes pickled)."""

    slot: int


def _call_with_shared(fn: Callable[..., R], *args: Any) -> R:
    """In a pool worker: `fn` with every `_SharedArg` replaced by the object it stands for."""
    return fn(*(_worker_shared[a.slot] if isinstance(a, _SharedArg) else a for a in args))


class LocalProcessExecutor:
    """A pool of local worker processes (spawned: no inherited threads or locks).

    At most `workers` tasks are submitted at a time: a million-part build holds no million futures,
    and on Ctrl-C/SIGTERM (workers ignore SIGINT; the parent stops the pool) only the tasks already
    running finish, at most one per worker. Workers are killed if the parent dies.

    Argument objects that the first two tasks both pass (the build's source with its 15,000 log
    names, the raster cache's config) are pickled once per worker, at its start-up, not into every
    task (at 7,200 logs that was 1.7 ms and 389 kB a task through the pipes): a task passing the
    same object sends a placeholder that the worker swaps back, so the tasks of one worker share one
    copy, as a sequential run does. Objects first seen later go with their task; errors name tasks
    by their real arguments.
    """

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = validate_workers(workers)

    def map_unordered(self, fn: Callable[..., R], tasks: Iterable[tuple[Any, ...]], *,
                      label: Callable[[tuple[Any, ...]], str] | None = None) -> Iterator[R]:
        shared, pending_args = peek_shared(tasks)
        slots = {id(value): slot for slot, value in enumerate(shared)}  # ids stay valid: `shared` holds them
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=context, initializer=_init_worker,
            initargs=(os.getpid(), shared),  # pickled once per worker process, when it starts
        )
        in_flight: dict[Future[R], tuple[Any, ...]] = {}

        def submit(args: tuple[Any, ...]) -> Future[R]:
            if not shared:
                return pool.submit(fn, *args)
            sent = (_SharedArg(slots[id(a)]) if id(a) in slots else a for a in args)
            return pool.submit(_call_with_shared, fn, *sent)

        try:
            def refill() -> None:
                while len(in_flight) < self.workers:
                    args = next(pending_args, None)
                    if args is None:
                        return
                    in_flight[submit(args)] = args

            refill()
            while in_flight:
                done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for future in done:
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        raise _worker_died(fn, list(in_flight.values()), label) from None
                    del in_flight[future]
                    yield result
                refill()
        finally:
            for future in in_flight:
                future.cancel()
            pool.shutdown(wait=True, cancel_futures=True)


def _worker_died(fn: Callable[..., Any], running: list[tuple[Any, ...]],
                 label: Callable[[tuple[Any, ...]], str] | None) -> WorkerDiedError:
    # The pool cannot say which worker died, nor why: every task that was running is named.
    names = ", ".join(describe_task(fn, args, label) for args in running)
    return WorkerDiedError(
        f"a worker process died while running {names} (killed by a signal, e.g. by the OOM killer when "
        "memory ran out); re-run to resume, with fewer --workers if memory is short"
    )

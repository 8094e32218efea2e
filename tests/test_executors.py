"""The local process pool sends an argument object its tasks share once per worker, not once per task,
and still names a dead worker's tasks by their real arguments; Ray's `workers` is derived, not stored."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import pytest

from tiwm_data.core.errors import WorkerDiedError
from tiwm_data.executors.base import default_workers, peek_shared, worth_sharing
from tiwm_data.executors.local import LocalProcessExecutor
from tiwm_data.executors.sequential import SequentialExecutor


def _count(log: str, event: str) -> None:
    with open(log, "a") as f:  # one short line per write: appends from several processes stay whole
        f.write(f"{event} {os.getpid()}\n")


def _unpickle(log: str, name: str, values: tuple[int, ...]) -> Counted:
    _count(log, "unpickle")
    return Counted(log, name, values)


class Counted:
    """An argument object that logs every pickling (in the parent) and unpickling (in a worker)."""

    def __init__(self, log: str, name: str, values: tuple[int, ...]) -> None:
        self.log, self.name, self.values = log, name, values

    def __reduce__(self) -> tuple[Any, ...]:
        _count(self.log, "pickle")
        return _unpickle, (self.log, self.name, self.values)


def _events(log: Path, event: str) -> list[str]:
    return [line.split()[1] for line in log.read_text().splitlines() if line.split()[0] == event]


def _value_at(shared: Counted, index: int) -> tuple[int, int]:
    return shared.values[index], os.getpid()


def _with_own(shared: Counted, own: list[int], index: int, other: Counted | None) -> int:
    return shared.values[index] + sum(own) + (other.values[index] if other is not None else 0)


def _kill_at(shared: Counted, index: int) -> int:
    if index == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    return shared.values[index]


def test_a_shared_argument_is_pickled_once_per_worker_not_per_task(tmp_path: Path) -> None:
    log = tmp_path / "pickles.log"
    shared = Counted(str(log), "logs", tuple(range(100, 120)))
    results = list(LocalProcessExecutor(2).map_unordered(_value_at, [(shared, i) for i in range(20)]))
    assert sorted(value for value, _ in results) == list(range(100, 120))
    worker_pids = {str(pid) for _, pid in results}
    pickles, unpickles = _events(log, "pickle"), _events(log, "unpickle")
    # Once per worker process started (both may start even if one runs every task), not 20 times.
    assert 1 <= len(pickles) == len(unpickles) <= 2
    assert set(pickles) == {str(os.getpid())}
    assert worker_pids <= set(unpickles) and len(set(unpickles)) == len(unpickles)


def test_arguments_that_differ_per_task_or_first_appear_later_still_arrive(tmp_path: Path) -> None:
    log = str(tmp_path / "pickles.log")
    shared = Counted(log, "a", tuple(range(20)))
    later = Counted(log, "b", tuple(range(1000, 1020)))  # first passed by task 10: sent with each task
    tasks = [(shared, [i, i], i, later if i >= 10 else None) for i in range(20)]
    expected = sorted(i + 2 * i + (1000 + i if i >= 10 else 0) for i in range(20))
    assert sorted(LocalProcessExecutor(2).map_unordered(_with_own, tasks)) == expected
    assert sorted(SequentialExecutor().map_unordered(_with_own, tasks)) == expected


def test_a_single_task_and_no_tasks() -> None:
    assert list(LocalProcessExecutor(2).map_unordered(abs, [([-3],)][:0])) == []
    assert list(LocalProcessExecutor(2).map_unordered(sum, [([1, 2],)])) == [3]


def test_only_objects_both_first_tasks_pass_are_shared() -> None:
    source, config = object(), {"size": 64}
    first = (source, [1], 3, "out", None, 2.5, b"x", True, config)
    second = (source, [1], 4, "out", None, 2.5, b"x", True, config)
    third = (source, [2], 5, "out", None, 2.5, b"x", True, config)
    shared, tasks = peek_shared(iter([first, second, third]))
    assert shared == (source, config)  # not the first task's own list, nor scalars
    assert list(tasks) == [first, second, third]  # the peeked tasks come back, in order
    assert peek_shared([(source, source), (source,)])[0] == (source,)
    assert peek_shared([first])[0] == () and list(peek_shared([])[1]) == []
    assert not any(worth_sharing(v) for v in (None, "s", b"b", 1, 1.5, False))
    assert all(worth_sharing(v) for v in ((1,), [1], {}, object()))


def test_a_dead_worker_names_its_tasks_by_their_real_arguments(tmp_path: Path) -> None:
    shared = Counted(str(tmp_path / "pickles.log"), "cfg", tuple(range(6)))
    tasks = [(shared, i) for i in range(6)]
    # `args[0].name` fails on a placeholder: the label must see the object itself.
    with pytest.raises(WorkerDiedError, match=r"worker process died while running .*task 3 of cfg"):
        list(LocalProcessExecutor(2).map_unordered(_kill_at, tasks, label=lambda args: f"task {args[1]} of "
                                                   f"{args[0].name}"))


def test_ray_workers_is_derived_from_the_request_or_the_instance() -> None:
    pytest.importorskip("ray")
    from tiwm_data.executors.ray import RayExecutor

    assert RayExecutor(3).workers == 3
    executor = RayExecutor()
    with pytest.raises(AttributeError):
        executor.workers = 5  # type: ignore[misc]
    import ray

    if not ray.is_initialized():
        assert executor.workers == default_workers()
        assert RayExecutor(address="10.0.0.1:6379").workers == 0

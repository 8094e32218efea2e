"""The Ray executor: the same `map_unordered` as the local pool, with tasks on a Ray cluster
(docs/cluster.md). Ray is an optional extra (`pip install 'tiwm[ray]'`), imported only when this
executor is built."""

from __future__ import annotations

import logging
import socket
import sys
from collections.abc import Callable, Iterable, Iterator
from types import ModuleType
from typing import Any, Final, TypeVar

from tiwm_data.core.checks import require_int
from tiwm_data.core.errors import ConfigError, WorkerDiedError, one_line
from tiwm_data.core.version import package_code_sha256
from tiwm_data.executors.base import default_workers, describe_task, peek_shared, validate_workers

R = TypeVar("R")

#: Times Ray re-runs a task whose worker died (not one that raised: that is the task's own error).
DEFAULT_MAX_RETRIES: Final[int] = 2
#: Object store of a local instance: results are per-file metadata, so a small store is plenty
#: (Ray's default takes 30 % of memory in /dev/shm).
LOCAL_OBJECT_STORE_BYTES: Final[int] = 256 * 1024 * 1024
#: How long closing waits for cancelled or running tasks to end before it gives up on them.
SETTLE_TIMEOUT_S: Final[float] = 600.0


def run_checked(expected_code_sha256: str, fn: Callable[..., R], *args: Any) -> R:
    """`fn(*args)` on a Ray worker, once its tiwm code is known to be the driver's."""
    mine = package_code_sha256()
    if mine != expected_code_sha256:
        raise ConfigError(f"a Ray worker on {socket.gethostname()} runs other tiwm code (tiwm_data sha256 "
                          f"{mine[:12]}) than the process that started the run ({expected_code_sha256[:12]}); "
                          "install the same tiwm on every node")
    return fn(*args)


def import_ray() -> ModuleType:
    """The `ray` module, or ConfigError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("executor ray: Ray is not installed; pip install 'tiwm[ray]' (or ray>=2.9)") from None
    return ray


class RayExecutor:
    """Ray tasks on a local instance (no `address`) or on the cluster at `address` ("auto": the one
    `ray start` made on this node).

        RayExecutor()                          a local Ray instance sized to this machine (or `workers`)
        RayExecutor(address="10.0.0.1:6379")   tasks on an existing cluster (`ray start --head` on one node)

    The local pool's guarantees (docs/cluster.md): results do not depend on where a task ran; at most
    `workers` tasks are in flight, so a million-part build holds no million object refs; a task that
    raises re-raises the same exception here; a worker that dies is retried `max_retries` times by Ray,
    then reported as a WorkerDiedError naming the task; leaving the loop waits for the tasks in flight
    and Ctrl-C kills them, so no task writes after the iterator is closed. Every node must see the
    output directory at the same path and run the same tiwm: each task first checks that its node's
    tiwm_data source hashes as this process's does, so a node with other code fails the task, named.

    Args:
        workers: at most this many tasks in flight; default: the local instance's CPUs (all usable
            CPUs of this machine) or the cluster's CPUs.
        address: a running cluster to join; None starts a local instance for the call.
        max_retries: re-runs of a task whose worker died.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None,
                 max_retries: int = DEFAULT_MAX_RETRIES) -> None:
        self._ray = import_ray()
        self._requested_workers = None if workers is None else validate_workers(workers)
        if address is not None and (not isinstance(address, str) or not address.strip()):
            raise ConfigError(f"ray address: must be host:port or 'auto', got {address!r}")
        self.address = address
        require_int("max_retries", max_retries, 0)
        self.max_retries = max_retries

    @property
    def workers(self) -> int:
        """At most this many tasks in flight: `workers` if given, else the CPUs of the Ray instance this
        process is connected to; not yet connected, those a local instance would get (all usable CPUs),
        or 0 for a cluster not yet joined (its size is unknown until then)."""
        if self._requested_workers is not None:
            return self._requested_workers
        if self._ray.is_initialized():
            return max(1, int(self._ray.cluster_resources().get("CPU", 1)))
        return default_workers() if self.address is None else 0

    def _connect(self) -> bool:
        """Start or join Ray unless this process already is connected; True if we did."""
        ray = self._ray
        if ray.is_initialized():
            return False
        common: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": True,
                                  "include_dashboard": False}
        try:
            if self.address is None:  # "local": a new instance even where `ray start` runs or RAY_ADDRESS is set
                ray.init(address="local", num_cpus=self.workers, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                         **common)
            else:
                ray.init(address=self.address, **common)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = "a local Ray instance" if self.address is None else f"the Ray cluster at {self.address}"
            raise ConfigError(f"executor ray: cannot start or join {where} ({one_line(exc)})") from None
        return True

    def map_unordered(self, fn: Callable[..., R], tasks: Iterable[tuple[Any, ...]], *,
                      label: Callable[[tuple[Any, ...]], str] | None = None) -> Iterator[R]:
        ray = self._ray
        started_here = self._connect()
        limit = self.workers  # connected: asks the cluster once, not at every refill
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(run_checked)
        code = package_code_sha256()
        shared, pending_args = peek_shared(tasks)
        in_flight: dict[Any, tuple[Any, ...]] = {}
        # The argument objects the tasks share (a source with its list of 15,000 logs, a raster config) go
        # to the object store once, not pickled into every task; any other argument goes with its task, so
        # that Ray frees it when the task ends (the export's per-map feature lists, say).
        refs = {id(value): ray.put(value) for value in shared}  # ids stay valid: `shared` holds the objects

        def by_ref(value: Any) -> Any:
            return refs.get(id(value), value)

        try:
            def refill() -> None:
                while len(in_flight) < limit:
                    args = next(pending_args, None)
                    if args is None:
                        return
                    in_flight[remote.remote(code, fn, *(by_ref(a) for a in args))] = args

            refill()
            while in_flight:
                done, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in done:
                    args = in_flight.pop(ref)
                    yield self._result(ref, fn, args, label)
                refill()
        finally:
            interrupted = sys.exc_info()[0] in (KeyboardInterrupt, SystemExit)
            if started_here and interrupted:
                ray.shutdown()  # our own instance: stopping it kills its workers, no cancel needed
            else:
                self._settle(list(in_flight), kill=interrupted)
                if started_here:
                    ray.shutdown()

    def _result(self, ref: Any, fn: Callable[..., R], args: tuple[Any, ...],
                label: Callable[[tuple[Any, ...]], str] | None) -> R:
        ray = self._ray
        try:
            result: R = ray.get(ref)
            return result
        except ray.exceptions.RayTaskError as exc:
            cause = exc.cause
            if isinstance(cause, BaseException):  # the task's own exception, as the local pool raises it
                raise cause from None
            raise
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError,
                ray.exceptions.OutOfMemoryError,  # Ray's own memory monitor killed the task
                ray.exceptions.RaySystemError) as exc:
            raise WorkerDiedError(
                f"a Ray worker died while running {describe_task(fn, args, label)} ({one_line(exc)}; "
                f"{self.max_retries} retries spent; e.g. a node lost or the OOM killer); re-run to resume"
            ) from None

    def _settle(self, refs: list[Any], kill: bool) -> None:
        """Wait for the tasks still in flight to end; with `kill` (Ctrl-C on a joined cluster), kill
        them first. (A local instance of ours is shut down instead: force-cancelling and then stopping
        it once made Ray's core abort with "an unexpected system state".)

        Without `kill` they run to the end, as the local pool lets its running tasks finish: Ray's
        gentle cancel would interrupt a running task mid-write, and at most `workers` are in flight.
        """
        if not refs:
            return
        ray = self._ray
        if kill:
            for ref in refs:
                ray.cancel(ref, force=True)
        ray.wait(refs, num_returns=len(refs), timeout=SETTLE_TIMEOUT_S)

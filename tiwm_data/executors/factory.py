"""An executor by name, for the command line and the build: the one module that knows every implementation."""

from __future__ import annotations

from typing import Final, Literal, TypeAlias, get_args

from tiwm_data.core.errors import ConfigError
from tiwm_data.executors.base import Executor, validate_workers
from tiwm_data.executors.local import LocalProcessExecutor
from tiwm_data.executors.sequential import SequentialExecutor

ExecutorName: TypeAlias = Literal["local", "sequential", "ray"]
EXECUTOR_NAMES: Final[tuple[ExecutorName, ...]] = get_args(ExecutorName)


def get_executor(name: ExecutorName, workers: int | None = None, ray_address: str | None = None) -> Executor:
    """An executor by name: "local" (process pool, default all cores), "sequential", or "ray" (a local
    Ray instance, or the cluster at `ray_address`; `tiwm_data.executors.ray`)."""
    if ray_address is not None and name != "ray":
        raise ConfigError(f"ray address {ray_address!r}: only for executor ray, not {name}")
    if name == "local":
        return LocalProcessExecutor(workers)
    if name == "sequential":
        validate_workers(workers)
        return SequentialExecutor()
    if name == "ray":
        from tiwm_data.executors.ray import RayExecutor  # optional extra: imported only when asked for

        return RayExecutor(workers, ray_address)
    raise ConfigError(f"executor: unknown executor {name!r}; known executors: {', '.join(EXECUTOR_NAMES)}")

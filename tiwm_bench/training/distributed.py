"""torchrun's process group for training: this process's rank and device, and the collectives that
make every rank stop together when one cannot go on (instead of the others waiting forever)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from tiwm_data.core.errors import ConfigError, OutputDirError, TiwmError


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job: rank, world size, whether we initialised torch.distributed."""

    rank: int
    world_size: int
    local_rank: int
    initialised_here: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"environment {name}={value!r}: expected an integer (as torchrun sets it)") from None


def setup_distributed(device: torch.device | None) -> tuple[DistContext, torch.device]:
    """Read torchrun's environment, pick the device and start the process group if needed."""
    world_size = env_int("WORLD_SIZE", 1)
    rank, local_rank = env_int("RANK", 0), env_int("LOCAL_RANK", 0)
    if device is None:
        device = torch.device(f"cuda:{local_rank}" if world_size > 1 else "cuda") if torch.cuda.is_available() \
            else torch.device("cpu")
    if world_size > 1 and device.type == "cuda" and device.index is None:
        device = torch.device("cuda", local_rank)  # one GPU per process
    initialised = False
    if world_size > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        initialised = True
    if world_size > 1:
        rank, world_size = dist.get_rank(), dist.get_world_size()
    return DistContext(rank, world_size, local_rank, initialised), device


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def all_ranks_agree(ctx: DistContext, device: torch.device, failure: TiwmError | None, run_dir: Path) -> None:
    """Raise `failure` if this rank failed, and an OutputDirError on the other ranks if any failed
    (under torchrun: instead of leaving them waiting at the next collective). A sync point."""
    ok = failure is None
    if ctx.enabled:
        flag = torch.tensor([0 if ok else 1], dtype=torch.int64, device=device)
        dist.all_reduce(flag)
        ok = ok and int(flag.item()) == 0
    if failure is not None:
        raise failure
    if not ok:
        raise OutputDirError(f"{run_dir}: another process of this torchrun job could not start the run "
                             "(its error says why)")

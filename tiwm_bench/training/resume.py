"""A training run's directory over its life: clearing an old run, writing run.json before the first
epoch, and loading a checkpoint back into the model, optimizer, scheduler and generators to resume."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import torch

from tiwm_bench.core.checkpoint import (
    CHECKPOINT_DIR,
    CHECKPOINT_FILE,
    LAST_CHECKPOINT,
    load_checkpoint,
    restore_rng_states,
)
from tiwm_bench.core.run_dir import METRICS_FILE, RUN_FILE, OwnedWrites, RunPlan, write_metrics
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.training.epoch import EpochRecord
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_data.core.errors import OutputDirError, one_line
from tiwm_data.storage.writer import atomic_write_json


def existing_epochs(run_dir: Path) -> int:
    """Epoch of last.pt (0 if there is none)."""
    last = run_dir / LAST_CHECKPOINT
    if not last.is_file():
        return 0
    return int(load_checkpoint(last)["epoch"])


def clear_run(run_dir: Path) -> None:
    """Delete the files a run writes (and nothing else) from `run_dir` (--overwrite): run.json,
    metrics.jsonl, last.pt and checkpoints/epoch-NNN.pt (checkpoints/ itself once empty)."""
    for name in (RUN_FILE, METRICS_FILE, LAST_CHECKPOINT):
        (run_dir / name).unlink(missing_ok=True)
    checkpoints = run_dir / CHECKPOINT_DIR
    if checkpoints.is_dir() and not checkpoints.is_symlink():
        for path in checkpoints.iterdir():
            if CHECKPOINT_FILE.fullmatch(path.name) and path.is_file() and not path.is_symlink():
                path.unlink()
        with contextlib.suppress(OSError):  # it holds files of someone else: they stay
            checkpoints.rmdir()


def start_run(run_dir: Path, identity: dict[str, Any], plan: RunPlan, owned: OwnedWrites,
              history: list[dict[str, Any]]) -> None:
    """Rank 0, once every check has passed: clear the old run (plan "clear"), write run.json, make
    checkpoints/ and, on resume, bring metrics.jsonl up to the checkpoint (it may lag if the last
    run died in between). What did not exist is registered with `owned`."""
    if plan == "clear":
        clear_run(run_dir)
    owned.creating(run_dir / RUN_FILE)
    atomic_write_json(run_dir / RUN_FILE, identity)
    checkpoints = run_dir / CHECKPOINT_DIR
    owned.creating(checkpoints)
    try:
        checkpoints.mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{checkpoints}: cannot create ({exc.strerror or exc})") from None
    if history:
        write_metrics(run_dir, history)


def _check_state_keys(name: str, saved: dict[str, Any], current: dict[str, Any]) -> None:
    """Raise ValueError unless `saved` has the keys of `current` (a fresh object's state_dict)."""
    if set(saved) != set(current):
        raise ValueError(f"{name} state has keys {sorted(map(str, saved))}, expected {sorted(map(str, current))}")


def resume_from(path: Path, checkpoint: dict[str, Any], model: TIWM, optimizer: torch.optim.Optimizer,
                scheduler: torch.optim.lr_scheduler.LRScheduler, target: IntentTarget | None) -> list[EpochRecord]:
    """Load a checkpoint (`load_checkpoint`) into the run's objects and restore the generators.

    Returns:
        the records of the checkpoint's epochs, oldest first.

    Raises:
        OutputDirError: the checkpoint does not fit this run's model, optimizer or scheduler.
    """
    try:
        model.load_state_dict(checkpoint["model"])
        saved_optimizer, current_optimizer = checkpoint["optimizer"], optimizer.state_dict()
        _check_state_keys("optimizer", saved_optimizer, current_optimizer)
        groups = saved_optimizer["param_groups"]
        if not isinstance(groups, list) or len(groups) != len(current_optimizer["param_groups"]) or not all(
                isinstance(group, dict) for group in groups):
            raise ValueError("optimizer param_groups do not match the run's")
        for group, current in zip(groups, current_optimizer["param_groups"], strict=True):
            _check_state_keys("optimizer param group", group, current)
        states = saved_optimizer["state"]
        if not isinstance(states, dict) or not all(
                isinstance(state, dict) and all(isinstance(v, torch.Tensor) for v in state.values())
                for state in states.values()):
            raise ValueError("optimizer state holds more than tensors")
        optimizer.load_state_dict(saved_optimizer)
        saved_scheduler = checkpoint["scheduler"]
        _check_state_keys("scheduler", saved_scheduler, scheduler.state_dict())
        if any(fn is not None for fn in saved_scheduler.get("lr_lambdas") or ()):
            raise ValueError("scheduler lr_lambdas must be None")
        scheduler.load_state_dict(saved_scheduler)
        if target is not None:
            target.load_state_dict(checkpoint["intent_target"])
        history = [EpochRecord.from_dict(line) for line in checkpoint["metrics"]]
        restore_rng_states(checkpoint["rng"])
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise OutputDirError(f"{path}: does not fit this run ({one_line(exc)}); pass --overwrite to start over") \
            from None
    return history

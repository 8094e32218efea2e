"""Train one TIWM variant (paper §IV-A): AdamW, warmup + cosine decay, a checkpoint every epoch.

    from tiwm_bench.train import train_variant
    result = train_variant("data/synth", "future-no-intent", "cpu", "runs/fni")
    result.final["val_ade_m"]

Run directory (everything written atomically, by rank 0 only):

    OUT/run.json                    what defines the run: variant, profile, model + train configs,
                                    dataset path + content hash, seed, epochs, sample limits, the
                                    training-split statistics the model normalizes with
    OUT/metrics.jsonl               one JSON line per finished epoch (see `EPOCH_FIELDS`)
    OUT/checkpoints/epoch-NNN.pt    model, optimizer, scheduler, RNG states, epoch, metrics so far
    OUT/last.pt                     a plain copy of the newest epoch checkpoint (no symlink)

Checkpoints (format `CHECKPOINT_FORMAT`) hold tensors and plain data only and are read with the
weights-only unpickler (`tiwm_bench.checkpoint`): a file from elsewhere cannot run code, and any
file that is not such a checkpoint is refused with one line naming it. Rank 0 holds the run
directory's lock (`tiwm_bench.run_dir.owned_output_dir`) from before its first write to the end;
everything that can refuse the run (options, dataset, directory, the checkpoint to resume) is
checked before run.json is written, and a run that fails before its first checkpoint removes
what it wrote (and the directory, if it created it), so it leaves nothing behind.

Determinism and resume: the weights are initialised from `seed`; every epoch reseeds the Python,
numpy and torch generators from (seed, epoch) and shuffles with `DistributedSampler(seed, epoch)` (or,
with `anchors_per_group` > 1, `tiwm_bench.batching.GroupedBatchSampler(seed, epoch)`),
so epoch e consumes the same samples and dropout masks whether it follows epoch e-1 in the same
process or in a resumed one. On CPU `torch.use_deterministic_algorithms(True)` is on during the run,
so the same seed gives the same loss curve bit for bit, and `resume=True` after an interruption
ends at the same weights and the same metrics.jsonl (except the wall-clock fields
`WALL_CLOCK_FIELDS`) as an uninterrupted run. metrics.jsonl is rewritten from the checkpoint's
record after each checkpoint, so it never runs ahead of the newest checkpoint.

Under `torchrun` (WORLD_SIZE > 1) the run initialises `torch.distributed` (nccl on GPU, gloo on
CPU), wraps the model in DistributedDataParallel and shards every epoch with a DistributedSampler;
the profile's batch size is per process. Validation runs on rank 0 over the whole split.
"""

from __future__ import annotations

import math
import os
import sys
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset
from tqdm import tqdm

from tiwm_bench.batching import GroupedBatchSampler, dedupe_frames, sample_frame_keys, scenario_groups
from tiwm_bench.checkpoint import (
    CHECKPOINT_DIR,
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    LAST_CHECKPOINT,
    checkpoint_bytes,
    checkpoint_name,
    load_checkpoint,
    plain_state,
    restore_rng_states,
    rng_states,
)
from tiwm_bench.diagnostics import effective_rank, ego_speed_mps, mean_pairwise_cosine, ridge_probe_r2
from tiwm_bench.inference import predict_loader
from tiwm_bench.intent_target import IntentTarget
from tiwm_bench.losses import ego_motion_loss, intent_loss, trajectory_loss
from tiwm_bench.metrics import MetricInputError, evaluate_planning, per_mode_l2_m
from tiwm_bench.model import TIWM, history_features, prepare_rasters
from tiwm_bench.profiles import Profile, TrainConfig, get_profile
from tiwm_bench.run_dir import (
    METRICS_FILE,
    RUN_FILE,
    OwnedWrites,
    owned_output_dir,
    plan_run_dir,
    read_metrics,
    write_metrics,
)
from tiwm_bench.seeding import deterministic, epoch_seed, seed_everything
from tiwm_bench.variants import VariantSpec, build_model, get_variant, variant_model_config
from tiwm_data.checks import is_int
from tiwm_data.dataset import open_dataset
from tiwm_data.errors import ConfigError, OutputDirError, TiwmError, one_line
from tiwm_data.loaders import RasterSampleDataset
from tiwm_data.samples import input_frame_indices
from tiwm_data.writer import atomic_write_bytes, atomic_write_json

__all__ = [
    "CHECKPOINT_FORMAT",
    "EPOCH_FIELDS",
    "RUN_FORMAT",
    "WALL_CLOCK_FIELDS",
    "RunResult",
    "TrainingError",
    "checkpoint_name",
    "load_checkpoint",
    "read_metrics",
    "run_identity",
    "train_variant",
]

RUN_FORMAT: Final[str] = "tiwm-run-1"
#: Keys of every metrics.jsonl line. val_* are the MAX protocol on the highest-weight mode
#: (means over validation samples, metres); "val" holds every protocol's mean and std.
#: Diagnostics (see `tiwm_bench.diagnostics`): train_intent_share = intent / total loss;
#: intent_grad_ratio = ‖∇ intent term‖ / ‖∇ trajectory term‖ on the tokenizer's parameters
#: (encoder, projection, token learner), mean over `GRAD_PROBE_STEPS` steps of the epoch (None
#: without intent loss or under DDP); token_* and speed_probe_r2 on the validation samples' T_t
#: flattened to (S, N·D); val_mode_accuracy = share of samples whose highest-weight mode is the
#: best-of-K mode.
EPOCH_FIELDS: Final[tuple[str, ...]] = (
    "epoch", "steps", "learning_rate", "train_loss", "train_traj_loss", "train_intent_loss",
    "train_intent_share", "intent_grad_ratio", "train_ego_motion_loss",
    "val_ade_m", "val_fde_m", "val_l2_1s_m", "val_l2_2s_m", "val_l2_3s_m", "val", "val_min_ade_m",
    "val_mode_accuracy", "token_mean_cosine", "token_effective_rank", "speed_probe_r2",
    "train_samples", "samples_per_s", "train_wall_s", "wall_s",
)
#: Steps per epoch (evenly spaced) at which the gradient-norm ratio is measured.
GRAD_PROBE_STEPS: Final[int] = 4
#: Floor of the per-step target spread σ (metres): the lateral offset at 0.5 s spreads by a few
#: centimetres on straight roads; dividing errors by that would make them dominate the loss.
MIN_TARGET_STD_M: Final[float] = 0.1
#: The fields that depend on the machine's speed, not on the computation.
WALL_CLOCK_FIELDS: Final[frozenset[str]] = frozenset({"samples_per_s", "train_wall_s", "wall_s"})


class TrainingError(TiwmError):
    """Training cannot go on (a non-finite loss); the message names the epoch and step."""


@dataclass(frozen=True)
class RunResult:
    """What `train_variant` returns.

    Attributes:
        run_dir: the run directory.
        variant: variant name.
        profile: profile name.
        epochs: epochs of the run (all finished).
        start_epoch: epochs that were already done when this call began (0: a fresh run).
        final: the last metrics.jsonl line (see `EPOCH_FIELDS`).
        num_parameters: trainable parameters of the model.
    """

    run_dir: Path
    variant: str
    profile: str
    epochs: int
    start_epoch: int
    final: dict[str, Any]
    num_parameters: int


def run_identity(variant: VariantSpec, profile: Profile, train: TrainConfig, dataset_path: Path,
                 content_hash: str, max_train_samples: int | None, max_val_samples: int | None,
                 normalization: dict[str, Any] | None = None) -> dict[str, Any]:
    """The run.json document: everything that decides the run's result (JSON-ready)."""
    return {
        "format": RUN_FORMAT,
        "variant": asdict(variant),
        "profile": profile.name,
        "profile_description": profile.description,
        "raster_size_px": profile.raster_size_px,
        "model_config": asdict(profile.model),
        "train_config": asdict(train),
        "dataset": {"path": str(dataset_path), "content_hash": content_hash},
        "seed": train.seed,
        "epochs": train.epochs,
        "max_train_samples": max_train_samples,
        "max_val_samples": max_val_samples,
        "normalization": normalization,
    }


def _base_and_indices(dataset: Dataset) -> tuple[RasterSampleDataset, np.ndarray]:
    """The `RasterSampleDataset` under `dataset` (itself or a `Subset` of it) and the indices into it."""
    if isinstance(dataset, Subset):
        return dataset.dataset, np.asarray(dataset.indices, dtype=np.int64)
    return dataset, np.arange(len(dataset))


def training_statistics(dataset: Dataset) -> dict[str, list]:
    """Per-step mean and spread of the training targets (x_m, y_m) and of the ego history
    features, over the samples of `dataset` (a `RasterSampleDataset` or a `Subset` of one).

    Returns JSON-ready lists: target_mean_xy_m (future_steps × 2), target_std_xy_m (future_steps
    × 2, one σ per step for both axes: √((σ_x² + σ_y²) / 2), floored at `MIN_TARGET_STD_M`),
    ego_feature_mean, ego_feature_std ((history_frames - 1) · 4; floored at the same value).

    One σ per step, not per axis: the lateral spread is 20-50× smaller than the longitudinal
    one, and dividing each axis by its own σ made lateral centimetres outweigh longitudinal
    metres in the loss (measured on the cpu profile: val ADE 3.68 m after 2 epochs), while the
    ADE weighs both alike.
    """
    base, indices = _base_and_indices(dataset)
    targets = base.target_poses[indices, :, :2].astype(np.float64)
    features = history_features(torch.from_numpy(base.history_poses[indices]).double()).numpy()
    return {
        "target_mean_xy_m": targets.mean(axis=0).tolist(),
        "target_std_xy_m": np.repeat(np.maximum(np.sqrt(targets.var(axis=0).mean(axis=1)), MIN_TARGET_STD_M)[:, None],
                                     2, axis=1).tolist(),
        "ego_feature_mean": features.mean(axis=0).tolist(),
        "ego_feature_std": np.maximum(features.std(axis=0), MIN_TARGET_STD_M).tolist(),
    }


def apply_normalization(model: TIWM, normalization: dict[str, Any] | None) -> None:
    """Load `training_statistics` into the model's normalization buffers (no-op for None)."""
    if normalization is None:
        return
    t = {k: torch.tensor(v, dtype=torch.float32) for k, v in normalization.items()}
    model.set_normalization(t["target_mean_xy_m"], t["target_std_xy_m"], t["ego_feature_mean"],
                            t["ego_feature_std"])


def lr_factor(step: int, total_steps: int, warmup_steps: int, schedule: str, min_ratio: float) -> float:
    """Learning rate at optimizer step `step` (0-based) as a fraction of the peak.

    Linear warmup from 1/(warmup_steps) to 1 over the first `warmup_steps` steps, then "cosine"
    from 1 down to `min_ratio` at `total_steps` (or "constant" 1).
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


# --- process setup ---------------------------------------------------------------------------

@dataclass(frozen=True)
class _Dist:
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


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"environment {name}={value!r}: expected an integer (as torchrun sets it)") from None


def _setup_distributed(device: torch.device | None) -> tuple[_Dist, torch.device]:
    """Read torchrun's environment, pick the device and start the process group if needed."""
    world_size = _env_int("WORLD_SIZE", 1)
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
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
    return _Dist(rank, world_size, local_rank, initialised), device


def _barrier(ctx: _Dist) -> None:
    if ctx.enabled:
        dist.barrier()


def _all_ranks_agree(ctx: _Dist, device: torch.device, failure: TiwmError | None, run_dir: Path) -> None:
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


# --- the model step --------------------------------------------------------------------------

class _TrainStep(nn.Module):
    """The model's forward pass as a module that returns a tuple, so that DDP sees all of it.

    forward(distinct frames (U, C, S, S) float, frame index (B, F), history poses (B, F, 3)) ->
    (trajectories, mode_logits, intent, ego motion (B, (F-1)·4) from `TIWM.ego_motion` or None).
    """

    def __init__(self, model: TIWM) -> None:
        super().__init__()
        self.model = model

    def forward(self, frames: torch.Tensor, frame_index: torch.Tensor, history_poses: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        out = self.model(frames, history_poses, frame_index=frame_index)
        motion = None if self.model.ego_motion is None else self.model.ego_motion(out.belief)
        return out.trajectories, out.mode_logits, out.intent, motion


def strided_indices(num_samples: int, max_samples: int) -> list[int]:
    """`max_samples` indices spread evenly over [0, num_samples): floor(i · num_samples / max_samples).

    Samples are ordered by scenario, so an even stride takes a few samples of every scenario
    (the first N would take all samples of the first few scenarios only).
    """
    count = min(num_samples, max_samples)
    return [i * num_samples // count for i in range(count)]


def _limit(dataset: RasterSampleDataset, max_samples: int | None, anchors_per_group: int = 1) -> Dataset:
    """`max_samples` samples drawn with an even stride (all if None); with anchors_per_group G > 1
    the stride runs over groups of G consecutive anchors, so the subset keeps frames to share."""
    if max_samples is None or max_samples >= len(dataset):
        return dataset
    if anchors_per_group == 1:
        return Subset(dataset, strided_indices(len(dataset), max_samples))
    groups = scenario_groups(dataset.scenario_ids, anchors_per_group)
    picked = [groups[i] for i in strided_indices(len(groups), -(-max_samples // anchors_per_group))]
    return Subset(dataset, np.concatenate(picked)[:max_samples].tolist())


def _check_limit(name: str, value: int | None) -> None:
    if value is not None and (not is_int(value) or value < 1):
        raise ConfigError(f"{name}: must be None or an integer >= 1, got {value!r}")


def _validate(model: TIWM, loader: DataLoader, input_size_px: int, device: torch.device) -> dict[str, Any]:
    """MAX/AVG metrics of the highest-weight mode over the loader's samples, best-of-K, mode
    accuracy and the token diagnostics."""
    predictions = predict_loader(model, loader, input_size_px, device, with_tokens=True)
    metrics = evaluate_planning(predictions.best_mode_xy_m(), predictions.target_xy_m).to_dict()
    per_mode_ade = per_mode_l2_m(predictions.modes_xy_m, predictions.target_xy_m).mean(axis=2)  # (S, K)
    tokens = predictions.belief_tokens
    base, _ = _base_and_indices(loader.dataset)
    scenario_ids = np.array([base.scenario_ids[i] for i in predictions.index])  # "index" is the base dataset's
    return {
        "val": metrics,
        "val_min_ade_m": float(per_mode_ade.min(axis=1).mean()),
        "val_mode_accuracy": float((per_mode_ade.argmin(axis=1) == predictions.mode_weights.argmax(axis=1)).mean()),
        "token_mean_cosine": mean_pairwise_cosine(tokens),
        "token_effective_rank": effective_rank(tokens),
        # penalty = number of features: with N·D features and ~600 fitting samples, a weaker
        # penalty interpolates the fitting half and the held-out R² says nothing
        "speed_probe_r2": ridge_probe_r2(tokens, ego_speed_mps(predictions.history_poses, base.spec.step_s),
                                         scenario_ids, alpha=float(tokens.shape[1])),
    }


def _existing_epochs(run_dir: Path) -> int:
    """Epoch of last.pt (0 if there is none)."""
    last = run_dir / LAST_CHECKPOINT
    if not last.is_file():
        return 0
    return int(load_checkpoint(last)["epoch"])


def _clear_run(run_dir: Path) -> None:
    """Delete the files a run writes (and nothing else) from `run_dir` (--overwrite): run.json,
    metrics.jsonl, last.pt and checkpoints/epoch-NNN.pt (checkpoints/ itself once empty)."""
    for name in (RUN_FILE, METRICS_FILE, LAST_CHECKPOINT):
        (run_dir / name).unlink(missing_ok=True)
    checkpoints = run_dir / CHECKPOINT_DIR
    if checkpoints.is_dir() and not checkpoints.is_symlink():
        for path in checkpoints.iterdir():
            if CHECKPOINT_FILE.fullmatch(path.name) and path.is_file() and not path.is_symlink():
                path.unlink()
        try:
            checkpoints.rmdir()
        except OSError:
            pass  # it holds files of someone else: they stay


def _start_run(run_dir: Path, identity: dict[str, Any], plan: str, owned: OwnedWrites,
               history: list[dict[str, Any]]) -> None:
    """Rank 0, once every check has passed: clear the old run (plan "clear"), write run.json, make
    checkpoints/ and, on resume, bring metrics.jsonl up to the checkpoint (it may lag if the last
    run died in between). What did not exist is registered with `owned`."""
    if plan == "clear":
        _clear_run(run_dir)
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


def _resume_from(path: Path, checkpoint: dict[str, Any], model: TIWM, optimizer: torch.optim.Optimizer,
                 scheduler: torch.optim.lr_scheduler.LRScheduler, target: IntentTarget | None) -> None:
    """Load a checkpoint (`load_checkpoint`) into the run's objects and restore the generators.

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
        for group, current in zip(groups, current_optimizer["param_groups"]):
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
        restore_rng_states(checkpoint["rng"])
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise OutputDirError(f"{path}: does not fit this run ({one_line(exc)}); pass --overwrite to start over") \
            from None


def _epoch_loader(dataset: Dataset, train: TrainConfig, ctx: _Dist, shuffle: bool, num_workers: int,
                  device: torch.device
                  ) -> tuple[DataLoader, DistributedSampler | GroupedBatchSampler | None, torch.Generator]:
    generator = torch.Generator()
    generator.manual_seed(train.seed)
    common = {"num_workers": num_workers, "pin_memory": device.type == "cuda", "persistent_workers": num_workers > 0}
    if shuffle and train.anchors_per_group > 1:
        base, indices = _base_and_indices(dataset)
        batches = GroupedBatchSampler(scenario_groups([base.scenario_ids[i] for i in indices], train.anchors_per_group),
                                      train.batch_size, train.seed, ctx.rank, ctx.world_size)
        return DataLoader(dataset, batch_sampler=batches, **common), batches, generator
    sampler = DistributedSampler(dataset, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True,
                                 seed=train.seed, drop_last=False) if shuffle else None
    loader = DataLoader(dataset, batch_size=train.batch_size, sampler=sampler, shuffle=False, generator=generator,
                        **common)
    return loader, sampler, generator


def train_variant(data: str | Path, variant: str | VariantSpec, profile: str | Profile, out_dir: str | Path, *,
                  epochs: int | None = None, seed: int | None = None, resume: bool = False,
                  overwrite: bool = False, device: str | torch.device | None = None, progress: bool = True,
                  num_workers: int = 0, max_train_samples: int | None = None,
                  max_val_samples: int | None = None) -> RunResult:
    """Train `variant` with `profile` on the dataset at `data`, writing the run to `out_dir`.

    Args:
        data: dataset directory (raster cache used when built, else rasterized on the fly).
        variant: a `VariantSpec` or a registry name (`VARIANT_NAMES`).
        profile: a `Profile` or a registry name (`PROFILE_NAMES`).
        out_dir: run directory (created).
        epochs: override the profile's epoch count (the cosine decay spans the run's steps).
        seed: override the profile's seed.
        resume: continue the run in `out_dir` from its last checkpoint (a finished run is just
            reported; an empty `out_dir` starts a fresh one).
        overwrite: replace whatever run `out_dir` holds.
        device: torch device; None picks cuda when available, else cpu.
        progress: show a tqdm bar with samples/s on stderr (rank 0).
        num_workers: DataLoader worker processes.
        max_train_samples: train on the first this many training samples only (None: the
            profile's limit, which is None = all except for `smoke`).
        max_val_samples: validate on the first this many validation samples only (likewise).

    Raises:
        ConfigError: unknown variant/profile or a bad option.
        OutputDirError: `out_dir` holds another run or this run without `resume`/`overwrite`,
            another process holds its lock, or its last.pt is not a tiwm checkpoint of this run.
        TrainingError: the loss became NaN or infinite (the last good checkpoint stays).
        DatasetError: the dataset cannot be read.
    """
    spec = get_variant(variant) if isinstance(variant, str) else variant
    prof = get_profile(profile) if isinstance(profile, str) else profile
    overrides: dict[str, Any] = {}
    if epochs is not None:
        overrides["epochs"] = epochs
    if seed is not None:
        overrides["seed"] = seed
    train = TrainConfig(**{**asdict(prof.train), **overrides}) if overrides else prof.train
    prof = replace(prof, model=variant_model_config(prof.model, spec))  # the model this variant builds
    if resume and overwrite:
        raise ConfigError("resume and overwrite: pass one of them, not both")
    _check_limit("max_train_samples", max_train_samples)
    _check_limit("max_val_samples", max_val_samples)
    max_train_samples = prof.max_train_samples if max_train_samples is None else max_train_samples
    max_val_samples = prof.max_val_samples if max_val_samples is None else max_val_samples
    if not is_int(num_workers) or num_workers < 0:
        raise ConfigError(f"num_workers: must be an integer >= 0, got {num_workers!r}")
    run_dir = Path(out_dir)
    dataset = open_dataset(data)
    train_set = _limit(RasterSampleDataset(data, split="train"), max_train_samples, train.anchors_per_group)
    val_set = _limit(RasterSampleDataset(data, split="val"), max_val_samples)
    normalization = training_statistics(train_set) if prof.model.target_normalization or prof.model.ego_status \
        or prof.model.ego_motion_head else None
    identity = run_identity(spec, prof, train, dataset.path, dataset.content_hash, max_train_samples,
                            max_val_samples, normalization)

    ctx, dev = _setup_distributed(torch.device(device) if device is not None else None)
    try:
        with ExitStack() as stack:
            failure: TiwmError | None = None
            owned = OwnedWrites(run_dir, [])  # other ranks write nothing
            plan = "fresh"
            try:
                if ctx.is_main:  # the one writer holds the lock from here to the end of the run
                    owned = stack.enter_context(owned_output_dir(run_dir))
                plan = plan_run_dir(run_dir, identity, resume, overwrite, _existing_epochs)
            except TiwmError as exc:
                failure = exc
            _all_ranks_agree(ctx, dev, failure, run_dir)  # every rank has looked before rank 0 writes
            with deterministic(dev.type == "cpu"):
                return _train(train_set, val_set, normalization, spec, prof, train, run_dir, identity, plan, owned,
                              ctx, dev, progress, num_workers)
    finally:
        if ctx.initialised_here:
            dist.destroy_process_group()


def _train(train_set: Dataset, val_set: Dataset, normalization: dict[str, Any] | None, spec: VariantSpec,
           prof: Profile, train: TrainConfig, run_dir: Path, identity: dict[str, Any], plan: str,
           owned: OwnedWrites, ctx: _Dist, device: torch.device, progress: bool, num_workers: int) -> RunResult:
    train_loader, sampler, generator = _epoch_loader(train_set, train, ctx, True, num_workers, device)
    base, _ = _base_and_indices(train_set)
    frame_keys = sample_frame_keys(base.scenario_ids, input_frame_indices(base.anchor_frames, base.spec))
    val_loader, _, _ = _epoch_loader(val_set, train, ctx, False, num_workers, device)

    seed_everything(train.seed)
    model = build_model(prof.model, spec)
    apply_normalization(model, normalization)
    model = model.to(device)
    target = IntentTarget(model, train.intent_target, train.intent_ema_decay) if spec.uses_intent_loss else None
    step_module: nn.Module = _TrainStep(model)
    if ctx.enabled:
        step_module = nn.parallel.DistributedDataParallel(
            step_module, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train.learning_rate, betas=train.adam_betas,
                                  eps=train.adam_eps, weight_decay=train.weight_decay)
    total_steps = len(train_loader) * train.epochs
    warmup_steps = round(train.warmup_fraction * total_steps)
    min_ratio = train.min_learning_rate / train.learning_rate
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: lr_factor(step, total_steps, warmup_steps, train.lr_schedule, min_ratio))

    history: list[dict[str, Any]] = []
    start_epoch = 0
    last = run_dir / LAST_CHECKPOINT
    if plan == "resume" and last.is_file():
        checkpoint = load_checkpoint(last, map_location=device)
        _resume_from(last, checkpoint, model, optimizer, scheduler, target)
        history = list(checkpoint["metrics"])
        start_epoch = checkpoint["epoch"]
    failure: TiwmError | None = None
    if ctx.is_main:  # nothing was written before this point (but the lock)
        try:
            _start_run(run_dir, identity, plan, owned, history)
        except TiwmError as exc:
            failure = exc
    _all_ranks_agree(ctx, device, failure, run_dir)

    num_parameters = sum(p.numel() for p in model.parameters() if p.requires_grad)
    for epoch in range(start_epoch + 1, train.epochs + 1):
        record = _run_epoch(epoch, step_module, model, target, frame_keys, optimizer, scheduler, train_loader,
                            sampler, generator, val_loader, spec, prof, train, ctx, device, progress)
        history.append(record)
        if ctx.is_main:
            checkpoint = {
                "format": CHECKPOINT_FORMAT, "epoch": epoch, "model": plain_state(model.state_dict()),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "rng": rng_states(),
                "intent_target": None if target is None else target.state_dict(),  # plain (or None: "online")
                "metrics": history, "variant": spec.name, "profile": prof.name,
                "model_config": asdict(prof.model), "train_config": asdict(train),
            }
            data_bytes = checkpoint_bytes(checkpoint)
            for path in (run_dir / CHECKPOINT_DIR / checkpoint_name(epoch), last, run_dir / METRICS_FILE):
                owned.creating(path)  # a no-op once kept, or for files that exist
            atomic_write_bytes(run_dir / CHECKPOINT_DIR / checkpoint_name(epoch), data_bytes)
            atomic_write_bytes(last, data_bytes)
            write_metrics(run_dir, history)
            owned.keep()  # the run can now be resumed: a later failure removes nothing
        _barrier(ctx)
    if not history:
        raise OutputDirError(f"{run_dir}: the run has no finished epoch")
    return RunResult(run_dir=run_dir, variant=spec.name, profile=prof.name, epochs=train.epochs,
                     start_epoch=start_epoch, final=history[-1], num_parameters=num_parameters)


def _tokenizer_parameters(model: TIWM) -> list[nn.Parameter]:
    """The parameters both loss terms reach: encoder, projection, token learner."""
    return [p for module in (model.encoder, model.projection, model.token_learner) for p in module.parameters()]


def _gradient_norm(term: torch.Tensor, parameters: list[nn.Parameter]) -> float:
    grads = torch.autograd.grad(term, parameters, retain_graph=True, allow_unused=True)
    return math.sqrt(sum(float(g.double().square().sum()) for g in grads if g is not None))


def _batch_frames(batch: dict[str, torch.Tensor], frame_keys: np.ndarray, input_size_px: int,
                  device: torch.device, crop_px: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's distinct frames, encoder-ready (U, C, S, S), and the index (B, F + 1) of each
    sample's frames among them (history frames, then t+0.5 s)."""
    positions, inverse = dedupe_frames(frame_keys[batch["index"].numpy()])
    flat = batch["rasters"].flatten(0, 1)
    frames = prepare_rasters(flat[torch.from_numpy(positions)].to(device, non_blocking=True), input_size_px, crop_px)
    return frames, torch.from_numpy(inverse).to(device)


def _run_epoch(epoch: int, step_module: nn.Module, model: TIWM, target: IntentTarget | None,
               frame_keys: np.ndarray, optimizer: torch.optim.Optimizer,
               scheduler: torch.optim.lr_scheduler.LRScheduler, loader: DataLoader,
               sampler: DistributedSampler | GroupedBatchSampler | None, generator: torch.Generator,
               val_loader: DataLoader,
               spec: VariantSpec, prof: Profile, train: TrainConfig, ctx: _Dist, device: torch.device,
               progress: bool) -> dict[str, Any]:
    """Train one epoch, validate on rank 0, return its metrics line."""
    started = time.perf_counter()
    seed_everything(epoch_seed(train.seed, epoch))
    generator.manual_seed(epoch_seed(train.seed, epoch))
    if sampler is not None:
        sampler.set_epoch(epoch)
    step_module.train()
    # Per-process sums (loss · samples) in float64; all-reduced at the end under DDP.
    sums = torch.zeros(5, dtype=torch.float64, device=device)  # total, traj, intent, ego motion, samples
    probe_steps = set(strided_indices(len(loader), GRAD_PROBE_STEPS)) \
        if spec.uses_intent_loss and not ctx.enabled else set()
    grad_ratios: list[float] = []
    target_std = model.target_std_xy_m
    samples_per_rank = sampler.num_samples if isinstance(sampler, GroupedBatchSampler) else \
        len(loader.dataset) if sampler is None else len(sampler)
    bar = tqdm(total=samples_per_rank * ctx.world_size,
               desc=f"{spec.name} epoch {epoch}/{train.epochs}", unit="sample", file=sys.stderr,
               disable=not progress or not ctx.is_main, leave=False, dynamic_ncols=True)
    try:
        for step, batch in enumerate(loader, start=1):
            frames, frame_index = _batch_frames(batch, frame_keys, prof.input_size_px, device,
                                                  prof.model.input_crop_px)
            target_xy_m = batch["target_poses"][..., :2].to(device, non_blocking=True)
            history_poses = batch["history_poses"].to(device, non_blocking=True)
            trajectories, mode_logits, intent, motion = step_module(frames, frame_index[:, :-1], history_poses)
            traj = trajectory_loss(trajectories, mode_logits, target_xy_m, weight=train.trajectory_loss_weight,
                                   smooth_l1_beta_m=train.smooth_l1_beta_m, target_std_xy_m=target_std,
                                   mode_label_temperature_m=train.mode_label_temperature_m,
                                   top1_weight=train.top1_loss_weight).total
            if target is not None:
                next_frames, next_index = torch.unique(frame_index[:, -1], return_inverse=True)
                target_tokens = target.tokens(frames[next_frames])[next_index]
                intent_term = intent_loss(intent, target_tokens, weight=spec.intent_loss_weight,
                                          reduction=train.intent_loss_reduction)
                if step - 1 in probe_steps:
                    parameters = _tokenizer_parameters(model)
                    traj_norm = _gradient_norm(traj, parameters)
                    grad_ratios.append(_gradient_norm(intent_term, parameters) / traj_norm if traj_norm > 0
                                       else math.inf)
            else:
                intent_term = torch.zeros((), device=device)
            if motion is not None:
                motion_term = ego_motion_loss(motion, model.ego_motion.z_scored(history_poses),
                                              train.ego_motion_loss_weight)
            else:
                motion_term = torch.zeros((), device=device)
            loss = traj + intent_term + motion_term
            batch_size = len(target_xy_m)
            observed = torch.stack([loss.detach(), traj.detach(), intent_term.detach(), motion_term.detach()]).double()
            if ctx.enabled:  # every rank must see a non-finite loss on any rank, or the others would hang
                checked = observed.clone()
                dist.all_reduce(checked)
            else:
                checked = observed
            if not bool(torch.isfinite(checked).all()):
                raise TrainingError(
                    f"non-finite loss at epoch {epoch}, step {step}/{len(loader)} "
                    f"(loss {observed[0].item()}, trajectory {observed[1].item()}, intent {observed[2].item()}, "
                    f"ego motion {observed[3].item()}); "
                    f"stopped, the last good checkpoint is epoch {epoch - 1}"
                    + ("" if epoch > 1 else " (none: the first epoch failed)")
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if train.grad_clip_norm is not None:
                nn.utils.clip_grad_norm_(model.parameters(), train.grad_clip_norm)
            optimizer.step()
            scheduler.step()
            if target is not None:
                target.update(model)
            sums += torch.cat([observed * batch_size, observed.new_tensor([batch_size])])
            elapsed = time.perf_counter() - started
            seen = bar.n + batch_size * ctx.world_size
            bar.set_postfix(loss=f"{observed[0].item():.4f}",
                            samples_per_s=f"{seen / elapsed:.1f}" if elapsed > 0 else "-", refresh=False)
            bar.update(batch_size * ctx.world_size)
    finally:
        bar.close()
    if ctx.enabled:
        dist.all_reduce(sums)
    train_wall_s = time.perf_counter() - started
    total, traj_sum, intent_sum, motion_sum, samples = (float(v) for v in sums.cpu())
    record: dict[str, Any] = {
        "epoch": epoch,
        "steps": epoch * len(loader),
        "learning_rate": float(optimizer.param_groups[0]["lr"]),
        "train_loss": total / samples,
        "train_traj_loss": traj_sum / samples,
        "train_intent_loss": intent_sum / samples if spec.uses_intent_loss else None,
        "train_intent_share": intent_sum / total if spec.uses_intent_loss and total > 0 else None,
        "intent_grad_ratio": float(np.mean(grad_ratios)) if grad_ratios else None,
        "train_ego_motion_loss": motion_sum / samples if model.ego_motion is not None else None,
        "train_samples": int(samples),
        "samples_per_s": samples / train_wall_s if train_wall_s > 0 else math.inf,
        "train_wall_s": train_wall_s,
    }
    if ctx.is_main:
        try:
            validation = _validate(model, val_loader, prof.input_size_px, device)
        except MetricInputError as exc:  # non-finite predictions: the weights diverged in the last step
            raise TrainingError(f"validation after epoch {epoch}: {exc}; stopped, the last good checkpoint is "
                                f"epoch {epoch - 1}") from None
        val = validation.pop("val")
        record.update(validation)
        record.update({
            "val_ade_m": val["ade_m"]["mean"], "val_fde_m": val["fde_m"]["mean"],
            "val_l2_1s_m": val["l2_1s_m"]["mean"], "val_l2_2s_m": val["l2_2s_m"]["mean"],
            "val_l2_3s_m": val["l2_3s_m"]["mean"], "val": val,
        })
        record["wall_s"] = time.perf_counter() - started
        if progress:
            tqdm.write(f"{spec.name} epoch {epoch}/{train.epochs}: train loss {record['train_loss']:.4f}, "
                       f"val ADE {record['val_ade_m']:.3f} m, FDE {record['val_fde_m']:.3f} m, "
                       f"{record['samples_per_s']:.1f} samples/s", file=sys.stderr)
    return {key: record[key] for key in EPOCH_FIELDS if key in record}

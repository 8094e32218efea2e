"""Train one TIWM variant (paper §IV-A): AdamW, warmup + cosine decay, a checkpoint every epoch.

    from tiwm_bench.training.train import train_variant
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
weights-only unpickler (`tiwm_bench.core.checkpoint`): a file from elsewhere cannot run code, and any
file that is not such a checkpoint is refused with one line naming it. Rank 0 holds the run
directory's lock (`tiwm_bench.core.run_dir.owned_output_dir`) from before its first write to the end;
everything that can refuse the run (options, dataset, directory, the checkpoint to resume) is
checked before run.json is written, and a run that fails before its first checkpoint removes
what it wrote (and the directory, if it created it), so it leaves nothing behind.

Determinism and resume: the weights are initialised from `seed`; every epoch reseeds the Python,
numpy and torch generators from (seed, epoch) and shuffles with `DistributedSampler(seed, epoch)` (or,
with `anchors_per_group` > 1, `tiwm_bench.training.batching.GroupedBatchSampler(seed, epoch)`),
so epoch e consumes the same samples and dropout masks whether it follows epoch e-1 in the same
process or in a resumed one. On CPU `torch.use_deterministic_algorithms(True)` is on during the run,
so the same seed gives the same loss curve bit for bit, and `resume=True` after an interruption
ends at the same weights and the same metrics.jsonl (except the wall-clock fields
`WALL_CLOCK_FIELDS`) as an uninterrupted run. metrics.jsonl is rewritten from the checkpoint's
record after each checkpoint, so it never runs ahead of the newest checkpoint.

Under `torchrun` (WORLD_SIZE > 1) the run initialises `torch.distributed` (nccl on GPU, gloo on
CPU), wraps the model in DistributedDataParallel and shards every epoch with a DistributedSampler;
the profile's batch size is per process. Validation runs on rank 0 over the whole split.

On CUDA the profile's `PerformanceConfig` applies (`tiwm_bench.model.inference.DeviceSettings`): bf16
autocast around the forward passes with float32 master weights and losses, channels-last
convolutions, bit-packed rasters copied from pinned memory non-blocking and unpacked on the device,
optionally torch.compile of the training step; on CPU every one of them is off, so the results above
hold unchanged (a setting given explicitly, `performance=`, applies on any device). Only the
precision changes results: a bf16 run's run.json says `"precision": "bf16"` (an fp32 run's has no
such key, as before), so resuming it in another precision is refused.

This module drives a run; its parts live in `tiwm_bench.training` (process group, samples and loaders,
the run directory's start and resume, one epoch).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Final, cast

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset

from tiwm_bench.core.checkpoint import (
    CHECKPOINT_DIR,
    CHECKPOINT_FORMAT,
    LAST_CHECKPOINT,
    checkpoint_bytes,
    checkpoint_name,
    load_checkpoint,
    plain_state,
    rng_states,
)
from tiwm_bench.core.run_dir import METRICS_FILE, OwnedWrites, owned_output_dir, plan_run_dir, write_metrics
from tiwm_bench.core.seeding import deterministic, seed_everything
from tiwm_bench.model.inference import DeviceSettings, torch_device
from tiwm_bench.model.profiles import PERFORMANCE_FIELDS, Profile, TrainConfig, get_profile
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.model.variants import VariantSpec, build_model, get_variant, variant_model_config
from tiwm_bench.training.batching import sample_frame_keys
from tiwm_bench.training.data import base_and_indices, epoch_loader, limit_samples, training_statistics
from tiwm_bench.training.distributed import DistContext, all_ranks_agree, barrier, setup_distributed
from tiwm_bench.training.epoch import TrainStep, run_epoch
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_bench.training.resume import existing_epochs, resume_from, start_run
from tiwm_data.core.checks import require_int
from tiwm_data.core.errors import ConfigError, OutputDirError, TiwmError, one_line
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import input_frame_indices
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.storage.writer import atomic_write_bytes

RUN_FORMAT: Final[str] = "tiwm-run-1"
#: The fields that depend on the machine's speed, not on the computation.
WALL_CLOCK_FIELDS: Final[frozenset[str]] = frozenset({"samples_per_s", "train_wall_s", "data_wait_s", "wall_s"})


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
                 normalization: dict[str, Any] | None = None, precision: str = "fp32") -> dict[str, Any]:
    """The run.json document: everything that decides the run's result (JSON-ready).

    `precision` is the one the run computes in (`DeviceSettings.precision`); it is written only
    when it is not "fp32", so that fp32 runs keep the run.json they had before precisions existed
    (and stay resumable). The other `PerformanceConfig` settings do not change results and are
    not recorded.
    """
    identity = {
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
    if precision != "fp32":
        identity["precision"] = precision
    return identity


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


def train_variant(data: str | Path, variant: str | VariantSpec, profile: str | Profile, out_dir: str | Path, *,
                  epochs: int | None = None, seed: int | None = None, resume: bool = False,
                  overwrite: bool = False, device: str | torch.device | None = None, progress: bool = True,
                  num_workers: int = 0, max_train_samples: int | None = None,
                  max_val_samples: int | None = None, performance: Mapping[str, Any] | None = None) -> RunResult:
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
        device: torch device; None picks cuda when available, else cpu. The profile's
            `PerformanceConfig` applies on cuda only.
        progress: show a tqdm bar with samples/s on stderr (rank 0).
        num_workers: DataLoader worker processes.
        max_train_samples: train on the first this many training samples only (None: the
            profile's limit, which is None = all except for `smoke`).
        max_val_samples: validate on the first this many validation samples only (likewise).
        performance: `PerformanceConfig` fields to set on top of the profile's ({"precision":
            "bf16"}, {"compile": True}); unlike the profile's own settings these apply on every
            device, CPU included.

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
    require_int("max_train_samples", max_train_samples, 1, none_ok=True)
    require_int("max_val_samples", max_val_samples, 1, none_ok=True)
    max_train_samples = prof.max_train_samples if max_train_samples is None else max_train_samples
    max_val_samples = prof.max_val_samples if max_val_samples is None else max_val_samples
    require_int("num_workers", num_workers, 0)
    run_dir = Path(out_dir)
    requested = torch_device(device)
    # the device type setup_distributed will pick, known before it starts a process group
    explicit = dict(performance or {})
    try:
        prof = replace(prof, performance=replace(prof.performance, **explicit))
    except TypeError as exc:  # an unknown field
        raise ConfigError(f"performance: {one_line(exc)}; known: {', '.join(PERFORMANCE_FIELDS)}") from None
    planned = resolve_settings(prof, requested if requested is not None else torch.device(
        "cuda" if torch.cuda.is_available() else "cpu"), explicit)
    dataset = open_dataset(data)
    train_set = limit_samples(RasterSampleDataset(data, split="train", packed=planned.packed), max_train_samples,
                              train.anchors_per_group)
    val_set = limit_samples(RasterSampleDataset(data, split="val", packed=planned.packed), max_val_samples)
    normalization = training_statistics(train_set) if prof.model.target_normalization or prof.model.ego_status \
        or prof.model.ego_motion_head else None
    identity = run_identity(spec, prof, train, dataset.path, dataset.content_hash, max_train_samples,
                            max_val_samples, normalization, planned.precision)

    ctx, dev = setup_distributed(requested)
    try:
        with ExitStack() as stack:
            failure: TiwmError | None = None
            owned = OwnedWrites(run_dir, [])  # other ranks write nothing
            plan = "fresh"
            try:
                if ctx.is_main:  # the one writer holds the lock from here to the end of the run
                    owned = stack.enter_context(owned_output_dir(run_dir))
                plan = plan_run_dir(run_dir, identity, resume, overwrite, existing_epochs)
            except TiwmError as exc:
                failure = exc
            all_ranks_agree(ctx, dev, failure, run_dir)  # every rank has looked before rank 0 writes
            if dev.type != planned.device.type:  # setup_distributed keeps the type it was given or chose
                raise ConfigError(f"device: planned for {planned.device.type}, got {dev}")
            settings = replace(planned, device=dev)
            with deterministic(dev.type == "cpu"):
                return _train(train_set, val_set, normalization, spec, prof, train, run_dir, identity, plan, owned,
                              ctx, settings, progress, num_workers)
    finally:
        if ctx.initialised_here:
            dist.destroy_process_group()


def resolve_settings(prof: Profile, device: torch.device, explicit: Collection[str] = ()) -> DeviceSettings:
    """The profile's `PerformanceConfig` on `device` (all off unless it is cuda, but the `explicit` fields)."""
    return DeviceSettings.resolve(prof.performance, device, explicit)


def _train(train_set: Dataset, val_set: Dataset, normalization: dict[str, Any] | None, spec: VariantSpec,
           prof: Profile, train: TrainConfig, run_dir: Path, identity: dict[str, Any], plan: str,
           owned: OwnedWrites, ctx: DistContext, settings: DeviceSettings, progress: bool,
           num_workers: int) -> RunResult:
    device = settings.device
    train_loader, sampler, generator = epoch_loader(train_set, train, ctx, True, num_workers, device)
    base, _ = base_and_indices(train_set)
    frame_keys = sample_frame_keys(base.scenario_ids, input_frame_indices(base.anchor_frames, base.spec))
    val_loader, _, _ = epoch_loader(val_set, train, ctx, False, num_workers, device)

    seed_everything(train.seed)
    model = build_model(prof.model, spec)
    apply_normalization(model, normalization)
    model = settings.prepare_model(model)  # on the device (channels-last weights where set), before the EMA copy
    target = IntentTarget(model, train.intent_target, train.intent_ema_decay) if spec.uses_intent_loss else None
    step_module: nn.Module = TrainStep(model)
    if ctx.enabled:
        step_module = nn.parallel.DistributedDataParallel(
            step_module, device_ids=[device.index] if device.type == "cuda" else None)
    if settings.compile:  # after DDP, as torch.compile's DDP support expects; `model` stays the eager module
        step_module = cast(nn.Module, torch.compile(step_module))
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
        resume_from(last, checkpoint, model, optimizer, scheduler, target)
        history = list(checkpoint["metrics"])
        start_epoch = checkpoint["epoch"]
    failure: TiwmError | None = None
    if ctx.is_main:  # nothing was written before this point (but the lock)
        try:
            start_run(run_dir, identity, plan, owned, history)
        except TiwmError as exc:
            failure = exc
    all_ranks_agree(ctx, device, failure, run_dir)

    num_parameters = sum(p.numel() for p in model.parameters() if p.requires_grad)
    for epoch in range(start_epoch + 1, train.epochs + 1):
        record = run_epoch(epoch, step_module, model, target, frame_keys, optimizer, scheduler, train_loader,
                            sampler, generator, val_loader, spec, prof, train, ctx, settings, progress)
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
        barrier(ctx)
    if not history:
        raise OutputDirError(f"{run_dir}: the run has no finished epoch")
    return RunResult(run_dir=run_dir, variant=spec.name, profile=prof.name, epochs=train.epochs,
                     start_epoch=start_epoch, final=history[-1], num_parameters=num_parameters)

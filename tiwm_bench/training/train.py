"""Train one TIWM variant (paper §IV-A): `train_variant` checks the options, the dataset and the run
directory, then trains with AdamW, warmup + cosine decay and a checkpoint every epoch. The run
directory, the checkpoints, determinism and resume, torchrun and the CUDA settings: docs/training.md."""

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
from tiwm_bench.core.run_dir import (
    METRICS_FILE,
    OwnedWrites,
    RunPlan,
    owned_output_dir,
    plan_run_dir,
    write_metrics,
)
from tiwm_bench.core.seeding import deterministic, seed_everything
from tiwm_bench.model.inference import DeviceSettings, torch_device
from tiwm_bench.model.profiles import PERFORMANCE_FIELDS, LrSchedule, Precision, Profile, TrainConfig, get_profile
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.model.variants import VariantSpec, build_model, get_variant, variant_model_config
from tiwm_bench.training.batching import sample_frame_keys
from tiwm_bench.training.data import base_and_indices, epoch_loader, limit_samples, training_statistics
from tiwm_bench.training.distributed import DistContext, all_ranks_agree, barrier, setup_distributed
from tiwm_bench.training.epoch import EpochContext, EpochRecord, TrainStep, run_epoch
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_bench.training.resume import existing_epochs, resume_from, start_run
from tiwm_data.core.checks import require_int
from tiwm_data.core.errors import ConfigError, OutputDirError, TiwmError, one_line
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import input_frame_indices
from tiwm_data.raster.config import HistoryFrame, RasterConfig, view_frame_indices
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.storage.writer import atomic_write_bytes

RUN_FORMAT: Final[str] = "tiwm-run-1"
#: The fields that depend on the machine's speed, not on the computation.
WALL_CLOCK_FIELDS: Final[frozenset[str]] = frozenset({"samples_per_s", "train_wall_s", "data_wait_s", "wall_s"})


@dataclass(frozen=True)
class TrainOptions:
    """How `train_variant` runs, beyond the variant and the profile. Frozen; validated on construction.

    Attributes:
        epochs: override the profile's epoch count (the cosine decay spans the run's steps).
        seed: override the profile's seed.
        resume: continue the run in the output directory from its last checkpoint (a finished run
            is just reported; an empty directory starts a fresh one).
        overwrite: replace whatever run the output directory holds.
        device: torch device; None picks cuda when available, else cpu. The profile's
            `PerformanceConfig` applies on cuda only.
        progress: show a tqdm bar with samples/s on stderr (rank 0).
        num_workers: DataLoader worker processes.
        max_train_samples: train on this many training samples only, drawn with an even stride
            (None: the profile's limit, which is None = all except for `smoke`).
        max_val_samples: validate on this many validation samples only (likewise).
        performance: `PerformanceConfig` fields to set on top of the profile's ({"precision":
            "bf16"}, {"compile": True}); unlike the profile's own settings these apply on every
            device, CPU included.
        history_frame: override the profile's `TrainConfig.history_frame`.
    """

    epochs: int | None = None
    seed: int | None = None
    resume: bool = False
    overwrite: bool = False
    device: str | torch.device | None = None
    progress: bool = True
    num_workers: int = 0
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    performance: Mapping[str, Any] | None = None
    history_frame: HistoryFrame | None = None

    def __post_init__(self) -> None:
        if self.resume and self.overwrite:
            raise ConfigError("resume and overwrite: pass one of them, not both")
        require_int("max_train_samples", self.max_train_samples, 1, none_ok=True)
        require_int("max_val_samples", self.max_val_samples, 1, none_ok=True)
        require_int("num_workers", self.num_workers, 0)


@dataclass(frozen=True)
class RunResult:
    """What `train_variant` returns.

    Attributes:
        run_dir: the run directory.
        variant: variant name.
        profile: profile name.
        epochs: epochs of the run (all finished).
        start_epoch: epochs that were already done when this call began (0: a fresh run).
        final: the last epoch's record (its validation fields are None on ranks other than 0).
        num_parameters: trainable parameters of the model.
    """

    run_dir: Path
    variant: str
    profile: str
    epochs: int
    start_epoch: int
    final: EpochRecord
    num_parameters: int


@dataclass(frozen=True)
class RunDefinition:
    """Everything that decides a run's result; `identity` is its run.json.

    Attributes:
        variant: the variant.
        profile: the profile, its model as the variant builds it.
        train: the profile's training settings with the run's epochs and seed.
        dataset_path, content_hash: the dataset trained on.
        max_train_samples, max_val_samples: the sample limits (None: all).
        normalization: the training-split statistics the model normalizes with (`training_statistics`;
            None when the model uses none).
        precision: the precision the run computes in (`DeviceSettings.precision`).
    """

    variant: VariantSpec
    profile: Profile
    train: TrainConfig
    dataset_path: Path
    content_hash: str
    max_train_samples: int | None
    max_val_samples: int | None
    normalization: dict[str, Any] | None = None
    precision: Precision = "fp32"

    def identity(self) -> dict[str, Any]:
        """The run.json document (JSON-ready).

        The precision is written only when it is not "fp32": an fp32 run's run.json has no
        "precision" key. The other `PerformanceConfig` settings do not change results and are
        not recorded.
        """
        identity: dict[str, Any] = {
            "format": RUN_FORMAT,
            "variant": asdict(self.variant),
            "profile": self.profile.name,
            "profile_description": self.profile.description,
            "raster_size_px": self.profile.raster_size_px,
            "model_config": asdict(self.profile.model),
            "train_config": asdict(self.train),
            "dataset": {"path": str(self.dataset_path), "content_hash": self.content_hash},
            "seed": self.train.seed,
            "epochs": self.train.epochs,
            "max_train_samples": self.max_train_samples,
            "max_val_samples": self.max_val_samples,
            "normalization": self.normalization,
        }
        if self.precision != "fp32":
            identity["precision"] = self.precision
        return identity


def apply_normalization(model: TIWM, normalization: dict[str, Any] | None) -> None:
    """Load `training_statistics` into the model's normalization buffers (no-op for None)."""
    if normalization is None:
        return
    t = {k: torch.tensor(v, dtype=torch.float32) for k, v in normalization.items()}
    model.set_normalization(t["target_mean_xy_m"], t["target_std_xy_m"], t["ego_feature_mean"],
                            t["ego_feature_std"])


def lr_factor(step: int, total_steps: int, warmup_steps: int, schedule: LrSchedule, min_ratio: float) -> float:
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


@dataclass(frozen=True)
class _PlannedRun:
    """What `train_variant` settles before the process group starts."""

    definition: RunDefinition
    train_set: Dataset[Any]
    val_set: Dataset[Any]
    run_dir: Path
    options: TrainOptions


def train_variant(data: str | Path, variant: str | VariantSpec, profile: str | Profile, out_dir: str | Path,
                  options: TrainOptions = TrainOptions()) -> RunResult:
    """Train `variant` with `profile` on the dataset at `data`, writing the run to `out_dir`.

        result = train_variant("data/synth", "future-no-intent", "cpu", "runs/fni", TrainOptions(epochs=2))
        result.final.val_ade_m

    Args:
        data: dataset directory (raster cache used when built, else rasterized on the fly).
        variant: a `VariantSpec` or a registry name (`VARIANT_NAMES`).
        profile: a `Profile` or a registry name (`PROFILE_NAMES`).
        out_dir: run directory (created).
        options: epochs, seed, resume / overwrite, device, sample limits and the rest (`TrainOptions`).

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
    if options.epochs is not None:
        overrides["epochs"] = options.epochs
    if options.seed is not None:
        overrides["seed"] = options.seed
    if options.history_frame is not None:
        overrides["history_frame"] = options.history_frame
    train = TrainConfig(**{**asdict(prof.train), **overrides}) if overrides else prof.train
    prof = replace(prof, model=variant_model_config(prof.model, spec))  # the model this variant builds
    max_train_samples = prof.max_train_samples if options.max_train_samples is None else options.max_train_samples
    max_val_samples = prof.max_val_samples if options.max_val_samples is None else options.max_val_samples
    run_dir = Path(out_dir)
    requested = torch_device(options.device)
    # the device type setup_distributed will pick, known before it starts a process group
    explicit = dict(options.performance or {})
    try:
        prof = replace(prof, performance=replace(prof.performance, **explicit))
    except TypeError as exc:  # an unknown field
        raise ConfigError(f"performance: {one_line(exc)}; known: {', '.join(PERFORMANCE_FIELDS)}") from None
    planned = resolve_settings(prof, requested if requested is not None else torch.device(
        "cuda" if torch.cuda.is_available() else "cpu"), explicit)
    dataset = open_dataset(data)
    raster = RasterConfig(history_frame=train.history_frame)
    train_set = limit_samples(RasterSampleDataset(data, split="train", config=raster, packed=planned.packed),
                              max_train_samples, train.anchors_per_group)
    val_set = limit_samples(RasterSampleDataset(data, split="val", config=raster, packed=planned.packed),
                            max_val_samples)
    normalization = training_statistics(train_set) if prof.model.target_normalization or prof.model.ego_status \
        or prof.model.ego_motion_head else None
    definition = RunDefinition(spec, prof, train, dataset.path, dataset.content_hash, max_train_samples,
                               max_val_samples, normalization, planned.precision)
    run = _PlannedRun(definition, train_set, val_set, run_dir, options)

    ctx, dev = setup_distributed(requested)
    try:
        with ExitStack() as stack:
            failure: TiwmError | None = None
            owned = OwnedWrites(run_dir, [])  # other ranks write nothing
            plan: RunPlan = "fresh"
            try:
                if ctx.is_main:  # the one writer holds the lock from here to the end of the run
                    owned = stack.enter_context(owned_output_dir(run_dir))
                plan = plan_run_dir(run_dir, definition.identity(), options.resume, options.overwrite,
                                    existing_epochs)
            except TiwmError as exc:
                failure = exc
            all_ranks_agree(ctx, dev, failure, run_dir)  # every rank has looked before rank 0 writes
            if dev.type != planned.device.type:  # setup_distributed keeps the type it was given or chose
                raise ConfigError(f"device: planned for {planned.device.type}, got {dev}")
            settings = replace(planned, device=dev)
            with deterministic(dev.type == "cpu"):
                return _train(run, plan, owned, ctx, settings)
    finally:
        if ctx.initialised_here:
            dist.destroy_process_group()


def resolve_settings(prof: Profile, device: torch.device, explicit: Collection[str] = ()) -> DeviceSettings:
    """The profile's `PerformanceConfig` on `device` (all off unless it is cuda, but the `explicit` fields)."""
    return DeviceSettings.resolve(prof.performance, device, explicit)


def _epoch_context(run: _PlannedRun, ctx: DistContext, settings: DeviceSettings) -> EpochContext:
    """The run's loaders, model, intent target, optimizer and schedule, seeded from the run's seed."""
    definition, device = run.definition, settings.device
    spec, prof, train = definition.variant, definition.profile, definition.train
    num_workers = run.options.num_workers
    train_loader, sampler, generator = epoch_loader(run.train_set, train, ctx, True, num_workers, device)
    base, _ = base_and_indices(run.train_set)
    frame_keys = sample_frame_keys(base.scenario_ids, input_frame_indices(base.anchor_frames, base.spec),
                                   view_frame_indices(base.anchor_frames, base.spec, base.config.history_frame))
    val_loader, _, _ = epoch_loader(run.val_set, train, ctx, False, num_workers, device)

    seed_everything(train.seed)
    model = build_model(prof.model, spec)
    apply_normalization(model, definition.normalization)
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
    return EpochContext(step_module=step_module, model=model, target=target, optimizer=optimizer,
                        scheduler=scheduler, loader=train_loader, sampler=sampler, generator=generator,
                        frame_keys=frame_keys, val_loader=val_loader, spec=spec, prof=prof, train=train,
                        dist_context=ctx, settings=settings, progress=run.options.progress)


def _save_checkpoint(context: EpochContext, run_dir: Path, owned: OwnedWrites, epoch: int,
                     history: list[EpochRecord]) -> None:
    """Rank 0: the epoch's checkpoint, last.pt and metrics.jsonl; from then on the run can be resumed."""
    lines = [record.to_dict() for record in history]
    checkpoint = {
        "format": CHECKPOINT_FORMAT, "epoch": epoch, "model": plain_state(context.model.state_dict()),
        "optimizer": context.optimizer.state_dict(), "scheduler": context.scheduler.state_dict(),
        "rng": rng_states(),
        "intent_target": None if context.target is None else context.target.state_dict(),  # plain (or None: "online")
        "metrics": lines, "variant": context.spec.name, "profile": context.prof.name,
        "model_config": asdict(context.prof.model), "train_config": asdict(context.train),
    }
    data_bytes = checkpoint_bytes(checkpoint)
    last = run_dir / LAST_CHECKPOINT
    for path in (run_dir / CHECKPOINT_DIR / checkpoint_name(epoch), last, run_dir / METRICS_FILE):
        owned.creating(path)  # a no-op once kept, or for files that exist
    atomic_write_bytes(run_dir / CHECKPOINT_DIR / checkpoint_name(epoch), data_bytes)
    atomic_write_bytes(last, data_bytes)
    write_metrics(run_dir, lines)
    owned.keep()  # the run can now be resumed: a later failure removes nothing


def _train(run: _PlannedRun, plan: RunPlan, owned: OwnedWrites, ctx: DistContext,
           settings: DeviceSettings) -> RunResult:
    context = _epoch_context(run, ctx, settings)
    run_dir, train = run.run_dir, run.definition.train
    history: list[EpochRecord] = []
    start_epoch = 0
    last = run_dir / LAST_CHECKPOINT
    if plan == "resume" and last.is_file():
        checkpoint = load_checkpoint(last, map_location=settings.device)
        history = resume_from(last, checkpoint, context.model, context.optimizer, context.scheduler, context.target)
        start_epoch = checkpoint["epoch"]
    failure: TiwmError | None = None
    if ctx.is_main:  # nothing was written before this point (but the lock)
        try:
            start_run(run_dir, run.definition.identity(), plan, owned, [record.to_dict() for record in history])
        except TiwmError as exc:
            failure = exc
    all_ranks_agree(ctx, settings.device, failure, run_dir)

    num_parameters = sum(p.numel() for p in context.model.parameters() if p.requires_grad)
    for epoch in range(start_epoch + 1, train.epochs + 1):
        history.append(run_epoch(epoch, context))
        if ctx.is_main:
            _save_checkpoint(context, run_dir, owned, epoch, history)
        barrier(ctx)
    if not history:
        raise OutputDirError(f"{run_dir}: the run has no finished epoch")
    return RunResult(run_dir=run_dir, variant=run.definition.variant.name, profile=run.definition.profile.name,
                     epochs=train.epochs, start_epoch=start_epoch, final=history[-1], num_parameters=num_parameters)

"""One training epoch (forward, losses, backward, optimizer step, the gradient-ratio probe) and the
validation that follows it on rank 0, returned as an `EpochRecord`, the run's metrics.jsonl line.
Batches reach the device along the run's `DeviceSettings` (`tiwm_bench.model.inference`)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Any, Final

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from tiwm_bench.core.seeding import epoch_seed, seed_everything
from tiwm_bench.metrics.open_loop import MetricInputError, evaluate_planning, per_mode_l2_m
from tiwm_bench.model.inference import DeviceSettings, predict_loader
from tiwm_bench.model.losses import TrajectoryLossConfig, ego_motion_loss, intent_loss, trajectory_loss
from tiwm_bench.model.profiles import Profile, TrainConfig
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.model.variants import VariantSpec
from tiwm_bench.training.batching import GroupedBatchSampler, dedupe_frames
from tiwm_bench.training.data import Batch, base_and_indices, strided_indices
from tiwm_bench.training.diagnostics import effective_rank, ego_speed_mps, mean_pairwise_cosine, ridge_probe_r2
from tiwm_bench.training.distributed import DistContext
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_data.core.errors import TiwmError


@dataclass(frozen=True, kw_only=True)
class EpochRecord:
    """One finished epoch: a metrics.jsonl line (`to_dict`) and a checkpoint's "metrics" entry.

    The validation fields (val_* to speed_probe_r2, and wall_s) are set on rank 0 only; on the other
    ranks they are None and `to_dict` leaves them out.

    Attributes:
        epoch: 1-based.
        steps: optimizer steps so far (epoch · steps per epoch).
        learning_rate: after the epoch's last step.
        train_loss, train_traj_loss: the epoch's mean total and trajectory loss per sample.
        train_intent_loss: mean intent term (None without intent loss).
        train_intent_share: intent / total loss (None without intent loss).
        intent_grad_ratio: ‖∇ intent term‖ / ‖∇ trajectory term‖ on the tokenizer's parameters
            (encoder, projection, token learner), mean over `GRAD_PROBE_STEPS` steps of the epoch
            (None without intent loss or under DDP).
        train_ego_motion_loss: mean ego-motion term (None without the ego-motion head).
        val_ade_m, val_fde_m, val_l2_1s_m, val_l2_2s_m, val_l2_3s_m: the MAX protocol on the
            highest-weight mode, means over the validation samples (metres).
        val: every protocol's mean and std (`PlanningMetrics.to_dict`).
        val_min_ade_m: best-of-K ADE over all steps, mean over the validation samples.
        val_mode_accuracy: share of samples whose highest-weight mode is the best-of-K mode.
        token_mean_cosine, token_effective_rank, speed_probe_r2: `tiwm_bench.training.diagnostics`
            on the validation samples' T_t flattened to (S, N·D).
        train_samples: samples trained on (all ranks).
        samples_per_s, train_wall_s, wall_s: training throughput, the training steps' and the whole
            epoch's seconds (wall-clock fields).
        data_wait_s: seconds the host spent waiting for the loader during the training steps (from
            the end of one step to the loader handing over the next batch, summed; a wall-clock
            field). On CUDA the device may still be finishing the previous step's backward and
            optimizer step meanwhile, so it bounds the time the device stalled for data from above.
    """

    epoch: int
    steps: int
    learning_rate: float
    train_loss: float
    train_traj_loss: float
    train_intent_loss: float | None
    train_intent_share: float | None
    intent_grad_ratio: float | None
    train_ego_motion_loss: float | None
    val_ade_m: float | None = None
    val_fde_m: float | None = None
    val_l2_1s_m: float | None = None
    val_l2_2s_m: float | None = None
    val_l2_3s_m: float | None = None
    val: dict[str, Any] | None = None
    val_min_ade_m: float | None = None
    val_mode_accuracy: float | None = None
    token_mean_cosine: float | None = None
    token_effective_rank: float | None = None
    speed_probe_r2: float | None = None
    train_samples: int
    samples_per_s: float
    train_wall_s: float
    data_wait_s: float
    wall_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """The metrics.jsonl line: every field in `EPOCH_FIELDS` order, the validation fields only once validated."""
        return {name: getattr(self, name) for name in EPOCH_FIELDS
                if self.val is not None or name not in VALIDATION_FIELDS}

    @classmethod
    def from_dict(cls, line: dict[str, Any]) -> EpochRecord:
        """The record of a `to_dict` line (from a checkpoint).

        Raises:
            ValueError: the line does not hold exactly the fields of a record.
        """
        unknown = sorted(set(line) - set(EPOCH_FIELDS))
        if unknown:
            raise ValueError(f"metrics line of epoch {line.get('epoch')!r}: unknown fields {', '.join(unknown)}")
        try:
            return cls(**line)
        except TypeError as exc:  # a field is missing
            raise ValueError(f"metrics line of epoch {line.get('epoch')!r}: {exc}") from None


#: Keys of every metrics.jsonl line, in the order of a checkpoint's records.
EPOCH_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in fields(EpochRecord))
#: The fields only rank 0's validation sets.
VALIDATION_FIELDS: Final[frozenset[str]] = frozenset(EPOCH_FIELDS[EPOCH_FIELDS.index("val_ade_m"):
                                                                  EPOCH_FIELDS.index("train_samples")] + ("wall_s",))
#: Steps per epoch (evenly spaced) at which the gradient-norm ratio is measured.
GRAD_PROBE_STEPS: Final[int] = 4


class TrainingError(TiwmError):
    """Training cannot go on (a non-finite loss); the message names the epoch and step."""


class TrainStep(nn.Module):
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


@dataclass(frozen=True)
class Validation:
    """What validation adds to an epoch's record (see `EpochRecord`); `val` is `PlanningMetrics.to_dict`."""

    val: dict[str, Any]
    val_min_ade_m: float
    val_mode_accuracy: float
    token_mean_cosine: float
    token_effective_rank: float
    speed_probe_r2: float


def validate(model: TIWM, loader: DataLoader[Batch], input_size_px: int, settings: DeviceSettings) -> Validation:
    """MAX/AVG metrics of the highest-weight mode over the loader's samples, best-of-K, mode
    accuracy and the token diagnostics (batches along the training's `settings`)."""
    predictions = predict_loader(model, loader, input_size_px, settings.device, with_tokens=True, settings=settings)
    metrics = evaluate_planning(predictions.best_mode_xy_m(), predictions.target_xy_m).to_dict()
    per_mode_ade = per_mode_l2_m(predictions.modes_xy_m, predictions.target_xy_m).mean(axis=2)  # (S, K)
    tokens = predictions.belief_tokens
    assert tokens is not None  # asked for with_tokens
    base, _ = base_and_indices(loader.dataset)
    scenario_ids = np.array([base.scenario_ids[i] for i in predictions.index])  # "index" is the base dataset's
    return Validation(
        val=metrics,
        val_min_ade_m=float(per_mode_ade.min(axis=1).mean()),
        val_mode_accuracy=float((per_mode_ade.argmin(axis=1) == predictions.mode_weights.argmax(axis=1)).mean()),
        token_mean_cosine=mean_pairwise_cosine(tokens),
        token_effective_rank=effective_rank(tokens),
        # penalty = number of features: with N·D features and ~600 fitting samples, a weaker
        # penalty interpolates the fitting half and the held-out R² says nothing
        speed_probe_r2=ridge_probe_r2(tokens, ego_speed_mps(predictions.history_poses, base.spec.step_s),
                                      scenario_ids, alpha=float(tokens.shape[1])),
    )


def _tokenizer_parameters(model: TIWM) -> list[nn.Parameter]:
    """The parameters both loss terms reach: encoder, projection, token learner."""
    return [p for module in (model.encoder, model.projection, model.token_learner) for p in module.parameters()]


def _gradient_norm(term: torch.Tensor, parameters: list[nn.Parameter]) -> float:
    grads = torch.autograd.grad(term, parameters, retain_graph=True, allow_unused=True)
    return math.sqrt(sum(float(g.double().square().sum()) for g in grads if g is not None))


def batch_frames(batch: Batch, frame_keys: np.ndarray, input_size_px: int,
                 settings: DeviceSettings, crop_px: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's distinct frames, encoder-ready (U, C, S, S) on the device, and the index (B, F + 1)
    of each sample's frames among them (history frames, then t+0.5 s)."""
    positions, inverse = dedupe_frames(frame_keys[batch["index"].numpy()])
    frames = settings.frames(batch["rasters"].flatten(0, 1), input_size_px, crop_px, pick=torch.from_numpy(positions))
    return frames, settings.to_device(torch.from_numpy(inverse))


@dataclass(frozen=True)
class EpochContext:
    """What every epoch of a run shares: the model and its optimisation, the data, the run's settings.

    Attributes:
        step_module: the training step (`TrainStep`, wrapped in DDP and compiled where the run says).
        model: the eager model under it.
        target: the intent loss's targets (None without intent loss).
        optimizer, scheduler: AdamW and its learning-rate schedule, stepped every batch.
        loader: the training batches; sampler: its sampler (None: not shuffled by one), reseeded per
            epoch; generator: the loader's generator, reseeded per epoch.
        frame_keys: int64 (S, F + 1) key of each sample's frames (`sample_frame_keys`).
        val_loader: the validation batches (read on rank 0).
        spec, prof, train: the variant, the profile (with the variant's model) and the training settings.
        dist_context: this process's place in the torchrun job.
        settings: the device path of every batch.
        progress: show a tqdm bar on stderr (rank 0).
    """

    step_module: nn.Module
    model: TIWM
    target: IntentTarget | None
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    loader: DataLoader[Batch]
    sampler: DistributedSampler[Any] | GroupedBatchSampler | None
    generator: torch.Generator
    frame_keys: np.ndarray
    val_loader: DataLoader[Batch]
    spec: VariantSpec
    prof: Profile
    train: TrainConfig
    dist_context: DistContext
    settings: DeviceSettings
    progress: bool

    @cached_property
    def trajectory_loss(self) -> TrajectoryLossConfig:
        """`train`'s trajectory loss settings, made once for the run's steps."""
        return self.train.trajectory_loss


@dataclass(frozen=True)
class StepLosses:
    """One step's loss terms (means over its batch), read back to the host once per step."""

    total: float
    trajectory: float
    intent: float
    ego_motion: float


@dataclass
class LossSums:
    """Σ loss · samples over an epoch's steps, in float64: per process until `all_reduced`."""

    total: float = 0.0
    trajectory: float = 0.0
    intent: float = 0.0
    ego_motion: float = 0.0
    samples: float = 0.0

    def add(self, losses: StepLosses, batch_size: int) -> None:
        self.total += losses.total * batch_size
        self.trajectory += losses.trajectory * batch_size
        self.intent += losses.intent * batch_size
        self.ego_motion += losses.ego_motion * batch_size
        self.samples += batch_size

    def all_reduced(self, device: torch.device) -> LossSums:
        """The sums over every process of the job (a collective)."""
        sums = torch.tensor([self.total, self.trajectory, self.intent, self.ego_motion, self.samples],
                            dtype=torch.float64, device=device)
        dist.all_reduce(sums)
        total, trajectory, intent, ego_motion, samples = (float(v) for v in sums.cpu())
        return LossSums(total, trajectory, intent, ego_motion, samples)


@dataclass(frozen=True)
class _StepTerms:
    """A step's loss to back-propagate, its terms (4,) float64 on the device, its batch size and, on a
    probe step, the gradient-norm ratio."""

    loss: torch.Tensor
    observed: torch.Tensor
    batch_size: int
    grad_ratio: float | None


def _intent_term(context: EpochContext, frames: torch.Tensor, frame_index: torch.Tensor, intent: torch.Tensor,
                 traj: torch.Tensor, probe: bool) -> tuple[torch.Tensor, float | None]:
    """The intent loss against the target tokens of each sample's frame t+0.5 s, and on a probe step the
    ratio of its gradient norm on the tokenizer to the trajectory term's."""
    if context.target is None:
        return torch.zeros((), device=context.settings.device), None
    next_frames, next_index = torch.unique(frame_index[:, -1], return_inverse=True)
    with context.settings.autocast():
        target_tokens = context.target.tokens(frames[next_frames]).float()[next_index]
    term = intent_loss(intent, target_tokens, weight=context.spec.intent_loss_weight,
                       reduction=context.train.intent_loss_reduction)
    if not probe:
        return term, None
    parameters = _tokenizer_parameters(context.model)
    traj_norm = _gradient_norm(traj, parameters)
    return term, _gradient_norm(term, parameters) / traj_norm if traj_norm > 0 else math.inf


def _step_terms(context: EpochContext, batch: Batch, module: nn.Module, probe: bool) -> _StepTerms:
    """Forward pass and loss terms of one batch (the forward in the run's autocast, the losses in float32)."""
    settings, prof = context.settings, context.prof
    frames, frame_index = batch_frames(batch, context.frame_keys, prof.input_size_px, settings,
                                       prof.model.input_crop_px)
    target_xy_m = settings.to_device(batch["target_poses"])[..., :2]
    history_poses = settings.to_device(batch["history_poses"])
    with settings.autocast():  # bf16 forward; the losses below run in float32 on float32 outputs
        outputs = module(frames, frame_index[:, :-1], history_poses)
    trajectories, mode_logits, intent = (t.float() for t in outputs[:3])  # no-ops in fp32
    motion = None if outputs[3] is None else outputs[3].float()
    traj = trajectory_loss(trajectories, mode_logits, target_xy_m, context.trajectory_loss,
                           target_std_xy_m=context.model.target_std_xy_m).total
    intent_term, grad_ratio = _intent_term(context, frames, frame_index, intent, traj, probe)
    if motion is not None:
        assert context.model.ego_motion is not None  # it made `motion`
        motion_term = ego_motion_loss(motion, context.model.ego_motion.z_scored(history_poses),
                                      context.train.ego_motion_loss_weight)
    else:
        motion_term = torch.zeros((), device=settings.device)
    loss = traj + intent_term + motion_term
    observed = torch.stack([loss.detach(), traj.detach(), intent_term.detach(), motion_term.detach()]).double()
    return _StepTerms(loss, observed, len(target_xy_m), grad_ratio)


def _checked_losses(context: EpochContext, observed: torch.Tensor, epoch: int, step: int) -> StepLosses:
    """The step's loss terms on the host; a TrainingError if any is not finite on any rank (every rank
    must see it, or the others would hang at the next collective)."""
    if context.dist_context.enabled:
        checked = observed.clone()
        dist.all_reduce(checked)
    else:
        checked = observed
    # The step's host-device sync, before the backward: the losses read back once (also for the
    # progress bar), so the host never waits for the backward and the optimizer step.
    observed_host = observed.cpu()
    total, trajectory, intent, ego_motion = observed_host.tolist()
    if not bool(torch.isfinite(checked.cpu() if context.dist_context.enabled else observed_host).all()):
        raise TrainingError(
            f"non-finite loss at epoch {epoch}, step {step}/{len(context.loader)} "
            f"(loss {total}, trajectory {trajectory}, intent {intent}, ego motion {ego_motion}); "
            f"stopped, the last good checkpoint is epoch {epoch - 1}"
            + ("" if epoch > 1 else " (none: the first epoch failed)")
        )
    return StepLosses(total, trajectory, intent, ego_motion)


def _optimizer_step(context: EpochContext, loss: torch.Tensor) -> None:
    context.optimizer.zero_grad(set_to_none=True)
    torch.autograd.backward(loss)
    if context.train.grad_clip_norm is not None:
        nn.utils.clip_grad_norm_(context.model.parameters(), context.train.grad_clip_norm)
    context.optimizer.step()
    context.scheduler.step()
    if context.target is not None:
        context.target.update(context.model)


def _samples_per_rank(context: EpochContext) -> int:
    sampler = context.sampler
    if isinstance(sampler, GroupedBatchSampler):
        return sampler.num_samples
    return len(base_and_indices(context.loader.dataset)[1]) if sampler is None else len(sampler)


def _train_record(context: EpochContext, epoch: int, sums: LossSums, grad_ratios: list[float],
                  train_wall_s: float, data_wait_s: float) -> EpochRecord:
    uses_intent_loss, samples = context.spec.uses_intent_loss, sums.samples
    return EpochRecord(
        epoch=epoch,
        steps=epoch * len(context.loader),
        learning_rate=float(context.optimizer.param_groups[0]["lr"]),
        train_loss=sums.total / samples,
        train_traj_loss=sums.trajectory / samples,
        train_intent_loss=sums.intent / samples if uses_intent_loss else None,
        train_intent_share=sums.intent / sums.total if uses_intent_loss and sums.total > 0 else None,
        intent_grad_ratio=float(np.mean(grad_ratios)) if grad_ratios else None,
        train_ego_motion_loss=sums.ego_motion / samples if context.model.ego_motion is not None else None,
        train_samples=int(samples),
        samples_per_s=samples / train_wall_s if train_wall_s > 0 else math.inf,
        train_wall_s=train_wall_s,
        data_wait_s=data_wait_s,
    )


def _validated(context: EpochContext, record: EpochRecord, started: float) -> EpochRecord:
    """`record` with rank 0's validation (and the epoch's wall time)."""
    try:
        validation = validate(context.model, context.val_loader, context.prof.input_size_px, context.settings)
    except MetricInputError as exc:  # non-finite predictions: the weights diverged in the last step
        raise TrainingError(f"validation after epoch {record.epoch}: {exc}; stopped, the last good checkpoint is "
                            f"epoch {record.epoch - 1}") from None
    val = validation.val
    record = replace(
        record, val_ade_m=val["ade_m"]["mean"], val_fde_m=val["fde_m"]["mean"], val_l2_1s_m=val["l2_1s_m"]["mean"],
        val_l2_2s_m=val["l2_2s_m"]["mean"], val_l2_3s_m=val["l2_3s_m"]["mean"], val=val,
        val_min_ade_m=validation.val_min_ade_m, val_mode_accuracy=validation.val_mode_accuracy,
        token_mean_cosine=validation.token_mean_cosine, token_effective_rank=validation.token_effective_rank,
        speed_probe_r2=validation.speed_probe_r2)
    return replace(record, wall_s=time.perf_counter() - started)


def run_epoch(epoch: int, context: EpochContext) -> EpochRecord:
    """Train one epoch, validate on rank 0, return its record."""
    train, process = context.train, context.dist_context
    started = time.perf_counter()
    seed_everything(epoch_seed(train.seed, epoch))
    context.generator.manual_seed(epoch_seed(train.seed, epoch))
    if context.sampler is not None:
        context.sampler.set_epoch(epoch)
    context.step_module.train()
    sums = LossSums()
    probe_steps = set(strided_indices(len(context.loader), GRAD_PROBE_STEPS)) \
        if context.spec.uses_intent_loss and not process.enabled else set()
    grad_ratios: list[float] = []
    # The probe differentiates the graph three times (retain_graph), which a compiled backward does not
    # allow (donated buffers): compiled runs take their probe steps eagerly.
    eager_step = TrainStep(context.model) if context.settings.compile and probe_steps else None
    bar = tqdm(total=_samples_per_rank(context) * process.world_size,
               desc=f"{context.spec.name} epoch {epoch}/{train.epochs}", unit="sample", file=sys.stderr,
               disable=not context.progress or not process.is_main, leave=False, dynamic_ncols=True)
    data_wait_s = 0.0
    try:
        step_done = time.perf_counter()
        for step, batch in enumerate(context.loader, start=1):
            data_wait_s += time.perf_counter() - step_done  # this batch's wait for the loader
            probe = step - 1 in probe_steps
            module = eager_step if eager_step is not None and probe else context.step_module
            terms = _step_terms(context, batch, module, probe)
            if terms.grad_ratio is not None:
                grad_ratios.append(terms.grad_ratio)
            losses = _checked_losses(context, terms.observed, epoch, step)
            _optimizer_step(context, terms.loss)
            sums.add(losses, terms.batch_size)
            elapsed = time.perf_counter() - started
            seen = bar.n + terms.batch_size * process.world_size
            bar.set_postfix(loss=f"{losses.total:.4f}",
                            samples_per_s=f"{seen / elapsed:.1f}" if elapsed > 0 else "-", refresh=False)
            bar.update(terms.batch_size * process.world_size)
            step_done = time.perf_counter()
    finally:
        bar.close()
    if process.enabled:
        sums = sums.all_reduced(context.settings.device)
    record = _train_record(context, epoch, sums, grad_ratios, time.perf_counter() - started, data_wait_s)
    if not process.is_main:
        return record
    record = _validated(context, record, started)
    if context.progress:
        tqdm.write(f"{context.spec.name} epoch {epoch}/{train.epochs}: train loss {record.train_loss:.4f}, "
                   f"val ADE {record.val_ade_m:.3f} m, FDE {record.val_fde_m:.3f} m, "
                   f"{record.samples_per_s:.1f} samples/s", file=sys.stderr)
    return record

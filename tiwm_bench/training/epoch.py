"""One training epoch (forward, losses, backward, optimizer step; the gradient-ratio probe) and the
validation that follows it on rank 0; `EPOCH_FIELDS` are the keys of the metrics line it returns.

Batches reach the device along the run's `DeviceSettings` (`tiwm_bench.model.inference`): on CUDA,
pinned copies issued non-blocking, bit-packed rasters unpacked on the device, channels-last
frames, and the forward passes under bf16 autocast with the losses in float32; on CPU none of it.
"""

from __future__ import annotations

import math
import sys
import time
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
from tiwm_bench.model.losses import ego_motion_loss, intent_loss, trajectory_loss
from tiwm_bench.model.profiles import Profile, TrainConfig
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.model.variants import VariantSpec
from tiwm_bench.training.batching import GroupedBatchSampler, dedupe_frames
from tiwm_bench.training.data import base_and_indices, strided_indices
from tiwm_bench.training.diagnostics import effective_rank, ego_speed_mps, mean_pairwise_cosine, ridge_probe_r2
from tiwm_bench.training.distributed import DistContext
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_data.core.errors import TiwmError

#: Keys of every metrics.jsonl line. val_* are the MAX protocol on the highest-weight mode
#: (means over validation samples, metres); "val" holds every protocol's mean and std.
#: Diagnostics (see `tiwm_bench.training.diagnostics`): train_intent_share = intent / total loss;
#: intent_grad_ratio = ‖∇ intent term‖ / ‖∇ trajectory term‖ on the tokenizer's parameters
#: (encoder, projection, token learner), mean over `GRAD_PROBE_STEPS` steps of the epoch (None
#: without intent loss or under DDP); token_* and speed_probe_r2 on the validation samples' T_t
#: flattened to (S, N·D); val_mode_accuracy = share of samples whose highest-weight mode is the
#: best-of-K mode. data_wait_s: seconds the host spent waiting for the loader during the epoch's
#: training steps (from the end of one step to the loader handing over the next batch, summed; a
#: wall-clock field). On CUDA the device may still be finishing the previous step's backward and
#: optimizer step meanwhile, so it bounds the time the device stalled for data from above.
EPOCH_FIELDS: Final[tuple[str, ...]] = (
    "epoch", "steps", "learning_rate", "train_loss", "train_traj_loss", "train_intent_loss",
    "train_intent_share", "intent_grad_ratio", "train_ego_motion_loss",
    "val_ade_m", "val_fde_m", "val_l2_1s_m", "val_l2_2s_m", "val_l2_3s_m", "val", "val_min_ade_m",
    "val_mode_accuracy", "token_mean_cosine", "token_effective_rank", "speed_probe_r2",
    "train_samples", "samples_per_s", "train_wall_s", "data_wait_s", "wall_s",
)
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


def validate(model: TIWM, loader: DataLoader, input_size_px: int, settings: DeviceSettings) -> dict[str, Any]:
    """MAX/AVG metrics of the highest-weight mode over the loader's samples, best-of-K, mode
    accuracy and the token diagnostics (batches along the training's `settings`)."""
    predictions = predict_loader(model, loader, input_size_px, settings.device, with_tokens=True, settings=settings)
    metrics = evaluate_planning(predictions.best_mode_xy_m(), predictions.target_xy_m).to_dict()
    per_mode_ade = per_mode_l2_m(predictions.modes_xy_m, predictions.target_xy_m).mean(axis=2)  # (S, K)
    tokens = predictions.belief_tokens
    assert tokens is not None  # asked for with_tokens
    base, _ = base_and_indices(loader.dataset)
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


def _tokenizer_parameters(model: TIWM) -> list[nn.Parameter]:
    """The parameters both loss terms reach: encoder, projection, token learner."""
    return [p for module in (model.encoder, model.projection, model.token_learner) for p in module.parameters()]


def _gradient_norm(term: torch.Tensor, parameters: list[nn.Parameter]) -> float:
    grads = torch.autograd.grad(term, parameters, retain_graph=True, allow_unused=True)
    return math.sqrt(sum(float(g.double().square().sum()) for g in grads if g is not None))


def batch_frames(batch: dict[str, torch.Tensor], frame_keys: np.ndarray, input_size_px: int,
                 settings: DeviceSettings, crop_px: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's distinct frames, encoder-ready (U, C, S, S) on the device, and the index (B, F + 1)
    of each sample's frames among them (history frames, then t+0.5 s)."""
    positions, inverse = dedupe_frames(frame_keys[batch["index"].numpy()])
    frames = settings.frames(batch["rasters"].flatten(0, 1), input_size_px, crop_px, pick=torch.from_numpy(positions))
    return frames, settings.to_device(torch.from_numpy(inverse))


def run_epoch(epoch: int, step_module: nn.Module, model: TIWM, target: IntentTarget | None,
              frame_keys: np.ndarray, optimizer: torch.optim.Optimizer,
              scheduler: torch.optim.lr_scheduler.LRScheduler, loader: DataLoader,
              sampler: DistributedSampler | GroupedBatchSampler | None, generator: torch.Generator,
              val_loader: DataLoader,
              spec: VariantSpec, prof: Profile, train: TrainConfig, ctx: DistContext, settings: DeviceSettings,
              progress: bool) -> dict[str, Any]:
    """Train one epoch, validate on rank 0, return its metrics line."""
    device = settings.device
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
    # The probe differentiates the graph three times (retain_graph), which a compiled backward does not
    # allow (donated buffers): compiled runs take their probe steps eagerly.
    eager_step = TrainStep(model) if settings.compile and probe_steps else None
    target_std = model.target_std_xy_m
    samples_per_rank = sampler.num_samples if isinstance(sampler, GroupedBatchSampler) else \
        len(base_and_indices(loader.dataset)[1]) if sampler is None else len(sampler)
    bar = tqdm(total=samples_per_rank * ctx.world_size,
               desc=f"{spec.name} epoch {epoch}/{train.epochs}", unit="sample", file=sys.stderr,
               disable=not progress or not ctx.is_main, leave=False, dynamic_ncols=True)
    data_wait_s = 0.0
    try:
        step_done = time.perf_counter()
        for step, batch in enumerate(loader, start=1):
            data_wait_s += time.perf_counter() - step_done  # this batch's wait for the loader
            frames, frame_index = batch_frames(batch, frame_keys, prof.input_size_px, settings,
                                               prof.model.input_crop_px)
            target_xy_m = settings.to_device(batch["target_poses"])[..., :2]
            history_poses = settings.to_device(batch["history_poses"])
            module = eager_step if eager_step is not None and step - 1 in probe_steps else step_module
            with settings.autocast():  # bf16 forward; the losses below run in float32 on float32 outputs
                outputs = module(frames, frame_index[:, :-1], history_poses)
            trajectories, mode_logits, intent = (t.float() for t in outputs[:3])  # no-ops in fp32
            motion = None if outputs[3] is None else outputs[3].float()
            traj = trajectory_loss(trajectories, mode_logits, target_xy_m, weight=train.trajectory_loss_weight,
                                   smooth_l1_beta_m=train.smooth_l1_beta_m, target_std_xy_m=target_std,
                                   mode_label_temperature_m=train.mode_label_temperature_m,
                                   top1_weight=train.top1_loss_weight).total
            if target is not None:
                next_frames, next_index = torch.unique(frame_index[:, -1], return_inverse=True)
                with settings.autocast():
                    target_tokens = target.tokens(frames[next_frames]).float()[next_index]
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
                assert model.ego_motion is not None  # it made `motion`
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
            # The step's host-device sync, before the backward: the losses read back once (also for the
            # progress bar), so the host never waits for the backward and the optimizer step.
            observed_host = observed.cpu()
            if not bool(torch.isfinite(checked.cpu() if ctx.enabled else observed_host).all()):
                raise TrainingError(
                    f"non-finite loss at epoch {epoch}, step {step}/{len(loader)} "
                    f"(loss {observed_host[0].item()}, trajectory {observed_host[1].item()}, "
                    f"intent {observed_host[2].item()}, ego motion {observed_host[3].item()}); "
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
            sums += torch.cat([observed * batch_size, observed.new_full((1,), batch_size)])  # no host copy
            elapsed = time.perf_counter() - started
            seen = bar.n + batch_size * ctx.world_size
            bar.set_postfix(loss=f"{observed_host[0].item():.4f}",
                            samples_per_s=f"{seen / elapsed:.1f}" if elapsed > 0 else "-", refresh=False)
            bar.update(batch_size * ctx.world_size)
            step_done = time.perf_counter()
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
        "data_wait_s": data_wait_s,
    }
    if ctx.is_main:
        try:
            validation = validate(model, val_loader, prof.input_size_px, settings)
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

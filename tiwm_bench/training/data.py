"""The samples of a training run: even-stride subsets, the training statistics the model normalizes
with, and the per-epoch loaders (a DistributedSampler, or grouped batches that share frames)."""

from __future__ import annotations

from typing import Any, Final, TypeAlias

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from tiwm_bench.model.inputs import history_features
from tiwm_bench.model.profiles import TrainConfig
from tiwm_bench.training.batching import GroupedBatchSampler, scenario_groups
from tiwm_bench.training.distributed import DistContext
from tiwm_data.raster.loader import RasterSampleDataset

#: A `RasterSampleDataset` item, or a batch of them: rasters, history_poses, target_poses, index.
Batch: TypeAlias = dict[str, torch.Tensor]

#: Floor of the per-step target spread σ (metres): the lateral offset at 0.5 s spreads by a few
#: centimetres on straight roads; dividing errors by that would make them dominate the loss.
MIN_TARGET_STD_M: Final[float] = 0.1


def base_and_indices(dataset: Dataset[Batch]) -> tuple[RasterSampleDataset, np.ndarray]:
    """The `RasterSampleDataset` under `dataset` (itself or a `Subset` of it) and the indices into it."""
    base = dataset.dataset if isinstance(dataset, Subset) else dataset
    if not isinstance(base, RasterSampleDataset):
        raise TypeError(f"expected a RasterSampleDataset or a Subset of one, got {type(dataset).__name__}")
    if isinstance(dataset, Subset):
        return base, np.asarray(dataset.indices, dtype=np.int64)
    return base, np.arange(len(base))


def training_statistics(dataset: Dataset[Batch]) -> dict[str, list[Any]]:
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
    base, indices = base_and_indices(dataset)
    targets = base.target_poses[indices, :, :2].astype(np.float64)
    features = history_features(torch.from_numpy(base.history_poses[indices]).double()).numpy()
    return {
        "target_mean_xy_m": targets.mean(axis=0).tolist(),
        "target_std_xy_m": np.repeat(np.maximum(np.sqrt(targets.var(axis=0).mean(axis=1)), MIN_TARGET_STD_M)[:, None],
                                     2, axis=1).tolist(),
        "ego_feature_mean": features.mean(axis=0).tolist(),
        "ego_feature_std": np.maximum(features.std(axis=0), MIN_TARGET_STD_M).tolist(),
    }


def strided_indices(num_samples: int, max_samples: int) -> list[int]:
    """`max_samples` indices spread evenly over [0, num_samples): floor(i · num_samples / max_samples).

    Samples are ordered by scenario, so an even stride takes a few samples of every scenario
    (the first N would take all samples of the first few scenarios only).
    """
    count = min(num_samples, max_samples)
    return [i * num_samples // count for i in range(count)]


def limit_samples(dataset: RasterSampleDataset, max_samples: int | None,
                  anchors_per_group: int = 1) -> Dataset[Batch]:
    """`max_samples` samples drawn with an even stride (all if None); with anchors_per_group G > 1
    the stride runs over groups of G consecutive anchors, so the subset keeps frames to share."""
    if max_samples is None or max_samples >= len(dataset):
        return dataset
    if anchors_per_group == 1:
        return Subset(dataset, strided_indices(len(dataset), max_samples))
    groups = scenario_groups(dataset.scenario_ids, anchors_per_group)
    picked = [groups[i] for i in strided_indices(len(groups), -(-max_samples // anchors_per_group))]
    return Subset(dataset, np.concatenate(picked)[:max_samples].tolist())


def epoch_loader(dataset: Dataset[Batch], train: TrainConfig, ctx: DistContext, shuffle: bool, num_workers: int,
                 device: torch.device
                 ) -> tuple[DataLoader[Batch], DistributedSampler[Batch] | GroupedBatchSampler | None, torch.Generator]:
    """The loader of one split for every epoch of a run, its sampler (`set_epoch` per epoch; None when
    not shuffled) and the generator the run reseeds per epoch. Shuffled with `anchors_per_group` > 1:
    grouped batches (`GroupedBatchSampler`); else a `DistributedSampler` (one shard per rank)."""
    generator = torch.Generator()
    generator.manual_seed(train.seed)
    common: dict[str, Any] = {"num_workers": num_workers, "pin_memory": device.type == "cuda",
                              "persistent_workers": num_workers > 0}
    if shuffle and train.anchors_per_group > 1:
        base, indices = base_and_indices(dataset)
        batches = GroupedBatchSampler(scenario_groups([base.scenario_ids[i] for i in indices], train.anchors_per_group),
                                      train.batch_size, train.seed, ctx.rank, ctx.world_size)
        return DataLoader(dataset, batch_sampler=batches, **common), batches, generator
    sampler: DistributedSampler[Batch] | None = DistributedSampler(
        dataset, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=True, seed=train.seed, drop_last=False) \
        if shuffle else None
    loader = DataLoader(dataset, batch_size=train.batch_size, sampler=sampler, shuffle=False, generator=generator,
                        **common)
    return loader, sampler, generator

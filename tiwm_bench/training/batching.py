"""Training batches that share frames: groups of consecutive anchors of one scenario
(`GroupedBatchSampler`), and each batch's distinct frames (`dedupe_frames`), so that the encoder runs
once per frame."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler


def sample_frame_keys(scenario_ids: list[str], input_frames: np.ndarray, view_frames: np.ndarray | None = None
                      ) -> np.ndarray:
    """One int64 key per raster of every sample: (S, F + 1) from the samples' scenario ids (S,), input
    frame indices (S, F + 1) and the frames they are drawn in (`view_frames`, same shape; None: each
    its own). Equal keys = the same raster: a frame drawn in another sample's anchor frame is another."""
    _, scenario_code = np.unique(np.asarray(scenario_ids), return_inverse=True)
    frames = np.asarray(input_frames, dtype=np.int64)
    views = frames if view_frames is None else np.asarray(view_frames, dtype=np.int64)
    span = int(max(frames.max(), views.max())) + 1 if frames.size else 1
    return (scenario_code.astype(np.int64)[:, None] * span + views) * span + frames


def scenario_groups(scenario_ids: list[str], anchors_per_group: int) -> list[np.ndarray]:
    """Sample indices cut into groups of up to `anchors_per_group` consecutive samples of one
    scenario (samples are ordered by scenario, then anchor, as `RasterSampleDataset` orders them).

    Args:
        scenario_ids: (S,) scenario of each sample.
        anchors_per_group: group size G (1: every sample on its own).
    """
    if anchors_per_group < 1:
        raise ValueError(f"anchors_per_group: must be >= 1, got {anchors_per_group}")
    ids = np.asarray(scenario_ids)
    bounds = np.r_[0, np.flatnonzero(ids[1:] != ids[:-1]) + 1, len(ids)]
    return [np.arange(first, min(first + anchors_per_group, stop))
            for start, stop in zip(bounds[:-1], bounds[1:], strict=True)
            for first in range(int(start), int(stop), anchors_per_group)]


def dedupe_frames(batch_frame_keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct frames of a batch: positions (U,) into the flattened (B · (F + 1)) frames, first
    occurrence of each key, and inverse (B, F + 1) such that flat[positions][inverse] == flat."""
    keys = np.asarray(batch_frame_keys)
    _, positions, inverse = np.unique(keys.reshape(-1), return_index=True, return_inverse=True)
    return positions.astype(np.int64), inverse.reshape(keys.shape).astype(np.int64)


class GroupedBatchSampler(Sampler[list[int]]):
    """Batches of whole groups of consecutive anchors, the groups shuffled per epoch.

        sampler = GroupedBatchSampler(scenario_groups(dataset.scenario_ids, 8), batch_size=32, seed=0)
        loader = DataLoader(dataset, batch_sampler=sampler)
        positions, inverse = dedupe_frames(frame_keys[batch["index"]])   # (U,), (B, F + 1)

    Consecutive samples of a scenario (anchors 0.5 s apart) share 3 of their 4 history frames, and
    a sample's frame t+0.5 s is the next sample's frame t. A batch of 32 shuffled samples encodes
    128 history frames (160 with the intent target); a batch of 4 groups of 8 consecutive anchors
    encodes 44 distinct history frames (48 with the target).

    Each batch holds batch_size / G groups (a scenario's last group may be shorter, so batches
    hold up to batch_size samples). Under DDP every rank takes every world_size-th group of the
    shuffled order, so the ranks see disjoint samples; like `DistributedSampler`, the order is
    padded with its first groups to a multiple of world_size, so every rank makes the same number
    of steps. Deterministic: the order depends only on (seed, epoch).

    Args:
        groups: from `scenario_groups`.
        batch_size: samples per batch (a multiple of the group size is best).
        seed: shuffling seed; `set_epoch` picks the epoch.
        rank, world_size: this process's share under DDP.
    """

    def __init__(self, groups: list[np.ndarray], batch_size: int, seed: int, rank: int = 0,
                 world_size: int = 1) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {batch_size}")
        self.groups = groups
        self.group_size = max(len(g) for g in groups)
        self.groups_per_batch = max(1, batch_size // self.group_size)
        self.seed, self.rank, self.world_size, self.epoch = seed, rank, world_size, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _my_groups(self) -> list[np.ndarray]:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.groups))
        order = np.resize(order, self._groups_per_rank * self.world_size)  # pads with the first groups
        return [self.groups[i] for i in order[self.rank::self.world_size]]

    @property
    def _groups_per_rank(self) -> int:
        return -(-len(self.groups) // self.world_size)

    def __iter__(self) -> Iterator[list[int]]:
        mine = self._my_groups()
        for start in range(0, len(mine), self.groups_per_batch):
            yield [int(i) for g in mine[start:start + self.groups_per_batch] for i in g]

    def __len__(self) -> int:
        return -(-self._groups_per_rank // self.groups_per_batch)

    @property
    def num_samples(self) -> int:
        """Samples this rank sees in the current epoch."""
        return sum(len(g) for g in self._my_groups())

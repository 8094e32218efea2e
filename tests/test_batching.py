"""Grouped batches of consecutive anchors and the frame de-duplication that makes them cheap."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tiwm_bench.model.profiles import get_profile
from tiwm_bench.model.variants import build_model
from tiwm_bench.training.batching import GroupedBatchSampler, dedupe_frames, sample_frame_keys, scenario_groups
from tiwm_data.dataset.samples import SampleSpec, input_frame_indices


def _samples(anchors_per_scenario: int = 16, scenarios: int = 3) -> tuple[list[str], np.ndarray]:
    spec = SampleSpec()
    ids = [f"s{i}" for i in range(scenarios) for _ in range(anchors_per_scenario)]
    anchors = np.tile(30 + 10 * np.arange(anchors_per_scenario), scenarios)
    return ids, input_frame_indices(anchors, spec)


def test_consecutive_anchors_share_frames_as_counted() -> None:
    ids, frames = _samples()
    keys = sample_frame_keys(ids, frames)
    # 8 consecutive anchors 10 frames apart: frames a-30 ... a+70+10, i.e. 8 + 3 + 1 distinct
    positions, inverse = dedupe_frames(keys[:8])
    assert len(positions) == 12
    assert len(dedupe_frames(keys[:8, :-1])[0]) == 11
    # different scenarios never share a key, even at the same frame number
    assert len(dedupe_frames(keys[[0, 16]])[0]) == 10
    flat = keys[:8].reshape(-1)
    assert np.array_equal(flat[positions][inverse], keys[:8])


def test_scenario_groups_cut_per_scenario() -> None:
    ids = ["a"] * 5 + ["b"] * 3
    groups = scenario_groups(ids, 2)
    assert [g.tolist() for g in groups] == [[0, 1], [2, 3], [4], [5, 6], [7]]
    assert [g.tolist() for g in scenario_groups(ids, 1)] == [[i] for i in range(8)]
    with pytest.raises(ValueError):
        scenario_groups(ids, 0)


def test_grouped_sampler_covers_every_sample_once_and_is_seeded() -> None:
    ids, _ = _samples(16, 5)
    groups = scenario_groups(ids, 8)
    sampler = GroupedBatchSampler(groups, batch_size=32, seed=3)
    sampler.set_epoch(1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 3 and sampler.num_samples == 80
    assert sorted(i for b in batches for i in b) == list(range(80))
    whole_groups = {tuple(g.tolist()) for g in groups}
    for batch in batches:  # whole groups only
        assert all(tuple(batch[i:i + 8]) in whole_groups for i in range(0, len(batch), 8))
    assert batches == list(sampler)  # same epoch, same order
    sampler.set_epoch(2)
    assert list(sampler) != batches


def test_grouped_sampler_ranks_are_disjoint_and_equally_long() -> None:
    groups = scenario_groups(["a"] * 24 + ["b"] * 16, 8)  # 5 groups over 2 ranks: padded to 6
    ranks = [GroupedBatchSampler(groups, batch_size=16, seed=0, rank=r, world_size=2) for r in range(2)]
    batches = [list(s) for s in ranks]
    assert len(batches[0]) == len(batches[1]) == len(ranks[0]) == 2
    seen = [set(i for b in r for i in b) for r in batches]
    assert seen[0] | seen[1] == set(range(40))


@pytest.mark.parametrize("motion_token", [False, True])
def test_model_on_deduplicated_frames_equals_the_plain_forward(motion_token: bool) -> None:
    torch.manual_seed(0)
    config = dataclasses.replace(get_profile("smoke").model, motion_token=motion_token)
    model = build_model(config, "future-no-intent").eval()
    ids, frames = _samples(4, 1)
    keys = sample_frame_keys(ids, frames)[:, :-1]  # history frames only
    positions, inverse = dedupe_frames(keys)
    distinct = torch.rand(len(positions), 6, 64, 64)
    per_sample = distinct[torch.from_numpy(inverse)]  # (4, 4, 6, 64, 64), frames repeated
    with torch.no_grad():
        plain = model(per_sample)
        indexed = model(distinct, frame_index=torch.from_numpy(inverse))
    assert torch.allclose(plain.trajectories, indexed.trajectories, atol=1e-6)
    assert torch.allclose(plain.mode_logits, indexed.mode_logits, atol=1e-6)

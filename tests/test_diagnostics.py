"""Token diagnostics in closed form, the EMA intent target, the warmup schedule, strided subsets."""

from __future__ import annotations

import math
from itertools import pairwise

import numpy as np
import pytest
import torch

from tiwm_bench.model.profiles import get_profile
from tiwm_bench.model.variants import build_model
from tiwm_bench.training.data import strided_indices
from tiwm_bench.training.diagnostics import (
    TRAVEL_GRID_M,
    effective_rank,
    ego_speed_mps,
    map_registration_costs,
    mean_pairwise_cosine,
    ridge_fit,
    ridge_probe_r2,
)
from tiwm_bench.training.intent_target import IntentTarget
from tiwm_bench.training.train import lr_factor
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.rasterize import pixel_from_ego


def test_effective_rank_closed_forms() -> None:
    # d orthogonal directions of equal spread: rank d (rows ±e_i centre to themselves)
    d = 5
    rows = np.concatenate([np.eye(d), -np.eye(d)])
    assert effective_rank(rows) == pytest.approx(d)
    # rank 1: points on a line
    assert effective_rank(np.outer(np.arange(6.0), [1.0, 2.0, 3.0])) == pytest.approx(1.0)
    # collapse: every row the same
    assert effective_rank(np.ones((4, 3))) == 0.0
    # two directions with spreads 3:1 -> p = (3/4, 1/4)
    two = np.array([[3.0, 0.0], [-3.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    p = np.array([0.75, 0.25])
    assert effective_rank(two) == pytest.approx(math.exp(-(p * np.log(p)).sum()))


def test_mean_pairwise_cosine_closed_forms() -> None:
    assert mean_pairwise_cosine(np.array([[1.0, 0.0], [2.0, 0.0], [5.0, 0.0]])) == pytest.approx(1.0)
    assert mean_pairwise_cosine(np.eye(3)) == pytest.approx(0.0)
    assert mean_pairwise_cosine(np.array([[1.0, 0.0], [-1.0, 0.0]])) == pytest.approx(-1.0)
    # 60 degrees between two rows, identical third: pairs (0.5, 0.5, 1) -> 2/3
    sixty = [math.cos(math.pi / 3), math.sin(math.pi / 3)]
    assert mean_pairwise_cosine(np.array([[1.0, 0.0], sixty, sixty])) == pytest.approx(2 / 3)


def test_ridge_probe_reads_a_linear_signal_and_not_noise() -> None:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(400, 6))
    groups = np.repeat(np.arange(40), 10)
    speed = 3.0 * features[:, 2] - features[:, 4] + 7.0
    assert ridge_probe_r2(features, speed, groups, alpha=1e-6) == pytest.approx(1.0, abs=1e-6)
    assert ridge_probe_r2(features, rng.normal(size=400), groups) < 0.1
    with pytest.raises(ValueError, match="two groups"):
        ridge_probe_r2(features, speed, np.zeros(400))


def test_ego_speed_from_the_last_history_step() -> None:
    history = np.zeros((2, 4, 3))
    history[0, -2, :2] = [-3.0, -4.0]  # 5 m in 0.5 s
    assert ego_speed_mps(history, 0.5).tolist() == [10.0, 0.0]


def test_ema_target_gets_no_gradient_and_follows_the_online_model() -> None:
    torch.manual_seed(0)
    model = build_model(get_profile("smoke").model, "future-intent")
    target = IntentTarget(model, "ema", decay=0.75)
    frames = torch.rand(2, 6, 64, 64)
    tokens = target.tokens(frames)
    assert not tokens.requires_grad and tokens.shape == (2, 8, 32)
    ema = target._ema
    assert ema is not None and not ema.training and not any(p.requires_grad for p in ema.parameters())
    before = {k: v.clone() for k, v in ema.state_dict().items()}
    with torch.no_grad():  # an "optimizer step" on the online model
        for p in model.parameters():
            p.add_(1.0)
    target.update(model)
    for (name, param), online in zip(ema.named_parameters(), model.parameters(), strict=True):
        # tau * old + (1 - tau) * new, new = old + 1 (the copy started equal)
        torch.testing.assert_close(param, before[name] + 0.25, msg=name)
        assert not torch.equal(param, online)
    # the online model's BatchNorm statistics are untouched by the target pass
    stats = [m.running_mean.clone() for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    target.tokens(frames)
    assert all(torch.equal(m.running_mean, s) for m, s in
               zip([m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)], stats, strict=True))
    restored = IntentTarget(model, "ema", decay=0.75)
    restored.load_state_dict(target.state_dict())
    torch.testing.assert_close(restored.tokens(frames), target.tokens(frames))


def test_online_target_uses_eval_mode_and_leaves_the_model_training() -> None:
    torch.manual_seed(0)
    model = build_model(get_profile("smoke").model, "future-intent").train()
    target = IntentTarget(model, "online", decay=0.99)
    stats = [m.running_mean.clone() for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    frames = torch.rand(3, 6, 64, 64)
    with torch.no_grad():
        model.eval()
        expected = model.encode_frame_tokens(frames)
        model.train()
    torch.testing.assert_close(target.tokens(frames), expected)
    assert model.training and target.state_dict() is None
    after = [m.running_mean for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert all(torch.equal(a, b) for a, b in zip(stats, after, strict=True))


def test_warmup_then_cosine() -> None:
    factors = [lr_factor(step, 10, 2, "cosine", 0.1) for step in range(10)]
    assert factors[:2] == [0.5, 1.0]
    assert factors[2] == pytest.approx(1.0)
    assert factors[-1] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 7 / 8)))
    assert all(a >= b for a, b in pairwise(factors[1:]))
    assert lr_factor(5, 10, 0, "constant", 0.0) == 1.0
    assert lr_factor(0, 10, 0, "cosine", 0.0) == 1.0


def test_strided_subset_spans_the_whole_split() -> None:
    assert strided_indices(10, 5) == [0, 2, 4, 6, 8]
    assert strided_indices(10, 3) == [0, 3, 6]
    assert strided_indices(4, 10) == [0, 1, 2, 3]
    picks = strided_indices(10368, 2048)
    assert len(set(picks)) == 2048 and picks[-1] >= 10368 - 16  # reaches the last scenario (16 samples each)


def _map_frames(travel_m: float, stop_line: bool) -> tuple[np.ndarray, np.ndarray]:
    """Two (2, 256, 256) map frames (LANE, STOP_LINE) 0.5 s apart of an ego driving straight up a lane
    strip; with `stop_line`, a stop line across it 10 m ahead of the ego in the later frame."""
    frames = np.zeros((2, 2, 256, 256), np.uint8)
    frames[:, 0, :, 120:136] = 1  # the lane: the same in both frames whatever the travel
    if stop_line:
        row_now = 108  # ≈ 10 m ahead of the rear axle (row 127.5) at 0.5 m/px, heading up
        row_before = row_now - round(travel_m / 0.5)  # it was further ahead before
        frames[1, 1, row_now:row_now + 2, 120:136] = 1
        frames[0, 1, row_before:row_before + 2, 120:136] = 1
    return frames[0], frames[1]


def test_map_registration_recovers_the_travel_a_stop_line_shows() -> None:
    matrix = pixel_from_ego(RasterConfig())
    pose = np.array([-6.0, 0.0, 0.0])  # 6 m behind: 12 m/s
    previous, current = _map_frames(6.0, stop_line=True)
    costs = map_registration_costs(previous, current, pose, matrix, crop_px=128)
    assert costs.shape == TRAVEL_GRID_M.shape
    assert TRAVEL_GRID_M[int(np.argmin(costs))] == pytest.approx(6.0)
    assert costs.min() == pytest.approx(0.0, abs=1e-6)  # a whole-pixel shift: the frames agree exactly
    assert costs[0] == pytest.approx(2 * 2 * 16)  # no travel: both stop lines (2 rows × 16 px) disagree
    # only the logged direction is kept: the distance searched is the same whatever the logged one
    assert np.array_equal(map_registration_costs(previous, current, np.array([-1.0, 0.0, 0.0]), matrix, 128), costs)


def test_map_registration_is_flat_where_the_map_looks_the_same() -> None:
    previous, current = _map_frames(6.0, stop_line=False)
    costs = map_registration_costs(previous, current, np.array([-6.0, 0.0, 0.0]), pixel_from_ego(RasterConfig()), 128)
    assert np.all(costs == 0.0)  # a straight strip: every travel matches


def test_ridge_fit_recovers_a_linear_target_and_shrinks_with_alpha() -> None:
    x = np.array([[0.0, 1.0], [1.0, 0.0], [2.0, 1.0], [3.0, 0.0], [4.0, 1.0]])
    y = 3.0 * x[:, 0] - 2.0 * x[:, 1] + 1.0
    query = np.array([[5.0, 0.0], [0.5, 0.5]])
    np.testing.assert_allclose(ridge_fit(x, y, alpha=0.0)(query), [16.0, 1.5], atol=1e-9)
    shrunk = ridge_fit(x, y, alpha=1e9)(query)  # all weight penalized away: the mean of y
    np.testing.assert_allclose(shrunk, [y.mean(), y.mean()], atol=1e-6)

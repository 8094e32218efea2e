"""Open-loop planning metrics: closed-form cases, MAX vs AVG, validation, and an independent re-implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiwm_bench.metrics.open_loop import (
    MeanStd,
    MetricInputError,
    ade_all_steps_m,
    evaluate_planning,
    horizon_step_indices,
    l2_at_horizons_m,
    l2_avg_to_horizons_m,
    mean_std,
    min_ade_m,
    min_fde_m,
    per_mode_l2_m,
    per_step_l2_m,
    summarize_l2,
)
from tiwm_data.core.errors import TiwmError

STEP_S = 0.5
MEAN_STD_FIELDS = ("l2_1s_m", "l2_2s_m", "l2_3s_m", "ade_m", "fde_m", "l2_avg_1s_m", "l2_avg_2s_m",
                   "l2_avg_3s_m", "ade_all_steps_m")


def straight_gt(n: int = 3, t: int = 6, speed_mps: float = 10.0) -> np.ndarray:
    """(n, t, 2): straight ahead at `speed_mps`, waypoints every 0.5 s."""
    x = speed_mps * STEP_S * np.arange(1, t + 1)
    gt = np.zeros((n, t, 2))
    gt[..., 0] = x
    return gt


@pytest.mark.parametrize("n", [1, 3, 17], ids=["one", "three", "seventeen"])
def test_perfect_prediction_is_zero(n: int) -> None:
    gt = straight_gt(n)
    metrics = evaluate_planning(gt.copy(), gt)
    assert metrics.num_samples == n
    for name in MEAN_STD_FIELDS:
        assert getattr(metrics, name) == MeanStd(0.0, 0.0), name


@pytest.mark.parametrize(
    "offset_m",
    [np.array([1.0, 0.0]), np.array([0.0, -2.5]), np.array([3.0, 4.0])],
    ids=["forward-1m", "right-2.5m", "3-4-5"],
)
def test_constant_offset_is_its_norm_everywhere(offset_m: np.ndarray) -> None:
    gt = straight_gt(4)
    expected = float(np.hypot(*offset_m))
    metrics = evaluate_planning(gt + offset_m, gt)
    for name in MEAN_STD_FIELDS:
        value = getattr(metrics, name)
        assert value.mean == pytest.approx(expected), name
        assert value.std == pytest.approx(0.0, abs=1e-12), name


def test_linear_error_growth_max_and_avg_differ() -> None:
    # e_k = k metres (k = 1..6 at 0.5 ... 3 s): lateral drift of 1 m per waypoint.
    gt = straight_gt(1)
    pred = gt.copy()
    pred[0, :, 1] = np.arange(1, 7)
    metrics = evaluate_planning(pred, gt)
    # MAX: the error at 1 s (k=2), 2 s (k=4), 3 s (k=6); ADE = (2 + 4 + 6) / 3; FDE = 6.
    assert (metrics.l2_1s_m.mean, metrics.l2_2s_m.mean, metrics.l2_3s_m.mean) == (2.0, 4.0, 6.0)
    assert metrics.ade_m.mean == pytest.approx(4.0)
    assert metrics.fde_m.mean == 6.0
    # AVG: (1+2)/2, (1+2+3+4)/4, (1+...+6)/6.
    assert metrics.l2_avg_1s_m.mean == pytest.approx(1.5)
    assert metrics.l2_avg_2s_m.mean == pytest.approx(2.5)
    assert metrics.l2_avg_3s_m.mean == pytest.approx(3.5)
    assert metrics.ade_all_steps_m.mean == pytest.approx(3.5)
    # The MAX average is 4/3.5 times the ADE under linear growth (metric-protocol.md §2).
    assert metrics.ade_m.mean / metrics.ade_all_steps_m.mean == pytest.approx(4.0 / 3.5)


def test_hand_computed_two_samples_mean_and_std() -> None:
    # Sample 0 errs only at 1 s (3-4-5 triangle at k=2); sample 1 only at 3 s (2 m at k=6).
    gt = straight_gt(2)
    pred = gt.copy()
    pred[0, 1] += (3.0, 4.0)
    pred[1, 5] += (0.0, 2.0)
    errors = per_step_l2_m(pred, gt)
    np.testing.assert_allclose(errors, [[0, 5, 0, 0, 0, 0], [0, 0, 0, 0, 0, 2]])
    metrics = summarize_l2(errors)
    assert metrics.l2_1s_m == MeanStd(2.5, 2.5)  # values 5 and 0
    assert metrics.l2_2s_m == MeanStd(0.0, 0.0)
    assert metrics.l2_3s_m == MeanStd(1.0, 1.0)  # values 0 and 2
    assert metrics.fde_m == metrics.l2_3s_m
    assert metrics.ade_m.mean == pytest.approx((5 / 3 + 2 / 3) / 2)
    assert metrics.ade_m.std == pytest.approx(abs(5 / 3 - 2 / 3) / 2)
    assert metrics.l2_avg_1s_m.mean == pytest.approx((2.5 + 0.0) / 2)  # sample 0: (0+5)/2
    assert metrics.l2_avg_2s_m.mean == pytest.approx((1.25 + 0.0) / 2)  # sample 0: 5/4
    assert metrics.l2_avg_3s_m.mean == pytest.approx((5 / 6 + 2 / 6) / 2)


def test_horizons_derive_from_step() -> None:
    assert horizon_step_indices((1.0, 2.0, 3.0), 0.5, 6).tolist() == [1, 3, 5]
    assert horizon_step_indices((1.0, 2.0, 3.0), 1.0, 3).tolist() == [0, 1, 2]
    assert horizon_step_indices((1.0, 2.0, 3.0), 0.1, 30).tolist() == [9, 19, 29]
    # 1 Hz waypoints: e_k = k, so MAX@1,2,3 s = 1, 2, 3 and AVG@2 s = 1.5.
    errors = np.array([[1.0, 2.0, 3.0]])
    assert l2_at_horizons_m(errors, step_s=1.0).tolist() == [[1.0, 2.0, 3.0]]
    assert l2_avg_to_horizons_m(errors, step_s=1.0).tolist() == [[1.0, 1.5, 2.0]]
    metrics = summarize_l2(errors, step_s=1.0)
    assert (metrics.ade_m.mean, metrics.fde_m.mean, metrics.step_s) == (2.0, 3.0, 1.0)


@pytest.mark.parametrize(
    ("horizons_s", "step_s", "num_steps", "expected"),
    [
        ((1.0,), 0.0, 6, "step_s: must be a positive"),
        ((1.0,), float("nan"), 6, "step_s: must be a positive"),
        ((1.0,), True, 6, "step_s: must be a positive"),
        ((1.25,), 0.5, 6, "1.25 s is not a positive whole number of 0.5 s steps"),
        ((0.0,), 0.5, 6, "is not a positive whole number"),
        ((3.0,), 0.5, 4, "3.0 s needs 6 waypoints of 0.5 s, the trajectories have 4"),
    ],
    ids=["zero-step", "nan-step", "bool-step", "off-grid", "zero-horizon", "too-short"],
)
def test_bad_horizons(horizons_s: tuple[float, ...], step_s: float, num_steps: int, expected: str) -> None:
    with pytest.raises(MetricInputError, match=expected.replace("(", r"\(").replace(".", r"\.")):
        horizon_step_indices(horizons_s, step_s, num_steps)


@pytest.mark.parametrize(
    ("pred_shape", "gt_shape", "expected"),
    [
        ((3, 6, 2), (3, 5, 2), "pred_xy_m: expected shape (3, 5, 2)"),
        ((2, 6, 2), (3, 6, 2), "pred_xy_m: expected shape (3, 6, 2)"),
        ((3, 6, 3), (3, 6, 3), "gt_xy_m: expected shape (N, T, 2)"),
        ((3, 6), (3, 6), "gt_xy_m: expected shape (N, T, 2)"),
        ((3, 6, 2), (3, 0, 2), "gt_xy_m: expected shape (N, T, 2) with T >= 1"),
        ((3, 1, 6, 2), (3, 6, 2), "pred_xy_m: expected shape (3, 6, 2)"),
    ],
    ids=["steps", "samples", "xyz", "no-xy-axis", "no-steps", "extra-mode-axis"],
)
def test_shape_errors(pred_shape: tuple[int, ...], gt_shape: tuple[int, ...], expected: str) -> None:
    with pytest.raises(MetricInputError) as info:
        per_step_l2_m(np.zeros(pred_shape), np.zeros(gt_shape))
    assert expected in str(info.value)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
@pytest.mark.parametrize("which", ["pred_xy_m", "gt_xy_m"])
def test_non_finite_inputs_name_the_array_and_index(bad: float, which: str) -> None:
    pred, gt = straight_gt(3), straight_gt(3)
    (pred if which == "pred_xy_m" else gt)[2, 4, 1] = bad
    with pytest.raises(MetricInputError, match=rf"{which}: not finite \(NaN or inf\) at index \(2, 4, 1\)"):
        evaluate_planning(pred, gt)


def test_errors_are_typed_value_errors_and_other_inputs() -> None:
    assert issubclass(MetricInputError, ValueError) and issubclass(MetricInputError, TiwmError)
    with pytest.raises(MetricInputError, match="pred_xy_m: not a numeric array"):
        per_step_l2_m([["a", "b"]], np.zeros((1, 1, 2)))
    with pytest.raises(MetricInputError, match="no samples to aggregate"):
        summarize_l2(np.zeros((0, 6)))
    with pytest.raises(MetricInputError, match="errors must be >= 0"):
        summarize_l2(-np.ones((1, 6)))
    with pytest.raises(MetricInputError, match=r"per_step_l2_m: expected shape \(N, T\)"):
        ade_all_steps_m(np.zeros((2, 6, 2)))
    with pytest.raises(MetricInputError, match="ade: no samples"):
        mean_std([], "ade")
    # Lists are accepted like arrays; inputs are not modified.
    gt = straight_gt(1)
    before = gt.copy()
    assert per_step_l2_m(gt.tolist(), gt).tolist() == [[0.0] * 6]
    np.testing.assert_array_equal(gt, before)


def test_best_of_k() -> None:
    gt = straight_gt(2)
    modes = np.repeat(gt[:, None], 3, axis=1)  # (2, 3, 6, 2)
    modes[:, 0] += (0.0, 1.0)  # mode 0: 1 m everywhere -> ADE 1, FDE 1
    modes[:, 1, :5] += (0.0, 3.0)  # mode 1: 3 m except the last point -> ADE 2.5, FDE 0
    modes[:, 2] += (2.0, 0.0)  # mode 2: 2 m everywhere
    modes[1, 0] += (0.0, 9.0)  # sample 1: mode 0 becomes 10 m everywhere
    assert per_mode_l2_m(modes, gt).shape == (2, 3, 6)
    # Each minimum is taken on its own: the best ADE mode and the best FDE mode may differ.
    np.testing.assert_allclose(min_ade_m(modes, gt), [1.0, 2.0])
    np.testing.assert_allclose(min_fde_m(modes, gt), [0.0, 0.0])
    np.testing.assert_allclose(min_ade_m(gt[:, None], gt), [0.0, 0.0])  # K = 1, perfect
    with pytest.raises(MetricInputError, match=r"pred_modes_xy_m: expected shape \(2, K, 6, 2\)"):
        min_ade_m(gt, gt)
    with pytest.raises(MetricInputError, match="pred_modes_xy_m: expected shape"):
        min_fde_m(np.zeros((2, 0, 6, 2)), gt)


def _reference_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, tuple[float, float]]:
    """Straightforward loops with math only, written independently of tiwm_bench.metrics.open_loop."""
    per_sample: dict[str, list[float]] = {name: [] for name in MEAN_STD_FIELDS}
    for p_traj, g_traj in zip(pred.tolist(), gt.tolist(), strict=True):
        e = [math.sqrt((p[0] - g[0]) ** 2 + (p[1] - g[1]) ** 2) for p, g in zip(p_traj, g_traj, strict=True)]
        at = {1: e[1], 2: e[3], 3: e[5]}
        per_sample["l2_1s_m"].append(at[1])
        per_sample["l2_2s_m"].append(at[2])
        per_sample["l2_3s_m"].append(at[3])
        per_sample["ade_m"].append((at[1] + at[2] + at[3]) / 3)
        per_sample["fde_m"].append(e[5])
        per_sample["l2_avg_1s_m"].append(sum(e[:2]) / 2)
        per_sample["l2_avg_2s_m"].append(sum(e[:4]) / 4)
        per_sample["l2_avg_3s_m"].append(sum(e[:6]) / 6)
        per_sample["ade_all_steps_m"].append(sum(e) / len(e))
    out = {}
    for name, values in per_sample.items():
        mean = sum(values) / len(values)
        out[name] = (mean, math.sqrt(sum((v - mean) ** 2 for v in values) / len(values)))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_independent_reimplementation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 50))
    gt = np.cumsum(rng.uniform(0.0, 6.0, (n, 6, 2)), axis=1)
    pred = gt + rng.normal(0.0, 1.0, (n, 6, 2)) * np.arange(1, 7)[None, :, None]
    metrics = evaluate_planning(pred, gt)
    for name, (mean, std) in _reference_metrics(pred, gt).items():
        value = getattr(metrics, name)
        assert value.mean == pytest.approx(mean, rel=1e-12), name
        assert value.std == pytest.approx(std, rel=1e-9, abs=1e-12), name
    # Key identity for 6 x 0.5 s: AVG L2@3s is the all-step ADE; MAX L2@3s is the FDE.
    assert metrics.l2_avg_3s_m.mean == pytest.approx(metrics.ade_all_steps_m.mean)
    assert metrics.l2_3s_m == metrics.fde_m
    # Best-of-K with K = 1 is the single-trajectory metric, sample by sample.
    np.testing.assert_allclose(min_ade_m(pred[:, None], gt), ade_all_steps_m(per_step_l2_m(pred, gt)))
    np.testing.assert_allclose(min_fde_m(pred[:, None], gt), per_step_l2_m(pred, gt)[:, -1])


def test_to_dict_is_json_ready() -> None:
    gt = straight_gt(2)
    document = evaluate_planning(gt + (0.0, 1.0), gt).to_dict()
    assert document["num_samples"] == 2 and document["step_s"] == 0.5
    assert set(document) == {"num_samples", "step_s", *MEAN_STD_FIELDS}
    assert document["ade_m"] == {"mean": 1.0, "std": 0.0}
    assert str(MeanStd(1.23456, 0.5)) == "1.235 ± 0.500"

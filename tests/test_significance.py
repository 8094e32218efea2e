"""Scenario-level paired bootstrap: closed-form cases, weighting by sample count, coverage in a
simulated case, permutation invariance, determinism, speed and bad input."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tiwm_bench.metrics.open_loop import MetricInputError
from tiwm_bench.report.significance import (
    DEFAULT_NUM_RESAMPLES,
    DEFAULT_SEED,
    PairedDifference,
    mean_over_seeds,
    paired_bootstrap,
)


def _scenarios(num_scenarios: int, per_scenario: int) -> np.ndarray:
    return np.repeat([f"s-{g:04d}" for g in range(num_scenarios)], per_scenario)


def _correlated_pair(rng: np.random.Generator, num_scenarios: int, true_difference: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ADE-like values: a scenario effect shared by both planners plus a scenario effect on the
    difference (the correlation the bootstrap must respect) plus per-sample noise; 5–30 samples each."""
    sizes = rng.integers(5, 31, size=num_scenarios)
    ids = np.repeat([f"s-{g:04d}" for g in range(num_scenarios)], sizes)
    code = np.repeat(np.arange(num_scenarios), sizes)
    base = rng.gamma(2.0, 0.5, size=num_scenarios)[code] + rng.normal(0.0, 0.1, size=ids.size)
    shift = true_difference + rng.normal(0.0, 0.3, size=num_scenarios)[code] + rng.normal(0.0, 0.1, size=ids.size)
    return base + shift, base, ids


def test_identical_planners_give_zero_with_zero_width() -> None:
    values = np.random.default_rng(1).uniform(0.1, 3.0, size=120)
    result = paired_bootstrap(values, values, _scenarios(12, 10))
    assert (result.mean_difference, result.ci_low, result.ci_high) == (0.0, 0.0, 0.0)
    assert result.verdict() == "not significant"
    assert (result.num_samples, result.num_scenarios) == (120, 12)
    assert (result.num_resamples, result.seed, result.confidence) == (DEFAULT_NUM_RESAMPLES, DEFAULT_SEED, 0.95)


@pytest.mark.parametrize("c", [0.1, -0.37, 1e-3, 2.5])
def test_constant_difference_gives_exactly_c_with_zero_width(c: float) -> None:
    ids = np.repeat(["s-0", "s-1", "s-2", "s-3"], [1, 7, 30, 2])  # unequal scenario sizes
    result = paired_bootstrap(np.full(40, c), np.zeros(40), ids)  # a_i - b_i == c exactly
    assert result.mean_difference == result.ci_low == result.ci_high == c
    assert result.verdict() == ("higher" if c > 0 else "lower")
    # On top of varied values: b on a dyadic grid, c dyadic, so a - b == c exactly in floats.
    b = np.random.default_rng(2).integers(0, 64, size=40) / 16.0
    dyadic = round(c * 8) / 8 or 0.125
    exact = paired_bootstrap(b + dyadic, b, ids)
    assert exact.mean_difference == exact.ci_low == exact.ci_high == dyadic
    # Arbitrary floats: a - b equals c only up to rounding, and so does the result.
    floats = np.random.default_rng(3).uniform(0.1, 3.0, size=40)
    rounded = paired_bootstrap(floats + c, floats, ids)
    assert rounded.mean_difference == pytest.approx(c, abs=1e-14)
    assert rounded.ci_high - rounded.ci_low < 1e-14


def test_one_scenario_gives_zero_width() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 2, size=17), rng.uniform(0, 2, size=17)
    result = paired_bootstrap(a, b, ["only"] * 17)
    assert result.num_scenarios == 1
    assert result.ci_low == result.ci_high == result.mean_difference
    assert result.mean_difference == pytest.approx(float(np.mean(a - b)), abs=1e-14)


def test_scenarios_weigh_their_sample_count() -> None:
    # Scenario A: 3 samples, difference 1; scenario B: 1 sample, difference 0. The mean over samples
    # is 3/4 (not the 1/2 of the scenario means). A resample is AA (mean 1), AB / BA (3/4) or BB (0),
    # with probabilities 1/4, 1/2, 1/4: the 2.5 % and 97.5 % quantiles of 2,000 draws are 0 and 1.
    a = np.array([1.0, 1.0, 1.0, 0.0])
    result = paired_bootstrap(a, np.zeros(4), ["A", "A", "A", "B"])
    assert result.mean_difference == 0.75
    assert (result.ci_low, result.ci_high) == (0.0, 1.0)
    assert result.verdict() == "not significant"


def test_interval_covers_the_true_difference_in_a_simulated_case() -> None:
    rng = np.random.default_rng(4)
    a, b, ids = _correlated_pair(rng, 72, 0.2)
    result = paired_bootstrap(a, b, ids)
    assert result.num_scenarios == 72
    assert result.ci_low < 0.2 < result.ci_high
    assert result.ci_low < result.mean_difference < result.ci_high
    assert result.verdict() == "higher"
    # Coverage over repeated simulations, near the nominal 95 % (a cluster bootstrap of 72 clusters
    # undercovers a little; resampling samples instead would cover far less here).
    covered = []
    for _ in range(100):
        a, b, ids = _correlated_pair(rng, 72, 0.2)
        r = paired_bootstrap(a, b, ids, num_resamples=500)
        covered.append(r.ci_low <= 0.2 <= r.ci_high)
    assert np.mean(covered) >= 0.85


def test_resampling_scenarios_is_wider_than_resampling_samples() -> None:
    a, b, ids = _correlated_pair(np.random.default_rng(5), 72, 0.0)
    clustered = paired_bootstrap(a, b, ids)
    naive = paired_bootstrap(a, b, np.arange(a.size).astype(str))  # every sample its own "scenario"
    assert naive.mean_difference == pytest.approx(clustered.mean_difference, abs=1e-12)
    assert (clustered.ci_high - clustered.ci_low) > 2 * (naive.ci_high - naive.ci_low)


def test_permuting_samples_changes_nothing() -> None:
    rng = np.random.default_rng(6)
    a, b, ids = _correlated_pair(rng, 30, 0.1)
    result = paired_bootstrap(a, b, ids)
    for _ in range(3):
        order = rng.permutation(a.size)
        assert paired_bootstrap(a[order], b[order], ids[order]) == result  # to the bit
    assert paired_bootstrap(list(a), list(b), list(ids)) == result


def test_deterministic_seed_and_settings() -> None:
    a, b, ids = _correlated_pair(np.random.default_rng(7), 40, 0.1)
    assert paired_bootstrap(a, b, ids) == paired_bootstrap(a, b, ids, seed=DEFAULT_SEED)
    other = paired_bootstrap(a, b, ids, seed=1)
    assert other.seed == 1 and other.mean_difference == paired_bootstrap(a, b, ids).mean_difference
    assert other.ci_low != paired_bootstrap(a, b, ids).ci_low
    wide = paired_bootstrap(a, b, ids, confidence=0.99, num_resamples=300)
    assert wide.num_resamples == 300 and wide.confidence == 0.99
    narrow = paired_bootstrap(a, b, ids, confidence=0.5, num_resamples=300)
    assert wide.ci_low < narrow.ci_low < narrow.ci_high < wide.ci_high
    assert set(paired_bootstrap(a, b, ids).to_dict()) == {
        "mean_difference", "ci_low", "ci_high", "confidence", "num_resamples", "seed", "num_samples", "num_scenarios"}


def test_vectorised_speed() -> None:
    # The paper's size: 72 validation scenarios, ~11k samples, 2,000 resamples.
    a, b, ids = _correlated_pair(np.random.default_rng(8), 72, 0.1)
    a, b, ids = np.tile(a, 8), np.tile(b, 8), np.tile(ids, 8)
    start = time.perf_counter()
    paired_bootstrap(a, b, ids)
    assert time.perf_counter() - start < 0.5  # milliseconds on an idle core; generous for a busy machine


@pytest.mark.parametrize(("ci_low", "ci_high", "verdict"), [
    (-0.3, -0.1, "lower"), (0.1, 0.2, "higher"), (-0.1, 0.1, "not significant"), (0.0, 0.2, "not significant"),
    (-0.2, 0.0, "not significant"), (0.0, 0.0, "not significant")])
def test_verdict(ci_low: float, ci_high: float, verdict: str) -> None:
    assert PairedDifference(0.0, ci_low, ci_high, 0.95, 10, 0, 5, 2).verdict() == verdict


def test_mean_over_seeds() -> None:
    np.testing.assert_array_equal(mean_over_seeds([[1.0, 2.0, 4.0], [3.0, 2.0, 0.0]]), [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(mean_over_seeds(np.array([[0.5, 1.5]])), [0.5, 1.5])
    with pytest.raises(MetricInputError, match="values_by_seed"):
        mean_over_seeds([])
    with pytest.raises(MetricInputError, match="values_by_seed"):
        mean_over_seeds([[1.0, 2.0], [1.0]])
    with pytest.raises(MetricInputError, match="not finite"):
        mean_over_seeds([[1.0, np.nan]])


def test_bad_input() -> None:
    ok = np.ones(4)
    ids = ["a", "a", "b", "b"]
    with pytest.raises(MetricInputError, match="same shape"):
        paired_bootstrap(ok, np.ones(3), ids)
    with pytest.raises(MetricInputError, match="same shape"):
        paired_bootstrap(ok, ok, ["a"])
    with pytest.raises(MetricInputError, match=r"expected shape \(S,\)"):
        paired_bootstrap(np.ones((2, 2)), np.ones((2, 2)), ids)
    with pytest.raises(MetricInputError, match="no samples"):
        paired_bootstrap([], [], [])
    with pytest.raises(MetricInputError, match="not finite"):
        paired_bootstrap([1.0, np.inf, 1.0, 1.0], ok, ids)
    with pytest.raises(MetricInputError, match="num_resamples"):
        paired_bootstrap(ok, ok, ids, num_resamples=0)
    with pytest.raises(MetricInputError, match="confidence"):
        paired_bootstrap(ok, ok, ids, confidence=1.0)

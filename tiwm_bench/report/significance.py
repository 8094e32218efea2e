"""Is planner A's mean error really lower than planner B's? A scenario-level paired bootstrap
(`paired_bootstrap`), pure numpy, no I/O, deterministic."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Final, Literal, TypeAlias

import numpy as np

from tiwm_bench.metrics.open_loop import MetricInputError
from tiwm_data.core.checks import is_int

#: Where an interval lies: below 0 ("lower": a below b), above 0 ("higher"), or touching or containing 0.
Verdict: TypeAlias = Literal["lower", "higher", "not significant"]

DEFAULT_NUM_RESAMPLES: Final[int] = 2000
DEFAULT_CONFIDENCE: Final[float] = 0.95
#: Seed of the resampling Generator: the same inputs always give the same interval.
DEFAULT_SEED: Final[int] = 0


@dataclass(frozen=True)
class PairedDifference:
    """mean(a) - mean(b) over the same samples and its scenario-bootstrap percentile interval.

    Attributes:
        mean_difference: mean over samples of a_i - b_i, in the unit of a and b.
        ci_low, ci_high: the percentile interval of the resampled means (same unit).
        confidence: the interval's nominal coverage, e.g. 0.95.
        num_resamples: bootstrap resamples drawn.
        seed: seed of the numpy Generator that drew them.
        num_samples: paired samples.
        num_scenarios: distinct scenarios (the resampled units).
    """

    mean_difference: float
    ci_low: float
    ci_high: float
    confidence: float
    num_resamples: int
    seed: int
    num_samples: int
    num_scenarios: int

    def verdict(self) -> Verdict:
        """"lower" (a below b: the interval lies below 0), "higher" (above 0), or "not significant"
        (the interval touches or contains 0)."""
        if self.ci_high < 0.0:
            return "lower"
        if self.ci_low > 0.0:
            return "higher"
        return "not significant"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _check_values(values: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MetricInputError(f"{name}: not a numeric array ({exc})") from None
    if array.ndim != 1:
        raise MetricInputError(f"{name}: expected shape (S,), got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array))[0])
        raise MetricInputError(f"{name}: not finite (NaN or inf) at index {bad}")
    return array


def mean_over_seeds(values_by_seed: Sequence[Any] | np.ndarray) -> np.ndarray:
    """Average each sample's value over training seeds: (num_seeds, S) -> float64 (S,).

    Every row must hold the same samples in the same order (one planner, one seed per row).

    Raises:
        MetricInputError: no seed, rows of different lengths, or non-finite values.
    """
    try:
        stacked = np.asarray(values_by_seed, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MetricInputError(f"values_by_seed: rows of different lengths or not numeric ({exc})") from None
    if stacked.ndim != 2 or stacked.shape[0] == 0:
        raise MetricInputError(f"values_by_seed: expected shape (num_seeds >= 1, S), got {stacked.shape}")
    if not np.all(np.isfinite(stacked)):
        raise MetricInputError("values_by_seed: not finite (NaN or inf)")
    mean: np.ndarray = stacked.mean(axis=0)
    return mean


def paired_bootstrap(a: Any, b: Any, scenario_ids: Any, *, num_resamples: int = DEFAULT_NUM_RESAMPLES,
                     confidence: float = DEFAULT_CONFIDENCE, seed: int = DEFAULT_SEED) -> PairedDifference:
    """Scenario-level paired bootstrap of mean(a) - mean(b).

        result = paired_bootstrap(ade_a_m, ade_b_m, scenario_ids)
        result.mean_difference, result.ci_low, result.ci_high, result.verdict()

    The two planners are scored on the same samples, so the per-sample difference d_i = a_i - b_i
    removes the difficulty every planner shares. Samples of one scenario (consecutive anchors 0.5 s
    apart of one log window) are strongly correlated, so resampling samples would pretend there is
    far more independent evidence than there is: whole scenarios are resampled with replacement
    instead (a cluster bootstrap). The statistic is the mean over samples of the resampled
    scenarios, i.e. each scenario weighs as many samples as it has, exactly as the mean over
    samples of Table I does:

        mean*_r = sum_{g in resample r} D_g / sum_{g in resample r} n_g,   D_g = sum of d_i in scenario g

    The interval is the percentile interval of mean*_r over `num_resamples` resamples. Everything is
    deterministic: a numpy Generator (PCG64) seeded `seed`, the samples put into a canonical order
    first (so permuting the inputs changes nothing, to the bit), and the differences taken around
    their median (so a constant difference c gives exactly c and an interval of zero width).

    Several training seeds: call `mean_over_seeds` on each planner's per-sample values first (one
    row per seed, the same samples in the same order) and bootstrap the seed-averaged values. The
    interval then reflects the scenario-to-scenario variation of the seed-averaged model, not the
    spread between independently trained models (Table I's ± across seeds shows that one).

    Args:
        a, b: float (S,) per-sample values of the two planners on the same samples (e.g. ADE in m).
        scenario_ids: (S,) each sample's scenario (any hashable, sortable values, e.g. str).
        num_resamples: resamples to draw (>= 1).
        confidence: nominal coverage of the percentile interval, in (0, 1).
        seed: seed of the numpy Generator.

    Returns:
        the mean difference and its interval; vectorised: 2,000 resamples of ~100 scenarios take
        milliseconds (memory num_resamples x num_scenarios indices).

    Raises:
        MetricInputError: no samples, shapes that differ, non-finite values, or bad settings.
    """
    a_arr, b_arr = _check_values(a, "a"), _check_values(b, "b")
    ids = np.asarray(scenario_ids)
    if ids.ndim != 1 or not a_arr.shape == b_arr.shape == ids.shape:
        raise MetricInputError(f"a, b and scenario_ids: expected the same shape (S,), got {a_arr.shape}, "
                               f"{b_arr.shape} and {ids.shape}")
    if a_arr.size == 0:
        raise MetricInputError("a, b: no samples to compare")
    if not is_int(num_resamples, numpy=True) or num_resamples < 1:
        raise MetricInputError(f"num_resamples: must be an integer >= 1, got {num_resamples!r}")
    if not isinstance(confidence, (int, float)) or isinstance(confidence, bool) or not 0.0 < confidence < 1.0:
        raise MetricInputError(f"confidence: must lie in (0, 1), got {confidence!r}")

    difference = a_arr - b_arr
    _, codes = np.unique(ids, return_inverse=True)  # scenario g = rank of its id: independent of sample order
    codes = codes.reshape(-1)
    order = np.lexsort((difference, codes))  # canonical order: by scenario, then by value
    difference, codes = difference[order], codes[order]
    # Around the median: a constant difference c becomes exact zeros, so c and a zero-width interval come out exactly.
    reference = float(np.median(difference))
    residual = difference - reference
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    sums = np.add.reduceat(residual, starts)  # D_g, (G,)
    counts = np.diff(np.r_[starts, codes.size]).astype(np.float64)  # n_g, (G,)
    num_scenarios = int(starts.size)

    generator = np.random.Generator(np.random.PCG64(seed))
    picks = generator.integers(0, num_scenarios, size=(int(num_resamples), num_scenarios))  # (R, G)
    resampled = reference + sums[picks].sum(axis=1) / counts[picks].sum(axis=1)  # (R,)
    tail = (1.0 - float(confidence)) / 2.0
    low, high = np.quantile(resampled, [tail, 1.0 - tail])
    return PairedDifference(
        mean_difference=float(reference + sums.sum() / counts.sum()), ci_low=float(low), ci_high=float(high),
        confidence=float(confidence), num_resamples=int(num_resamples), seed=int(seed),
        num_samples=int(difference.size), num_scenarios=num_scenarios,
    )

"""Streaming accumulators behind the dataset statistics: a fine fixed-width float histogram and an exact
integer counter, both of fixed size, mergeable, so statistics stream over any number of scenarios."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)
class StreamingHistogram:
    """Fixed-width histogram of a float quantity with exact count, sum, min and max.

    Each bin also keeps the smallest and largest value it received, and a percentile is
    interpolated between those rather than between the bin edges: a quantity that sits exactly on
    a value (a stopped ego's 0 m/s, a constant yaw rate) then gets that value back, and any other
    percentile lies within `bin_width` of the inverted-CDF percentile (the ceil(q n)-th smallest
    value). Values below `low` or at/above `high` go to under/overflow
    counters; a percentile that falls there is reported as the exact min/max.
    """

    low: float
    high: float
    bin_width: float
    counts: np.ndarray = field(init=False)
    bin_min: np.ndarray = field(init=False)
    bin_max: np.ndarray = field(init=False)
    underflow: int = 0
    overflow: int = 0
    count: int = 0
    total: float = 0.0
    minimum: float = math.inf
    maximum: float = -math.inf

    def __post_init__(self) -> None:
        if not (self.bin_width > 0 and self.high > self.low):
            raise ValueError(f"StreamingHistogram: need high > low and bin_width > 0, got {self}")
        self.num_bins = int(round((self.high - self.low) / self.bin_width))
        self.counts = np.zeros(self.num_bins, dtype=np.int64)
        self.bin_min = np.full(self.num_bins, np.inf)
        self.bin_max = np.full(self.num_bins, -np.inf)

    def add(self, values: np.ndarray) -> None:
        values = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
        if values.size == 0:
            return
        index = np.floor((values - self.low) / self.bin_width).astype(np.int64)
        self.underflow += int(np.count_nonzero(index < 0))
        self.overflow += int(np.count_nonzero(index >= self.num_bins))
        inside = (index >= 0) & (index < self.num_bins)
        index, inside_values = index[inside], values[inside]
        self.counts += np.bincount(index, minlength=self.num_bins)
        if index.size:
            # Values are sorted, so each bin's values are one run: its first and last are its extremes.
            first = np.flatnonzero(np.diff(index, prepend=-1))
            last = np.append(first[1:], index.size) - 1
            bins = index[first]
            self.bin_min[bins] = np.minimum(self.bin_min[bins], inside_values[first])
            self.bin_max[bins] = np.maximum(self.bin_max[bins], inside_values[last])
        self.count += values.size
        self.total += float(values.sum())
        self.minimum = min(self.minimum, float(values[0]))
        self.maximum = max(self.maximum, float(values[-1]))

    def merge(self, other: StreamingHistogram) -> None:
        if (other.low, other.high, other.bin_width) != (self.low, self.high, self.bin_width):
            raise ValueError("StreamingHistogram.merge: histograms have different bins")
        self.counts += other.counts
        np.minimum(self.bin_min, other.bin_min, out=self.bin_min)
        np.maximum(self.bin_max, other.bin_max, out=self.bin_max)
        self.underflow += other.underflow
        self.overflow += other.overflow
        self.count += other.count
        self.total += other.total
        self.minimum = min(self.minimum, other.minimum)
        self.maximum = max(self.maximum, other.maximum)

    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def percentile(self, q: float) -> float | None:
        """Percentile q in [0, 100], interpolated inside its bin; None when empty."""
        if self.count == 0:
            return None
        rank = q / 100.0 * self.count
        if rank <= self.underflow:
            return self.minimum
        cumulative = self.underflow + np.cumsum(self.counts)
        if rank > cumulative[-1]:
            return self.maximum
        b = int(np.searchsorted(cumulative, rank, side="left"))
        before = cumulative[b] - self.counts[b]
        # The rank lands inside bin b (rank > before), which therefore holds values.
        fraction = (rank - before) / self.counts[b]
        return float(self.bin_min[b] + fraction * (self.bin_max[b] - self.bin_min[b]))

    def share_below(self, threshold: float) -> float | None:
        """Share of values < threshold; exact when threshold lies on a bin edge."""
        if self.count == 0:
            return None
        edge = int(round((threshold - self.low) / self.bin_width))
        return float((self.underflow + self.counts[: max(0, edge)].sum()) / self.count)

    def coarse_counts(self, edges: Sequence[float]) -> list[int]:
        """Counts in [edges[k], edges[k+1]) and a last open bin [edges[-1], inf); edges on bin edges."""
        positions = [int(round((e - self.low) / self.bin_width)) for e in edges]
        out = [int(self.counts[a:b].sum()) for a, b in zip(positions[:-1], positions[1:], strict=True)]
        out.append(int(self.counts[positions[-1]:].sum()) + self.overflow)
        return out


@dataclass(eq=False)
class IntegerCounter:
    """Exact distribution of a non-negative integer quantity (e.g. agents per frame)."""

    counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.int64).reshape(-1)
        if values.size == 0:
            return
        new = np.bincount(values)
        if new.size > self.counts.size:
            self.counts = np.concatenate([self.counts, np.zeros(new.size - self.counts.size, np.int64)])
        self.counts[: new.size] += new

    def merge(self, other: IntegerCounter) -> None:
        self.add(np.repeat(np.arange(other.counts.size), other.counts))

    @property
    def count(self) -> int:
        return int(self.counts.sum())

    def mean(self) -> float | None:
        n = self.count
        return float(np.dot(np.arange(self.counts.size), self.counts) / n) if n else None

    def percentile(self, q: float) -> int | None:
        """Smallest value whose cumulative share reaches q/100 (inverted CDF); None when empty."""
        n = self.count
        if n == 0:
            return None
        cumulative = np.cumsum(self.counts)
        return int(np.searchsorted(cumulative, max(q / 100.0 * n, 1e-12), side="left"))

    def maximum(self) -> int | None:
        nonzero = np.flatnonzero(self.counts)
        return int(nonzero[-1]) if nonzero.size else None

"""The dataset walk: `StatisticsAccumulator` folds scenarios one at a time into the realism statistics
and `compute_statistics` streams a whole dataset through it, giving the JSON-ready dict."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from tiwm_data.core.constants import PACIFICA, US_PER_S, VehicleParameters
from tiwm_data.core.errors import ScenarioError
from tiwm_data.dataset.samples import SampleSpec, sample_anchor_frames
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.stats.agents import AGENT_RADIUS_M, agents_within_radius_per_frame
from tiwm_data.stats.comfort import (
    COMFORT_QUANTITIES,
    NUPLAN_COMFORT_BOUNDS,
    ComfortBounds,
    ComfortFilterSpec,
    comfort_within_bounds,
    nuplan_comfort_quantities,
)
from tiwm_data.stats.histograms import IntegerCounter, StreamingHistogram
from tiwm_data.stats.kinematics import SLIP_LIMIT_RAD, SLIP_SPAN_S, is_slipping, rear_axle_slip
from tiwm_data.stats.lanes import build_lane_lookup, lane_change_flags
from tiwm_data.stats.motion import STOPPED_SPEED_MPS, ego_speed_mps, sample_motion_events
from tiwm_data.stats.physical import (
    DRIVABLE_AREA_TOLERANCE_M,
    build_drivable_area,
    moving_vehicles_off_drivable,
    vehicle_overlaps,
)

#: Percentiles reported for speeds and for acceleration-like quantities.
SPEED_PERCENTILES: tuple[float, ...] = (5.0, 25.0, 50.0, 75.0, 95.0)
TAIL_PERCENTILES: tuple[float, ...] = (1.0, 5.0, 50.0, 95.0, 99.0)
COUNT_PERCENTILES: tuple[float, ...] = (5.0, 50.0, 95.0)
#: Coarse ego-speed histogram printed by `format_statistics`: 2 m/s bins, the last one open.
SPEED_HISTOGRAM_EDGES_MPS: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0)
#: The same at 0.5 m/s up to 30 m/s, kept in the JSON for distribution comparisons (KS, Wasserstein).
FINE_SPEED_HISTOGRAM_EDGES_MPS: tuple[float, ...] = tuple(0.5 * k for k in range(61))


#: (low, high, bin width) of the fine histograms behind every percentile.
HISTOGRAM_BINS: dict[str, tuple[float, float, float]] = {
    "speed_mps": (0.0, 60.0, 0.01),
    "accel_mps2": (-30.0, 30.0, 0.01),
    "yaw_rate_radps": (-5.0, 5.0, 0.001),
    "yaw_accel_radps2": (-50.0, 50.0, 0.01),
    "jerk_mps3": (-200.0, 200.0, 0.01),
    "slip_deg": (0.0, 180.0, 0.005),
}
_COMFORT_BINS = {
    "lon_accel_mps2": "accel_mps2",
    "lat_accel_mps2": "accel_mps2",
    "yaw_rate_radps": "yaw_rate_radps",
    "yaw_accel_radps2": "yaw_accel_radps2",
    "lon_jerk_mps3": "jerk_mps3",
    "jerk_mps3": "jerk_mps3",
}
_SAMPLE_EVENTS = ("turning", "turning_left", "turning_right", "stopping", "starting", "changing_lane")
_AGENT_GROUPS: dict[str, tuple[str, ...] | None] = {"all": None, "vehicle": ("vehicle",), "pedestrian": ("pedestrian",)}


def _histogram(kind: str) -> StreamingHistogram:
    return StreamingHistogram(*HISTOGRAM_BINS[kind])


def _share(numerator: int, denominator: int) -> float | None:
    return numerator / denominator if denominator else None


def _round(value: float | None, digits: int = 6) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _percentiles(hist: StreamingHistogram, qs: Sequence[float]) -> dict[str, float | None]:
    return {f"p{q:g}": _round(hist.percentile(q)) for q in qs}


class StatisticsAccumulator:
    """Folds scenarios one at a time into bounded-size statistics; `result()` gives the JSON dict.

    Memory does not grow with the number of scenarios: only histograms, counters and the (small)
    sets of scenario types and tags are kept.
    """

    def __init__(
        self,
        spec: SampleSpec = SampleSpec(),
        vehicle: VehicleParameters = PACIFICA,
        bounds: ComfortBounds = NUPLAN_COMFORT_BOUNDS,
        filters: ComfortFilterSpec = ComfortFilterSpec(),
    ) -> None:
        self.spec, self.vehicle, self.bounds, self.filters = spec, vehicle, bounds, filters
        self.num_scenarios = 0
        self.num_frames = 0
        self.speed = _histogram("speed_mps")
        self.lon_accel = _histogram("accel_mps2")
        self.lat_accel = _histogram("accel_mps2")
        self.yaw_rate = _histogram("yaw_rate_radps")
        self.comfort = {name: _histogram(_COMFORT_BINS[name]) for name in COMFORT_QUANTITIES}
        self.comfort_within = Counter({name: 0 for name in (*COMFORT_QUANTITIES, "all")})
        self.comfort_frames = 0
        self.comfort_scenarios = 0
        self.comfort_scenarios_within = 0
        self.comfort_scenarios_too_short = 0
        self.agents = {group: IntegerCounter() for group in _AGENT_GROUPS}
        self.num_samples = 0
        self.sample_events = Counter({name: 0 for name in (*_SAMPLE_EVENTS, "none")})
        self.scenario_types: Counter[str] = Counter()
        self.tags: Counter[str] = Counter()
        self.overlap_pairs = 0
        self.overlap_frames = 0
        self.ego_overlap_frames = 0
        self.scenarios_with_overlap = 0
        self.off_drivable = Counter({"ego_moving": 0, "ego_off": 0, "agents_moving": 0, "agents_off": 0})
        self.scenarios_with_off_drivable = 0
        self.slip = _histogram("slip_deg")
        self.slip_spans_over = 0
        self.scenarios_slipping = 0

    def add(self, scenario: Scenario) -> None:
        """Fold one scenario in. Raises ScenarioError if its frame rate differs from the spec's."""
        meta, ego = scenario.meta, scenario.ego
        if meta.frame_interval_us != self.spec.frame_interval_us:
            raise ScenarioError(
                f"scenario {meta.scenario_id}: frame_interval_us {meta.frame_interval_us} differs from "
                f"the sample spec's {self.spec.frame_interval_us}"
            )
        self.num_scenarios += 1
        self.num_frames += len(ego)
        self.scenario_types[meta.scenario_type] += 1
        self.tags.update(set(meta.tags))

        self.speed.add(ego_speed_mps(ego))
        self.lon_accel.add(ego.ax_body_mps2)
        self.lat_accel.add(ego.ay_body_mps2)
        self.yaw_rate.add(ego.yaw_rate_radps)

        if len(ego) >= self.filters.min_frames:
            quantities = nuplan_comfort_quantities(
                ego, meta.frame_interval_us / US_PER_S, self.vehicle, self.filters
            )
            within = comfort_within_bounds(quantities, self.bounds)
            for name in COMFORT_QUANTITIES:
                self.comfort[name].add(quantities[name])
            for name, flags in within.items():
                self.comfort_within[name] += int(flags.sum())
            self.comfort_frames += len(within["all"])
            self.comfort_scenarios += 1
            self.comfort_scenarios_within += int(bool(within["all"].all()))
        else:
            self.comfort_scenarios_too_short += 1

        for group, categories in _AGENT_GROUPS.items():
            self.agents[group].add(agents_within_radius_per_frame(ego, scenario.agents, AGENT_RADIUS_M, categories))

        anchors = sample_anchor_frames(len(ego), self.spec)
        if anchors.size:
            events = sample_motion_events(ego, anchors, self.spec)
            events["changing_lane"] = lane_change_flags(
                ego, anchors, build_lane_lookup(scenario.map_features), self.spec
            )
            any_event = np.zeros(anchors.size, dtype=bool)
            for name in _SAMPLE_EVENTS:
                self.sample_events[name] += int(events[name].sum())
                any_event |= events[name]
            self.sample_events["none"] += int((~any_event).sum())
            self.num_samples += int(anchors.size)

        overlaps = vehicle_overlaps(scenario, self.vehicle)
        frames_with_overlap = int(np.count_nonzero(overlaps.pairs_per_frame))
        self.overlap_pairs += int(overlaps.pairs_per_frame.sum())
        self.overlap_frames += frames_with_overlap
        self.ego_overlap_frames += int(np.count_nonzero(overlaps.ego_pairs_per_frame))
        self.scenarios_with_overlap += int(frames_with_overlap > 0)

        off = moving_vehicles_off_drivable(scenario, build_drivable_area(scenario.map_features), self.vehicle)
        self.off_drivable.update(off)
        self.scenarios_with_off_drivable += int(off["ego_off"] + off["agents_off"] > 0)

        slip = rear_axle_slip(ego)
        self.slip.add(np.degrees(np.abs(slip.slip_rad)))
        self.slip_spans_over += int(np.count_nonzero(np.abs(slip.slip_rad) > SLIP_LIMIT_RAD))
        self.scenarios_slipping += int(is_slipping(slip))

    def merge(self, other: StatisticsAccumulator) -> None:
        """Add another accumulator's scenarios (e.g. from a worker process) into this one."""
        if (other.spec, other.vehicle, other.bounds, other.filters) != (
            self.spec, self.vehicle, self.bounds, self.filters
        ):
            raise ValueError("StatisticsAccumulator.merge: accumulators use different settings")
        for name in ("num_scenarios", "num_frames", "comfort_frames", "comfort_scenarios",
                     "comfort_scenarios_within", "comfort_scenarios_too_short", "num_samples",
                     "overlap_pairs", "overlap_frames", "ego_overlap_frames", "scenarios_with_overlap",
                     "scenarios_with_off_drivable", "slip_spans_over", "scenarios_slipping"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for mine, theirs in ((self.speed, other.speed), (self.lon_accel, other.lon_accel),
                             (self.lat_accel, other.lat_accel), (self.yaw_rate, other.yaw_rate),
                             (self.slip, other.slip)):
            mine.merge(theirs)
        for name in COMFORT_QUANTITIES:
            self.comfort[name].merge(other.comfort[name])
        for group in _AGENT_GROUPS:
            self.agents[group].merge(other.agents[group])
        for counter, their_counts in ((self.comfort_within, other.comfort_within),
                                (self.sample_events, other.sample_events),
                                (self.scenario_types, other.scenario_types), (self.tags, other.tags),
                                (self.off_drivable, other.off_drivable)):
            counter.update(their_counts)

    def result(self) -> dict[str, Any]:
        """The statistics as plain JSON types (None where a figure has no data)."""
        frame_interval_s = self.spec.frame_interval_us / US_PER_S
        speed = {
            "mean": _round(self.speed.mean()),
            **_percentiles(self.speed, SPEED_PERCENTILES),
            "stopped_share": _round(self.speed.share_below(STOPPED_SPEED_MPS), 6),
            "stopped_below_mps": STOPPED_SPEED_MPS,
            "histogram_edges_mps": list(SPEED_HISTOGRAM_EDGES_MPS),
            "histogram_counts": self.speed.coarse_counts(SPEED_HISTOGRAM_EDGES_MPS),
            "fine_histogram_edges_mps": list(FINE_SPEED_HISTOGRAM_EDGES_MPS),
            "fine_histogram_counts": self.speed.coarse_counts(FINE_SPEED_HISTOGRAM_EDGES_MPS),
        }

        def tail(hist: StreamingHistogram) -> dict[str, float | None]:
            return {"mean": _round(hist.mean()), **_percentiles(hist, TAIL_PERCENTILES)}

        comfort_quantities = {}
        for name in COMFORT_QUANTITIES:
            low, high = self.bounds.interval(name)
            comfort_quantities[name] = {
                "bounds": [low, high],
                "share_frames_within": _round(_share(self.comfort_within[name], self.comfort_frames), 6),
                **tail(self.comfort[name]),
                "min": _round(self.comfort[name].minimum) if self.comfort[name].count else None,
                "max": _round(self.comfort[name].maximum) if self.comfort[name].count else None,
            }
        agents = {}
        for group, counter in self.agents.items():
            agents[group] = {
                "mean": _round(counter.mean()),
                **{f"p{q:g}": counter.percentile(q) for q in COUNT_PERCENTILES},
                "max": counter.maximum(),
            }
        samples: dict[str, int | float | None] = {"count": self.num_samples}
        for name in _SAMPLE_EVENTS:
            samples[f"share_{name}"] = _round(_share(self.sample_events[name], self.num_samples), 6)
        samples["share_straight_constant_speed"] = _round(
            _share(self.sample_events["none"], self.num_samples), 6
        )
        ordered_types = sorted(self.scenario_types.items(), key=lambda kv: (-kv[1], kv[0]))
        ordered_tags = sorted(self.tags.items(), key=lambda kv: (-kv[1], kv[0]))
        moving = self.off_drivable["ego_moving"] + self.off_drivable["agents_moving"]
        off = self.off_drivable["ego_off"] + self.off_drivable["agents_off"]
        return {
            "num_scenarios": self.num_scenarios,
            "num_frames": self.num_frames,
            "num_samples": self.num_samples,
            "frame_interval_us": self.spec.frame_interval_us,
            "duration_h": _round(self.num_frames * frame_interval_s / 3600.0),
            "ego_speed_mps": speed,
            "ego_lon_accel_mps2": tail(self.lon_accel),
            "ego_lat_accel_mps2": tail(self.lat_accel),
            "ego_yaw_rate_radps": tail(self.yaw_rate),
            "comfort": {
                "frames": self.comfort_frames,
                "share_frames_within_all": _round(_share(self.comfort_within["all"], self.comfort_frames), 6),
                "scenarios": self.comfort_scenarios,
                "share_scenarios_within_all": _round(
                    _share(self.comfort_scenarios_within, self.comfort_scenarios), 6
                ),
                "scenarios_too_short": self.comfort_scenarios_too_short,
                "quantities": comfort_quantities,
                "filters": {
                    "accel_window": self.filters.accel_window,
                    "accel_polyorder": self.filters.accel_polyorder,
                    "deriv_window": self.filters.deriv_window,
                    "deriv_polyorder": self.filters.deriv_polyorder,
                    "yaw_accel_polyorder": self.filters.yaw_accel_polyorder,
                    "frame_step": self.filters.frame_step,
                    "dt_s": frame_interval_s * self.filters.frame_step,
                },
            },
            "agents_within_50m": agents,
            "samples": samples,
            "scenario_types": {
                "counts": dict(ordered_types),
                "shares": {k: _round(v / self.num_scenarios, 6) for k, v in ordered_types},
            },
            "tags": {
                "counts": dict(ordered_tags),
                "shares": {k: _round(v / self.num_scenarios, 6) for k, v in ordered_tags},
            },
            "physical": {
                "vehicle_overlap_pairs": self.overlap_pairs,
                "vehicle_overlap_frames": self.overlap_frames,
                "ego_overlap_frames": self.ego_overlap_frames,
                "scenarios_with_overlap": self.scenarios_with_overlap,
                "moving_vehicle_observations": moving,
                "moving_off_drivable": off,
                "share_moving_off_drivable": _round(_share(off, moving), 6),
                "ego_moving_frames": self.off_drivable["ego_moving"],
                "ego_off_drivable_frames": self.off_drivable["ego_off"],
                "scenarios_with_off_drivable": self.scenarios_with_off_drivable,
                "drivable_tolerance_m": DRIVABLE_AREA_TOLERANCE_M,
            },
            "kinematics": {
                "span_s": SLIP_SPAN_S,
                "spans": self.slip.count,
                "ego_rear_axle_slip_deg": {
                    **_percentiles(self.slip, (50.0, 99.0)),
                    "max": _round(self.slip.maximum) if self.slip.count else None,
                },
                "slip_limit_deg": _round(math.degrees(SLIP_LIMIT_RAD)),
                "share_spans_over_limit": _round(_share(self.slip_spans_over, self.slip.count), 6),
                "scenarios_slipping": self.scenarios_slipping,
            },
        }


def compute_statistics(
    scenarios: Iterable[Scenario],
    spec: SampleSpec = SampleSpec(),
    vehicle: VehicleParameters = PACIFICA,
    filters: ComfortFilterSpec = ComfortFilterSpec(),
) -> dict[str, Any]:
    """Realism statistics of a stream of scenarios (consumed once, one scenario in memory at a time).

    Args:
        scenarios: any iterable, e.g. a generator reading one scenario at a time from shards.
        spec: how samples are cut (anchors, 3 s future); its frame interval must match the data.
        vehicle: the ego footprint (box centre, overlap tests, comfort's centre acceleration).
        filters: Savitzky–Golay settings of the comfort figures.

    Returns:
        A JSON-serialisable dict; see `StatisticsAccumulator.result` for the keys and
        `format_statistics` for a readable rendering.
    """
    accumulator = StatisticsAccumulator(spec, vehicle, NUPLAN_COMFORT_BOUNDS, filters)
    for scenario in scenarios:
        accumulator.add(scenario)
    return accumulator.result()

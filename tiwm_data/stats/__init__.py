"""Dataset statistics for `tiwm-data info`: realism figures that can be compared with nuPlan.

Every metric is a small pure function of one scenario (or one track) with its shapes and units in
the docstring: ego speed and sample futures (`motion`), agents around the ego (`agents`), lane
changes (`lanes`), nuPlan comfort (`comfort`), overlapping boxes and the drivable area
(`physical`). `accumulator.StatisticsAccumulator` folds their per-scenario results into the
fixed-size histograms and counters of `histograms`, so `compute_statistics` streams over any
number of scenarios in bounded memory and two accumulators can be merged (one per worker process);
`formatting.format_statistics` renders the result as text. Percentiles of continuous quantities
come from fine fixed-width histograms, so they are exact to the bin width named in
`HISTOGRAM_BINS` (see `StreamingHistogram`); integer counts are exact.

Conventions follow the rest of the package: world frame in metres, body/ego frame at the rear
axle (x forward, y left), angles in radians wrapped to (-pi, pi], time in µs on disk and in seconds
here. nuPlan facts (comfort bounds, filter settings, 0.3 m drivable-area tolerance) are nuPlan's
own values, named where they are used (docs/synthetic.md, Realism).

    from tiwm_data.stats import compute_statistics, format_statistics
"""

from tiwm_data.stats.accumulator import (
    COUNT_PERCENTILES,
    FINE_SPEED_HISTOGRAM_EDGES_MPS,
    HISTOGRAM_BINS,
    SPEED_HISTOGRAM_EDGES_MPS,
    SPEED_PERCENTILES,
    TAIL_PERCENTILES,
    StatisticsAccumulator,
    compute_statistics,
)
from tiwm_data.stats.agents import AGENT_RADIUS_M, agents_within_radius_per_frame
from tiwm_data.stats.comfort import (
    COMFORT_QUANTITIES,
    NUPLAN_COMFORT_BOUNDS,
    ComfortBounds,
    ComfortFilterSpec,
    comfort_within_bounds,
    nuplan_comfort_quantities,
)
from tiwm_data.stats.formatting import format_statistics
from tiwm_data.stats.histograms import IntegerCounter, StreamingHistogram
from tiwm_data.stats.lanes import LaneLookup, build_lane_lookup, lane_change_flags, lanes_containing_xy
from tiwm_data.stats.motion import (
    MOVING_SPEED_MPS,
    STOPPED_SPEED_MPS,
    TURN_THRESHOLD_RAD,
    ego_speed_mps,
    sample_motion_events,
)
from tiwm_data.stats.physical import (
    DRIVABLE_AREA_TOLERANCE_M,
    DRIVABLE_LAYERS,
    MOVING_VEHICLE_SPEED_MPS,
    OverlapCounts,
    build_drivable_area,
    ego_box_centre_world_m,
    moving_vehicles_off_drivable,
    outside_drivable_area,
    vehicle_overlaps,
)

__all__ = [
    "AGENT_RADIUS_M",
    "COMFORT_QUANTITIES",
    "COUNT_PERCENTILES",
    "DRIVABLE_AREA_TOLERANCE_M",
    "DRIVABLE_LAYERS",
    "FINE_SPEED_HISTOGRAM_EDGES_MPS",
    "HISTOGRAM_BINS",
    "MOVING_SPEED_MPS",
    "MOVING_VEHICLE_SPEED_MPS",
    "NUPLAN_COMFORT_BOUNDS",
    "SPEED_HISTOGRAM_EDGES_MPS",
    "SPEED_PERCENTILES",
    "STOPPED_SPEED_MPS",
    "TAIL_PERCENTILES",
    "TURN_THRESHOLD_RAD",
    "ComfortBounds",
    "ComfortFilterSpec",
    "IntegerCounter",
    "LaneLookup",
    "OverlapCounts",
    "StatisticsAccumulator",
    "StreamingHistogram",
    "agents_within_radius_per_frame",
    "build_drivable_area",
    "build_lane_lookup",
    "comfort_within_bounds",
    "compute_statistics",
    "ego_box_centre_world_m",
    "ego_speed_mps",
    "format_statistics",
    "lane_change_flags",
    "lanes_containing_xy",
    "moving_vehicles_off_drivable",
    "nuplan_comfort_quantities",
    "outside_drivable_area",
    "sample_motion_events",
    "vehicle_overlaps",
]

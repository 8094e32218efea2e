"""Dataset statistics for `tiwm-data info`: realism figures that can be compared with nuPlan.

Every metric is a small pure function of one scenario (or one track) with its shapes and units in
the docstring; `StatisticsAccumulator` folds their per-scenario results into fixed-size histograms
and counters, so `compute_statistics` streams over any number of scenarios in bounded memory and
two accumulators can be merged (one per worker process). Percentiles of continuous quantities come
from fine fixed-width histograms, so they are exact to the bin width named in `HISTOGRAM_BINS`
(see `StreamingHistogram`); integer counts are exact.

Conventions follow the rest of the package: world frame in metres, body/ego frame at the rear
axle (x forward, y left), angles in radians wrapped to (-pi, pi], time in µs on disk and in seconds
here. nuPlan facts (comfort bounds, filter settings, 0.3 m drivable-area tolerance) are nuPlan's
own values, named where they are used (docs/synthetic.md, Realism).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from scipy.signal import savgol_filter

from tiwm_data.boxes import DEFAULT_MIN_PENETRATION_M, box_circumradius_m, boxes_overlap
from tiwm_data.checks import is_int
from tiwm_data.constants import PACIFICA, US_PER_S, VehicleParameters
from tiwm_data.errors import ConfigError, ScenarioError
from tiwm_data.samples import SampleSpec, future_poses_in_ego_frame_batch, sample_anchor_frames
from tiwm_data.scenario import AgentTracks, EgoTrack, MapFeature, Scenario

#: Percentiles reported for speeds and for acceleration-like quantities.
SPEED_PERCENTILES: tuple[float, ...] = (5.0, 25.0, 50.0, 75.0, 95.0)
TAIL_PERCENTILES: tuple[float, ...] = (1.0, 5.0, 50.0, 95.0, 99.0)
COUNT_PERCENTILES: tuple[float, ...] = (5.0, 50.0, 95.0)

#: Below this speed the ego counts as stopped (nuPlan's `low_magnitude_speed` lower edge).
STOPPED_SPEED_MPS: float = 0.3
#: A sample "stops" / "starts" when its speed crosses between these two thresholds.
MOVING_SPEED_MPS: float = 1.0
#: A sample "turns" when the heading of its last future pose differs from t by more than this.
TURN_THRESHOLD_RAD: float = math.radians(30.0)
#: Agents nearer than this to the ego rear axle are counted per frame.
AGENT_RADIUS_M: float = 50.0
#: A vehicle faster than this is "moving" for the drivable-area check.
MOVING_VEHICLE_SPEED_MPS: float = 0.5
#: nuPlan's drivable-area compliance tolerance (docs/metrics_description.md).
DRIVABLE_AREA_TOLERANCE_M: float = 0.3
#: Layers whose union is the drivable area here (nuPlan's DRIVABLE_AREA also has car parks and
#: generic drivable areas, which this data model does not carry).
DRIVABLE_LAYERS: tuple[str, ...] = ("LANE", "LANE_CONNECTOR", "INTERSECTION")
#: Coarse ego-speed histogram printed by `format_statistics`: 2 m/s bins, the last one open.
SPEED_HISTOGRAM_EDGES_MPS: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0)
#: The same at 0.5 m/s up to 30 m/s, kept in the JSON for distribution comparisons (KS, Wasserstein).
FINE_SPEED_HISTOGRAM_EDGES_MPS: tuple[float, ...] = tuple(0.5 * k for k in range(61))


# --------------------------------------------------------------------------------------------
# nuPlan comfort
# --------------------------------------------------------------------------------------------

COMFORT_QUANTITIES: tuple[str, ...] = (
    "lon_accel_mps2",
    "lat_accel_mps2",
    "yaw_rate_radps",
    "yaw_accel_radps2",
    "lon_jerk_mps3",
    "jerk_mps3",
)


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's ego comfort bounds (`ego_is_comfortable`), "determined empirically from expert data".

    Attributes:
        min_lon_accel_mps2, max_lon_accel_mps2: longitudinal acceleration range.
        max_abs_lat_accel_mps2: |lateral acceleration| bound.
        max_abs_yaw_rate_radps: |yaw rate| bound.
        max_abs_yaw_accel_radps2: |yaw acceleration| bound.
        max_abs_lon_jerk_mps3: |longitudinal jerk| bound.
        max_abs_jerk_mps3: |jerk| bound (jerk of the acceleration magnitude, as nuPlan).
    """

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_yaw_rate_radps: float = 0.95
    max_abs_yaw_accel_radps2: float = 1.93
    max_abs_lon_jerk_mps3: float = 4.13
    max_abs_jerk_mps3: float = 8.37

    def interval(self, quantity: str) -> tuple[float, float]:
        """The closed interval [low, high] allowed for one of COMFORT_QUANTITIES."""
        table = {
            "lon_accel_mps2": (self.min_lon_accel_mps2, self.max_lon_accel_mps2),
            "lat_accel_mps2": (-self.max_abs_lat_accel_mps2, self.max_abs_lat_accel_mps2),
            "yaw_rate_radps": (-self.max_abs_yaw_rate_radps, self.max_abs_yaw_rate_radps),
            "yaw_accel_radps2": (-self.max_abs_yaw_accel_radps2, self.max_abs_yaw_accel_radps2),
            "lon_jerk_mps3": (-self.max_abs_lon_jerk_mps3, self.max_abs_lon_jerk_mps3),
            "jerk_mps3": (-self.max_abs_jerk_mps3, self.max_abs_jerk_mps3),
        }
        if quantity not in table:
            raise KeyError(f"unknown comfort quantity {quantity!r}; known: {COMFORT_QUANTITIES}")
        return table[quantity]


NUPLAN_COMFORT_BOUNDS = ComfortBounds()


@dataclass(frozen=True)
class ComfortFilterSpec:
    """Savitzky–Golay settings of nuPlan's `state_extractors`, applied at the log rate.

    Attributes:
        accel_window, accel_polyorder: smoothing of the accelerations (nuPlan: 8, 2).
        deriv_window, deriv_polyorder: first derivatives, i.e. jerks from the smoothed
            accelerations and yaw rate from the unwrapped heading (nuPlan: 15, 2).
        yaw_accel_polyorder: yaw acceleration is the second derivative of the unwrapped heading
            over `deriv_window` with this polynomial order (nuPlan's yaw-acceleration metric asks
            for deriv 2, polyorder 3).
        frame_step: evaluate on every `frame_step`-th logged frame. 1 (default) filters the 20 Hz
            log itself, so the windows span 0.4 s and 0.75 s; 2 reproduces nuPlan's 10 Hz
            simulation rate, at which its metrics run and its windows span 0.8 s and 1.5 s.

    Notes:
        The even window 8 is kept on purpose: it is what nuPlan passes, and scipy has accepted even
        windows in `savgol_filter` since 1.8 (scipy PR 14342; 1.17 here). An even window has no
        centre sample, so in the interior the fitted polynomial is evaluated half a sample after
        the output sample (25 ms at 20 Hz); the first and last four outputs (mode "interp") are
        evaluated at the samples themselves. Window 9 would remove that shift but would no longer
        reproduce nuPlan's numbers. A scipy proposal (PR 25070, open) would reject even windows;
        tests/test_stats.py pins the behaviour so such a change fails loudly instead of silently.
        Windows longer than the track are cut to its length, as nuPlan does.

        nuPlan's `extract_ego_yaw_rate` does not forward its `window_length` argument, so nuPlan
        effectively differentiates the heading with a 5-sample window at its 10 Hz simulation
        rate. The 15-sample default here (0.75 s at 20 Hz) follows the reference notes and is a
        setting, not a hidden constant.
    """

    accel_window: int = 8
    accel_polyorder: int = 2
    deriv_window: int = 15
    deriv_polyorder: int = 2
    yaw_accel_polyorder: int = 3
    frame_step: int = 1

    def __post_init__(self) -> None:
        if not is_int(self.frame_step) or self.frame_step < 1:
            raise ConfigError(f"ComfortFilterSpec.frame_step: must be an integer >= 1, got {self.frame_step!r}")
        for window, order, name in (
            (self.accel_window, self.accel_polyorder, "accel"),
            (self.deriv_window, self.deriv_polyorder, "deriv"),
            (self.deriv_window, self.yaw_accel_polyorder, "yaw_accel"),
        ):
            if order < 0 or window <= order:
                raise ConfigError(
                    f"ComfortFilterSpec: {name} window {window} must exceed its polyorder {order}"
                )
        if self.yaw_accel_polyorder < 2:
            raise ConfigError("ComfortFilterSpec.yaw_accel_polyorder: must be >= 2 for a 2nd derivative")

    @property
    def min_frames(self) -> int:
        """Shortest track the filters accept (each window is cut to the track length)."""
        evaluated = max(self.accel_polyorder, self.deriv_polyorder, self.yaw_accel_polyorder) + 1
        return (evaluated - 1) * self.frame_step + 1


def _savgol(values: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta_s: float = 1.0) -> np.ndarray:
    return savgol_filter(
        values, window_length=min(window, len(values)), polyorder=polyorder, deriv=deriv, delta=delta_s
    )


def ego_speed_mps(ego: EgoTrack) -> np.ndarray:
    """Rear-axle speed, float64 (num_frames,) m/s (norm of the body-frame velocity)."""
    return np.hypot(ego.vx_body_mps, ego.vy_body_mps)


def nuplan_comfort_quantities(
    ego: EgoTrack,
    frame_interval_s: float = 0.05,
    vehicle: VehicleParameters = PACIFICA,
    filters: ComfortFilterSpec = ComfortFilterSpec(),
) -> dict[str, np.ndarray]:
    """The six quantities of nuPlan's comfort metric, per frame, as nuPlan's state extractors do.

    - lon/lat acceleration: the body-frame acceleration moved from the rear axle to the box centre
      (nuPlan uses `center_acceleration_2d`), then smoothed (window 8, polyorder 2). The shift is
      rigid-body kinematics, a_c = a_r + alpha x r + omega x (omega x r) with r = (d, 0):
      ax_c = ax - omega^2 d, ay_c = ay + alpha d; omega is the logged yaw rate and alpha its
      central difference (logs carry no angular acceleration).
    - lon jerk: first derivative of the smoothed lon acceleration (window 15, polyorder 2).
    - jerk: first derivative of the smoothed magnitude of the rear-axle acceleration (nuPlan's
      "magnitude" coordinate), so it is d|a|/dt, not |da/dt|.
    - yaw rate / yaw acceleration: first / second derivative of the unwrapped heading.

    Args:
        ego: track of num_frames >= `filters.min_frames` frames, equally spaced.
        frame_interval_s: time between logged frames.
        vehicle: gives d = rear axle to box centre.
        filters: Savitzky–Golay settings.

    Returns:
        {name: float64 (num_evaluated,)} for every name in COMFORT_QUANTITIES, at frames
        0, frame_step, 2 frame_step, ... (num_evaluated = ceil(num_frames / frame_step)).

    Raises:
        ScenarioError: the track is shorter than the filters allow.
    """
    num_frames = len(ego)
    if num_frames < filters.min_frames:
        raise ScenarioError(
            f"ego: comfort filters need >= {filters.min_frames} frames, the track has {num_frames}"
        )
    step = filters.frame_step
    dt = float(frame_interval_s) * step
    d = vehicle.rear_axle_to_center_m
    omega = ego.yaw_rate_radps[::step]
    alpha = np.gradient(omega, dt)
    ax, ay = ego.ax_body_mps2[::step], ego.ay_body_mps2[::step]
    ax_centre = ax - omega**2 * d
    ay_centre = ay + alpha * d
    accel_magnitude = np.hypot(ax, ay)

    lon = _savgol(ax_centre, filters.accel_window, filters.accel_polyorder)
    lat = _savgol(ay_centre, filters.accel_window, filters.accel_polyorder)
    magnitude = _savgol(accel_magnitude, filters.accel_window, filters.accel_polyorder)
    heading = np.unwrap(ego.heading_world_rad[::step])
    return {
        "lon_accel_mps2": lon,
        "lat_accel_mps2": lat,
        "yaw_rate_radps": _savgol(heading, filters.deriv_window, filters.deriv_polyorder, 1, dt),
        "yaw_accel_radps2": _savgol(heading, filters.deriv_window, filters.yaw_accel_polyorder, 2, dt),
        "lon_jerk_mps3": _savgol(lon, filters.deriv_window, filters.deriv_polyorder, 1, dt),
        "jerk_mps3": _savgol(magnitude, filters.deriv_window, filters.deriv_polyorder, 1, dt),
    }


def comfort_within_bounds(
    quantities: dict[str, np.ndarray], bounds: ComfortBounds = NUPLAN_COMFORT_BOUNDS
) -> dict[str, np.ndarray]:
    """Per-frame bound checks: {name: bool (num_frames,)} for each quantity, plus "all"."""
    within: dict[str, np.ndarray] = {}
    for name in COMFORT_QUANTITIES:
        low, high = bounds.interval(name)
        values = quantities[name]
        within[name] = (values >= low) & (values <= high)
    within["all"] = np.logical_and.reduce([within[name] for name in COMFORT_QUANTITIES])
    return within


# --------------------------------------------------------------------------------------------
# Agents around the ego
# --------------------------------------------------------------------------------------------


def agents_within_radius_per_frame(
    ego: EgoTrack,
    agents: AgentTracks,
    radius_m: float = AGENT_RADIUS_M,
    categories: Sequence[str] | None = None,
) -> np.ndarray:
    """Number of agent boxes whose centre is within `radius_m` of the ego rear axle, per frame.

    Args:
        ego: (num_frames,) track.
        agents: long-format boxes; rows of other frames are ignored by construction.
        radius_m: inclusive distance bound.
        categories: count only these categories (None: all).

    Returns:
        int64 (num_frames,); frames without agents count 0.
    """
    num_frames = len(ego)
    if len(agents) == 0:
        return np.zeros(num_frames, dtype=np.int64)
    frame = agents.frame_index.astype(np.int64)
    distance = np.hypot(agents.x_world_m - ego.x_world_m[frame], agents.y_world_m - ego.y_world_m[frame])
    keep = distance <= radius_m
    if categories is not None:
        # Comparing the object array directly is several times faster than converting it to str.
        keep &= np.isin(agents.category, list(categories))
    return np.bincount(frame[keep], minlength=num_frames).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Sample futures: turns, stops, starts, lane changes
# --------------------------------------------------------------------------------------------


def sample_motion_events(
    ego: EgoTrack,
    anchors: np.ndarray,
    spec: SampleSpec = SampleSpec(),
    turn_threshold_rad: float = TURN_THRESHOLD_RAD,
    stopped_speed_mps: float = STOPPED_SPEED_MPS,
    moving_speed_mps: float = MOVING_SPEED_MPS,
) -> dict[str, np.ndarray]:
    """What the future of each sample does, from the ego track alone.

    - turning: |heading of the last future pose in the ego frame at t| > turn_threshold_rad;
      turning_left / turning_right split it by sign (left = counter-clockwise = positive).
    - stopping: speed at t > moving_speed_mps and some frame in (t, t + horizon] is slower than
      stopped_speed_mps.
    - starting: speed at t < stopped_speed_mps and some frame in (t, t + horizon] is faster than
      moving_speed_mps.
    Speeds are checked at every logged frame of the future, not only at the 0.5 s poses.

    Args:
        ego: the track; anchors: int (num_samples,) anchors whose future is inside the track.

    Returns:
        {"turning", "turning_left", "turning_right", "stopping", "starting"}: bool (num_samples,).
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    poses = future_poses_in_ego_frame_batch(ego, anchors, spec)
    final_heading = poses[:, -1, 2] if anchors.size else np.zeros(0)
    speed = ego_speed_mps(ego)
    horizon = spec.future_span_frames
    if anchors.size:
        # (num_samples, horizon) speeds of the frames after each anchor.
        future_speed = speed[anchors[:, None] + np.arange(1, horizon + 1)]
        slowest, fastest = future_speed.min(axis=1), future_speed.max(axis=1)
    else:
        slowest = fastest = np.zeros(0)
    speed_t = speed[anchors]
    return {
        "turning": np.abs(final_heading) > turn_threshold_rad,
        "turning_left": final_heading > turn_threshold_rad,
        "turning_right": final_heading < -turn_threshold_rad,
        "stopping": (speed_t > moving_speed_mps) & (slowest < stopped_speed_mps),
        "starting": (speed_t < stopped_speed_mps) & (fastest > moving_speed_mps),
    }


def _polygons_of(features: Sequence[MapFeature]) -> np.ndarray:
    """Shapely polygons of polygon features, built in one vectorised call. Object (num_features,)."""
    if not features:
        return np.zeros(0, dtype=object)
    coords = np.concatenate([f.coords_world_m for f in features], axis=0)
    ring_ids = np.repeat(np.arange(len(features)), [len(f.coords_world_m) for f in features])
    # linearrings closes each ring; the data model stores rings without the repeated vertex.
    return shapely.polygons(shapely.linearrings(coords, indices=ring_ids))


@dataclass(frozen=True)
class LaneLookup:
    """LANE polygons of one map with their roadblock and lane index, for point-in-lane queries.

    Attributes:
        polygons: object (num_lanes,) shapely polygons.
        roadblock_code: int64 (num_lanes,), dense code of `roadblock_id`.
        lane_index: int64 (num_lanes,), 0 = leftmost lane of the roadblock.
        tree: STRtree over `polygons`.
    """

    polygons: np.ndarray
    roadblock_code: np.ndarray
    lane_index: np.ndarray
    tree: shapely.STRtree


def build_lane_lookup(map_features: Sequence[MapFeature]) -> LaneLookup | None:
    """Index the LANE features that carry both `roadblock_id` and `lane_index`; None if there are none."""
    lanes = [
        f for f in map_features
        if f.layer == "LANE" and f.roadblock_id is not None and f.lane_index is not None
    ]
    if not lanes:
        return None
    polygons = _polygons_of(lanes)
    _, roadblock_code = np.unique(np.array([f.roadblock_id for f in lanes], dtype=object).astype(str),
                                  return_inverse=True)
    lane_index = np.array([int(f.lane_index) for f in lanes], dtype=np.int64)  # type: ignore[arg-type]
    return LaneLookup(polygons, roadblock_code.astype(np.int64), lane_index, shapely.STRtree(polygons))


def lanes_containing_xy(lookup: LaneLookup, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (point, lane) pairs where the lane polygon contains the point.

    Args:
        x_m, y_m: float (num_points,) world coordinates.

    Returns:
        (point_index, lane_index_in_lookup), two int64 arrays of equal length; a point on no lane
        is absent, a point on two overlapping lanes appears twice.
    """
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    # Bounding-box candidates from the tree, then the exact test on those pairs only.
    point_index, lane = lookup.tree.query(shapely.points(x, y))
    inside = shapely.contains_xy(lookup.polygons[lane], x[point_index], y[point_index])
    return point_index[inside].astype(np.int64), lane[inside].astype(np.int64)


def lane_change_flags(
    ego: EgoTrack, anchors: np.ndarray, lookup: LaneLookup | None, spec: SampleSpec = SampleSpec()
) -> np.ndarray:
    """Whether each sample changes lane within its future.

    A sample changes lane when a roadblock holds the rear axle both at t and at t + horizon (3 s)
    but no lane of that roadblock holds it at both instants, i.e. the lane index differs.
    Points on no LANE (inside an intersection, off the map) never count: turning through a
    junction is a turn, not a lane change.

    Returns:
        bool (num_samples,).
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    num_samples = anchors.size
    flags = np.zeros(num_samples, dtype=bool)
    if lookup is None or num_samples == 0:
        return flags
    frames = np.concatenate([anchors, anchors + spec.future_span_frames])
    point, lane = lanes_containing_xy(lookup, ego.x_world_m[frames], ego.y_world_m[frames])
    sample = point % num_samples
    at_end = point >= num_samples
    num_roadblocks = int(lookup.roadblock_code.max()) + 1
    num_lane_indices = int(lookup.lane_index.max()) + 1
    # Integer keys (sample, roadblock) and (sample, roadblock, lane index) turn the set logic into
    # sorted-array intersections.
    key_roadblock = sample * num_roadblocks + lookup.roadblock_code[lane]
    key_lane = key_roadblock * num_lane_indices + lookup.lane_index[lane]
    shared_roadblocks = np.intersect1d(key_roadblock[~at_end], key_roadblock[at_end])
    same_lane_roadblocks = np.intersect1d(key_lane[~at_end], key_lane[at_end]) // num_lane_indices
    changed = np.setdiff1d(shared_roadblocks, same_lane_roadblocks)
    flags[changed // num_roadblocks] = True
    return flags


# --------------------------------------------------------------------------------------------
# Physical sanity: overlapping vehicle boxes, vehicles off the drivable area
# --------------------------------------------------------------------------------------------


def ego_box_centre_world_m(ego: EgoTrack, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Centre of the ego box, `rear_axle_to_center_m` ahead of the rear axle. float64 (num_frames, 2)."""
    d = vehicle.rear_axle_to_center_m
    return np.stack(
        [ego.x_world_m + d * np.cos(ego.heading_world_rad), ego.y_world_m + d * np.sin(ego.heading_world_rad)],
        axis=-1,
    )


@dataclass(frozen=True)
class OverlapCounts:
    """Overlapping vehicle-box pairs per frame.

    Attributes:
        pairs_per_frame: int64 (num_frames,), overlapping pairs among ego + vehicle agents.
        ego_pairs_per_frame: int64 (num_frames,), those of them that involve the ego.
    """

    pairs_per_frame: np.ndarray
    ego_pairs_per_frame: np.ndarray


#: Bound on num_frames_in_chunk * pairs_per_frame for the padded distance pre-filter (memory).
_PAIR_CHUNK_ELEMENTS = 1 << 21


def vehicle_overlaps(
    scenario: Scenario,
    vehicle: VehicleParameters = PACIFICA,
    min_penetration_m: float = DEFAULT_MIN_PENETRATION_M,
) -> OverlapCounts:
    """Count, per frame, pairs of vehicle boxes that overlap (ego included, Pacifica footprint).

    Only agents of category "vehicle" take part. Pairs whose centres are farther apart than the
    sum of their circumradii cannot touch and are dropped before the separating-axis test.
    """
    ego, agents = scenario.ego, scenario.agents
    num_frames = len(ego)
    centre = ego_box_centre_world_m(ego, vehicle)
    is_vehicle = agents.category == "vehicle" if len(agents) else np.zeros(0, dtype=bool)
    # Ego rows first, so the stable sort puts the ego at rank 0 of every frame.
    frame = np.concatenate([np.arange(num_frames, dtype=np.int64), agents.frame_index[is_vehicle].astype(np.int64)])
    columns = {
        "x": np.concatenate([centre[:, 0], agents.x_world_m[is_vehicle]]),
        "y": np.concatenate([centre[:, 1], agents.y_world_m[is_vehicle]]),
        "h": np.concatenate([ego.heading_world_rad, agents.heading_world_rad[is_vehicle]]),
        "l": np.concatenate([np.full(num_frames, vehicle.length_m), agents.length_m[is_vehicle]]),
        "w": np.concatenate([np.full(num_frames, vehicle.width_m), agents.width_m[is_vehicle]]),
    }
    pairs = np.zeros(num_frames, dtype=np.int64)
    ego_pairs = np.zeros(num_frames, dtype=np.int64)
    if num_frames == 0:
        return OverlapCounts(pairs, ego_pairs)
    order = np.argsort(frame, kind="stable")
    frame = frame[order]
    columns = {k: v[order] for k, v in columns.items()}
    per_frame = np.bincount(frame, minlength=num_frames)
    first_row = np.cumsum(per_frame) - per_frame
    rank = np.arange(len(frame)) - first_row[frame]
    width = int(per_frame.max())
    if width < 2:
        return OverlapCounts(pairs, ego_pairs)
    # Padded (num_frames, width) tables; empty slots are NaN so every comparison with them fails.
    padded = {}
    for name, values in columns.items():
        table = np.full((num_frames, width), np.nan)
        table[frame, rank] = values
        padded[name] = table
    radius = box_circumradius_m(padded["l"], padded["w"])
    # Every unordered pair of slots once: (num_pairs,) slot indices with first < second.
    first, second = np.triu_indices(width, k=1)
    chunk = max(1, _PAIR_CHUNK_ELEMENTS // first.size)
    for start in range(0, num_frames, chunk):
        stop = min(num_frames, start + chunk)
        cx, cy, r = padded["x"][start:stop], padded["y"][start:stop], radius[start:stop]
        dx = cx[:, first] - cx[:, second]
        dy = cy[:, first] - cy[:, second]
        reach = r[:, first] + r[:, second]
        # Squared distances avoid a square root per pair; NaN slots compare False.
        f, pair = np.nonzero(dx * dx + dy * dy <= reach * reach)
        if f.size == 0:
            continue
        i, j = first[pair], second[pair]
        f = f + start
        hit = boxes_overlap(
            padded["x"][f, i], padded["y"][f, i], padded["h"][f, i], padded["l"][f, i], padded["w"][f, i],
            padded["x"][f, j], padded["y"][f, j], padded["h"][f, j], padded["l"][f, j], padded["w"][f, j],
            min_penetration_m=min_penetration_m,
        )
        pairs += np.bincount(f[hit], minlength=num_frames)
        ego_pairs += np.bincount(f[hit & (i == 0)], minlength=num_frames)
    return OverlapCounts(pairs, ego_pairs)


def build_drivable_area(
    map_features: Sequence[MapFeature], tolerance_m: float = DRIVABLE_AREA_TOLERANCE_M
) -> shapely.Geometry | None:
    """Union of the LANE, LANE_CONNECTOR and INTERSECTION polygons grown by `tolerance_m` (nuPlan's
    0.3 m drivable-area tolerance), prepared for fast point queries; None if the map has none."""
    polygons = _polygons_of([f for f in map_features if f.layer in DRIVABLE_LAYERS])
    if not len(polygons):
        return None
    area = shapely.union_all(polygons).buffer(tolerance_m)
    shapely.prepare(area)
    return area


def outside_drivable_area(x_m: np.ndarray, y_m: np.ndarray, drivable_area: shapely.Geometry | None) -> np.ndarray:
    """Whether each point lies outside the (tolerance-grown) drivable area.

    Args:
        x_m, y_m: float (num_points,) world coordinates.
        drivable_area: from `build_drivable_area`; None means no drivable area, so every point
            is outside.

    Returns:
        bool (num_points,).
    """
    x = np.asarray(x_m, dtype=np.float64).reshape(-1)
    y = np.asarray(y_m, dtype=np.float64).reshape(-1)
    if drivable_area is None or x.size == 0:
        return np.ones(x.size, dtype=bool)
    return ~shapely.contains_xy(drivable_area, x, y)


def moving_vehicles_off_drivable(
    scenario: Scenario,
    drivable_area: shapely.Geometry | None,
    vehicle: VehicleParameters = PACIFICA,
    moving_speed_mps: float = MOVING_VEHICLE_SPEED_MPS,
) -> dict[str, int]:
    """Moving vehicle observations (ego frames and vehicle-agent rows faster than moving_speed_mps)
    and how many of them have their box centre outside the drivable area.

    Returns:
        {"ego_moving", "ego_off", "agents_moving", "agents_off"} counts.
    """
    ego, agents = scenario.ego, scenario.agents
    ego_moving = ego_speed_mps(ego) > moving_speed_mps
    centre = ego_box_centre_world_m(ego, vehicle)[ego_moving]
    ego_off = outside_drivable_area(centre[:, 0], centre[:, 1], drivable_area)
    if len(agents):
        moving = (agents.category == "vehicle") & (
            np.hypot(agents.vx_world_mps, agents.vy_world_mps) > moving_speed_mps
        )
        agents_off = outside_drivable_area(agents.x_world_m[moving], agents.y_world_m[moving], drivable_area)
    else:
        agents_off = np.zeros(0, dtype=bool)
    return {
        "ego_moving": int(ego_moving.sum()),
        "ego_off": int(ego_off.sum()),
        "agents_moving": int(agents_off.size),
        "agents_off": int(agents_off.sum()),
    }


# --------------------------------------------------------------------------------------------
# Streaming accumulators
# --------------------------------------------------------------------------------------------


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

    def merge(self, other: "StreamingHistogram") -> None:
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
        out = [int(self.counts[a:b].sum()) for a, b in zip(positions[:-1], positions[1:])]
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

    def merge(self, other: "IntegerCounter") -> None:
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


#: (low, high, bin width) of the fine histograms behind every percentile.
HISTOGRAM_BINS: dict[str, tuple[float, float, float]] = {
    "speed_mps": (0.0, 60.0, 0.01),
    "accel_mps2": (-30.0, 30.0, 0.01),
    "yaw_rate_radps": (-5.0, 5.0, 0.001),
    "yaw_accel_radps2": (-50.0, 50.0, 0.01),
    "jerk_mps3": (-200.0, 200.0, 0.01),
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

    def merge(self, other: "StatisticsAccumulator") -> None:
        """Add another accumulator's scenarios (e.g. from a worker process) into this one."""
        if (other.spec, other.vehicle, other.bounds, other.filters) != (
            self.spec, self.vehicle, self.bounds, self.filters
        ):
            raise ValueError("StatisticsAccumulator.merge: accumulators use different settings")
        for name in ("num_scenarios", "num_frames", "comfort_frames", "comfort_scenarios",
                     "comfort_scenarios_within", "comfort_scenarios_too_short", "num_samples",
                     "overlap_pairs", "overlap_frames", "ego_overlap_frames", "scenarios_with_overlap",
                     "scenarios_with_off_drivable"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for mine, theirs in ((self.speed, other.speed), (self.lon_accel, other.lon_accel),
                             (self.lat_accel, other.lat_accel), (self.yaw_rate, other.yaw_rate)):
            mine.merge(theirs)
        for name in COMFORT_QUANTITIES:
            self.comfort[name].merge(other.comfort[name])
        for group in _AGENT_GROUPS:
            self.agents[group].merge(other.agents[group])
        for counter, theirs in ((self.comfort_within, other.comfort_within),
                                (self.sample_events, other.sample_events),
                                (self.scenario_types, other.scenario_types), (self.tags, other.tags),
                                (self.off_drivable, other.off_drivable)):
            counter.update(theirs)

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
        samples = {"count": self.num_samples}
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


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


def _num(value: Any, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return f"{value:,}"
    return f"{value:.{digits}f}"


def _pct(value: Any) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}%"


def _percentile_text(block: dict[str, Any], qs: Sequence[float], digits: int = 2) -> str:
    return "  ".join(f"p{q:g} {_num(block.get(f'p{q:g}'), digits)}" for q in qs)


def format_statistics(stats: dict[str, Any]) -> list[str]:
    """Human-readable lines of `compute_statistics` output, for `tiwm-data info`."""
    lines: list[str] = []
    lines.append(
        f"scenarios {_num(stats['num_scenarios'])}  frames {_num(stats['num_frames'])}"
        f" ({_num(stats['duration_h'])} h)  samples {_num(stats['num_samples'])}"
    )
    speed = stats["ego_speed_mps"]
    lines.append(
        f"ego speed [m/s]: mean {_num(speed['mean'])}  {_percentile_text(speed, SPEED_PERCENTILES)}"
        f"  stopped (<{speed['stopped_below_mps']:g} m/s) {_pct(speed['stopped_share'])}"
    )
    edges, counts = speed["histogram_edges_mps"], speed["histogram_counts"]
    total = max(1, sum(counts))
    for k, count in enumerate(counts):
        label = f"{edges[k]:g}-{edges[k + 1]:g}" if k + 1 < len(edges) else f">={edges[k]:g}"
        share = count / total
        lines.append(f"  {label:>7} m/s {'#' * int(round(40 * share)):<40} {100 * share:5.1f}%")
    for key, label in (("ego_lon_accel_mps2", "ego lon accel [m/s²]"),
                       ("ego_lat_accel_mps2", "ego lat accel [m/s²]"),
                       ("ego_yaw_rate_radps", "ego yaw rate [rad/s]")):
        digits = 3 if "yaw" in key else 2
        lines.append(f"{label}: {_percentile_text(stats[key], TAIL_PERCENTILES, digits)}")

    comfort = stats["comfort"]
    lines.append(
        f"nuPlan comfort (Savitzky-Golay at {comfort['filters']['dt_s']:g} s): frames within all bounds "
        f"{_pct(comfort['share_frames_within_all'])}, scenarios fully within "
        f"{_pct(comfort['share_scenarios_within_all'])}"
    )
    for name, block in comfort["quantities"].items():
        low, high = block["bounds"]
        lines.append(
            f"  {name:<17} [{low:g}, {high:g}]: {_pct(block['share_frames_within'])} of frames"
            f"  (p1 {_num(block['p1'])}, p99 {_num(block['p99'])}, min {_num(block['min'])},"
            f" max {_num(block['max'])})"
        )
    parts = []
    for group, block in stats["agents_within_50m"].items():
        parts.append(
            f"{group} mean {_num(block['mean'], 1)} "
            + " ".join(f"p{q:g} {_num(block[f'p{q:g}'])}" for q in COUNT_PERCENTILES)
            + f" max {_num(block['max'])}"
        )
    lines.append("agents within 50 m per frame: " + "; ".join(parts))
    samples = stats["samples"]
    lines.append(
        f"samples' 3 s future: turns {_pct(samples['share_turning'])} (left {_pct(samples['share_turning_left'])},"
        f" right {_pct(samples['share_turning_right'])}), stops {_pct(samples['share_stopping'])},"
        f" starts {_pct(samples['share_starting'])}, changes lane {_pct(samples['share_changing_lane'])},"
        f" straight at constant speed {_pct(samples['share_straight_constant_speed'])}"
    )
    for key, label in (("scenario_types", "scenario types"), ("tags", "tags (share of scenarios)")):
        block = stats[key]
        entries = [f"{name} {count} ({_pct(block['shares'][name])})" for name, count in block["counts"].items()]
        lines.append(f"{label}: " + (", ".join(entries) if entries else "none"))
    physical = stats["physical"]
    lines.append(
        f"vehicle box overlaps: {_num(physical['vehicle_overlap_frames'])} frames"
        f" ({_num(physical['vehicle_overlap_pairs'])} pairs, {_num(physical['ego_overlap_frames'])} frames"
        f" with the ego) in {_num(physical['scenarios_with_overlap'])} scenarios"
    )
    lines.append(
        f"moving vehicles off the drivable area ({physical['drivable_tolerance_m']:g} m tolerance):"
        f" {_pct(physical['share_moving_off_drivable'])} ({_num(physical['moving_off_drivable'])} of"
        f" {_num(physical['moving_vehicle_observations'])}; ego {_num(physical['ego_off_drivable_frames'])}"
        f" frames) in {_num(physical['scenarios_with_off_drivable'])} scenarios"
    )
    return lines

"""Realism statistics: each metric on closed-form tracks, then `compute_statistics` end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from factories import circle_ego, ego_track, straight_ego
from scipy.signal import savgol_filter

from tiwm_data.core.constants import PACIFICA
from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.dataset.samples import SampleSpec, sample_anchor_frames
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, MapFeature, Scenario, ScenarioMeta
from tiwm_data.stats.accumulator import StatisticsAccumulator, compute_statistics
from tiwm_data.stats.agents import agents_within_radius_per_frame
from tiwm_data.stats.comfort import (
    COMFORT_QUANTITIES,
    NUPLAN_COMFORT_BOUNDS,
    ComfortFilterSpec,
    comfort_within_bounds,
    nuplan_comfort_quantities,
)
from tiwm_data.stats.formatting import format_statistics
from tiwm_data.stats.histograms import IntegerCounter, StreamingHistogram
from tiwm_data.stats.lanes import build_lane_lookup, lane_change_flags
from tiwm_data.stats.motion import ego_speed_mps, sample_motion_events
from tiwm_data.stats.physical import (
    build_drivable_area,
    ego_box_centre_world_m,
    moving_vehicles_off_drivable,
    outside_drivable_area,
    vehicle_overlaps,
)

DT_S = 0.05
FRAME_US = 50_000
D_M = PACIFICA.rear_axle_to_center_m


# ---------------------------------------------------------------------------------------------
# Hand-made scenarios


def profile_ego(speed_mps: np.ndarray, y_m: float = 0.0) -> EgoTrack:
    """Along world +x with a given speed profile; acceleration is its exact derivative."""
    speed = np.asarray(speed_mps, dtype=np.float64)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT_S)])
    return ego_track(x, np.full(len(speed), y_m), 0.0, speed, ax_mps2=np.gradient(speed, DT_S))


def make_agents(rows: list[tuple]) -> AgentTracks:
    """Rows (frame, token, category, x, y, heading, length, width, vx, vy), in any order."""
    if not rows:
        return AgentTracks.empty()
    rows = sorted(rows, key=lambda r: (r[0], r[1]))
    columns = list(zip(*rows, strict=True))
    return AgentTracks(
        frame_index=np.array(columns[0], dtype=np.int32),
        track_token=np.array(columns[1], dtype=object),
        category=np.array(columns[2], dtype=object),
        **{
            name: np.array(columns[k], dtype=np.float64)
            for k, name in enumerate(
                ["x_world_m", "y_world_m", "heading_world_rad", "length_m", "width_m", "vx_world_mps",
                 "vy_world_mps"],
                start=3,
            )
        },
    )


def rect(feature_id: str, layer: str, x0: float, y0: float, x1: float, y1: float, **links: object) -> MapFeature:
    coords = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
    return MapFeature(feature_id=feature_id, layer=layer, coords_world_m=coords, **links)  # type: ignore[arg-type]


def two_lane_road(x0: float = -100.0, x1: float = 1000.0, roadblock: str = "rb1") -> tuple[MapFeature, ...]:
    """Lanes of one roadblock driving +x: lane 0 (leftmost) y in [3.5, 7], lane 1 y in [0, 3.5]."""
    return (
        rect(f"{roadblock}-l0", "LANE", x0, 3.5, x1, 7.0, roadblock_id=roadblock, lane_index=0),
        rect(f"{roadblock}-l1", "LANE", x0, 0.0, x1, 3.5, roadblock_id=roadblock, lane_index=1),
    )


def make_scenario(
    ego: EgoTrack,
    agents: AgentTracks | None = None,
    features: tuple[MapFeature, ...] = (),
    scenario_type: str = "unknown",
    tags: tuple[str, ...] = (),
    scenario_id: str = "s0",
) -> Scenario:
    n = len(ego)
    meta = ScenarioMeta(
        scenario_id=scenario_id, source="synthetic", log_name="log", location="synthetic",
        map_name="city", map_version="1", start_timestamp_us=0, end_timestamp_us=(n - 1) * FRAME_US,
        num_frames=n, frame_interval_us=FRAME_US, scenario_type=scenario_type, tags=tuple(sorted(tags)),
        split="train",
    )
    scenario = Scenario(meta, ego, agents if agents is not None else AgentTracks.empty(), features)
    scenario.validate()
    return scenario


# ---------------------------------------------------------------------------------------------
# Comfort


def test_constant_speed_straight_track_has_zero_jerk_and_is_comfortable() -> None:
    quantities = nuplan_comfort_quantities(straight_ego())
    for name in COMFORT_QUANTITIES:
        np.testing.assert_allclose(quantities[name], 0.0, atol=1e-9)
    assert comfort_within_bounds(quantities)["all"].all()


def test_braking_spike_of_5_mps2_breaks_the_lon_accel_bound() -> None:
    speed = np.full(241, 15.0)
    speed[100:121] = 15.0 - 5.0 * DT_S * np.arange(21)  # one second at -5 m/s²
    speed[121:] = speed[120]
    quantities = nuplan_comfort_quantities(profile_ego(speed))
    within = comfort_within_bounds(quantities)
    assert quantities["lon_accel_mps2"].min() < NUPLAN_COMFORT_BOUNDS.min_lon_accel_mps2
    assert not within["lon_accel_mps2"][105:115].any()
    # The step from 0 to -5 m/s² within a frame is also a jerk far beyond 4.13 m/s³.
    assert np.abs(quantities["lon_jerk_mps3"]).max() > NUPLAN_COMFORT_BOUNDS.max_abs_lon_jerk_mps3
    assert not within["all"].all()
    assert within["all"][:80].all() and within["all"][150:].all()


def test_steady_circle_moves_acceleration_to_the_box_centre() -> None:
    # v = 8 m/s on R = 20 m: yaw rate 0.4 rad/s, lateral 3.2 m/s² at the rear axle. At the centre,
    # d ahead, the centripetal term adds -omega² d longitudinally; alpha = 0 adds nothing laterally.
    quantities = nuplan_comfort_quantities(circle_ego(241, 20.0, 0.4))
    np.testing.assert_allclose(quantities["yaw_rate_radps"], 0.4, atol=1e-9)
    np.testing.assert_allclose(quantities["yaw_accel_radps2"], 0.0, atol=1e-9)
    np.testing.assert_allclose(quantities["lat_accel_mps2"], 3.2, atol=1e-9)
    np.testing.assert_allclose(quantities["lon_accel_mps2"], -0.16 * D_M, atol=1e-9)
    np.testing.assert_allclose(quantities["jerk_mps3"], 0.0, atol=1e-9)
    assert comfort_within_bounds(quantities)["all"].all()


def test_heading_wrap_does_not_spike_the_yaw_rate() -> None:
    # Starts heading just below +pi and turns left through the +-pi seam.
    quantities = nuplan_comfort_quantities(circle_ego(241, 10.0, 0.5, heading0_rad=math.pi - 0.2))
    np.testing.assert_allclose(quantities["yaw_rate_radps"], 0.5, atol=1e-9)


def test_yaw_rate_over_bound_is_flagged() -> None:
    within = comfort_within_bounds(nuplan_comfort_quantities(circle_ego(241, 5.0, 1.0)))
    assert not within["yaw_rate_radps"].any()
    assert within["yaw_accel_radps2"].all()


def test_even_accel_window_evaluates_half_a_sample_late() -> None:
    # The documented consequence of keeping nuPlan's window 8: on a ramp the interior output is
    # the ramp half a sample later; at the ends ("interp" mode) it is the ramp itself.
    ramp = np.arange(40, dtype=np.float64)
    smoothed = savgol_filter(ramp, window_length=8, polyorder=2)
    np.testing.assert_allclose(smoothed[4:-4], ramp[4:-4] + 0.5, atol=1e-9)
    np.testing.assert_allclose(smoothed[:4], ramp[:4], atol=1e-9)
    np.testing.assert_allclose(smoothed[-4:], ramp[-4:], atol=1e-9)


def test_comfort_at_nuplans_10_hz_uses_every_other_frame() -> None:
    filters = ComfortFilterSpec(frame_step=2)
    quantities = nuplan_comfort_quantities(circle_ego(241, 20.0, 0.4), filters=filters)
    assert all(len(v) == 121 for v in quantities.values())
    np.testing.assert_allclose(quantities["yaw_rate_radps"], 0.4, atol=1e-9)
    speed = np.full(241, 15.0)
    speed[100:121] = 15.0 - 5.0 * DT_S * np.arange(21)
    speed[121:] = speed[120]
    braking = nuplan_comfort_quantities(profile_ego(speed), filters=filters)
    assert not comfort_within_bounds(braking)["lon_accel_mps2"].all()
    stats = compute_statistics([make_scenario(straight_ego())], filters=filters)
    assert stats["comfort"]["frames"] == 121
    assert stats["comfort"]["filters"]["dt_s"] == pytest.approx(0.1)


def test_comfort_needs_a_few_frames() -> None:
    with pytest.raises(ScenarioError, match="comfort filters"):
        nuplan_comfort_quantities(straight_ego(num_frames=3))
    short = nuplan_comfort_quantities(straight_ego(num_frames=4))  # windows are cut to the track length
    assert all(len(v) == 4 for v in short.values())


def test_comfort_filter_spec_rejects_window_not_above_polyorder() -> None:
    with pytest.raises(ConfigError, match="accel window"):
        ComfortFilterSpec(accel_window=2, accel_polyorder=2)
    with pytest.raises(ConfigError, match="frame_step"):
        ComfortFilterSpec(frame_step=0)


# ---------------------------------------------------------------------------------------------
# Agents within 50 m


def test_agents_within_radius_counts_inclusive_distance_and_categories() -> None:
    ego = straight_ego(num_frames=3, speed_mps=0.0)
    rows = [
        (1, "a", "vehicle", 10.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),
        (1, "b", "vehicle", 0.0, 49.9, 0.0, 4.0, 2.0, 0.0, 0.0),
        (1, "c", "vehicle", -30.0, 40.0, 0.0, 4.0, 2.0, 0.0, 0.0),  # exactly 50 m
        (1, "d", "vehicle", 60.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),
        (1, "e", "pedestrian", 5.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0),
        (2, "a", "vehicle", 10.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),
    ]
    agents = make_agents(rows)
    np.testing.assert_array_equal(agents_within_radius_per_frame(ego, agents), [0, 4, 1])
    np.testing.assert_array_equal(agents_within_radius_per_frame(ego, agents, categories=("vehicle",)), [0, 3, 1])
    np.testing.assert_array_equal(agents_within_radius_per_frame(ego, agents, categories=("pedestrian",)), [0, 1, 0])
    np.testing.assert_array_equal(agents_within_radius_per_frame(ego, AgentTracks.empty()), [0, 0, 0])


# ---------------------------------------------------------------------------------------------
# Sample futures


def test_constant_speed_straight_samples_have_no_event() -> None:
    events = sample_motion_events(straight_ego(), sample_anchor_frames(241))
    for name, flags in events.items():
        assert flags.shape == (16,)
        assert not flags.any(), name


@pytest.mark.parametrize("yaw_rate_radps", [math.pi / 6, -math.pi / 6], ids=["left", "right"])
def test_sample_that_turns_90_degrees_counts_as_turning(yaw_rate_radps: float) -> None:
    # pi/6 rad/s for 3 s is a 90° turn.
    events = sample_motion_events(circle_ego(241, 15.0, yaw_rate_radps), sample_anchor_frames(241))
    assert events["turning"].all()
    assert events["turning_left"].all() == (yaw_rate_radps > 0)
    assert events["turning_right"].all() == (yaw_rate_radps < 0)


def test_gentle_curve_below_30_degrees_is_not_a_turn() -> None:
    # 0.15 rad/s for 3 s = 25.8°.
    events = sample_motion_events(circle_ego(241, 50.0, 0.15), sample_anchor_frames(241))
    assert not events["turning"].any()


def test_stop_and_start_are_detected_from_the_future_speeds() -> None:
    speed = np.concatenate([np.full(100, 8.0), np.linspace(8.0, 0.0, 41), np.zeros(40), np.linspace(0, 6, 60)])
    ego = profile_ego(speed)
    anchors = sample_anchor_frames(len(speed))
    events = sample_motion_events(ego, anchors)
    speed_t = speed[anchors]
    expected_stop = [(speed_t[k] > 1.0) and speed[a + 1:a + 61].min() < 0.3 for k, a in enumerate(anchors)]
    expected_start = [(speed_t[k] < 0.3) and speed[a + 1:a + 61].max() > 1.0 for k, a in enumerate(anchors)]
    np.testing.assert_array_equal(events["stopping"], expected_stop)
    np.testing.assert_array_equal(events["starting"], expected_start)
    # Hand-checked: anchor 90 (8 m/s, stops by frame 140) stops; anchor 130 (2 m/s) still stops;
    # anchor 150 (stopped, moving > 1 m/s from frame ~191) starts; anchor 40 does neither.
    index = {int(a): k for k, a in enumerate(anchors)}
    assert events["stopping"][index[90]] and events["stopping"][index[130]]
    assert events["starting"][index[150]]
    assert not events["stopping"][index[40]] and not events["starting"][index[40]]


def lane_change_ego(n: int = 241, change_start_frame: int = 100, change_frames: int = 80) -> EgoTrack:
    """10 m/s along +x in lane 1 (y = 1.75) moving smoothly to lane 0 (y = 5.25)."""
    t = np.clip((np.arange(n) - change_start_frame) / change_frames, 0.0, 1.0)
    y = 1.75 + 3.5 * (3 * t**2 - 2 * t**3)
    x = 10.0 * DT_S * np.arange(n)
    heading = np.arctan2(np.gradient(y), np.gradient(x))
    return ego_track(x, y, heading, 10.0)


def test_lane_change_within_one_roadblock_is_detected() -> None:
    ego = lane_change_ego()
    anchors = sample_anchor_frames(241)
    flags = lane_change_flags(ego, anchors, build_lane_lookup(two_lane_road()))
    start_lane_1 = ego.y_world_m[anchors] < 3.5
    end_lane_0 = ego.y_world_m[anchors + 60] > 3.5
    np.testing.assert_array_equal(flags, start_lane_1 & end_lane_0)
    assert 0 < flags.sum() < len(anchors)


def test_staying_in_lane_across_roadblocks_and_leaving_the_lanes_are_not_lane_changes() -> None:
    ego = straight_ego(y0_m=1.75)  # x from 0 to 120 m
    anchors = sample_anchor_frames(241)
    # Roadblock rb1 ends at x = 60, rb2 starts there; lane index 1 -> 0 but the roadblock changes.
    features = (
        rect("a", "LANE", -10, 0, 60, 3.5, roadblock_id="rb1", lane_index=1),
        rect("b", "LANE", 60, 0, 200, 3.5, roadblock_id="rb2", lane_index=0),
    )
    assert not lane_change_flags(ego, anchors, build_lane_lookup(features)).any()
    # Lanes that stop at x = 60: later positions are on no lane at all.
    short_road = two_lane_road(x0=-10, x1=60)
    assert not lane_change_flags(ego, anchors, build_lane_lookup(short_road)).any()
    assert not lane_change_flags(ego, anchors, None).any()


def test_lane_lookup_ignores_lanes_without_links() -> None:
    assert build_lane_lookup((rect("x", "LANE", 0, 0, 10, 3),)) is None
    assert build_lane_lookup(()) is None


# ---------------------------------------------------------------------------------------------
# Physical sanity


def test_ego_box_centre_is_ahead_of_the_rear_axle() -> None:
    ego = ego_track(np.array([0.0, 10.0]), np.array([0.0, 5.0]), np.array([0.0, math.pi / 2]))
    np.testing.assert_allclose(ego_box_centre_world_m(ego), [[D_M, 0.0], [10.0, 5.0 + D_M]], atol=1e-12)


def test_two_boxes_placed_to_overlap_give_one_overlap_frame() -> None:
    ego = straight_ego(num_frames=10, speed_mps=0.0)  # box centre at (D_M, 0), heading 0
    rows = [
        # Frame 5: a car 3 m ahead of the ego's centre overlaps it (the ego is 5.176 m long).
        (5, "car", "vehicle", D_M + 3.0, 0.0, 0.0, 4.5, 2.0, 0.0, 0.0),
        # Frames 0..9: a parked car beside the ego, 0.5 m clear of it.
        *[(f, "parked", "vehicle", D_M, 2.297 / 2 + 0.5 + 1.0, 0.0, 4.5, 2.0, 0.0, 0.0) for f in range(10)],
        # A pedestrian inside the ego box never counts.
        (3, "ped", "pedestrian", D_M, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0),
    ]
    counts = vehicle_overlaps(make_scenario(ego, make_agents(rows)))
    np.testing.assert_array_equal(counts.pairs_per_frame, np.eye(10, dtype=np.int64)[5])
    np.testing.assert_array_equal(counts.ego_pairs_per_frame, np.eye(10, dtype=np.int64)[5])


def test_overlap_between_two_agents_does_not_involve_the_ego() -> None:
    ego = straight_ego(num_frames=4, speed_mps=0.0)
    rows = [
        (2, "a", "vehicle", 100.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),
        (2, "b", "vehicle", 103.0, 0.5, 0.3, 4.0, 2.0, 0.0, 0.0),
        (2, "c", "vehicle", 101.0, -1.0, 0.0, 4.0, 2.0, 0.0, 0.0),  # overlaps a and b
        (3, "a", "vehicle", 100.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),
        (3, "b", "vehicle", 104.0, 0.0, 0.0, 4.0, 2.0, 0.0, 0.0),  # touching only
    ]
    counts = vehicle_overlaps(make_scenario(ego, make_agents(rows)))
    np.testing.assert_array_equal(counts.pairs_per_frame, [0, 0, 3, 0])
    np.testing.assert_array_equal(counts.ego_pairs_per_frame, [0, 0, 0, 0])


def test_outside_drivable_area_uses_the_0_3_m_tolerance() -> None:
    area = build_drivable_area((
        rect("l", "LANE", 0, 0, 100, 3.5, roadblock_id="r", lane_index=0),
        rect("j", "INTERSECTION", 100, -10, 120, 10),
        rect("s", "STOP_LINE", 0, 10, 100, 20),  # not drivable
    ))
    x = np.array([50.0, 50.0, 50.0, 110.0, 50.0, 125.0])
    y = np.array([1.0, 3.7, 3.9, 9.0, 15.0, 0.0])
    np.testing.assert_array_equal(outside_drivable_area(x, y, area), [False, False, True, False, True, True])
    assert outside_drivable_area(x, y, None).all()


def test_moving_vehicles_off_drivable_counts_ego_and_moving_vehicle_agents_only() -> None:
    features = two_lane_road()
    ego = straight_ego(num_frames=5, speed_mps=2.0, y0_m=1.75)
    rows = [
        (0, "in", "vehicle", 20.0, 1.75, 0.0, 4.0, 2.0, 5.0, 0.0),
        (0, "off", "vehicle", 20.0, -2.0, 0.0, 4.0, 2.0, 0.0, 5.0),
        (0, "parked_off", "vehicle", 20.0, -5.0, 0.0, 4.0, 2.0, 0.0, 0.0),
        (0, "walker_off", "pedestrian", 20.0, -5.0, 0.0, 0.5, 0.5, 1.5, 0.0),
    ]
    scenario = make_scenario(ego, make_agents(rows), features)
    counts = moving_vehicles_off_drivable(scenario, build_drivable_area(features))
    assert counts == {"ego_moving": 5, "ego_off": 0, "agents_moving": 2, "agents_off": 1}


# ---------------------------------------------------------------------------------------------
# Accumulators


def test_streaming_histogram_percentiles_match_numpy_to_the_bin_width() -> None:
    rng = np.random.default_rng(3)
    values = rng.normal(5.0, 3.0, 50_000)
    hist = StreamingHistogram(-20.0, 30.0, 0.01)
    for chunk in np.array_split(values, 7):
        hist.add(chunk)
    for q in (0.5, 1, 5, 25, 50, 75, 95, 99.9):
        # Within one bin of the order statistic the inverted CDF picks.
        assert hist.percentile(q) == pytest.approx(np.percentile(values, q, method="inverted_cdf"), abs=0.01)
    assert hist.mean() == pytest.approx(values.mean())
    assert hist.count == values.size
    assert hist.share_below(3.0) == pytest.approx(np.mean(values < 3.0))
    assert hist.percentile(0) == values.min() and hist.percentile(100) == values.max()


def test_streaming_histogram_reports_exact_extremes_for_out_of_range_tails() -> None:
    hist = StreamingHistogram(0.0, 10.0, 0.01)
    hist.add(np.array([-7.0, -3.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 12.0, 15.0]))
    assert (hist.underflow, hist.overflow) == (2, 2)
    assert hist.percentile(10) == -7.0  # inside the underflow: the exact minimum
    assert hist.percentile(95) == 15.0  # inside the overflow: the exact maximum
    assert 3.0 <= hist.percentile(50) <= 4.0  # between the 5th and 6th of ten values
    assert hist.coarse_counts([0.0, 5.0]) == [4, 4]  # the last bin is open and holds the overflow


def test_streaming_histogram_of_constant_is_exact_and_empty_is_none() -> None:
    hist = StreamingHistogram(0.0, 60.0, 0.01)
    assert hist.percentile(50) is None and hist.mean() is None
    hist.add(np.full(100, 10.0))
    assert [hist.percentile(q) for q in (1, 50, 99)] == [10.0, 10.0, 10.0]
    assert hist.coarse_counts([0.0, 2.0, 10.0]) == [0, 0, 100]


def test_integer_counter_matches_numpy_inverted_cdf() -> None:
    rng = np.random.default_rng(5)
    values = rng.poisson(12, 5_000)
    counter = IntegerCounter()
    counter.add(values[:1000])
    other = IntegerCounter()
    other.add(values[1000:])
    counter.merge(other)
    for q in (5, 50, 95, 100):
        assert counter.percentile(q) == int(np.percentile(values, q, method="inverted_cdf"))
    assert counter.mean() == pytest.approx(values.mean())
    assert counter.maximum() == values.max()


# ---------------------------------------------------------------------------------------------
# compute_statistics end to end


def three_scenarios() -> list[Scenario]:
    """(a) cruising at 10 m/s behind a car, (b) stopped among pedestrians, (c) a left turn circle."""
    road = two_lane_road()
    cruise = straight_ego(y0_m=1.75)
    lead = [(f, "lead", "vehicle", 25.0 + 0.5 * f, 1.75, 0.0, 4.5, 2.0, 10.0, 0.0) for f in range(241)]
    far = [(f, "far", "vehicle", 500.0, 1.75, 0.0, 4.5, 2.0, 0.0, 0.0) for f in range(0, 241, 2)]
    a = make_scenario(cruise, make_agents(lead + far), road, "following_lane_with_lead",
                      ("following_lane_with_lead", "high_magnitude_speed"), "a")

    stopped = straight_ego(speed_mps=0.0, y0_m=1.75)
    walkers = [(f, f"p{k}", "pedestrian", 5.0 + k, 10.0, 0.0, 0.6, 0.6, 0.0, 1.0) for f in range(241) for k in range(3)]
    b = make_scenario(stopped, make_agents(walkers), road, "stationary_in_traffic", ("stationary_in_traffic",), "b")

    turn = circle_ego(241, 15.0, math.pi / 6)  # 90° every 3 s, 7.85 m/s, no map (off drivable)
    c = make_scenario(turn, None, (), "starting_left_turn", ("high_magnitude_speed", "starting_left_turn"), "c")
    return [a, b, c]


def test_compute_statistics_on_three_hand_made_scenarios() -> None:
    scenarios = three_scenarios()
    stats = compute_statistics(iter(scenarios))  # a one-shot iterator: the function streams
    json.dumps(stats, allow_nan=False)

    assert (stats["num_scenarios"], stats["num_frames"], stats["num_samples"]) == (3, 723, 48)
    speed = stats["ego_speed_mps"]
    assert speed["stopped_share"] == pytest.approx(1 / 3)
    assert speed["mean"] == pytest.approx((10.0 + 0.0 + 15.0 * math.pi / 6) / 3, abs=1e-6)
    assert speed["p50"] == pytest.approx(15.0 * math.pi / 6, abs=0.01)
    assert speed["histogram_counts"][0] == 241 and speed["histogram_counts"][3] == 241  # 0-2, 6-8 m/s
    assert speed["histogram_counts"][5] == 241  # 10-12 m/s
    fine = speed["fine_histogram_counts"]
    assert len(fine) == len(speed["fine_histogram_edges_mps"]) == 61
    assert (fine[0], fine[15], fine[20], sum(fine)) == (241, 241, 241, 723)  # 0, 7.85 and 10 m/s
    assert stats["ego_lat_accel_mps2"]["p99"] == pytest.approx((15.0 * math.pi / 6) * math.pi / 6, abs=0.01)
    assert stats["ego_yaw_rate_radps"]["p99"] == pytest.approx(math.pi / 6, abs=0.001)

    comfort = stats["comfort"]
    assert comfort["share_frames_within_all"] == pytest.approx(1.0)
    assert comfort["share_scenarios_within_all"] == pytest.approx(1.0)
    assert comfort["quantities"]["yaw_rate_radps"]["max"] == pytest.approx(math.pi / 6, abs=1e-6)

    agents = stats["agents_within_50m"]
    # a: the lead keeps a 25 m gap (1 per frame; the parked car 500 m away never counts);
    # b: 3 pedestrians per frame; c: nobody.
    assert agents["vehicle"]["max"] == 1 and agents["pedestrian"]["max"] == 3
    assert agents["all"]["mean"] == pytest.approx((241 * 1 + 241 * 3) / 723)
    assert (agents["all"]["p5"], agents["all"]["p50"], agents["all"]["p95"]) == (0, 1, 3)

    samples = stats["samples"]
    assert samples["count"] == 48
    assert samples["share_turning"] == pytest.approx(16 / 48)
    assert samples["share_turning_left"] == pytest.approx(16 / 48)
    assert samples["share_stopping"] == 0 and samples["share_starting"] == 0
    assert samples["share_changing_lane"] == 0
    assert samples["share_straight_constant_speed"] == pytest.approx(32 / 48)

    assert stats["scenario_types"]["counts"] == {
        "following_lane_with_lead": 1, "starting_left_turn": 1, "stationary_in_traffic": 1
    }
    assert list(stats["tags"]["counts"].items())[0] == ("high_magnitude_speed", 2)
    assert stats["tags"]["shares"]["high_magnitude_speed"] == pytest.approx(2 / 3)

    physical = stats["physical"]
    assert physical["vehicle_overlap_frames"] == 0 and physical["scenarios_with_overlap"] == 0
    # Moving: a's ego (241) and lead (241); c's ego (241) has no map, so it is all off-road.
    assert physical["moving_vehicle_observations"] == 723
    assert physical["moving_off_drivable"] == 241
    assert physical["ego_off_drivable_frames"] == 241
    assert physical["scenarios_with_off_drivable"] == 1

    lines = format_statistics(stats)
    text = "\n".join(lines)
    assert all(isinstance(line, str) and "\n" not in line for line in lines)
    for needle in ("ego speed", "comfort", "agents within 50 m", "turns 33.3%", "stationary_in_traffic 1",
                   "overlaps", "drivable"):
        assert needle in text, needle


def test_statistics_count_an_overlap_and_a_lane_change() -> None:
    ego = lane_change_ego()
    # A car on the ego's box centre at frame 120, in the middle of the lane change.
    x_crash, y_crash = float(ego.x_world_m[120] + D_M), float(ego.y_world_m[120])
    crash = [(120, "crash", "vehicle", x_crash, y_crash, 0.0, 4.0, 2.0, 10.0, 0.0)]
    scenario = make_scenario(ego, make_agents(crash), two_lane_road(), "changing_lane", ("changing_lane",))
    stats = compute_statistics([scenario])
    assert stats["physical"]["vehicle_overlap_frames"] == 1
    assert stats["physical"]["ego_overlap_frames"] == 1
    assert stats["physical"]["scenarios_with_overlap"] == 1
    assert stats["samples"]["share_changing_lane"] > 0
    assert stats["samples"]["share_turning"] == 0


def test_merged_accumulators_equal_one_pass() -> None:
    scenarios = three_scenarios()
    whole = StatisticsAccumulator()
    for s in scenarios:
        whole.add(s)
    left, right = StatisticsAccumulator(), StatisticsAccumulator()
    left.add(scenarios[0])
    right.add(scenarios[1])
    right.add(scenarios[2])
    left.merge(right)
    assert left.result() == whole.result()


def test_empty_input_gives_json_with_no_numbers_invented() -> None:
    stats = compute_statistics([])
    json.dumps(stats, allow_nan=False)
    assert stats["num_scenarios"] == 0
    assert stats["ego_speed_mps"]["mean"] is None
    assert stats["comfort"]["share_frames_within_all"] is None
    assert format_statistics(stats)


def test_short_scenario_is_counted_but_not_sampled_or_filtered() -> None:
    stats = compute_statistics([make_scenario(straight_ego(num_frames=3))])
    assert stats["num_frames"] == 3 and stats["num_samples"] == 0
    assert stats["comfort"]["scenarios_too_short"] == 1


def test_frame_rate_mismatch_is_rejected() -> None:
    scenario = make_scenario(straight_ego())
    with pytest.raises(ScenarioError, match="frame_interval_us"):
        compute_statistics([scenario], spec=SampleSpec(frame_interval_us=100_000))


def test_ego_speed_is_the_norm_of_the_body_velocity() -> None:
    ego = ego_track(np.zeros(2), np.zeros(2), 0.0, np.array([3.0, 0.0]))
    ego.vy_body_mps[:] = [4.0, 1.0]
    np.testing.assert_allclose(ego_speed_mps(ego), [5.0, 1.0])

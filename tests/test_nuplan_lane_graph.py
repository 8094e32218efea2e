"""What an export derives for nuPlan's files: lane boundaries, roadblock connectors and the route, on
hand-made roads whose answers are known."""

from __future__ import annotations

import numpy as np
import shapely

from tiwm_data.dataset.scenario import MapFeature
from tiwm_data.export.lane_graph import lane_boundaries, roadblock_connectors, route_roadblock_ids


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _lane(fid: str, roadblock: str, x0: float, x1: float, y0: float = 0.0) -> MapFeature:
    return MapFeature(fid, "LANE", _box(x0, y0, x1, y0 + 3.0), roadblock_id=roadblock, lane_index=0,
                      speed_limit_mps=10.0)


def _connector(fid: str, roadblock: str, ring: np.ndarray, upstream: str, downstream: str) -> MapFeature:
    return MapFeature(fid, "LANE_CONNECTOR", ring, roadblock_id=roadblock, exit_lane_id=upstream,
                      entry_lane_id=downstream, intersection_id="9", speed_limit_mps=10.0, has_traffic_light=False)


def test_boundaries_of_a_rectangle_lane() -> None:
    # Driving +x along y = 1.5: the left side is y = 3 and the right y = 0, both from x = 0 to x = 10.
    left, right = lane_boundaries(_box(0.0, 0.0, 10.0, 3.0), np.array([[0.0, 1.5], [10.0, 1.5]]))
    np.testing.assert_array_equal(left, [[0.0, 3.0], [10.0, 3.0]])
    np.testing.assert_array_equal(right, [[0.0, 0.0], [10.0, 0.0]])
    # Driving -x the sides swap and run the other way.
    left, right = lane_boundaries(_box(0.0, 0.0, 10.0, 3.0), np.array([[10.0, 1.5], [0.0, 1.5]]))
    np.testing.assert_array_equal(left, [[10.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(right, [[10.0, 3.0], [0.0, 3.0]])


def test_boundaries_of_a_curved_connector_lie_half_a_width_either_side() -> None:
    # A left turn of radius 10 m, 3.5 m wide, as the synthetic city builds connectors (a flat-capped buffer).
    t = np.linspace(0.0, np.pi / 2, 24)
    centre = np.column_stack([10.0 * np.sin(t), 10.0 - 10.0 * np.cos(t)])
    ring = np.asarray(shapely.LineString(centre).buffer(1.75, cap_style="flat").exterior.coords)[:-1]
    left, right = lane_boundaries(ring, centre)
    line = shapely.LineString(centre)
    for side, inward in ((left, 1.0), (right, -1.0)):
        np.testing.assert_allclose(shapely.distance(shapely.points(side), line), 1.75, atol=0.02)
        # the left side is nearer the turn's centre (0, 10), and each side runs from the start to the end
        assert inward * (np.hypot(side[:, 0], side[:, 1] - 10.0).mean() - 10.0) < 0
        assert np.hypot(*(side[0] - centre[0])) < 2.0 and np.hypot(*(side[-1] - centre[-1])) < 2.0


def test_roadblock_connector_ends_follow_nuplan_direction() -> None:
    lanes = [_lane("1", "100", 0.0, 50.0), _lane("2", "200", 60.0, 100.0)]
    conn = _connector("5", "150", _box(50.0, 0.0, 60.0, 3.0), upstream="1", downstream="2")
    dangling = _connector("6", "160", _box(50.0, 10.0, 60.0, 13.0), upstream="1", downstream="7")
    ends = roadblock_connectors(lanes, [conn, dangling])
    assert (ends[150].from_roadblock, ends[150].to_roadblock, ends[150].intersection) == (100, 200, 9)
    assert (ends[160].from_roadblock, ends[160].to_roadblock) == (100, None)  # lane 7 is not in the map
    # a second connector of group 160 knows its downstream roadblock: each end is taken where it is known
    other = _connector("8", "160", _box(50.0, 13.0, 60.0, 16.0), upstream="9", downstream="2")
    ends = roadblock_connectors(lanes, [conn, dangling, other])
    assert (ends[160].from_roadblock, ends[160].to_roadblock) == (100, 200)


def test_route_of_a_drive_through_a_junction() -> None:
    # Roadblock 100 (x 0..50), then a junction with two overlapping connector groups leaving it: 150 straight on
    # to roadblock 200, 160 turning up to roadblock 300. Inside the overlap both contain the ego; the devkit keeps
    # both as candidates until one of them alone contains a point.
    lanes = [_lane("1", "100", 0.0, 50.0), _lane("2", "200", 60.0, 100.0),
             MapFeature("3", "LANE", _box(50.0, 10.0, 53.0, 40.0), roadblock_id="300", lane_index=0)]
    straight = _connector("5", "150", _box(50.0, 0.0, 60.0, 3.0), upstream="1", downstream="2")
    turn = _connector("6", "160", np.array([[50.0, 0.0], [53.0, 0.0], [53.0, 10.0], [50.0, 10.0]]),
                      upstream="1", downstream="3")
    features = lanes + [straight, turn]
    x = np.arange(5.0, 96.0, 1.0)
    assert route_roadblock_ids(features, x, np.full_like(x, 1.5)) == ["100", "150", "200"]
    y = np.arange(2.0, 30.0, 1.0)
    x_turn = np.concatenate([np.arange(5.0, 51.5, 1.0), np.full_like(y, 51.5)])
    y_turn = np.concatenate([np.full(len(x_turn) - len(y), 1.5), y])
    assert route_roadblock_ids(features, x_turn, y_turn) == ["100", "160", "300"]
    assert route_roadblock_ids(features, np.array([500.0]), np.array([500.0])) == []  # off the map

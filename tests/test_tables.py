"""Scenarios <-> arrow tables: exact round trip and row order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest
from factories import make_scenario, values_equal

from tiwm_data.core.errors import SchemaError
from tiwm_data.dataset.scenario import AgentTracks, MapFeature, TrafficLights
from tiwm_data.dataset.tables import scenarios_from_tables, scenarios_to_tables


def test_round_trip_is_exact() -> None:
    scenarios = [make_scenario(f"s-{i}", num_frames=6 + i, seed=i) for i in range(3)]
    back = scenarios_from_tables(scenarios_to_tables(scenarios))
    assert len(back) == 3
    for original, restored in zip(scenarios, back, strict=True):
        assert values_equal(original, restored)
    # Restored arrays are independent copies with the model's dtypes.
    assert back[0].agents.frame_index.dtype == np.int32
    assert back[0].agents.track_token.dtype == object
    assert back[0].ego.timestamp_us.dtype == np.int64


def test_round_trip_survives_ipc() -> None:
    """Through Arrow IPC bytes, as through a file: no state hides in the in-memory tables."""
    scenario = make_scenario()
    tables = {}
    for name, table in scenarios_to_tables([scenario]).items():
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, table.schema) as writer:
            writer.write_table(table)
        tables[name] = pa.ipc.open_stream(sink.getvalue()).read_all()
    assert values_equal(scenario, scenarios_from_tables(tables)[0])


def test_empty_agents_and_lights_round_trip() -> None:
    scenario = dataclasses.replace(
        make_scenario(), agents=AgentTracks.empty(), traffic_lights=TrafficLights.empty(), map_features=()
    )
    tables = scenarios_to_tables([scenario])
    assert tables["agents"].num_rows == 0 and tables["map_features"].num_rows == 0
    assert values_equal(scenario, scenarios_from_tables(tables)[0])


def test_rows_are_sorted_by_schema_keys() -> None:
    scenarios = [make_scenario("s-b", seed=1), make_scenario("s-a", seed=2)]
    # Features and lights deliberately out of order in the input.
    shuffled = dataclasses.replace(
        scenarios[0],
        map_features=tuple(reversed(scenarios[0].map_features)),
        traffic_lights=TrafficLights(
            scenarios[0].traffic_lights.frame_index[::-1].copy(),
            scenarios[0].traffic_lights.lane_connector_id[::-1].copy(),
            scenarios[0].traffic_lights.status[::-1].copy(),
        ),
    )
    tables = scenarios_to_tables([shuffled, scenarios[1]])
    assert tables["scenarios"].column("scenario_id").to_pylist() == ["s-a", "s-b"]
    for name, keys in {
        "ego": ["scenario_id", "frame_index"],
        "agents": ["scenario_id", "frame_index", "track_token"],
        "traffic_lights": ["scenario_id", "frame_index", "lane_connector_id"],
        "map_features": ["scenario_id", "layer", "feature_id"],
    }.items():
        rows = list(zip(*(tables[name].column(k).to_pylist() for k in keys), strict=True))
        assert rows == sorted(rows), name
    back = {s.meta.scenario_id: s for s in scenarios_from_tables(tables)}
    assert values_equal(back["s-b"], scenarios[0])


def test_derived_timestamps_and_nullable_links() -> None:
    scenario = make_scenario(start_timestamp_us=5_000_000)
    tables = scenarios_to_tables([scenario])
    agents = tables["agents"]
    frames = np.asarray(agents.column("frame_index"))
    assert np.array_equal(np.asarray(agents.column("timestamp_us")), 5_000_000 + 50_000 * frames)
    features = {row["feature_id"]: row for row in tables["map_features"].to_pylist()}
    assert features["lc-1"]["has_traffic_light"] is True and features["lc-1"]["lane_index"] is None
    assert features["lane-1"]["lane_index"] == 0 and features["lane-1"]["turn_type"] is None
    assert features["cw-1"]["xs_world_m"] == [120.0, 124.0, 124.0, 120.0]


def test_duplicate_scenario_ids_are_refused() -> None:
    with pytest.raises(SchemaError, match="'s-1' appears twice"):
        scenarios_to_tables([make_scenario("s-1"), make_scenario("s-1", seed=3)])


def test_polyline_and_polygon_shapes_survive() -> None:
    scenario = make_scenario()
    path = MapFeature("bp-9", "BASELINE_PATH", np.array([[0.0, 0.0], [1.0, 2.0]]), lane_id="lane-1")
    scenario = dataclasses.replace(scenario, map_features=(path, *scenario.map_features))
    back = scenarios_from_tables(scenarios_to_tables([scenario]))[0]
    restored = {f.feature_id: f for f in back.map_features}
    assert restored["bp-9"].coords_world_m.shape == (2, 2)
    assert restored["ix-1"].coords_world_m.shape == (4, 2)

"""Scenarios <-> the five arrow tables of a dataset part, with an exact round trip.

Rows follow each schema's `sort_by`; the columns derived from the ego track on write (`timestamp_us` of
agents and traffic lights) are dropped on read. Map features come back in (layer, feature_id) order.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from itertools import pairwise
from typing import Any

import numpy as np
import pyarrow as pa

from tiwm_data.core.errors import SchemaError
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, MapFeature, Scenario, ScenarioMeta, TrafficLights
from tiwm_data.storage.schema import TABLE_NAMES, TableName, arrow_schema, validate_table

_EGO_FLOATS = (
    "x_world_m", "y_world_m", "heading_world_rad", "vx_body_mps", "vy_body_mps",
    "ax_body_mps2", "ay_body_mps2", "yaw_rate_radps",
)
_AGENT_FLOATS = (
    "x_world_m", "y_world_m", "heading_world_rad", "length_m", "width_m",
    "vx_world_mps", "vy_world_mps",
)
_META_FIELDS = (
    "scenario_id", "source", "log_name", "location", "map_name", "map_version",
    "start_timestamp_us", "end_timestamp_us", "num_frames", "frame_interval_us",
    "scenario_type", "tags", "split", "seed", "preset",
)
_FEATURE_LINKS = (
    "lane_id", "lane_connector_id", "roadblock_id", "lane_index", "entry_lane_id", "exit_lane_id", "intersection_id",
    "turn_type", "stop_line_type", "intersection_type", "speed_limit_mps", "has_traffic_light",
)


def _table(name: TableName, columns: dict[str, Any]) -> pa.Table:
    schema = arrow_schema(name)
    arrays = [pa.array(columns[f.name], type=f.type) for f in schema]
    return pa.Table.from_arrays(arrays, schema=schema)


def _concat(arrays: list[np.ndarray], dtype: Any) -> np.ndarray:
    return np.concatenate(arrays).astype(dtype, copy=False) if arrays else np.zeros(0, dtype)


def _ids(scenarios: Sequence[Scenario], counts: list[int]) -> np.ndarray:
    return np.repeat(np.array([s.meta.scenario_id for s in scenarios], dtype=object), counts)


def scenarios_table(scenarios: Sequence[Scenario]) -> pa.Table:
    """One row per scenario (input already sorted by scenario_id)."""
    columns: dict[str, list[Any]] = {name: [] for name in _META_FIELDS}
    for scenario in scenarios:
        for name in _META_FIELDS:
            value = getattr(scenario.meta, name)
            columns[name].append(list(value) if name == "tags" else value)
    return _table("scenarios", columns)


def ego_table(scenarios: Sequence[Scenario]) -> pa.Table:
    """One row per (scenario, frame)."""
    counts = [len(s.ego) for s in scenarios]
    columns: dict[str, Any] = {
        "scenario_id": _ids(scenarios, counts),
        "frame_index": _concat([np.arange(n, dtype=np.int32) for n in counts], np.int32),
        "timestamp_us": _concat([s.ego.timestamp_us for s in scenarios], np.int64),
    }
    for name in _EGO_FLOATS:
        columns[name] = _concat([getattr(s.ego, name) for s in scenarios], np.float64)
    return _table("ego", columns)


def agents_table(scenarios: Sequence[Scenario]) -> pa.Table:
    """One row per (scenario, frame, observed track); the model keeps agents sorted."""
    counts = [len(s.agents) for s in scenarios]
    frames = [s.agents.frame_index.astype(np.int32, copy=False) for s in scenarios]
    columns: dict[str, Any] = {
        "scenario_id": _ids(scenarios, counts),
        "frame_index": _concat(frames, np.int32),
        "timestamp_us": _concat([s.ego.timestamp_us[f] for s, f in zip(scenarios, frames, strict=True)], np.int64),
        "track_token": _concat([s.agents.track_token for s in scenarios], object),
        "category": _concat([s.agents.category for s in scenarios], object),
    }
    for name in _AGENT_FLOATS:
        columns[name] = _concat([getattr(s.agents, name) for s in scenarios], np.float64)
    return _table("agents", columns)


def traffic_lights_table(scenarios: Sequence[Scenario]) -> pa.Table:
    """One row per (scenario, frame, lane connector), sorted by frame then connector id."""
    ids, frames, stamps, connectors, statuses = [], [], [], [], []
    for scenario in scenarios:
        lights = scenario.traffic_lights
        frame = lights.frame_index.astype(np.int32, copy=False)
        order = np.lexsort((lights.lane_connector_id.astype(str), frame))
        ids.append(np.full(len(lights), scenario.meta.scenario_id, dtype=object))
        frames.append(frame[order])
        stamps.append(scenario.ego.timestamp_us[frame[order]])
        connectors.append(lights.lane_connector_id[order])
        statuses.append(lights.status[order])
    return _table(
        "traffic_lights",
        {
            "scenario_id": _concat(ids, object),
            "frame_index": _concat(frames, np.int32),
            "timestamp_us": _concat(stamps, np.int64),
            "lane_connector_id": _concat(connectors, object),
            "status": _concat(statuses, object),
        },
    )


def map_features_table(scenarios: Sequence[Scenario]) -> pa.Table:
    """One row per (scenario, feature), sorted by layer name then feature id."""
    ids: list[str] = []
    feature_ids: list[str] = []
    layers: list[str] = []
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    links: dict[str, list[Any]] = {name: [] for name in _FEATURE_LINKS}
    for scenario in scenarios:
        for feature in sorted(scenario.map_features, key=lambda f: (f.layer, f.feature_id)):
            ids.append(scenario.meta.scenario_id)
            feature_ids.append(feature.feature_id)
            layers.append(feature.layer)
            coords = np.asarray(feature.coords_world_m, dtype=np.float64)
            xs.append(coords[:, 0])
            ys.append(coords[:, 1])
            for name in _FEATURE_LINKS:
                links[name].append(getattr(feature, name))
    offsets = np.zeros(len(xs) + 1, dtype=np.int32)
    np.cumsum([len(x) for x in xs], out=offsets[1:])
    schema = arrow_schema("map_features")

    def coordinate_list(parts: list[np.ndarray]) -> pa.ListArray:
        values = pa.array(_concat(parts, np.float64), type=pa.float64())
        return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), values)

    arrays = {
        "scenario_id": pa.array(ids, type=pa.string()),
        "feature_id": pa.array(feature_ids, type=pa.string()),
        "layer": pa.array(layers, type=pa.string()),
        "xs_world_m": coordinate_list(xs),
        "ys_world_m": coordinate_list(ys),
        **{name: pa.array(links[name], type=schema.field(name).type) for name in _FEATURE_LINKS},
    }
    return pa.Table.from_arrays([arrays[f.name] for f in schema], schema=schema)


def scenarios_to_tables(scenarios: Iterable[Scenario], validate: bool = True) -> dict[TableName, pa.Table]:
    """Scenarios -> {table name: pa.Table}, rows sorted, each table checked against its schema.

    Scenarios are ordered by scenario_id; duplicate ids raise SchemaError.
    """
    ordered = sorted(scenarios, key=lambda s: s.meta.scenario_id)
    for previous, current in pairwise(ordered):
        if previous.meta.scenario_id == current.meta.scenario_id:
            raise SchemaError(f"table scenarios: scenario_id {current.meta.scenario_id!r} appears twice")
    tables: dict[TableName, pa.Table] = {
        "scenarios": scenarios_table(ordered),
        "ego": ego_table(ordered),
        "agents": agents_table(ordered),
        "map_features": map_features_table(ordered),
        "traffic_lights": traffic_lights_table(ordered),
    }
    if validate:
        for name, table in tables.items():
            validate_table(name, table)
    return tables


def _numpy(table: pa.Table, name: str) -> np.ndarray:
    values: np.ndarray = table.column(name).to_numpy()
    return values


def _slices(table: pa.Table, name: str) -> dict[str, slice]:
    """scenario_id -> row slice; the table is sorted by scenario_id, so each id is one run."""
    ids = table.column("scenario_id").to_numpy()
    if len(ids) == 0:
        return {}
    starts = np.flatnonzero(np.concatenate([[True], ids[1:] != ids[:-1]]))
    stops = np.append(starts[1:], len(ids))
    slices = {str(ids[a]): slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)}
    if len(slices) != len(starts):
        raise SchemaError(f"table {name}: rows are not grouped by scenario_id")
    return slices


def scenarios_from_tables(tables: dict[TableName, pa.Table]) -> list[Scenario]:
    """{table name: pa.Table} (one part, or any set of whole scenarios) -> scenarios by id.

    Inverse of `scenarios_to_tables`; arrays are copies, not views of the tables.
    """
    missing = [name for name in TABLE_NAMES if name not in tables]
    if missing:
        raise SchemaError(f"scenarios_from_tables: missing tables {missing}")
    meta_rows = tables["scenarios"].to_pylist()
    ego, agents, lights, features = (
        tables["ego"], tables["agents"], tables["traffic_lights"], tables["map_features"]
    )
    ego_rows, agent_rows = _slices(ego, "ego"), _slices(agents, "agents")
    light_rows, feature_rows = _slices(lights, "traffic_lights"), _slices(features, "map_features")
    ego_cols = {n: _numpy(ego, n) for n in ("timestamp_us", *_EGO_FLOATS)}
    agent_cols = {
        n: _numpy(agents, n) for n in ("frame_index", "track_token", "category", *_AGENT_FLOATS)
    }
    light_cols = {n: _numpy(lights, n) for n in ("frame_index", "lane_connector_id", "status")}
    xs = features.column("xs_world_m").combine_chunks()
    ys = features.column("ys_world_m").combine_chunks()
    offsets = xs.offsets.to_numpy()
    xs_values, ys_values = xs.values.to_numpy(), ys.values.to_numpy()
    feature_meta = features.select(["feature_id", "layer", *_FEATURE_LINKS]).to_pylist()

    empty = slice(0, 0)
    result = []
    for row in meta_rows:
        meta = ScenarioMeta(**{**row, "tags": tuple(row["tags"])})
        sid = meta.scenario_id
        rows = ego_rows.get(sid, empty)
        ego_track = EgoTrack(**{n: ego_cols[n][rows].copy() for n in ego_cols})
        rows = agent_rows.get(sid, empty)
        agent_tracks = AgentTracks(**{n: agent_cols[n][rows].copy() for n in agent_cols})
        rows = light_rows.get(sid, empty)
        traffic = TrafficLights(**{n: light_cols[n][rows].copy() for n in light_cols})
        rows = feature_rows.get(sid, empty)
        map_features = []
        for i in range(rows.start, rows.stop):
            a, b = offsets[i], offsets[i + 1]
            coords = np.column_stack([xs_values[a:b], ys_values[a:b]])
            map_features.append(MapFeature(coords_world_m=coords, **feature_meta[i]))
        result.append(Scenario(meta, ego_track, agent_tracks, tuple(map_features), traffic))
    return result

"""`MapFeature` records -> a nuPlan `map.gpkg`: `write_map_gpkg` writes a city's map with nuPlan's layer and column
names (the table of `tiwm_data.nuplan.map_layers`) through `export.gpkg_writer`, so that GDAL, the devkit and
`tiwm_data.nuplan.maps.MapIndex` read it back; the derived layers come from `export.lane_graph`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from dataclasses import fields
from typing import Any, Final

import numpy as np
import shapely

from tiwm_data.core.constants import MAP_LAYERS, STOP_LINE_TYPES
from tiwm_data.core.errors import ScenarioError
from tiwm_data.dataset.scenario import MapFeature
from tiwm_data.export.gpkg_writer import LayerSpec, write_geopackage
from tiwm_data.export.lane_graph import lane_boundaries, roadblock_connectors, roadblock_polygons
from tiwm_data.nuplan.gpkg_format import WGS84_GEODETIC_SRS, SrsSpec
from tiwm_data.nuplan.map_layers import (
    BOUNDARIES,
    EMPTY_LAYERS,
    GEN_CONNECTOR_POLYGONS,
    LANE_GROUP_CONNECTORS,
    LANE_GROUPS,
    MAP_FORMAT_VERSION,
    MAP_STORAGE_CRS,
    META_LAYER,
    STORED_FIELDS,
    MapStorage,
    project_geometries,
)

_FIELD_NAMES: Final[tuple[str, ...]] = tuple(f.name for f in fields(MapFeature))
_LINK_FIELDS: Final[tuple[str, ...]] = ("lane_id", "lane_connector_id", "roadblock_id", "entry_lane_id", "exit_lane_id",
                                        "intersection_id")


def _fid(value: str | None, what: str) -> int | None:
    """int(value) for canonical non-negative integer text; ScenarioError naming `what` otherwise."""
    if value is None:
        return None
    if not isinstance(value, str) or not value.isascii() or not value.isdigit() or str(int(value)) != value:
        raise ScenarioError(f"{what}: {value!r} is not a canonical non-negative integer id (the nuPlan fid)")
    return int(value)


def _same(a: MapFeature, b: MapFeature) -> str | None:
    """The first field in which two records differ, or None."""
    for name in _FIELD_NAMES:
        x, y = getattr(a, name), getattr(b, name)
        if name == "coords_world_m":
            if x.shape != y.shape or not np.array_equal(x, y):
                return name
        elif x != y:
            return name
    return None


def _dedupe(features: Iterable[MapFeature]) -> dict[str, dict[str, MapFeature]]:
    by_layer: dict[str, dict[str, MapFeature]] = {layer: {} for layer in MAP_LAYERS}
    for feature in features:
        where = f"map feature {feature.layer}/{feature.feature_id}"
        if feature.layer not in by_layer:
            raise ScenarioError(f"{where}: layer {feature.layer!r} is not one of {MAP_LAYERS}")
        feature.validate("write_map_gpkg")
        _fid(feature.feature_id, f"{where}: feature_id")
        for name in _LINK_FIELDS:
            _fid(getattr(feature, name), f"{where}: {name}")
        for name in _FIELD_NAMES[3:]:
            if getattr(feature, name) is not None and name not in STORED_FIELDS[feature.layer]:
                raise ScenarioError(f"{where}: field {name} is set but a {feature.layer} has no column for it")
        seen = by_layer[feature.layer].get(feature.feature_id)
        if seen is None:
            by_layer[feature.layer][feature.feature_id] = feature
        else:
            differs = _same(seen, feature)
            if differs is not None:
                raise ScenarioError(f"{where}: two copies differ in {differs}")
    return {layer: dict(sorted(items.items(), key=lambda kv: int(kv[0]))) for layer, items in by_layer.items()}


def _polygon(feature: MapFeature) -> shapely.Polygon:
    return shapely.Polygon(feature.coords_world_m)


def _bool_int(value: Any) -> int | None:
    return None if value is None else int(bool(value))


def _srs_for_epsg(epsg: int) -> SrsSpec:
    if 32601 <= epsg <= 32660:
        return SrsSpec.utm_wgs84(epsg - 32600, north=True)
    if 32701 <= epsg <= 32760:
        return SrsSpec.utm_wgs84(epsg - 32700, north=False)
    raise ValueError(f"utm_epsg must be a WGS 84 / UTM code (32601-32660 or 32701-32760), got {epsg}")



def write_map_gpkg(path: str | os.PathLike[str], features: Iterable[MapFeature], utm_epsg: int = 32611,
                   storage: MapStorage = "utm") -> None:
    """Write `features` as a nuPlan `map.gpkg` at `path` (atomically; the layers are in docs/nuplan.md).

    `storage` (one of MAP_STORAGE_CRS) is the CRS the feature layers are stored in; meta's projectedCoordSystem is
    EPSG:`utm_epsg` either way, and features come in and are read back in that UTM zone.

    The same feature may come many times (once per scenario): identical copies are merged, copies that differ are
    a ScenarioError naming the feature and field. Ids that are not canonical integer text, links that name no
    feature of the right layer (baseline paths), and fields a layer cannot store are ScenarioErrors too.
    """
    srs = _srs_for_epsg(utm_epsg)
    if storage not in MAP_STORAGE_CRS:
        raise ValueError(f"storage must be one of {MAP_STORAGE_CRS}, got {storage!r}")
    by_layer = _dedupe(features)
    lanes = list(by_layer["LANE"].values())
    conns = list(by_layer["LANE_CONNECTOR"].values())
    paths = list(by_layer["BASELINE_PATH"].values())
    stops = list(by_layer["STOP_LINE"].values())
    lane_ids, conn_ids = set(by_layer["LANE"]), set(by_layer["LANE_CONNECTOR"])

    def ids(items: Sequence[MapFeature]) -> list[int]:
        return [int(f.feature_id) for f in items]

    def link(items: Sequence[MapFeature], name: str) -> list[int | None]:
        return [_fid(getattr(f, name), f"map feature {f.layer}/{f.feature_id}: {name}") for f in items]

    path_of: dict[tuple[str, str], MapFeature] = {}
    for bp in paths:
        for name, layer, known in (("lane_id", "LANE", lane_ids), ("lane_connector_id", "LANE_CONNECTOR", conn_ids)):
            value = getattr(bp, name)
            if value is not None and value not in known:
                raise ScenarioError(f"map feature BASELINE_PATH/{bp.feature_id}: {name} {value!r} names no {layer} "
                                    "of this map")
        owner = bp.baseline_owner()
        if owner is not None:
            path_of.setdefault(owner, bp)
    light_lines: dict[str, list[int]] = {}
    for sl in stops:
        if sl.stop_line_type == "TRAFFIC_LIGHT" and sl.lane_id is not None:
            light_lines.setdefault(sl.lane_id, []).append(int(sl.feature_id))
    # "" rather than NULL when unsignalised: GDAL reads NULL as NaN, and the devkit's bool(NaN) is True
    tl_fids = ["" if not c.has_traffic_light else ",".join(map(str, light_lines.get(c.exit_lane_id or "", [])))
               for c in conns]
    conn_lines = [shapely.LineString(path_of[("LANE_CONNECTOR", c.feature_id)].coords_world_m)
                  if ("LANE_CONNECTOR", c.feature_id) in path_of else _polygon(c).exterior for c in conns]
    conn_lines = [shapely.LineString(g.coords) for g in conn_lines]
    roadblocks = roadblock_polygons(lanes)
    roadblock_conns = roadblock_connectors(lanes, conns)
    # one left and one right boundary per lane, then per connector (nuPlan shares them between neighbours)
    sides = [lane_boundaries(f.coords_world_m, path_of[(f.layer, f.feature_id)].coords_world_m
                             if (f.layer, f.feature_id) in path_of else None) for f in lanes + conns]
    boundary_lines = [shapely.LineString(xy) for pair in sides for xy in pair]
    left_fids, right_fids = list(range(1, 2 * len(sides), 2)), list(range(2, 2 * len(sides) + 1, 2))
    intersections = list(by_layer["INTERSECTION"].values())
    crosswalks = list(by_layer["CROSSWALK"].values())
    layers = [
        LayerSpec("lanes_polygons", "POLYGON",
                  {"lane_fid": "INTEGER", "lane_group_fid": "INTEGER", "lane_index": "INTEGER",
                   "speed_limit_mps": "REAL", "left_boundary_fid": "INTEGER", "right_boundary_fid": "INTEGER"},
                  ids(lanes),
                  {"lane_fid": ids(lanes), "lane_group_fid": link(lanes, "roadblock_id"),
                   "lane_index": [f.lane_index for f in lanes], "speed_limit_mps": [f.speed_limit_mps for f in lanes],
                   "left_boundary_fid": left_fids[:len(lanes)], "right_boundary_fid": right_fids[:len(lanes)]},
                  [_polygon(f) for f in lanes]),
        LayerSpec("lane_connectors", "LINESTRING",
                  {"entry_lane_fid": "INTEGER", "exit_lane_fid": "INTEGER", "lane_group_connector_fid": "INTEGER",
                   "intersection_fid": "INTEGER", "speed_limit_mps": "REAL", "traffic_light_stop_line_fids": "TEXT",
                   "tiwm_turn_type": "TEXT", "tiwm_has_traffic_light": "INTEGER"},
                  ids(conns),
                  {"entry_lane_fid": link(conns, "entry_lane_id"), "exit_lane_fid": link(conns, "exit_lane_id"),
                   "lane_group_connector_fid": link(conns, "roadblock_id"),
                   "intersection_fid": link(conns, "intersection_id"),
                   "speed_limit_mps": [f.speed_limit_mps for f in conns], "traffic_light_stop_line_fids": tl_fids,
                   "tiwm_turn_type": [f.turn_type for f in conns],
                   "tiwm_has_traffic_light": [_bool_int(f.has_traffic_light) for f in conns]},
                  conn_lines),
        LayerSpec(GEN_CONNECTOR_POLYGONS, "POLYGON",
                  {"lane_connector_fid": "INTEGER", "left_boundary_fid": "INTEGER", "right_boundary_fid": "INTEGER"},
                  ids(conns),
                  {"lane_connector_fid": ids(conns), "left_boundary_fid": left_fids[len(lanes):],
                   "right_boundary_fid": right_fids[len(lanes):]},
                  [_polygon(f) for f in conns]),
        LayerSpec(BOUNDARIES, "LINESTRING", {}, list(range(1, len(boundary_lines) + 1)), {}, boundary_lines),
        LayerSpec("baseline_paths", "LINESTRING", {"lane_fid": "INTEGER", "lane_connector_fid": "INTEGER"},
                  ids(paths),
                  {"lane_fid": link(paths, "lane_id"), "lane_connector_fid": link(paths, "lane_connector_id")},
                  [shapely.LineString(f.coords_world_m) for f in paths]),
        LayerSpec("intersections", "POLYGON", {"tiwm_intersection_type": "TEXT", "tiwm_has_traffic_light": "INTEGER"},
                  ids(intersections),
                  {"tiwm_intersection_type": [f.intersection_type for f in intersections],
                   "tiwm_has_traffic_light": [_bool_int(f.has_traffic_light) for f in intersections]},
                  [_polygon(f) for f in intersections]),
        LayerSpec("stop_polygons", "POLYGON", {"stop_polygon_type_fid": "INTEGER", "tiwm_lane_fid": "INTEGER"},
                  ids(stops),
                  {"stop_polygon_type_fid": [None if f.stop_line_type is None
                                             else STOP_LINE_TYPES.index(f.stop_line_type) for f in stops],
                   "tiwm_lane_fid": link(stops, "lane_id")},
                  [_polygon(f) for f in stops]),
        LayerSpec("crosswalks", "POLYGON", {}, ids(crosswalks), {}, [_polygon(f) for f in crosswalks]),
        LayerSpec(LANE_GROUPS, "POLYGON", {}, list(roadblocks), {}, list(roadblocks.values())),
        LayerSpec(LANE_GROUP_CONNECTORS, "POLYGON",
                  {"from_lane_group_fid": "INTEGER", "to_lane_group_fid": "INTEGER", "intersection_fid": "INTEGER"},
                  list(roadblock_conns),
                  {"from_lane_group_fid": [c.from_roadblock for c in roadblock_conns.values()],
                   "to_lane_group_fid": [c.to_roadblock for c in roadblock_conns.values()],
                   "intersection_fid": [c.intersection for c in roadblock_conns.values()]},
                  [c.polygon for c in roadblock_conns.values()]),
        # the devkit's drivable area is road_segments + intersections + generic_drivable_areas + carpark_areas
        LayerSpec("road_segments", "POLYGON", {}, list(roadblocks), {}, list(roadblocks.values())),
        *(LayerSpec(name, "POLYGON", {}, [], {}, []) for name in EMPTY_LAYERS),
        LayerSpec(META_LAYER, None, {"key": "TEXT", "value": "TEXT"}, [1, 2],
                  {"key": ["projectedCoordSystem", "tiwm_map_format"],
                   "value": [f"EPSG:{utm_epsg}", MAP_FORMAT_VERSION]}),
    ]
    if storage == "lonlat":
        import pyproj

        to_lonlat = pyproj.Transformer.from_crs(utm_epsg, 4326, always_xy=True)  # one for every layer
        layers = [layer if layer.geometries is None
                  else dataclasses.replace(layer, geometries=project_geometries(layer.geometries, to_lonlat))
                  for layer in layers]
        srs = WGS84_GEODETIC_SRS
    write_geopackage(path, layers, srs)


"""nuPlan `map.gpkg` files <-> `MapFeature` records: write a city's map, read the features near a scenario.

A nuPlan map is a GeoPackage (`<location>/<version>/map.gpkg`, docs/nuplan.md) read by the devkit
through GDAL: one feature layer per `SemanticMapLayer`, an attributes table `meta` whose `projectedCoordSystem`
row names the city's UTM CRS. `write_map_gpkg` writes our features with nuPlan's layer and column names (through
`tiwm_data.nuplan.gpkg`, so GDAL reads it back); `MapIndex` holds a map's layers in memory (as nuPlan's
lru-cached `load_vector_layer` does) and returns the features near an ego path, by the rule the synthetic
generator uses, so that a synthetic scenario exported and read back has exactly its own map features.

Layers and columns. nuPlan columns are the devkit's names; columns starting `tiwm_` are ours: the devkit ignores
columns it does not know, and they carry the `MapFeature` fields that nuPlan's maps have no column for (so every
field survives a round trip exactly). fids are `int(feature_id)`; ids must be canonical integer text ("17", not
"017" or "+17"), and so must every link, because they come back as `str(int)`.

| MapFeature layer: field            | GPKG layer . column                                   | note |
|------------------------------------|-------------------------------------------------------|------|
| LANE: feature_id                   | lanes_polygons . fid, lane_fid (= fid)                |      |
| LANE: coords_world_m               | lanes_polygons . geom (POLYGON)                       |      |
| LANE: roadblock_id                 | lanes_polygons . lane_group_fid                       |      |
| LANE: lane_index                   | lanes_polygons . lane_index                           |      |
| LANE: speed_limit_mps              | lanes_polygons . speed_limit_mps                      | NULL = None |
| LANE_CONNECTOR: feature_id         | lane_connectors . fid                                 |      |
| LANE_CONNECTOR: coords_world_m     | gen_lane_connectors_scaled_width_polygons . geom      | (a)  |
| (derived)                          | lane_connectors . geom (LINESTRING)                   | (b)  |
| LANE_CONNECTOR: exit_lane_id       | lane_connectors . exit_lane_fid (upstream lane)       | (j)  |
| LANE_CONNECTOR: entry_lane_id      | lane_connectors . entry_lane_fid (downstream lane)    | (j)  |
| LANE_CONNECTOR: roadblock_id       | lane_connectors . lane_group_connector_fid            |      |
| LANE_CONNECTOR: intersection_id    | lane_connectors . intersection_fid                    |      |
| LANE_CONNECTOR: speed_limit_mps    | lane_connectors . speed_limit_mps                     |      |
| LANE_CONNECTOR: has_traffic_light  | lane_connectors . tiwm_has_traffic_light (0/1/NULL)   | (c)  |
| (derived)                          | lane_connectors . traffic_light_stop_line_fids (TEXT) | (c)  |
| LANE_CONNECTOR: turn_type          | lane_connectors . tiwm_turn_type (TEXT)               | (d)  |
| BASELINE_PATH: feature_id, coords  | baseline_paths . fid, geom (LINESTRING)               |      |
| BASELINE_PATH: lane_id             | baseline_paths . lane_fid                             | (e)  |
| BASELINE_PATH: lane_connector_id   | baseline_paths . lane_connector_fid                   | (e)  |
| INTERSECTION: feature_id, coords   | intersections . fid, geom (POLYGON)                   |      |
| INTERSECTION: intersection_type    | intersections . tiwm_intersection_type (TEXT)         | (f)  |
| INTERSECTION: has_traffic_light    | intersections . tiwm_has_traffic_light (0/1/NULL)     |      |
| STOP_LINE: feature_id, coords      | stop_polygons . fid, geom (POLYGON)                   |      |
| STOP_LINE: stop_line_type          | stop_polygons . stop_polygon_type_fid                 | (g)  |
| STOP_LINE: lane_id                 | stop_polygons . tiwm_lane_fid                         |      |
| CROSSWALK: feature_id, coords      | crosswalks . fid, geom (POLYGON)                      |      |
| (derived)                          | lane_groups_polygons . fid, geom (POLYGON)            | (h)  |
| (derived)                          | road_segments . fid, geom (POLYGON): the same         | (h)  |
| (derived)                          | lane_group_connectors . fid, from_lane_group_fid,     | (k)  |
|                                    |   to_lane_group_fid, intersection_fid, geom (POLYGON) |      |
| (derived)                          | boundaries . fid, geom (LINESTRING); left_boundary_fid| (l)  |
|                                    |   / right_boundary_fid on lanes_polygons and (a)      |      |
| (none)                             | walkways, carpark_areas, generic_drivable_areas: empty|      |
| (map)                              | meta . key, value                                     | (i)  |

(a) POLYGON; its lane_connector_fid (and its fid) is the connector's fid; the reader joins on lane_connector_fid.
(b) The connector's baseline path when the map has one, else its polygon's exterior ring (closed). The devkit uses
    this geometry only for proximity tests; the reader uses the polygon (a), as the synthetic generator does.
(c) tiwm_has_traffic_light is the field. traffic_light_stop_line_fids is what the devkit's `has_traffic_lights()`
    reads (truthy = signalised): the fids of the TRAFFIC_LIGHT stop lines whose lane is the connector's upstream
    lane (exit_lane_id),
    "a,b"; "" when not signalised (not NULL: GDAL reads NULL as NaN, and bool(NaN) is True); also "" when signalised
    but the map holds no such stop line (then only tiwm_has_traffic_light says so).
(d) A TURN_TYPES name. Real maps carry a `turn_type_fid` the devkit does not read; its numbering is not documented,
    so we do not write it.
(e) The link to the baseline's lane or connector, as the devkit joins them (`NuPlanLane.baseline_path`: the row
    whose lane_fid is the lane's fid); the other column is NULL. A link naming no feature of the map is an error.
(f) The devkit hard-codes IntersectionType.DEFAULT ("GPKG does not support intersection types yet").
(g) nuPlan's StopLineType numbers: PED_CROSSING 0, STOP_SIGN 1, TRAFFIC_LIGHT 2, TURN_STOP 3, YIELD 4, UNKNOWN 5.
(h) One row per LANE roadblock_id (fid = that id): the union of its lanes; if the lanes do not touch, the union
    closed by 1 cm, and if still in pieces its convex hull. Read back as `MapIndex.roadblock_polygons`. Written
    as road_segments too, so that the devkit's drivable area (road_segments + intersections + generic drivable
    areas + car parks) covers the roads.
(i) projectedCoordSystem = "EPSG:<utm_epsg>"; the layers are stored in that WGS 84 / UTM zone too, or with
    storage="lonlat" in EPSG:4326 longitude/latitude, as the released nuPlan maps are said to be (then every
    reader, ours included, reprojects them); tiwm_map_format = "2".
(j) As the devkit's lane graph reads them (`NuPlanLaneConnector.incoming_edges` is the exit_lane_fid lane,
    `outgoing_edges` the entry_lane_fid lane): a connector exits its upstream lane and enters its downstream one.
(k) One row per LANE_CONNECTOR roadblock_id: the union of its connectors (as (h)), from the roadblock of their
    upstream lanes to that of their downstream lanes; NULL where the map lacks those lanes (a partial map: the
    devkit then reads the column as floats). `tiwm_data.nuplan.lane_graph`.
(l) Two per lane and per connector, not shared between neighbours as nuPlan's are: the polygon's ring cut where
    the baseline path starts and ends, each side in the driving direction (`lane_graph.lane_boundaries`).

A field a layer does not store (e.g. a LANE with a turn_type) is refused on write rather than dropped; the derived
layers are written for the devkit and not read back. Polygons are written with their exterior ring as given and come
back without the repeated closing vertex; holes in a read polygon are dropped (MapFeature keeps the exterior only).

Reading a real nuPlan map: every layer is reprojected from the CRS the GeoPackage records for it
(gpkg_geometry_columns.srs_id, resolved through gpkg_spatial_ref_sys as GDAL does) to meta's projectedCoordSystem,
as the devkit's `load_vector_layer` does with `to_crs`; a layer whose CRS cannot be resolved is a SourceError
naming the file and layer, and a layer already in the map's CRS (ours) is not touched. The `tiwm_` columns are
optional. Without them turn_type, intersection_type and a stop
line's lane_id are None, and a connector's has_traffic_light is `bool(traffic_light_stop_line_fids)`, as in the
devkit. The nuPlan columns in `REQUIRED_COLUMNS` are required: a missing layer or column is a SourceError naming
the file, layer and column.

Selection rule (`MapIndex.features_near`, the synthetic generator's `_scenario`): the box of the ego path's
vertices grown by `margin_m` on each side, axis-aligned in a frame rotated by `frame_rotation_rad` from the world
frame (0 for nuPlan; a synthetic city's placement rotation reproduces its generator's box exactly, because the
generator draws the box in the city's local frame); a feature is near when its geometry (polygon, or the baseline
polyline; a connector by its polygon) intersects the box; then a near lane or connector brings its baseline path
and a near baseline path its lane or connector (`scenario.with_linked_lanes`, by the lane_fid / lane_connector_fid
links).
Features come back sorted by (layer, feature_id), the order of `Scenario.map_features`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from tiwm_data.constants import INTERSECTION_TYPES, MAP_LAYERS, MAP_MARGIN_M, STOP_LINE_TYPES, TURN_TYPES
from tiwm_data.errors import ScenarioError, SourceError, one_line
from tiwm_data.nuplan.gpkg import WGS84_GEODETIC_SRS, GeoPackage, GpkgLayer, LayerSpec, SrsSpec, write_geopackage
from tiwm_data.nuplan.lane_graph import lane_boundaries, roadblock_connectors, roadblock_polygons
from tiwm_data.scenario import MapFeature, with_linked_lanes

#: GPKG layer of each MapFeature layer (the LANE_CONNECTOR polygon lives in GEN_CONNECTOR_POLYGONS).
GPKG_LAYERS: Final[dict[str, str]] = {
    "LANE": "lanes_polygons",
    "LANE_CONNECTOR": "lane_connectors",
    "INTERSECTION": "intersections",
    "STOP_LINE": "stop_polygons",
    "CROSSWALK": "crosswalks",
    "BASELINE_PATH": "baseline_paths",
}
GEN_CONNECTOR_POLYGONS: Final[str] = "gen_lane_connectors_scaled_width_polygons"
LANE_GROUPS: Final[str] = "lane_groups_polygons"
LANE_GROUP_CONNECTORS: Final[str] = "lane_group_connectors"
BOUNDARIES: Final[str] = "boundaries"
#: Layers the devkit's map loader opens that our features have nothing for: written empty.
EMPTY_LAYERS: Final[tuple[str, ...]] = ("walkways", "carpark_areas", "generic_drivable_areas")
META_LAYER: Final[str] = "meta"
MAP_FORMAT_VERSION: Final[str] = "2"

#: nuPlan columns the reader needs, per GPKG layer.
REQUIRED_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "lanes_polygons": ("lane_group_fid", "lane_index", "speed_limit_mps"),
    "lane_connectors": ("entry_lane_fid", "exit_lane_fid", "lane_group_connector_fid", "intersection_fid",
                        "speed_limit_mps", "traffic_light_stop_line_fids"),
    GEN_CONNECTOR_POLYGONS: ("lane_connector_fid",),
    "baseline_paths": ("lane_fid", "lane_connector_fid"),
    "intersections": (),
    "stop_polygons": ("stop_polygon_type_fid",),
    "crosswalks": (),
}
#: Our optional columns, per GPKG layer.
TIWM_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "lane_connectors": ("tiwm_turn_type", "tiwm_has_traffic_light"),
    "intersections": ("tiwm_intersection_type", "tiwm_has_traffic_light"),
    "stop_polygons": ("tiwm_lane_fid",),
}
#: The MapFeature fields (besides feature_id, layer, coords_world_m) each layer stores.
STORED_FIELDS: Final[dict[str, frozenset[str]]] = {
    "LANE": frozenset({"roadblock_id", "lane_index", "speed_limit_mps"}),
    "LANE_CONNECTOR": frozenset({"roadblock_id", "entry_lane_id", "exit_lane_id", "intersection_id", "turn_type",
                                 "speed_limit_mps", "has_traffic_light"}),
    "INTERSECTION": frozenset({"intersection_type", "has_traffic_light"}),
    "STOP_LINE": frozenset({"lane_id", "stop_line_type"}),
    "CROSSWALK": frozenset(),
    "BASELINE_PATH": frozenset({"lane_id", "lane_connector_id"}),
}
_POLYGON_GPKG_LAYERS: Final[frozenset[str]] = frozenset(
    {"lanes_polygons", GEN_CONNECTOR_POLYGONS, "intersections", "stop_polygons", "crosswalks"}
)
_FIELD_NAMES: Final[tuple[str, ...]] = tuple(f.name for f in fields(MapFeature))
_LINK_FIELDS: Final[tuple[str, ...]] = ("lane_id", "lane_connector_id", "roadblock_id", "entry_lane_id", "exit_lane_id",
                                        "intersection_id")
_EPSG_RE: Final[re.Pattern[str]] = re.compile(r"\s*epsg:(\d+)\s*", re.IGNORECASE)
_PROJ_UTM_RE: Final[re.Pattern[str]] = re.compile(r"\+proj=utm\b.*?\+zone=(\d+)", re.IGNORECASE)


# ------------------------------------------------------------------------------------------------ writing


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


#: The coordinate systems `write_map_gpkg` can store layers in: the map's own UTM zone, or longitude / latitude
#: (EPSG:4326, how the released nuPlan maps are said to be stored; readers reproject to the UTM zone).
MAP_STORAGE_CRS: Final[tuple[str, ...]] = ("utm", "lonlat")


def write_map_gpkg(path: str | os.PathLike[str], features: Iterable[MapFeature], utm_epsg: int = 32611,
                   storage: str = "utm") -> None:
    """Write `features` as a nuPlan `map.gpkg` at `path` (atomically; see the module docstring for the layers).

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
                  else dataclasses.replace(layer, geometries=_projected(layer.geometries, to_lonlat))
                  for layer in layers]
        srs = WGS84_GEODETIC_SRS
    write_geopackage(path, layers, srs)


def _projected(geometries: Sequence[BaseGeometry | None], transformer: Any) -> list[BaseGeometry | None]:
    """Every geometry's vertices through a pyproj `transformer` (always_xy); NULL geometries stay NULL.
    Raises pyproj's ProjError for a vertex it cannot project."""

    def project(xy: np.ndarray) -> np.ndarray:
        return np.column_stack(transformer.transform(xy[:, 0], xy[:, 1], errcheck=True))

    return [None if g is None else shapely.transform(g, project) for g in geometries]


# ------------------------------------------------------------------------------------------------ reading


def parse_projected_crs(value: str) -> int:
    """EPSG code of a `projectedCoordSystem` value: "EPSG:32611" (any case) or a PROJ string "+proj=utm +zone=11"
    (with "+south" for the southern hemisphere). ValueError for anything else."""
    match = _EPSG_RE.fullmatch(value)
    if match:
        return int(match.group(1))
    match = _PROJ_UTM_RE.search(value)
    if match and re.search(r"\+(datum|ellps)=WGS84\b", value, re.IGNORECASE):
        return (32700 if re.search(r"\+south\b", value) else 32600) + int(match.group(1))
    raise ValueError(f"projectedCoordSystem {value!r} is neither 'EPSG:<code>' nor a WGS 84 '+proj=utm' string")


class _Reprojection:
    """Brings a layer from the CRS the GeoPackage records for it to the map's projectedCoordSystem, as
    nuPlan's map loader does (it reads each layer in its stored CRS and calls `to_crs` with the meta
    layer's system; the released maps are said to store WGS 84 longitude/latitude).

    A layer's CRS is resolved as GDAL resolves it: `gpkg_geometry_columns.srs_id` names a row of
    `gpkg_spatial_ref_sys`, read as its EPSG code when the organisation is EPSG and the code equals the
    srs_id, else from its WKT definition. A layer already in the map's CRS is left bit for bit.
    """

    def __init__(self, gpkg: GeoPackage, epsg: int) -> None:
        import pyproj  # only nuPlan maps need it; pyproj loads PROJ's database on import

        self._pyproj = pyproj
        self._gpkg = gpkg
        self._target = pyproj.CRS.from_epsg(epsg)
        self._transformers: dict[int, Any] = {}

    def _source_crs(self, layer: GpkgLayer) -> Any:
        where = f"{self._gpkg.path}: layer {layer.name!r}"
        srs_id = layer.srs_id
        if srs_id is None or srs_id in (0, -1):
            raise SourceError(f"{where}: srs_id {srs_id} is an undefined coordinate system "
                              "(gpkg_geometry_columns); cannot place it on the map")
        try:
            srs = self._gpkg.srs(srs_id)
        except SourceError as exc:
            raise SourceError(f"{exc} (the CRS of layer {layer.name!r})") from None
        try:
            if srs.organization.upper() == "EPSG" and srs.organization_coordsys_id == srs_id:
                return self._pyproj.CRS.from_epsg(srs_id)
            if srs.definition.strip().lower() == "undefined":
                raise ValueError("its definition is 'undefined'")
            return self._pyproj.CRS.from_wkt(srs.definition)
        except (self._pyproj.exceptions.CRSError, ValueError) as exc:
            raise SourceError(f"{where}: gpkg_spatial_ref_sys row {srs_id} ({srs.srs_name!r}) is not a usable "
                              f"CRS ({one_line(exc)})") from None

    def __call__(self, layer: GpkgLayer) -> GpkgLayer:
        if layer.srs_id not in self._transformers:
            source = self._source_crs(layer)
            self._transformers[layer.srs_id] = None if source == self._target else \
                self._pyproj.Transformer.from_crs(source, self._target, always_xy=True)
        transformer = self._transformers[layer.srs_id]
        if transformer is None or layer.geometries is None:
            return layer
        try:
            geometries = _projected(layer.geometries, transformer)
        except self._pyproj.exceptions.ProjError as exc:
            raise SourceError(f"{self._gpkg.path}: layer {layer.name!r}: coordinates cannot be projected to "
                              f"EPSG:{self._target.to_epsg()} ({one_line(exc)})") from None
        return dataclasses.replace(layer, geometries=geometries)


def _text_id(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, float):
        if math.isnan(value):
            return None
        if not value.is_integer():
            raise ValueError(f"{value!r} is not an integer id")
    return str(int(value))


@dataclass(frozen=True, eq=False)
class MapIndex:
    """A nuPlan map.gpkg in memory: every feature as a MapFeature, with an STRtree over their geometries.

    Attributes:
        path: the file.
        epsg: EPSG code of `meta.projectedCoordSystem` (the layers' coordinates are in that CRS).
        features: every feature, sorted by (layer, feature_id).
        roadblock_polygons: `lane_groups_polygons` by fid (a LANE's roadblock_id): nuPlan's roadblocks,
            which the scenario model has no layer for.
    """

    path: Path
    epsg: int
    features: tuple[MapFeature, ...]
    _geometries: tuple[BaseGeometry, ...]
    _tree: shapely.STRtree
    roadblock_polygons: dict[str, BaseGeometry] = field(default_factory=dict)

    @classmethod
    def open(cls, path: str | os.PathLike[str], expected_epsg: int | None = None) -> MapIndex:
        """Read the map at `path` once; SourceError naming the file (and layer, column, fid) if it is not one."""
        path = Path(path)
        with GeoPackage.open(path) as gpkg:
            try:
                meta = gpkg.read_meta(META_LAYER)
            except SourceError as exc:
                raise SourceError(f"{exc} (nuPlan maps name their CRS in the 'meta' layer)") from None
            if "projectedCoordSystem" not in meta:
                raise SourceError(f"{path}: layer 'meta' has no 'projectedCoordSystem' row")
            try:
                epsg = parse_projected_crs(meta["projectedCoordSystem"])
            except ValueError as exc:
                raise SourceError(f"{path}: layer 'meta': {exc}") from None
            if expected_epsg is not None and epsg != expected_epsg:
                raise SourceError(f"{path}: layer 'meta': projectedCoordSystem is EPSG:{epsg}, "
                                  f"expected EPSG:{expected_epsg}")
            written_as = meta.get("tiwm_map_format", MAP_FORMAT_VERSION)  # absent in nuPlan's own maps
            if written_as != MAP_FORMAT_VERSION:
                raise SourceError(f"{path}: layer 'meta': tiwm_map_format {written_as!r} is not {MAP_FORMAT_VERSION!r} "
                                  "(format 1 stored lane connectors reversed); export the map again")
            available = {info.name for info in gpkg.layers()}
            to_map_crs = _Reprojection(gpkg, epsg)
            layers: dict[str, GpkgLayer] = {}
            for name, required in REQUIRED_COLUMNS.items():
                if name not in available:
                    raise SourceError(f"{path}: no layer {name!r} (a nuPlan map needs {', '.join(REQUIRED_COLUMNS)})")
                layer = gpkg.read_layer(name)
                for column in required:
                    if column not in layer.columns:
                        raise SourceError(f"{path}: layer {name!r} has no column {column!r} "
                                          f"(columns: {', '.join(layer.columns) or '(none)'})")
                if layer.geometries is None:
                    raise SourceError(f"{path}: layer {name!r} is an attributes table, expected a feature layer")
                layers[name] = to_map_crs(layer)
            if LANE_GROUPS not in available:
                raise SourceError(f"{path}: no layer {LANE_GROUPS!r} (nuPlan's roadblock polygons)")
            roadblocks = gpkg.read_layer(LANE_GROUPS)
            if roadblocks.geometries is None:
                raise SourceError(f"{path}: layer {LANE_GROUPS!r} is an attributes table, expected a feature layer")
            roadblocks = to_map_crs(roadblocks)
        built = _Builder(path, layers).build()
        built.sort(key=lambda item: (item[1].layer, item[1].feature_id))
        geometries = tuple(g for g, _ in built)
        tree = shapely.STRtree(np.array(geometries, dtype=object))
        return cls(path, epsg, tuple(f for _, f in built), geometries, tree,
                   {str(int(fid)): geometry for fid, geometry in zip(roadblocks.fids, roadblocks.geometries)})

    @functools.cached_property
    def bounds_world_m(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of every feature, in the map's CRS (NaN for a map without any)."""
        return tuple(float(v) for v in shapely.total_bounds(np.array(self._geometries, dtype=object)))

    def features_near(self, x_world_m: np.ndarray, y_world_m: np.ndarray, margin_m: float = MAP_MARGIN_M,
                      frame_rotation_rad: float = 0.0) -> tuple[MapFeature, ...]:
        """The features near an ego path by the synthetic generator's rule (module docstring), sorted by
        (layer, feature_id). `frame_rotation_rad`: the box is axis-aligned in the frame whose x axis points at this
        angle in the world frame (0: the world frame)."""
        x = np.asarray(x_world_m, dtype=np.float64).ravel()
        y = np.asarray(y_world_m, dtype=np.float64).ravel()
        if x.shape != y.shape or x.size == 0 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("x_world_m and y_world_m must be equal-length, non-empty and finite")
        box = _query_box(x, y, float(margin_m), float(frame_rotation_rad))
        hits = self._tree.query(box, predicate="intersects")
        near = {(self.features[i].layer, self.features[i].feature_id) for i in hits.tolist()}
        return tuple(with_linked_lanes(self.features, near))


def _query_box(x: np.ndarray, y: np.ndarray, margin_m: float, theta: float) -> BaseGeometry:
    if theta == 0.0:
        return shapely.box(x.min() - margin_m, y.min() - margin_m, x.max() + margin_m, y.max() + margin_m)
    c, s = np.cos(theta), np.sin(theta)
    x0, y0 = float(x[0]), float(y[0])  # rotate about a nearby point: small numbers keep the precision
    u = c * (x - x0) + s * (y - y0)
    v = -s * (x - x0) + c * (y - y0)
    corners_u = np.array([u.min() - margin_m, u.max() + margin_m, u.max() + margin_m, u.min() - margin_m])
    corners_v = np.array([v.min() - margin_m, v.min() - margin_m, v.max() + margin_m, v.max() + margin_m])
    return shapely.Polygon(np.column_stack([x0 + c * corners_u - s * corners_v, y0 + s * corners_u + c * corners_v]))


class _Builder:
    """GPKG layers -> (proximity geometry, MapFeature) pairs."""

    def __init__(self, path: Path, layers: dict[str, GpkgLayer]) -> None:
        self.path = path
        self.layers = layers

    def column(self, layer: str, name: str, convert: Any) -> list[Any]:
        table = self.layers[layer]
        if name not in table.columns:
            return [None] * len(table)
        out = []
        for fid, value in zip(table.fids.tolist(), list(table.columns[name])):
            if isinstance(value, np.generic):
                value = value.item()
            try:
                out.append(None if value is None else convert(value))
            except (TypeError, ValueError) as exc:
                raise SourceError(
                    f"{self.path}: layer {layer!r} fid {fid} column {name!r}: {value!r} ({exc})") from None
        return out

    def geometry(self, layer: str, i: int, fid: int) -> BaseGeometry:
        geometry = self.layers[layer].geometries[i]  # type: ignore[index]
        expected = "Polygon" if layer in _POLYGON_GPKG_LAYERS else "LineString"
        if geometry is None or geometry.is_empty:
            raise SourceError(f"{self.path}: layer {layer!r} fid {fid}: empty or NULL geometry")
        if geometry.geom_type != expected:
            raise SourceError(f"{self.path}: layer {layer!r} fid {fid}: a {geometry.geom_type}, expected a {expected}")
        if geometry.has_z:
            geometry = shapely.force_2d(geometry)
        return geometry

    def coords(self, geometry: BaseGeometry) -> np.ndarray:
        if geometry.geom_type == "Polygon":
            ring = shapely.get_coordinates(geometry.exterior)
            return np.ascontiguousarray(ring[:-1] if len(ring) > 1 and np.array_equal(ring[0], ring[-1]) else ring)
        return np.ascontiguousarray(shapely.get_coordinates(geometry))

    def rows(self, layer: str) -> list[tuple[int, int, BaseGeometry]]:
        return [(i, fid, self.geometry(layer, i, fid)) for i, fid in enumerate(self.layers[layer].fids.tolist())]

    def choice(self, layer: str, name: str, allowed: tuple[str, ...]) -> Any:
        def convert(value: Any) -> str:
            if value not in allowed:
                raise ValueError(f"not one of {allowed}")
            return str(value)
        return self.column(layer, name, convert)

    def build(self) -> list[tuple[BaseGeometry, MapFeature]]:
        out: list[tuple[BaseGeometry, MapFeature]] = []
        L = "lanes_polygons"
        group, index, speed = (self.column(L, "lane_group_fid", _text_id), self.column(L, "lane_index", int),
                               self.column(L, "speed_limit_mps", float))
        for i, fid, geom in self.rows(L):
            out.append((geom, MapFeature(str(fid), "LANE", self.coords(geom), roadblock_id=group[i],
                                         lane_index=index[i], speed_limit_mps=speed[i])))
        C = "lane_connectors"
        polygons: dict[int, BaseGeometry] = {}
        gen_fids = self.column(GEN_CONNECTOR_POLYGONS, "lane_connector_fid", int)
        for i, fid, geom in self.rows(GEN_CONNECTOR_POLYGONS):
            if gen_fids[i] is None:
                raise SourceError(
                    f"{self.path}: layer {GEN_CONNECTOR_POLYGONS!r} fid {fid}: lane_connector_fid is NULL")
            polygons.setdefault(gen_fids[i], geom)
        entry, exit_ = self.column(C, "entry_lane_fid", _text_id), self.column(C, "exit_lane_fid", _text_id)
        cgroup = self.column(C, "lane_group_connector_fid", _text_id)
        inter = self.column(C, "intersection_fid", _text_id)
        cspeed = self.column(C, "speed_limit_mps", float)
        tl_lines = self.column(C, "traffic_light_stop_line_fids", str)
        turn = self.choice(C, "tiwm_turn_type", TURN_TYPES)
        has_tl = (self.column(C, "tiwm_has_traffic_light", lambda v: bool(int(v)))
                  if "tiwm_has_traffic_light" in self.layers[C].columns else [bool(t) for t in tl_lines])
        for i, fid in enumerate(self.layers[C].fids.tolist()):
            polygon = polygons.get(fid)
            if polygon is None:
                raise SourceError(f"{self.path}: layer {C!r} fid {fid}: no {GEN_CONNECTOR_POLYGONS!r} row with "
                                  f"lane_connector_fid {fid}")
            out.append((polygon, MapFeature(str(fid), "LANE_CONNECTOR", self.coords(polygon), roadblock_id=cgroup[i],
                                            entry_lane_id=entry[i], exit_lane_id=exit_[i], intersection_id=inter[i],
                                            turn_type=turn[i], speed_limit_mps=cspeed[i], has_traffic_light=has_tl[i])))
        B = "baseline_paths"
        on_lane, on_conn = self.column(B, "lane_fid", _text_id), self.column(B, "lane_connector_fid", _text_id)
        for i, fid, geom in self.rows(B):
            if on_lane[i] is not None and on_conn[i] is not None:
                raise SourceError(f"{self.path}: layer {B!r} fid {fid}: both lane_fid and lane_connector_fid are set")
            out.append((geom, MapFeature(str(fid), "BASELINE_PATH", self.coords(geom), lane_id=on_lane[i],
                                         lane_connector_id=on_conn[i])))
        X = "intersections"
        kind = self.choice(X, "tiwm_intersection_type", INTERSECTION_TYPES)
        x_tl = self.column(X, "tiwm_has_traffic_light", lambda v: bool(int(v)))
        for i, fid, geom in self.rows(X):
            out.append((geom, MapFeature(str(fid), "INTERSECTION", self.coords(geom), intersection_type=kind[i],
                                         has_traffic_light=x_tl[i])))
        S = "stop_polygons"
        stype = self.column(S, "stop_polygon_type_fid", lambda v: STOP_LINE_TYPES[_index(v, len(STOP_LINE_TYPES))])
        slane = self.column(S, "tiwm_lane_fid", _text_id)
        for i, fid, geom in self.rows(S):
            out.append((geom, MapFeature(str(fid), "STOP_LINE", self.coords(geom), lane_id=slane[i],
                                         stop_line_type=stype[i])))
        for i, fid, geom in self.rows("crosswalks"):
            out.append((geom, MapFeature(str(fid), "CROSSWALK", self.coords(geom))))
        for _, feature in out:
            try:
                feature.validate(str(self.path))
            except ScenarioError as exc:
                raise SourceError(str(exc)) from None
        return out


def _index(value: Any, size: int) -> int:
    i = int(value)
    if i != value or not 0 <= i < size:
        raise ValueError(f"not an integer in 0..{size - 1}")
    return i


@functools.lru_cache(maxsize=16)
def _cached_index(path: str, mtime_ns: int, size: int, expected_epsg: int | None) -> MapIndex:
    del mtime_ns, size  # part of the cache key only: a rewritten file is read again
    return MapIndex.open(path, expected_epsg)


def load_map_index(path: str | os.PathLike[str], expected_epsg: int | None = None) -> MapIndex:
    """`MapIndex.open`, cached per (file, mtime, size) like nuPlan's lru-cached vector layers (16 maps)."""
    resolved = Path(path).resolve()
    try:
        stat = resolved.stat()
    except OSError as exc:
        raise SourceError(f"{path}: cannot read map ({exc.strerror or exc})") from None
    return _cached_index(str(resolved), stat.st_mtime_ns, stat.st_size, expected_epsg)


def read_map_features(path: str | os.PathLike[str], x_world_m: np.ndarray, y_world_m: np.ndarray,
                      margin_m: float = MAP_MARGIN_M, frame_rotation_rad: float = 0.0,
                      expected_epsg: int | None = None) -> tuple[MapFeature, ...]:
    """The map features of the map.gpkg at `path` near an ego path (see `MapIndex.features_near`); the map is read
    once and cached. `expected_epsg`: SourceError unless the map's projectedCoordSystem is that code."""
    return load_map_index(path, expected_epsg).features_near(x_world_m, y_world_m, margin_m, frame_rotation_rad)

"""The layout of a nuPlan `map.gpkg` as tiwm writes and reads it: layer and column names, what each layer stores.

A nuPlan map is a GeoPackage (`<location>/<version>/map.gpkg`, docs/nuplan.md) read by the devkit
through GDAL: one feature layer per `SemanticMapLayer`, an attributes table `meta` whose `projectedCoordSystem`
row names the city's UTM CRS. The writer (`tiwm_data.export.map_writer.write_map_gpkg`) and the reader
(`tiwm_data.nuplan.maps.MapIndex`) both follow the table below.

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
    devkit then reads the column as floats). `tiwm_data.export.lane_graph`.
(l) Two per lane and per connector, not shared between neighbours as nuPlan's are: the polygon's ring cut where
    the baseline path starts and ends, each side in the driving direction (`export.lane_graph.lane_boundaries`).

A field a layer does not store (e.g. a LANE with a turn_type) is refused on write rather than dropped; the derived
layers are written for the devkit and not read back. Polygons are written with their exterior ring as given and come
back without the repeated closing vertex; holes in a read polygon are dropped (MapFeature keeps the exterior only).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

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
#: The coordinate systems `write_map_gpkg` can store layers in: the map's own UTM zone, or longitude / latitude
#: (EPSG:4326, how the released nuPlan maps are said to be stored; readers reproject to the UTM zone).
MAP_STORAGE_CRS: Final[tuple[str, ...]] = ("utm", "lonlat")


def project_geometries(geometries: Sequence[BaseGeometry | None], transformer: Any) -> list[BaseGeometry | None]:
    """Every geometry's vertices through a pyproj `transformer` (always_xy); NULL geometries stay NULL.
    Raises pyproj's ProjError for a vertex it cannot project."""

    def project(xy: np.ndarray) -> np.ndarray:
        return np.column_stack(transformer.transform(xy[:, 0], xy[:, 1], errcheck=True))

    return [None if g is None else shapely.transform(g, project) for g in geometries]

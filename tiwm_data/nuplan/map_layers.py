"""The layout of a nuPlan `map.gpkg` as tiwm writes and reads it: layer and column names, what each
layer stores (the full table is in docs/nuplan.md, "The map.gpkg layout")."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final, Literal, TypeAlias, get_args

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
MapStorage: TypeAlias = Literal["utm", "lonlat"]
MAP_STORAGE_CRS: Final[tuple[MapStorage, ...]] = get_args(MapStorage)


def project_geometries(geometries: Sequence[BaseGeometry | None], transformer: Any) -> list[BaseGeometry | None]:
    """Every geometry's vertices through a pyproj `transformer` (always_xy); NULL geometries stay NULL.
    Raises pyproj's ProjError for a vertex it cannot project."""

    def project(xy: np.ndarray) -> np.ndarray:
        return np.column_stack(transformer.transform(xy[:, 0], xy[:, 1], errcheck=True))

    return [None if g is None else shapely.transform(g, project) for g in geometries]

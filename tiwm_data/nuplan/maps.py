"""nuPlan `map.gpkg` files -> `MapFeature` records: read a city's map (`MapIndex.open`), return the features
near a scenario (`MapIndex.features_near`). The layers and columns it reads are in docs/nuplan.md,
"The map.gpkg layout"; the writer is `tiwm_data.export.map_writer`."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from tiwm_data.core.constants import INTERSECTION_TYPES, MAP_MARGIN_M, STOP_LINE_TYPES, TURN_TYPES
from tiwm_data.core.errors import ScenarioError, SourceError, one_line
from tiwm_data.dataset.scenario import MapFeature, with_linked_lanes
from tiwm_data.nuplan.gpkg import GeoPackage, GpkgLayer
from tiwm_data.nuplan.map_layers import (
    GEN_CONNECTOR_POLYGONS,
    LANE_GROUPS,
    MAP_FORMAT_VERSION,
    META_LAYER,
    REQUIRED_COLUMNS,
    project_geometries,
)

_POLYGON_GPKG_LAYERS: Final[frozenset[str]] = frozenset(
    {"lanes_polygons", GEN_CONNECTOR_POLYGONS, "intersections", "stop_polygons", "crosswalks"}
)
_EPSG_RE: Final[re.Pattern[str]] = re.compile(r"\s*epsg:(\d+)\s*", re.IGNORECASE)
_PROJ_UTM_RE: Final[re.Pattern[str]] = re.compile(r"\+proj=utm\b.*?\+zone=(\d+)", re.IGNORECASE)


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
        srs_id = layer.srs_id
        if srs_id is None or srs_id not in self._transformers:
            source = self._source_crs(layer)
            assert srs_id is not None  # _source_crs refuses a layer without one
            self._transformers[srs_id] = None if source == self._target else \
                self._pyproj.Transformer.from_crs(source, self._target, always_xy=True)
        transformer = self._transformers[srs_id]
        if transformer is None or layer.geometries is None:
            return layer
        try:
            geometries = project_geometries(layer.geometries, transformer)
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

    It holds a map's layers as nuPlan's lru-cached `load_vector_layer` does, and returns the features near
    an ego path by the rule the synthetic generator uses, so that a synthetic scenario exported and read
    back has exactly its own map features.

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
        """Read the map at `path` once; SourceError naming the file (and layer, column, fid) if it is not one.

        Every layer is reprojected from the CRS the GeoPackage records for it to meta's projectedCoordSystem
        (`_Reprojection`). The nuPlan columns of `REQUIRED_COLUMNS` are required; the `tiwm_` columns are
        optional: without them turn_type, intersection_type and a stop line's lane_id are None, and a
        connector's has_traffic_light is `bool(traffic_light_stop_line_fids)`, as in the devkit.
        """
        path = Path(path)
        with GeoPackage.open(path) as gpkg:
            epsg = _map_epsg(gpkg, expected_epsg)
            available = {info.name for info in gpkg.layers()}
            to_map_crs = _Reprojection(gpkg, epsg)
            layers: dict[str, GpkgLayer] = {}
            for name, required in REQUIRED_COLUMNS.items():
                if name not in available:
                    raise SourceError(f"{path}: no layer {name!r} (a nuPlan map needs {', '.join(REQUIRED_COLUMNS)})")
                layers[name] = to_map_crs(_feature_layer(gpkg, name, required))
            if LANE_GROUPS not in available:
                raise SourceError(f"{path}: no layer {LANE_GROUPS!r} (nuPlan's roadblock polygons)")
            roadblocks = to_map_crs(_feature_layer(gpkg, LANE_GROUPS, ()))
            assert roadblocks.geometries is not None  # a feature layer, checked above; reprojection keeps that
        built = _Builder(path, layers).build()
        built.sort(key=lambda item: (item[1].layer, item[1].feature_id))
        geometries = tuple(g for g, _ in built)
        tree = shapely.STRtree(np.array(geometries, dtype=object))
        return cls(path, epsg, tuple(f for _, f in built), geometries, tree,
                   {str(int(fid)): geometry
                    for fid, geometry in zip(roadblocks.fids, roadblocks.geometries, strict=True)})

    @functools.cached_property
    def bounds_world_m(self) -> tuple[float, float, float, float]:
        """(min_x, min_y, max_x, max_y) of every feature, in the map's CRS (NaN for a map without any)."""
        min_x, min_y, max_x, max_y = (float(v) for v in shapely.total_bounds(np.array(self._geometries, dtype=object)))
        return min_x, min_y, max_x, max_y

    def features_near(self, x_world_m: np.ndarray, y_world_m: np.ndarray, margin_m: float = MAP_MARGIN_M,
                      frame_rotation_rad: float = 0.0) -> tuple[MapFeature, ...]:
        """The features near an ego path by the synthetic generator's rule, sorted by (layer, feature_id), the
        order of `Scenario.map_features`.

        The rule (the synthetic generator's `_scenario`): the box of the ego path's vertices grown by
        `margin_m` on each side, axis-aligned in the frame whose x axis points at `frame_rotation_rad` in the
        world frame (0 for nuPlan; a synthetic city's placement rotation reproduces its generator's box
        exactly, because the generator draws the box in the city's local frame); a feature is near when its
        geometry (polygon, or the baseline polyline; a connector by its polygon) intersects the box; then a
        near lane or connector brings its baseline path and a near baseline path its lane or connector
        (`scenario.with_linked_lanes`, by the lane_fid / lane_connector_fid links).
        """
        x = np.asarray(x_world_m, dtype=np.float64).ravel()
        y = np.asarray(y_world_m, dtype=np.float64).ravel()
        if x.shape != y.shape or x.size == 0 or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError("x_world_m and y_world_m must be equal-length, non-empty and finite")
        box = _query_box(x, y, float(margin_m), float(frame_rotation_rad))
        hits = self._tree.query(box, predicate="intersects")
        near = {(self.features[i].layer, self.features[i].feature_id) for i in hits.tolist()}
        return tuple(with_linked_lanes(self.features, near))


def _map_epsg(gpkg: GeoPackage, expected_epsg: int | None) -> int:
    """The EPSG code of the map's projectedCoordSystem (meta), checked against `expected_epsg` and the
    map format; SourceError naming the file otherwise."""
    path = gpkg.path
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
    return epsg


def _feature_layer(gpkg: GeoPackage, name: str, required: tuple[str, ...]) -> GpkgLayer:
    """Layer `name`, which must be a feature layer with the `required` columns (SourceError naming them)."""
    layer = gpkg.read_layer(name)
    for column in required:
        if column not in layer.columns:
            raise SourceError(f"{gpkg.path}: layer {name!r} has no column {column!r} "
                              f"(columns: {', '.join(layer.columns) or '(none)'})")
    if layer.geometries is None:
        raise SourceError(f"{gpkg.path}: layer {name!r} is an attributes table, expected a feature layer")
    return layer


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
        for fid, value in zip(table.fids.tolist(), list(table.columns[name]), strict=True):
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
        out = [*self.lanes(), *self.connectors(), *self.baselines(), *self.intersections(), *self.stop_lines(),
               *self.crosswalks()]
        for _, feature in out:
            try:
                feature.validate(str(self.path))
            except ScenarioError as exc:
                raise SourceError(str(exc)) from None
        return out

    def lanes(self) -> list[tuple[BaseGeometry, MapFeature]]:
        lanes = "lanes_polygons"
        group, index, speed = (self.column(lanes, "lane_group_fid", _text_id), self.column(lanes, "lane_index", int),
                               self.column(lanes, "speed_limit_mps", float))
        return [(geom, MapFeature(str(fid), "LANE", self.coords(geom), roadblock_id=group[i], lane_index=index[i],
                                  speed_limit_mps=speed[i]))
                for i, fid, geom in self.rows(lanes)]

    def connectors(self) -> list[tuple[BaseGeometry, MapFeature]]:
        connectors = "lane_connectors"
        polygons: dict[int, BaseGeometry] = {}
        gen_fids = self.column(GEN_CONNECTOR_POLYGONS, "lane_connector_fid", int)
        for i, fid, geom in self.rows(GEN_CONNECTOR_POLYGONS):
            if gen_fids[i] is None:
                raise SourceError(
                    f"{self.path}: layer {GEN_CONNECTOR_POLYGONS!r} fid {fid}: lane_connector_fid is NULL")
            polygons.setdefault(gen_fids[i], geom)
        entry = self.column(connectors, "entry_lane_fid", _text_id)
        exit_ = self.column(connectors, "exit_lane_fid", _text_id)
        cgroup = self.column(connectors, "lane_group_connector_fid", _text_id)
        inter = self.column(connectors, "intersection_fid", _text_id)
        cspeed = self.column(connectors, "speed_limit_mps", float)
        tl_lines = self.column(connectors, "traffic_light_stop_line_fids", str)
        turn = self.choice(connectors, "tiwm_turn_type", TURN_TYPES)
        has_tl = (self.column(connectors, "tiwm_has_traffic_light", lambda v: bool(int(v)))
                  if "tiwm_has_traffic_light" in self.layers[connectors].columns else [bool(t) for t in tl_lines])
        out = []
        for i, fid in enumerate(self.layers[connectors].fids.tolist()):
            polygon = polygons.get(fid)
            if polygon is None:
                raise SourceError(f"{self.path}: layer {connectors!r} fid {fid}: no {GEN_CONNECTOR_POLYGONS!r} "
                                  f"row with lane_connector_fid {fid}")
            out.append((polygon, MapFeature(str(fid), "LANE_CONNECTOR", self.coords(polygon), roadblock_id=cgroup[i],
                                            entry_lane_id=entry[i], exit_lane_id=exit_[i], intersection_id=inter[i],
                                            turn_type=turn[i], speed_limit_mps=cspeed[i], has_traffic_light=has_tl[i])))
        return out

    def baselines(self) -> list[tuple[BaseGeometry, MapFeature]]:
        baselines = "baseline_paths"
        on_lane = self.column(baselines, "lane_fid", _text_id)
        on_conn = self.column(baselines, "lane_connector_fid", _text_id)
        out = []
        for i, fid, geom in self.rows(baselines):
            if on_lane[i] is not None and on_conn[i] is not None:
                raise SourceError(f"{self.path}: layer {baselines!r} fid {fid}: both lane_fid and "
                                  "lane_connector_fid are set")
            out.append((geom, MapFeature(str(fid), "BASELINE_PATH", self.coords(geom), lane_id=on_lane[i],
                                         lane_connector_id=on_conn[i])))
        return out

    def intersections(self) -> list[tuple[BaseGeometry, MapFeature]]:
        intersections = "intersections"
        kind = self.choice(intersections, "tiwm_intersection_type", INTERSECTION_TYPES)
        x_tl = self.column(intersections, "tiwm_has_traffic_light", lambda v: bool(int(v)))
        return [(geom, MapFeature(str(fid), "INTERSECTION", self.coords(geom), intersection_type=kind[i],
                                  has_traffic_light=x_tl[i]))
                for i, fid, geom in self.rows(intersections)]

    def stop_lines(self) -> list[tuple[BaseGeometry, MapFeature]]:
        stops = "stop_polygons"
        stype = self.column(stops, "stop_polygon_type_fid", lambda v: STOP_LINE_TYPES[_index(v, len(STOP_LINE_TYPES))])
        slane = self.column(stops, "tiwm_lane_fid", _text_id)
        return [(geom, MapFeature(str(fid), "STOP_LINE", self.coords(geom), lane_id=slane[i], stop_line_type=stype[i]))
                for i, fid, geom in self.rows(stops)]

    def crosswalks(self) -> list[tuple[BaseGeometry, MapFeature]]:
        return [(geom, MapFeature(str(fid), "CROSSWALK", self.coords(geom)))
                for _, fid, geom in self.rows("crosswalks")]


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

"""GeoPackage (OGC 1.2/1.3) vector reader and writer on sqlite3, struct, numpy and shapely; no GDAL at runtime.

nuPlan ships each city map as `<location>/<version>/map.gpkg`: feature layers (`lanes_polygons`, `baseline_paths`,
...) whose geometry column is `geom`, and an attributes table `meta` (key/value) whose `projectedCoordSystem` row
names the city's UTM CRS. nuPlan reads them through GDAL (`pyogrio`); this module reads the same files, and writes
files that GDAL reads back with the same fids, attributes, geometries and CRS.

Scope and choices:
- Geometry types: Point, LineString, Polygon, MultiPoint, MultiLineString, MultiPolygon, 2D or with Z. The reader
  keeps z (shapely 3D coordinates); the writer writes 2D only (z=0, m=0 in `gpkg_geometry_columns`) and refuses
  3D geometries rather than drop z silently. M/ZM, curves, GeometryCollection and ExtendedGeoPackageBinary blobs
  are refused with an error naming the file, layer and fid.
- Attribute columns: INTEGER, REAL and TEXT, NULL allowed. SQLite has no NaN: a NaN written to REAL reads back NULL.
- The writer makes no spatial index (the R-tree extension): GDAL reads such files and scans for spatial filters.
- Reading errors are `SourceError`s naming the file (and layer, column or fid); a malformed `LayerSpec` / `SrsSpec`
  is a programming error (`ValueError`); a destination that cannot be written is an `OutputDirError`.

GeoPackage geometry blob (spec §2.1.3): b"GP", version byte (0 = version 1), flags byte, srs_id int32, envelope
(0/32/48/48/64 bytes for indicator 0-4), then ISO WKB. Flags: bit 0 byte order of srs_id and envelope (1 = little
endian), bits 1-3 envelope indicator, bit 4 empty geometry, bit 5 extended type.
"""

from __future__ import annotations

import os
import re
import sqlite3
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import shapely
import shapely.errors
from shapely.geometry.base import BaseGeometry

from tiwm_data.errors import SourceError
from tiwm_data.nuplan.sqlite_ro import READ_ERRORS, connect_read_only
from tiwm_data.writer import atomic_sqlite_file

#: PRAGMA application_id of a GeoPackage: the ASCII bytes "GPKG".
GPKG_APPLICATION_ID: Final[int] = 0x47504B47
#: PRAGMA user_version of GeoPackage 1.3.0.
GPKG_USER_VERSION: Final[int] = 10300
#: Fixed `gpkg_contents.last_change`, so that equal inputs give byte-identical files.
LAST_CHANGE: Final[str] = "2000-01-01T00:00:00.000Z"
#: Column names the writer uses (nuPlan's maps use the same).
FID_COLUMN: Final[str] = "fid"
GEOMETRY_COLUMN: Final[str] = "geom"
#: `gpkg_geometry_columns.geometry_type_name` values this module reads and writes.
GEOMETRY_TYPE_NAMES: Final[tuple[str, ...]] = (
    "GEOMETRY", "POINT", "LINESTRING", "POLYGON", "MULTIPOINT", "MULTILINESTRING", "MULTIPOLYGON",
)
#: SQL types of attribute columns the writer accepts.
COLUMN_TYPES: Final[tuple[str, ...]] = ("INTEGER", "REAL", "TEXT")

_SQLITE_MAGIC: Final[bytes] = b"SQLite format 3\x00"
_PAGE_SIZE_BYTES: Final[int] = 4096
_LAYER_DATA_TYPES: Final[tuple[str, ...]] = ("features", "attributes", "aspatial")  # "aspatial": GDAL < 2.2
_ENVELOPE_BYTES: Final[dict[int, int]] = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}
_WKB_TYPE_NAMES: Final[dict[int, str]] = {
    0: "GEOMETRY", 1: "POINT", 2: "LINESTRING", 3: "POLYGON", 4: "MULTIPOINT", 5: "MULTILINESTRING",
    6: "MULTIPOLYGON", 7: "GEOMETRYCOLLECTION", 8: "CIRCULARSTRING", 9: "COMPOUNDCURVE", 10: "CURVEPOLYGON",
    11: "MULTICURVE", 12: "MULTISURFACE", 13: "CURVE", 14: "SURFACE", 15: "POLYHEDRALSURFACE", 16: "TIN",
    17: "TRIANGLE",
}
_SHAPELY_TYPES: Final[dict[str, str]] = {
    "POINT": "Point", "LINESTRING": "LineString", "POLYGON": "Polygon", "MULTIPOINT": "MultiPoint",
    "MULTILINESTRING": "MultiLineString", "MULTIPOLYGON": "MultiPolygon",
}
# GeoPackage data types (spec Table 1) that hold integers / doubles.
_INTEGER_DECLARED: Final[frozenset[str]] = frozenset({"INTEGER", "INT", "TINYINT", "SMALLINT", "MEDIUMINT", "BOOLEAN"})
_REAL_DECLARED: Final[frozenset[str]] = frozenset({"REAL", "FLOAT", "DOUBLE"})
_NAME_RE: Final[re.Pattern[str]] = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class SrsSpec:
    """One row of `gpkg_spatial_ref_sys`.

    Attributes:
        srs_name: human-readable name, e.g. "WGS 84 / UTM zone 11N".
        srs_id: the id layers refer to; by convention the EPSG code.
        organization: "EPSG", or "NONE" for the undefined systems.
        organization_coordsys_id: the code within `organization`. GDAL builds the CRS from the EPSG code when
            organization is "EPSG" and this equals srs_id, and from `definition` otherwise.
        definition: OGC WKT (version 1), or "undefined".
        description: free text.
    """

    srs_name: str
    srs_id: int
    organization: str
    organization_coordsys_id: int
    definition: str
    description: str = ""

    def __post_init__(self) -> None:
        if not self.srs_name or not self.organization or not self.definition:
            raise ValueError(f"SrsSpec {self.srs_id}: srs_name, organization and definition must be non-empty")

    @classmethod
    def utm_wgs84(cls, zone: int, north: bool = True) -> SrsSpec:
        """WGS 84 / UTM zone `zone` (EPSG 326zz north, 327zz south), e.g. zone 11 north = EPSG:32611 (Las Vegas)."""
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone must be in 1..60, got {zone}")
        epsg = (32600 if north else 32700) + zone
        name = f"WGS 84 / UTM zone {zone}{'N' if north else 'S'}"
        central_meridian_deg = 6 * zone - 183
        false_northing_m = 0 if north else 10_000_000
        wkt = (
            f'PROJCS["{name}",{_WGS84_GEOGCS},PROJECTION["Transverse_Mercator"],'
            f'PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",{central_meridian_deg}],'
            f'PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],'
            f'PARAMETER["false_northing",{false_northing_m}],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
            f'AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG","{epsg}"]]'
        )
        return cls(name, epsg, "EPSG", epsg, wkt, "")


_WGS84_GEOGCS: Final[str] = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],'
    'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]]'
)
#: The three rows every GeoPackage must hold (spec Requirement 11), exactly as the spec spells them.
WGS84_GEODETIC_SRS: Final[SrsSpec] = SrsSpec(
    "WGS 84 geodetic", 4326, "EPSG", 4326, _WGS84_GEOGCS,
    "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid",
)
UNDEFINED_CARTESIAN_SRS: Final[SrsSpec] = SrsSpec(
    "Undefined cartesian SRS", -1, "NONE", -1, "undefined", "undefined cartesian coordinate reference system"
)
UNDEFINED_GEOGRAPHIC_SRS: Final[SrsSpec] = SrsSpec(
    "Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"
)
_MANDATORY_SRS: Final[dict[int, SrsSpec]] = {
    s.srs_id: s for s in (UNDEFINED_CARTESIAN_SRS, UNDEFINED_GEOGRAPHIC_SRS, WGS84_GEODETIC_SRS)
}


@dataclass(frozen=True)
class LayerInfo:
    """One vector layer as `gpkg_contents` (and `gpkg_geometry_columns`) describe it.

    Attributes:
        name: table name.
        data_type: "features" or "attributes" ("aspatial" in files from GDAL < 2.2).
        srs_id: the layer's SRS (None for attributes).
        geometry_column: name of the geometry column (None for attributes).
        geometry_type_name: e.g. "POLYGON", "GEOMETRY" (None for attributes).
        bounds: (min_x, min_y, max_x, max_y) from gpkg_contents, in the layer's SRS units; None when not recorded.
    """

    name: str
    data_type: str
    srs_id: int | None
    geometry_column: str | None
    geometry_type_name: str | None
    bounds: tuple[float, float, float, float] | None


@dataclass(frozen=True, eq=False)
class GpkgLayer:
    """A layer read into memory, rows sorted by fid.

    Attributes:
        name: table name.
        fids: (N,) int64 feature ids (the INTEGER PRIMARY KEY).
        columns: attribute column name -> N values, in table order. INTEGER-like columns without NULL are (N,)
            int64 arrays, REAL-like columns without NULL (N,) float64 arrays; any column with a NULL, and TEXT,
            BLOB and date columns, are lists with None for NULL.
        geometries: N shapely geometries (None for a NULL geometry), or None for an attributes table.
        srs_id: the layer's SRS id (None for attributes).
        geometry_type_name: e.g. "POLYGON" (None for attributes).
    """

    name: str
    fids: np.ndarray
    columns: dict[str, np.ndarray | list[Any]]
    geometries: list[BaseGeometry | None] | None
    srs_id: int | None
    geometry_type_name: str | None

    def __len__(self) -> int:
        return int(self.fids.shape[0])


@dataclass(frozen=True, eq=False)
class LayerSpec:
    """A layer to write: a feature table (`geometry_type_name` set) or an attributes table (None, e.g. `meta`).

    Attributes:
        name: table name, [A-Za-z_][A-Za-z0-9_]*, not starting with "gpkg_", "rtree_" or "sqlite_".
        geometry_type_name: one of GEOMETRY_TYPE_NAMES, or None for an attributes table.
        columns: ordered attribute column name -> SQL type ("INTEGER", "REAL" or "TEXT"); not "fid" or "geom".
        fids: (N,) distinct non-negative feature ids.
        values: column name -> N values (sequence or array); None is NULL, NaN in a REAL column is NULL too.
        geometries: N 2D shapely geometries of `geometry_type_name` (any supported type for GEOMETRY), None for a
            NULL geometry; None (the whole field) for an attributes table.
        description: `gpkg_contents.description`.
    """

    name: str
    geometry_type_name: str | None
    columns: Mapping[str, str]
    fids: Sequence[int] | np.ndarray
    values: Mapping[str, Sequence[Any] | np.ndarray]
    geometries: Sequence[BaseGeometry | None] | None = None
    description: str = ""

    def __post_init__(self) -> None:
        where = f"layer {self.name!r}"
        if not _NAME_RE.fullmatch(self.name) or self.name.lower().startswith(("gpkg_", "rtree_", "sqlite_")):
            raise ValueError(f"{where}: invalid table name")
        if self.geometry_type_name is not None and self.geometry_type_name not in GEOMETRY_TYPE_NAMES:
            raise ValueError(f"{where}: geometry_type_name must be one of {GEOMETRY_TYPE_NAMES} or None")
        seen = {FID_COLUMN, GEOMETRY_COLUMN}
        for column, sql_type in self.columns.items():
            if not _NAME_RE.fullmatch(column) or column.lower() in seen:
                raise ValueError(f"{where}: invalid or duplicate column name {column!r}")
            seen.add(column.lower())  # SQLite column names are case-insensitive
            if sql_type not in COLUMN_TYPES:
                raise ValueError(f"{where}: column {column!r} has type {sql_type!r}, expected one of {COLUMN_TYPES}")
        num_rows = len(self.fids)
        if set(self.values) != set(self.columns):
            raise ValueError(f"{where}: values must have exactly the columns {list(self.columns)}")
        for column, values in self.values.items():
            if len(values) != num_rows:
                raise ValueError(f"{where}: column {column!r} has {len(values)} values for {num_rows} fids")
        if (self.geometries is None) != (self.geometry_type_name is None):
            raise ValueError(f"{where}: geometries must be given exactly when geometry_type_name is")
        if self.geometries is not None and len(self.geometries) != num_rows:
            raise ValueError(f"{where}: {len(self.geometries)} geometries for {num_rows} fids")


class GeoPackage:
    """A GeoPackage opened read-only; one SQLite connection serves several layers.

        with GeoPackage.open(path) as gpkg:
            names = [info.name for info in gpkg.layers()]
            lanes = gpkg.read_layer("lanes_polygons", columns=["lane_fid"])
    """

    def __init__(self, path: Path, connection: sqlite3.Connection) -> None:
        self.path = path
        self._connection: sqlite3.Connection | None = connection
        self._layers: dict[str, LayerInfo] = {}

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> GeoPackage:
        """Open `path` read-only; SourceError if it is not a readable GeoPackage."""
        path = Path(path)
        _check_sqlite_header(path)
        try:
            connection = connect_read_only(path)
        except sqlite3.Error as exc:
            raise SourceError(f"{path}: cannot open as SQLite ({exc})") from None
        gpkg = cls(path, connection)
        try:
            gpkg._layers = gpkg._read_contents()
        except BaseException:
            gpkg.close()
            raise
        return gpkg

    def close(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def __enter__(self) -> GeoPackage:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def layers(self) -> tuple[LayerInfo, ...]:
        """The feature and attributes layers listed in gpkg_contents (tiles are not listed)."""
        return tuple(self._layers.values())

    def srs(self, srs_id: int) -> SrsSpec:
        """The `gpkg_spatial_ref_sys` row with this id."""
        rows = self._query(
            "SELECT srs_name, srs_id, organization, organization_coordsys_id, definition, description "
            "FROM gpkg_spatial_ref_sys WHERE srs_id = ?", (srs_id,), "gpkg_spatial_ref_sys",
        )
        if not rows:
            raise SourceError(f"{self.path}: no srs_id {srs_id} in gpkg_spatial_ref_sys")
        name, sid, org, org_id, definition, description = rows[0]
        try:
            return SrsSpec(str(name), int(sid), str(org), int(org_id), str(definition), str(description or ""))
        except (TypeError, ValueError) as exc:
            raise SourceError(f"{self.path}: gpkg_spatial_ref_sys row {srs_id} is malformed ({exc})") from None

    def read_layer(self, name: str, columns: Sequence[str] | None = None) -> GpkgLayer:
        """Read one layer (all attribute columns, or `columns` in that order), rows sorted by fid."""
        info = self._layers.get(name)
        if info is None:
            raise SourceError(f"{self.path}: no layer {name!r}; layers are: {', '.join(self._layers) or '(none)'}")
        where = f"{self.path}: layer {name!r}"
        table_info = self._query(f"PRAGMA table_info({_quote(name)})", (), f"layer {name!r}")
        if not table_info:
            raise SourceError(f"{where}: listed in gpkg_contents but the table does not exist")
        declared = {row[1]: str(row[2] or "") for row in table_info}
        primary_keys = [row[1] for row in table_info if row[5]]
        # Spec: one INTEGER PRIMARY KEY (the fid); fall back to SQLite's rowid, which it aliases when present.
        fid_column = primary_keys[0] if len(primary_keys) == 1 else "rowid"
        geometry_column = info.geometry_column
        if info.data_type == "features":
            if geometry_column is None:
                raise SourceError(f"{where}: features layer without a gpkg_geometry_columns row")
            if geometry_column not in declared:
                raise SourceError(f"{where}: geometry column {geometry_column!r} is not in the table")
            if info.geometry_type_name not in GEOMETRY_TYPE_NAMES:
                raise SourceError(
                    f"{where}: unsupported geometry type {info.geometry_type_name!r} in gpkg_geometry_columns "
                    f"(supported: {', '.join(GEOMETRY_TYPE_NAMES)})"
                )
        attribute_columns = [c for c in declared if c not in (fid_column, geometry_column)]
        if columns is None:
            selected = attribute_columns
        else:
            selected = list(columns)
            for column in selected:
                if column not in attribute_columns:
                    raise SourceError(
                        f"{where}: no attribute column {column!r}; columns are: {', '.join(attribute_columns)}"
                    )
        expressions = [_quote(fid_column)]
        if geometry_column is not None:
            expressions.append(_quote(geometry_column))
        expressions += [_quote(c) for c in selected]
        rows = self._query(
            f"SELECT {', '.join(expressions)} FROM {_quote(name)} ORDER BY {_quote(fid_column)}", (), f"layer {name!r}"
        )
        try:
            fids = np.array([row[0] for row in rows], dtype=np.int64)
        except (TypeError, ValueError, OverflowError):
            raise SourceError(f"{where}: fid column {fid_column!r} holds non-integer values") from None
        offset = 1
        geometries = None
        if geometry_column is not None:
            geometries = _parse_geometries([row[1] for row in rows], fids, where)
            offset = 2
        values = {
            column: _column_values([row[offset + i] for row in rows], declared[column])
            for i, column in enumerate(selected)
        }
        return GpkgLayer(name, fids, values, geometries, info.srs_id, info.geometry_type_name)

    def read_meta(self, layer: str = "meta") -> dict[str, str]:
        """A key/value table (nuPlan's `meta`) as a dict; the first row of a repeated key wins, as in nuPlan."""
        table = self.read_layer(layer, columns=["key", "value"])
        meta: dict[str, str] = {}
        for fid, key, value in zip(table.fids.tolist(), table.columns["key"], table.columns["value"]):
            if key is None or value is None:
                raise SourceError(f"{self.path}: layer {layer!r} fid {fid}: key and value must not be NULL")
            meta.setdefault(str(key), str(value))
        return meta

    def _query(self, sql: str, params: tuple[Any, ...], what: str) -> list[tuple[Any, ...]]:
        if self._connection is None:
            raise ValueError(f"{self.path}: GeoPackage is closed")
        try:
            return self._connection.execute(sql, params).fetchall()
        except READ_ERRORS as exc:
            # Truncated or corrupt pages surface here as "database disk image is malformed".
            raise SourceError(f"{self.path}: cannot read {what} ({exc})") from None

    def _read_contents(self) -> dict[str, LayerInfo]:
        tables = {row[0] for row in self._query("SELECT name FROM sqlite_master", (), "sqlite_master")}
        if "gpkg_contents" not in tables:
            raise SourceError(f"{self.path}: not a GeoPackage (no gpkg_contents table)")
        geometry_columns: dict[str, tuple[Any, ...]] = {}
        if "gpkg_geometry_columns" in tables:
            for row in self._query(
                "SELECT table_name, column_name, geometry_type_name, srs_id FROM gpkg_geometry_columns",
                (), "gpkg_geometry_columns",
            ):
                where = f"{self.path}: gpkg_geometry_columns row {row[0]!r}"
                geometry_columns[row[0]] = (_typed(row[1], str, f"{where} column 'column_name'"),
                                            _typed(row[2], str, f"{where} column 'geometry_type_name'"),
                                            _typed(row[3], int, f"{where} column 'srs_id'"))
        layers: dict[str, LayerInfo] = {}
        for table_name, data_type, min_x, min_y, max_x, max_y, srs_id in self._query(
            "SELECT table_name, data_type, min_x, min_y, max_x, max_y, srs_id FROM gpkg_contents", (), "gpkg_contents"
        ):
            if data_type not in _LAYER_DATA_TYPES:
                continue
            where = f"{self.path}: gpkg_contents row {table_name!r}"
            if not isinstance(table_name, str):
                raise SourceError(f"{where} column 'table_name': not a text")
            corners = [_typed(value, (int, float), f"{where} column {name!r}")
                       for name, value in zip(("min_x", "min_y", "max_x", "max_y"), (min_x, min_y, max_x, max_y))]
            bounds = None if None in corners else tuple(float(c) for c in corners)
            column, type_name, srs = geometry_columns.get(table_name, (None, None, srs_id))
            if data_type != "features":  # GDAL records srs_id 0 for attributes tables; they have no SRS
                column, type_name, srs = None, None, None
            layers[table_name] = LayerInfo(
                table_name, "features" if data_type == "features" else "attributes",
                _typed(srs, int, f"{where} column 'srs_id'"), column,
                None if type_name is None else type_name.upper(), bounds,
            )
        return layers


def list_layers(path: str | os.PathLike[str]) -> tuple[LayerInfo, ...]:
    """The feature and attributes layers of the GeoPackage at `path`."""
    with GeoPackage.open(path) as gpkg:
        return gpkg.layers()


def read_layer(path: str | os.PathLike[str], layer: str, columns: Sequence[str] | None = None) -> GpkgLayer:
    """Read one layer of the GeoPackage at `path` (see `GeoPackage.read_layer`)."""
    with GeoPackage.open(path) as gpkg:
        return gpkg.read_layer(layer, columns)


def read_meta(path: str | os.PathLike[str], layer: str = "meta") -> dict[str, str]:
    """nuPlan's key/value `meta` table, e.g. {"projectedCoordSystem": "epsg:32611", ...}."""
    with GeoPackage.open(path) as gpkg:
        return gpkg.read_meta(layer)


def _check_sqlite_header(path: Path) -> None:
    """Reject non-SQLite and truncated files up front, with a message naming the file."""
    try:
        size_bytes = path.stat().st_size
        with open(path, "rb") as handle:
            header = handle.read(100)
    except FileNotFoundError:
        raise SourceError(f"{path}: no such file") from None
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(header) < 100 or not header.startswith(_SQLITE_MAGIC):
        raise SourceError(f"{path}: not a GeoPackage (not an SQLite database)")
    (page_size_bytes,) = struct.unpack_from(">H", header, 16)
    page_size_bytes = 65536 if page_size_bytes == 1 else page_size_bytes
    change_counter, num_pages = struct.unpack_from(">II", header, 24)
    (version_valid_for,) = struct.unpack_from(">I", header, 92)
    # The in-header page count is valid only when the two counters match (SQLite file format §1.3.7).
    if num_pages and change_counter == version_valid_for and size_bytes < num_pages * page_size_bytes:
        raise SourceError(
            f"{path}: truncated GeoPackage (header says {num_pages * page_size_bytes} bytes, file has {size_bytes})"
        )


def _typed(value: Any, kind: type | tuple[type, ...], where: str) -> Any:
    """`value` if it is NULL or a `kind` (a value of the GeoPackage's own tables); SourceError naming `where` else."""
    if value is None or isinstance(value, kind):
        return value
    names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
    raise SourceError(f"{where}: {value!r} is not of type {names}")


def _quote(identifier: str) -> str:
    return '"' + identifier.replace('"', '""') + '"'


def _column_values(values: list[Any], declared_type: str) -> np.ndarray | list[Any]:
    base_type = declared_type.split("(")[0].strip().upper()
    if base_type in _INTEGER_DECLARED and all(type(v) is int for v in values):
        return np.array(values, dtype=np.int64)
    if base_type in _REAL_DECLARED and all(type(v) in (int, float) for v in values):
        return np.array(values, dtype=np.float64)
    return values


def _parse_geometries(blobs: list[Any], fids: np.ndarray, where: str) -> list[BaseGeometry | None]:
    geometries: list[BaseGeometry | None] = [None] * len(blobs)
    indices, wkbs = [], []
    for i, blob in enumerate(blobs):
        if blob is None:
            continue
        if not isinstance(blob, bytes):
            raise SourceError(f"{where} fid {fids[i]}: geometry is a {type(blob).__name__}, not a BLOB")
        indices.append(i)
        wkbs.append(_wkb_from_blob(blob, f"{where} fid {fids[i]}"))
    if not wkbs:
        return geometries
    try:
        parsed = shapely.from_wkb(wkbs)  # one vectorised GEOS call for the whole layer
    except (shapely.errors.ShapelyError, ValueError):
        for i, wkb in zip(indices, wkbs):  # find the culprit, to name its fid
            try:
                shapely.from_wkb(wkb)
            except (shapely.errors.ShapelyError, ValueError) as exc:
                raise SourceError(f"{where} fid {fids[i]}: corrupt WKB geometry ({exc})") from None
        raise SourceError(f"{where}: corrupt WKB geometries") from None
    for i, geometry in zip(indices, parsed):
        geometries[i] = geometry
    return geometries


def _wkb_from_blob(blob: bytes, where: str) -> bytes:
    """Check a GeoPackage geometry blob's header and return its WKB part."""
    if len(blob) < 8:
        raise SourceError(f"{where}: truncated geometry blob ({len(blob)} bytes)")
    if blob[:2] != b"GP":
        raise SourceError(f"{where}: not a GeoPackage geometry blob (magic {blob[:2]!r}, expected b'GP')")
    if blob[2] != 0:
        raise SourceError(f"{where}: unsupported GeoPackage binary version byte {blob[2]}")
    flags = blob[3]
    if flags & 0b0010_0000:
        raise SourceError(f"{where}: ExtendedGeoPackageBinary geometries (non-standard types) are not supported")
    envelope_indicator = (flags >> 1) & 0b111
    if envelope_indicator not in _ENVELOPE_BYTES:
        raise SourceError(f"{where}: invalid envelope indicator {envelope_indicator} in geometry blob")
    wkb = blob[8 + _ENVELOPE_BYTES[envelope_indicator]:]
    if len(wkb) < 5 or wkb[0] not in (0, 1):
        raise SourceError(f"{where}: truncated or corrupt WKB after the geometry blob header")
    (type_code,) = struct.unpack_from("<I" if wkb[0] == 1 else ">I", wkb, 1)
    _check_wkb_type(type_code, where)
    return wkb


def _check_wkb_type(type_code: int, where: str) -> None:
    """Accept ISO WKB 2D/Z codes of the six supported types (and EWKB's Z flag); refuse M, SRID and the rest."""
    if type_code & 0xE000_0000:  # EWKB flags: 0x80000000 Z, 0x40000000 M, 0x20000000 SRID
        has_m_or_srid = bool(type_code & 0x6000_0000)
        base = type_code & 0x0FFF_FFFF
    else:
        dimensions, base = divmod(type_code, 1000)  # ISO: 0 2D, 1000 Z, 2000 M, 3000 ZM
        has_m_or_srid = dimensions not in (0, 1)
    if base not in range(1, 7) or has_m_or_srid:
        name = _WKB_TYPE_NAMES.get(base, "unknown")
        raise SourceError(
            f"{where}: unsupported geometry type {name} (WKB type code {type_code}); "
            "supported: 2D or Z POINT, LINESTRING, POLYGON and their MULTI forms"
        )


# --- writer -------------------------------------------------------------------------------------------------------

_DDL: Final[tuple[str, ...]] = (
    # Table definitions as in the GeoPackage 1.3 spec, Annex C.
    "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
    "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
    "description TEXT)",
    "CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
    "identifier TEXT UNIQUE, description TEXT DEFAULT '', "
    "last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')), "
    "min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER, "
    "CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))",
    "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
    "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
    "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
    "CONSTRAINT uk_gc_table_name UNIQUE (table_name), "
    "CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name), "
    "CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id))",
)


@dataclass(frozen=True, eq=False)
class _EncodedLayer:
    spec: LayerSpec
    rows: list[tuple[Any, ...]]
    bounds: tuple[float, float, float, float] | None


def write_geopackage(path: str | os.PathLike[str], layers: Sequence[LayerSpec], srs: SrsSpec) -> None:
    """Write `layers` as a GeoPackage at `path`, atomically and deterministically.

    Feature layers use `srs` (the mandatory srs_id -1, 0 and 4326 rows are always written; `srs` may be one of
    them). The file is built under a hidden temp name in the same directory and renamed into place, so `path`
    holds either the whole new file or what it held before. Equal inputs give byte-identical files (fixed
    last_change, no timestamps; the SQLite library version is part of the header).
    """
    path = Path(path)
    names = [layer.name.lower() for layer in layers]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: layer names must be distinct (case-insensitively): {[lr.name for lr in layers]}")
    if srs.srs_id in _MANDATORY_SRS and srs != _MANDATORY_SRS[srs.srs_id]:
        raise ValueError(f"{path}: srs_id {srs.srs_id} is reserved for {_MANDATORY_SRS[srs.srs_id].srs_name!r}")
    encoded = [_encode_layer(layer, srs.srs_id) for layer in layers]  # fail on bad values before touching disk
    with atomic_sqlite_file(path) as connection:
        _write_tables(connection, encoded, srs)


def _write_tables(connection: sqlite3.Connection, layers: list[_EncodedLayer], srs: SrsSpec) -> None:
    # page_size before the first table; DELETE journal so that no -wal/-shm files are left next to the file.
    connection.execute(f"PRAGMA page_size = {_PAGE_SIZE_BYTES}")
    connection.execute("PRAGMA journal_mode = DELETE")
    connection.execute(f"PRAGMA application_id = {GPKG_APPLICATION_ID}")
    connection.execute(f"PRAGMA user_version = {GPKG_USER_VERSION}")
    connection.execute("BEGIN")
    for ddl in _DDL:
        connection.execute(ddl)
    srs_rows = list(_MANDATORY_SRS.values()) + ([] if srs.srs_id in _MANDATORY_SRS else [srs])
    connection.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [(s.srs_name, s.srs_id, s.organization, s.organization_coordsys_id, s.definition, s.description)
         for s in srs_rows],
    )
    for layer in layers:
        spec = layer.spec
        is_features = spec.geometry_type_name is not None
        column_defs = [f"{_quote(FID_COLUMN)} INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL"]
        if is_features:
            column_defs.append(f"{_quote(GEOMETRY_COLUMN)} {spec.geometry_type_name}")
        column_defs += [f"{_quote(name)} {sql_type}" for name, sql_type in spec.columns.items()]
        connection.execute(f"CREATE TABLE {_quote(spec.name)} ({', '.join(column_defs)})")
        width = len(layer.rows[0]) if layer.rows else 0
        if layer.rows:
            connection.executemany(
                f"INSERT INTO {_quote(spec.name)} VALUES ({', '.join('?' * width)})", layer.rows
            )
        min_x, min_y, max_x, max_y = layer.bounds or (None, None, None, None)
        connection.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, last_change, "
            "min_x, min_y, max_x, max_y, srs_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (spec.name, "features" if is_features else "attributes", spec.name, spec.description, LAST_CHANGE,
             min_x, min_y, max_x, max_y, srs.srs_id if is_features else None),
        )
        if is_features:
            connection.execute(
                "INSERT INTO gpkg_geometry_columns VALUES (?, ?, ?, ?, 0, 0)",
                (spec.name, GEOMETRY_COLUMN, spec.geometry_type_name, srs.srs_id),
            )
    connection.execute("COMMIT")


def _encode_layer(spec: LayerSpec, srs_id: int) -> _EncodedLayer:
    where = f"layer {spec.name!r}"
    fids = _fid_list(spec.fids, where)
    columns = [
        _encode_column(spec.values[name], sql_type, f"{where} column {name!r}", fids)
        for name, sql_type in spec.columns.items()
    ]
    bounds = None
    if spec.geometries is None:
        rows = list(zip(fids, *columns))
    else:
        blobs, bounds = _encode_geometries(spec, fids, srs_id)
        rows = list(zip(fids, blobs, *columns))
    return _EncodedLayer(spec, rows, bounds)


def _fid_list(fids: Sequence[int] | np.ndarray, where: str) -> list[int]:
    values = fids.tolist() if isinstance(fids, np.ndarray) else list(fids)
    try:
        as_ints = [int(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: fids must be integers") from None
    if any(i != v or isinstance(v, bool) for i, v in zip(as_ints, values)) or any(i < 0 for i in as_ints):
        raise ValueError(f"{where}: fids must be non-negative integers")
    if len(set(as_ints)) != len(as_ints):
        raise ValueError(f"{where}: fids must be distinct")
    return as_ints


def _encode_column(values: Sequence[Any] | np.ndarray, sql_type: str, where: str, fids: list[int]) -> list[Any]:
    items = values.tolist() if isinstance(values, np.ndarray) else list(values)
    out: list[Any] = []
    for fid, value in zip(fids, items):
        if isinstance(value, np.generic):
            value = value.item()
        if value is None:
            out.append(None)
        elif sql_type == "INTEGER" and isinstance(value, int) and not isinstance(value, bool):
            out.append(value)
        elif sql_type == "REAL" and isinstance(value, (int, float)) and not isinstance(value, bool):
            out.append(None if value != value else float(value))  # NaN: SQLite would store NULL anyway
        elif sql_type == "TEXT" and isinstance(value, str):
            out.append(value)
        else:
            raise ValueError(f"{where} fid {fid}: {value!r} is not a valid {sql_type} value (or None)")
    return out


def _encode_geometries(
    spec: LayerSpec, fids: list[int], srs_id: int
) -> tuple[list[bytes | None], tuple[float, float, float, float] | None]:
    where = f"layer {spec.name!r}"
    expected = _SHAPELY_TYPES.get(spec.geometry_type_name or "")
    allowed = (expected,) if expected else tuple(_SHAPELY_TYPES.values())  # GEOMETRY: any supported type
    geometries = list(spec.geometries or [])
    for fid, geometry in zip(fids, geometries):
        if geometry is None:
            continue
        if not isinstance(geometry, BaseGeometry):
            raise ValueError(f"{where} fid {fid}: {type(geometry).__name__} is not a shapely geometry")
        if geometry.geom_type not in allowed:
            raise ValueError(f"{where} fid {fid}: a {geometry.geom_type} in a {spec.geometry_type_name} layer")
        if geometry.has_z:
            raise ValueError(f"{where} fid {fid}: has z coordinates; this writer writes 2D layers (z=0)")
    array = np.empty(len(geometries), dtype=object)
    for i, geometry in enumerate(geometries):  # item by item: numpy must not unpack multi-part geometries
        array[i] = geometry
    present = ~shapely.is_missing(array)
    empty = present & shapely.is_empty(array)
    try:
        wkbs = shapely.to_wkb(array, byte_order=1, output_dimension=2, flavor="iso")
    except TypeError:  # shapely < 2.1 has no flavor; 2D extended WKB is ISO WKB
        wkbs = shapely.to_wkb(array, byte_order=1, output_dimension=2)
    envelopes = shapely.bounds(array)  # (N, 4) min_x, min_y, max_x, max_y; NaN for missing/empty
    # Header flags: little-endian (bit 0); envelope indicator 1 = [minx, maxx, miny, maxy] (bits 1-3), or none
    # and the empty bit (bit 4) for an empty geometry.
    srs_bytes = struct.pack("<i", srs_id)
    empty_header = b"GP\x00" + bytes([0b0001_0001]) + srs_bytes
    blobs: list[bytes | None] = []
    for i, wkb in enumerate(wkbs):
        if not present[i]:
            blobs.append(None)
        elif empty[i]:
            blobs.append(empty_header + wkb)
        else:
            min_x, min_y, max_x, max_y = envelopes[i].tolist()
            envelope = struct.pack("<4d", min_x, max_x, min_y, max_y)
            blobs.append(b"GP\x00" + bytes([0b0000_0011]) + srs_bytes + envelope + wkb)
    bounds = None
    extents = envelopes[present & ~empty]
    if extents.shape[0]:
        bounds = (
            float(extents[:, 0].min()), float(extents[:, 1].min()),
            float(extents[:, 2].max()), float(extents[:, 3].max()),
        )
    return blobs, bounds

"""GeoPackage vector reader on sqlite3, struct, numpy and shapely, without GDAL: nuPlan's `map.gpkg` files
(and ours) read as GDAL reads them — the layers `gpkg_contents` lists, their fids, attribute columns and
geometries, and the `gpkg_spatial_ref_sys` rows they name (docs/nuplan.md, "GeoPackage files")."""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias

import numpy as np
import shapely
import shapely.errors
from shapely.geometry.base import BaseGeometry

from tiwm_data.core.errors import SourceError
from tiwm_data.nuplan.gpkg_format import GEOMETRY_TYPE_NAMES, SrsSpec, quote_identifier
from tiwm_data.nuplan.sqlite_ro import READ_ERRORS, connect_read_only

_SQLITE_MAGIC: Final[bytes] = b"SQLite format 3\x00"
_LAYER_DATA_TYPES: Final[tuple[str, ...]] = ("features", "attributes", "aspatial")  # "aspatial": GDAL < 2.2
_ENVELOPE_BYTES: Final[dict[int, int]] = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}
_WKB_TYPE_NAMES: Final[dict[int, str]] = {
    0: "GEOMETRY", 1: "POINT", 2: "LINESTRING", 3: "POLYGON", 4: "MULTIPOINT", 5: "MULTILINESTRING",
    6: "MULTIPOLYGON", 7: "GEOMETRYCOLLECTION", 8: "CIRCULARSTRING", 9: "COMPOUNDCURVE", 10: "CURVEPOLYGON",
    11: "MULTICURVE", 12: "MULTISURFACE", 13: "CURVE", 14: "SURFACE", 15: "POLYHEDRALSURFACE", 16: "TIN",
    17: "TRIANGLE",
}
# GeoPackage data types (spec Table 1) that hold integers / doubles.
_INTEGER_DECLARED: Final[frozenset[str]] = frozenset({"INTEGER", "INT", "TINYINT", "SMALLINT", "MEDIUMINT", "BOOLEAN"})
_REAL_DECLARED: Final[frozenset[str]] = frozenset({"REAL", "FLOAT", "DOUBLE"})


#: What a layer of `gpkg_contents` holds: features (with geometries) or attributes only.
LayerDataType: TypeAlias = Literal["features", "attributes"]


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
    data_type: LayerDataType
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
        table_info = self._query(f"PRAGMA table_info({quote_identifier(name)})", (), f"layer {name!r}")
        if not table_info:
            raise SourceError(f"{where}: listed in gpkg_contents but the table does not exist")
        declared = {row[1]: str(row[2] or "") for row in table_info}
        primary_keys = [row[1] for row in table_info if row[5]]
        # Spec: one INTEGER PRIMARY KEY (the fid); fall back to SQLite's rowid, which it aliases when present.
        fid_column = primary_keys[0] if len(primary_keys) == 1 else "rowid"
        geometry_column = info.geometry_column
        if info.data_type == "features":
            _check_geometry_column(info, declared, where)
        attribute_columns = [c for c in declared if c not in (fid_column, geometry_column)]
        selected = attribute_columns if columns is None else list(columns)
        for column in selected:
            if column not in attribute_columns:
                raise SourceError(
                    f"{where}: no attribute column {column!r}; columns are: {', '.join(attribute_columns)}"
                )
        expressions = [quote_identifier(fid_column)]
        if geometry_column is not None:
            expressions.append(quote_identifier(geometry_column))
        expressions += [quote_identifier(c) for c in selected]
        rows = self._query(
            f"SELECT {', '.join(expressions)} FROM {quote_identifier(name)} ORDER BY {quote_identifier(fid_column)}",
            (), f"layer {name!r}",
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
        for fid, key, value in zip(table.fids.tolist(), table.columns["key"], table.columns["value"], strict=True):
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
                       for name, value in zip(("min_x", "min_y", "max_x", "max_y"), (min_x, min_y, max_x, max_y),
                                              strict=True)]
            bounds: tuple[float, float, float, float] | None = None
            if None not in corners:
                left, bottom, right, top = (float(c) for c in corners)
                bounds = (left, bottom, right, top)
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


def _check_geometry_column(info: LayerInfo, declared: dict[str, str], where: str) -> None:
    """SourceError unless a features layer names a geometry column of its table, of a type we read."""
    if info.geometry_column is None:
        raise SourceError(f"{where}: features layer without a gpkg_geometry_columns row")
    if info.geometry_column not in declared:
        raise SourceError(f"{where}: geometry column {info.geometry_column!r} is not in the table")
    if info.geometry_type_name not in GEOMETRY_TYPE_NAMES:
        raise SourceError(
            f"{where}: unsupported geometry type {info.geometry_type_name!r} in gpkg_geometry_columns "
            f"(supported: {', '.join(GEOMETRY_TYPE_NAMES)})"
        )


def _typed(value: Any, kind: type | tuple[type, ...], where: str) -> Any:
    """`value` if it is NULL or a `kind` (a value of the GeoPackage's own tables); SourceError naming `where` else."""
    if value is None or isinstance(value, kind):
        return value
    names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
    raise SourceError(f"{where}: {value!r} is not of type {names}")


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
        for i, wkb in zip(indices, wkbs, strict=True):  # find the culprit, to name its fid
            try:
                shapely.from_wkb(wkb)
            except (shapely.errors.ShapelyError, ValueError) as exc:
                raise SourceError(f"{where} fid {fids[i]}: corrupt WKB geometry ({exc})") from None
        raise SourceError(f"{where}: corrupt WKB geometries") from None
    for i, geometry in zip(indices, parsed, strict=True):
        geometries[i] = geometry
    return geometries


def _wkb_from_blob(blob: bytes, where: str) -> bytes:
    """Check a GeoPackage geometry blob's header and return its WKB part.

    The blob (spec §2.1.3): b"GP", a version byte (0 = version 1), a flags byte, srs_id int32, the envelope
    (0/32/48/48/64 bytes for indicator 0-4), then ISO WKB. Flags: bit 0 the byte order of srs_id and the
    envelope (1 = little endian), bits 1-3 the envelope indicator, bit 4 empty geometry, bit 5 extended type.
    """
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

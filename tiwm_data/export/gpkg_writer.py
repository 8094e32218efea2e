"""GeoPackage vector writer on sqlite3, struct, numpy and shapely (`write_geopackage`): files that GDAL
and `tiwm_data.nuplan.gpkg` read back with the same fids, attributes, geometries and CRS, written
atomically and deterministically. The format facts and the scope are in docs/nuplan.md, "GeoPackage files"."""

from __future__ import annotations

import os
import re
import sqlite3
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias, get_args

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from tiwm_data.nuplan.gpkg_format import (
    FID_COLUMN,
    GEOMETRY_COLUMN,
    GEOMETRY_TYPE_NAMES,
    GPKG_APPLICATION_ID,
    GPKG_USER_VERSION,
    MANDATORY_SRS,
    GeometryTypeName,
    SrsSpec,
    quote_identifier,
)
from tiwm_data.storage.writer import atomic_sqlite_file

#: Fixed `gpkg_contents.last_change`, so that equal inputs give byte-identical files.
LAST_CHANGE: Final[str] = "2000-01-01T00:00:00.000Z"
#: SQL types of attribute columns the writer accepts.
ColumnType: TypeAlias = Literal["INTEGER", "REAL", "TEXT"]
COLUMN_TYPES: Final[tuple[ColumnType, ...]] = get_args(ColumnType)

_PAGE_SIZE_BYTES: Final[int] = 4096
_SHAPELY_TYPES: Final[dict[str, str]] = {
    "POINT": "Point", "LINESTRING": "LineString", "POLYGON": "Polygon", "MULTIPOINT": "MultiPoint",
    "MULTILINESTRING": "MultiLineString", "MULTIPOLYGON": "MultiPolygon",
}
_NAME_RE: Final[re.Pattern[str]] = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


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
    geometry_type_name: GeometryTypeName | None
    columns: Mapping[str, ColumnType]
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
    if srs.srs_id in MANDATORY_SRS and srs != MANDATORY_SRS[srs.srs_id]:
        raise ValueError(f"{path}: srs_id {srs.srs_id} is reserved for {MANDATORY_SRS[srs.srs_id].srs_name!r}")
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
    srs_rows = list(MANDATORY_SRS.values()) + ([] if srs.srs_id in MANDATORY_SRS else [srs])
    connection.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [(s.srs_name, s.srs_id, s.organization, s.organization_coordsys_id, s.definition, s.description)
         for s in srs_rows],
    )
    for layer in layers:
        spec = layer.spec
        is_features = spec.geometry_type_name is not None
        column_defs = [f"{quote_identifier(FID_COLUMN)} INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL"]
        if is_features:
            column_defs.append(f"{quote_identifier(GEOMETRY_COLUMN)} {spec.geometry_type_name}")
        column_defs += [f"{quote_identifier(name)} {sql_type}" for name, sql_type in spec.columns.items()]
        connection.execute(f"CREATE TABLE {quote_identifier(spec.name)} ({', '.join(column_defs)})")
        width = len(layer.rows[0]) if layer.rows else 0
        if layer.rows:
            connection.executemany(
                f"INSERT INTO {quote_identifier(spec.name)} VALUES ({', '.join('?' * width)})", layer.rows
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
        rows = list(zip(fids, *columns, strict=True))
    else:
        blobs, bounds = _encode_geometries(spec, fids, srs_id)
        rows = list(zip(fids, blobs, *columns, strict=True))
    return _EncodedLayer(spec, rows, bounds)


def _fid_list(fids: Sequence[int] | np.ndarray, where: str) -> list[int]:
    values = fids.tolist() if isinstance(fids, np.ndarray) else list(fids)
    try:
        as_ints = [int(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(f"{where}: fids must be integers") from None
    if any(i != v or isinstance(v, bool) for i, v in zip(as_ints, values, strict=True)) or any(i < 0 for i in as_ints):
        raise ValueError(f"{where}: fids must be non-negative integers")
    if len(set(as_ints)) != len(as_ints):
        raise ValueError(f"{where}: fids must be distinct")
    return as_ints


def _encode_column(values: Sequence[Any] | np.ndarray, sql_type: str, where: str, fids: list[int]) -> list[Any]:
    items = values.tolist() if isinstance(values, np.ndarray) else list(values)
    out: list[Any] = []
    for fid, value in zip(fids, items, strict=True):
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
    for fid, geometry in zip(fids, geometries, strict=True):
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

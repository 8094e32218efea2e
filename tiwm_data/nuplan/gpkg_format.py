"""GeoPackage (OGC 1.2/1.3) facts that the reader (`gpkg`) and the writer (`export.gpkg_writer`) share.

nuPlan ships each city map as `<location>/<version>/map.gpkg`: feature layers (`lanes_polygons`, `baseline_paths`,
...) whose geometry column is `geom`, and an attributes table `meta` (key/value) whose `projectedCoordSystem` row
names the city's UTM CRS. nuPlan reads them through GDAL (`pyogrio`); `tiwm_data.nuplan.gpkg` reads the same files
on sqlite3, struct, numpy and shapely (no GDAL at runtime), and `tiwm_data.export.gpkg_writer` writes files
that GDAL reads back with the same fids, attributes, geometries and CRS.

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

from dataclasses import dataclass
from typing import Final

#: PRAGMA application_id of a GeoPackage: the ASCII bytes "GPKG".
GPKG_APPLICATION_ID: Final[int] = 0x47504B47
#: PRAGMA user_version of GeoPackage 1.3.0.
GPKG_USER_VERSION: Final[int] = 10300
#: Column names the writer uses (nuPlan's maps use the same).
FID_COLUMN: Final[str] = "fid"
GEOMETRY_COLUMN: Final[str] = "geom"
#: `gpkg_geometry_columns.geometry_type_name` values the reader and the writer handle.
GEOMETRY_TYPE_NAMES: Final[tuple[str, ...]] = (
    "GEOMETRY", "POINT", "LINESTRING", "POLYGON", "MULTIPOINT", "MULTILINESTRING", "MULTIPOLYGON",
)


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
#: Those three rows by srs_id: the writer writes every one of them, and refuses an `SrsSpec` that reuses their ids.
MANDATORY_SRS: Final[dict[int, SrsSpec]] = {
    s.srs_id: s for s in (UNDEFINED_CARTESIAN_SRS, UNDEFINED_GEOGRAPHIC_SRS, WGS84_GEODETIC_SRS)
}


def quote_identifier(identifier: str) -> str:
    """An SQL identifier (table or column name) in double quotes, inner quotes doubled."""
    return '"' + identifier.replace('"', '""') + '"'

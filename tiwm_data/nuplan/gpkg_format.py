"""GeoPackage (OGC 1.2/1.3) facts that the reader (`gpkg`) and the writer (`export.gpkg_writer`) share; the
scope both keep to and the geometry blob layout are in docs/nuplan.md, "GeoPackage files"."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, get_args

#: PRAGMA application_id of a GeoPackage: the ASCII bytes "GPKG".
GPKG_APPLICATION_ID: Final[int] = 0x47504B47
#: PRAGMA user_version of GeoPackage 1.3.0.
GPKG_USER_VERSION: Final[int] = 10300
#: Column names the writer uses (nuPlan's maps use the same).
FID_COLUMN: Final[str] = "fid"
GEOMETRY_COLUMN: Final[str] = "geom"
#: `gpkg_geometry_columns.geometry_type_name` values the reader and the writer handle.
GeometryTypeName: TypeAlias = Literal[
    "GEOMETRY", "POINT", "LINESTRING", "POLYGON", "MULTIPOINT", "MULTILINESTRING", "MULTIPOLYGON",
]
GEOMETRY_TYPE_NAMES: Final[tuple[GeometryTypeName, ...]] = get_args(GeometryTypeName)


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

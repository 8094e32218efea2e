"""nuPlan writers: a tiwm dataset as nuPlan's files (`exporter.export_nuplan`, the `export-nuplan` command), and
the log, map and GeoPackage writers it uses. They sit above the sources: they may import the nuPlan readers'
shared definitions (`nuplan.gpkg_format`, `nuplan.map_layers`, `nuplan.db_schema`, `nuplan.files`), never the
reverse.

`from tiwm_data.nuplan.export import export_nuplan` is the public entry; modules inside this package import from
its submodules, not from here.
"""

from tiwm_data.nuplan.export.exporter import (
    EXPORT_FILE,
    EXPORT_FORMAT,
    EXPORT_MARKER,
    MAPS_INDEX_FILE,
    NUPLAN_LOCATIONS,
    SYNTHETIC_EPSG,
    export_nuplan,
)

__all__ = ["EXPORT_FILE", "EXPORT_FORMAT", "EXPORT_MARKER", "MAPS_INDEX_FILE", "NUPLAN_LOCATIONS", "SYNTHETIC_EPSG",
           "export_nuplan"]

"""File names of a nuPlan tree that both the reader and the exporter use.

Here, not in the exporter, so that the reader (`tiwm_data.nuplan.source`) needs nothing of it.
"""

from typing import Final

#: What `tiwm-data export-nuplan` writes at the root of its output; the reader takes each exported log's
#: split and each map's frame rotation from it.
EXPORT_FILE: Final[str] = "tiwm-export.json"
#: nuPlan's map index (`GPKGMapsDB(map_version="nuplan-maps-v1.0", map_root=...)` reads it).
MAPS_INDEX_FILE: Final[str] = "nuplan-maps-v1.0.json"

"""`tiwm-data export-nuplan`: a tiwm dataset as nuPlan's files, for nuPlan's own tools and back.

    OUT/splits/<split_dir>/<logfile>.db        one log database per scenario window (`logs.py`)
    OUT/maps/<map_name>/<map_version>/map.gpkg every map the scenarios use (`maps.py`)
    OUT/maps/nuplan-maps-v1.0.json              nuPlan's map index: {map_name: {"version", "layers"}}
    OUT/tiwm-export.json                        what nuPlan's files cannot hold: the source dataset's
                                                content hash, each log's train/val split, each map's
                                                frame rotation (see `synthetic.log.city_frame_rotation_rad`)

The scenarios stream through (one in memory at a time); the map features of each map are merged as
they come (bounded by the maps, not the dataset). Every file is written atomically, and the export
refuses a non-empty directory unless `overwrite`, which replaces only the files an export writes.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from tiwm_data.dataset import open_dataset
from tiwm_data.errors import OutputDirError
from tiwm_data.nuplan.logs import log_file_name, write_scenario_log
from tiwm_data.nuplan.maps import write_map_gpkg
from tiwm_data.scenario import MapFeature
from tiwm_data.writer import atomic_write_json

__all__ = ["EXPORT_FILE", "EXPORT_FORMAT", "MAPS_INDEX_FILE", "export_nuplan"]

EXPORT_FORMAT: Final[str] = "tiwm-nuplan-export-1"
EXPORT_FILE: Final[str] = "tiwm-export.json"
#: nuPlan's map index (`GPKGMapsDB(map_version="nuplan-maps-v1.0", map_root=...)` reads it).
MAPS_INDEX_FILE: Final[str] = "nuplan-maps-v1.0.json"
#: The projected CRS written into every exported map and log (synthetic cities sit at UTM-like
#: coordinates; nuPlan's Las Vegas map is in zone 11N).
SYNTHETIC_EPSG: Final[int] = 32611


def _prepare(out: Path, overwrite: bool, split_dir: str) -> None:
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise OutputDirError(f"{out}: not empty; choose another --out or pass --overwrite")
        shutil.rmtree(out / "splits" / split_dir, ignore_errors=True)
        shutil.rmtree(out / "maps", ignore_errors=True)
        (out / EXPORT_FILE).unlink(missing_ok=True)
    try:
        (out / "splits" / split_dir).mkdir(parents=True, exist_ok=True)
        (out / "maps").mkdir(exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{out}: cannot create ({exc.strerror or exc})") from None


def export_nuplan(data: str | Path, out_dir: str | Path, *, split_dir: str = "mini", overwrite: bool = False,
                  on_scenario: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export every scenario of the dataset at `data` to nuPlan's layout under `out_dir`.

    Args:
        data: a tiwm dataset directory.
        out_dir: the export root (created).
        split_dir: the directory under OUT/splits the logs go to (nuPlan: mini, trainval, test).
        overwrite: replace an earlier export in `out_dir`.
        on_scenario: called with each scenario id once its log is written (progress).

    Returns:
        the tiwm-export.json document.

    Raises:
        OutputDirError: `out_dir` is not empty (and not `overwrite`) or cannot be written.
        DatasetError: the dataset cannot be read. SourceError / ScenarioError: a scenario or map
            feature nuPlan's format cannot hold (the message names it).
    """
    dataset = open_dataset(data)
    out = Path(out_dir)
    _prepare(out, overwrite, split_dir)
    config = dataset.build_config
    synthetic = config.get("source") == "synthetic"
    features: dict[str, dict[tuple[str, str], MapFeature]] = {}
    maps: dict[str, dict[str, Any]] = {}
    logs: dict[str, dict[str, str]] = {}
    for scenario in dataset.iter_scenarios():
        meta = scenario.meta
        logfile = log_file_name(scenario)
        write_scenario_log(out / "splits" / split_dir / f"{logfile}.db", scenario, epsg=SYNTHETIC_EPSG)
        logs[logfile] = {"scenario_id": meta.scenario_id, "split": meta.split, "map_name": meta.map_name}
        merged = features.setdefault(meta.map_name, {})
        for feature in scenario.map_features:
            merged.setdefault((feature.layer, feature.feature_id), feature)  # write_map_gpkg checks copies agree
        maps.setdefault(meta.map_name, {"version": meta.map_version, "location": meta.location})
        if on_scenario is not None:
            on_scenario(meta.scenario_id)
    if synthetic:
        from tiwm_data.synthetic.config import SyntheticConfig
        from tiwm_data.synthetic.log import city_frame_rotation_rad

        synthetic_config = SyntheticConfig.from_dict(config)
        for name, entry in maps.items():
            entry["frame_rotation_rad"] = city_frame_rotation_rad(synthetic_config, name)
    for name, entry in maps.items():
        path = out / "maps" / name / entry["version"] / "map.gpkg"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputDirError(f"{path.parent}: cannot create ({exc.strerror or exc})") from None
        write_map_gpkg(path, features[name].values(), utm_epsg=SYNTHETIC_EPSG)
    # Vector layers only: nuPlan reads "layers" for raster layers, which an export has none of.
    atomic_write_json(out / "maps" / MAPS_INDEX_FILE,
                      {name: {"version": entry["version"], "layers": {}} for name, entry in sorted(maps.items())})
    document = {
        "format": EXPORT_FORMAT, "source_dataset": {"path": str(dataset.path), "content_hash": dataset.content_hash},
        "split_dir": split_dir, "epsg": SYNTHETIC_EPSG, "logs": dict(sorted(logs.items())),
        "maps": dict(sorted(maps.items())),
    }
    atomic_write_json(out / EXPORT_FILE, document)
    return document

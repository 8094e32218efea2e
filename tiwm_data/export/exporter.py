"""`tiwm-data export-nuplan`: a tiwm dataset as nuPlan's files, for nuPlan's own tools and back
(docs/nuplan.md, "Exports"): the layout of OUT, the parts and maps as tasks of an executor, and the
rules of `--overwrite`."""

from __future__ import annotations

import json
import shutil
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_data.core.errors import ConfigError, DatasetError, OutputDirError
from tiwm_data.dataset.reader import Dataset, open_dataset
from tiwm_data.dataset.scenario import MapFeature, Scenario
from tiwm_data.dataset.tables import scenarios_from_tables
from tiwm_data.executors.base import Executor
from tiwm_data.executors.factory import ExecutorName, get_executor
from tiwm_data.export.log_writer import log_file_name, write_scenario_log
from tiwm_data.export.map_writer import write_map_gpkg
from tiwm_data.nuplan.files import EXPORT_FILE, MAPS_INDEX_FILE
from tiwm_data.nuplan.map_layers import MAP_STORAGE_CRS, MapStorage
from tiwm_data.storage.locking import directory_entries, exclusive_lock
from tiwm_data.storage.safe_paths import check_name, inside
from tiwm_data.storage.writer import atomic_write_json

EXPORT_FORMAT: Final[str] = "tiwm-nuplan-export-1"
#: Written into maps/ and splits/<split_dir>/ before anything else: `overwrite` deletes only directories
#: that carry it.
EXPORT_MARKER: Final[str] = ".tiwm-nuplan-export"
#: The projected CRS written into every exported map and log (synthetic cities sit at UTM-like
#: coordinates; nuPlan's Las Vegas map is in zone 11N).
SYNTHETIC_EPSG: Final[int] = 32611
#: The four locations nuPlan's GPKGMapsDB loads a layer of on construction (gpkg_mapsdb.py MAP_LOCATIONS), with
#: the map versions of nuplan-maps-v1.0 (devkit docs/dataset_setup.md) and their UTM zones (by public accounts
#: of the released maps' projectedCoordSystem; the devkit does not list them).
NUPLAN_LOCATIONS: Final[dict[str, tuple[str, int]]] = {
    "sg-one-north": ("9.17.1964", 32648),
    "us-ma-boston": ("9.12.1817", 32619),
    "us-nv-las-vegas-strip": ("9.15.1915", 32611),
    "us-pa-pittsburgh-hazelwood": ("9.17.1937", 32617),
}


def _is_ours(directory: Path) -> bool:
    marker = directory / EXPORT_MARKER
    return not directory.is_symlink() and marker.is_file() and not marker.is_symlink()


def _refuse_foreign(out: Path, directories: tuple[Path, ...]) -> None:
    """OutputDirError unless every export directory and document that exists in `out` is an export's."""
    for directory in directories:
        if (directory.exists() or directory.is_symlink()) and not _is_ours(directory):
            raise OutputDirError(f"{directory}: not written by export-nuplan (no {EXPORT_MARKER}); --overwrite "
                                 "replaces only an earlier export, so choose another --out")
    document = out / EXPORT_FILE
    if document.exists() or document.is_symlink():
        try:
            ours = json.loads(document.read_text(encoding="utf-8")).get("format") == EXPORT_FORMAT
        except (OSError, ValueError, AttributeError):
            ours = False
        if document.is_symlink() or not ours:
            raise OutputDirError(f"{document}: not written by export-nuplan (format is not {EXPORT_FORMAT}); "
                                 "--overwrite replaces only an earlier export, so choose another --out")


def _prepare(out: Path, overwrite: bool, split_dir: str) -> tuple[Path, Path]:
    """The (logs, maps) directories of the export, created empty with their markers. Call under the lock."""
    where = f"{out}: export directory"
    logs_dir = inside(out, f"splits/{split_dir}", where, OutputDirError)  # a symlink out of OUT is refused
    maps_dir = inside(out, "maps", where, OutputDirError)
    if directory_entries(out):
        if not overwrite:
            raise OutputDirError(f"{out}: not empty; choose another --out or pass --overwrite")
        _refuse_foreign(out, (logs_dir, maps_dir))  # all checked before anything is deleted
        try:
            for directory in (logs_dir, maps_dir):
                if directory.exists():
                    shutil.rmtree(directory)
            (out / EXPORT_FILE).unlink(missing_ok=True)
        except OSError as exc:
            raise OutputDirError(f"{out}: cannot remove the earlier export ({exc.strerror or exc})") from None
    for directory in (logs_dir, maps_dir):
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputDirError(f"{directory}: cannot create ({exc.strerror or exc})") from None
        atomic_write_json(directory / EXPORT_MARKER, {"format": EXPORT_FORMAT})
    return logs_dir, maps_dir


@dataclass(frozen=True)
class ExportOptions:
    """What an export writes, beyond the dataset. Frozen; validated on construction.

    Attributes:
        split_dir: the directory under OUT/splits the logs go to (nuPlan: mini, trainval, test); a safe
            directory name.
        map_storage: the CRS the map layers are stored in (`map_layers.MAP_STORAGE_CRS`: "utm", or "lonlat" as
            the released nuPlan maps are said to be, which makes a round trip go through the reader's
            reprojection).
    """

    split_dir: str = "mini"
    map_storage: MapStorage = "utm"

    def __post_init__(self) -> None:
        check_name(self.split_dir, "--split-dir", ConfigError)
        if self.map_storage not in MAP_STORAGE_CRS:
            raise ConfigError(f"--map-storage: must be one of {', '.join(MAP_STORAGE_CRS)}, got {self.map_storage!r}")


def export_nuplan(data: str | Path, out_dir: str | Path, options: ExportOptions = ExportOptions(), *,
                  overwrite: bool = False, on_scenario: Callable[[str], None] | None = None,
                  executor: ExecutorName | Executor = "sequential", workers: int | None = None) -> dict[str, Any]:
    """Export every scenario of the dataset at `data` to nuPlan's layout under `out_dir`.

    Args:
        data: a tiwm dataset directory.
        out_dir: the export root (created).
        options: the split directory and the map storage.
        overwrite: replace an earlier export in `out_dir` (one whose directories carry EXPORT_MARKER).
        on_scenario: called with each scenario id once its log is written (progress).
        executor: where the parts and maps are written: "sequential" (this process; the default here,
            the command line's is "local"), "local", "ray", or an Executor instance.
        workers: tasks in parallel for "local" / "ray".

    Returns:
        the tiwm-export.json document.

    Raises:
        OutputDirError: `out_dir` is not empty (and not `overwrite`), holds directories an export did not
            write, is locked by another process, or cannot be written.
        DatasetError: the dataset cannot be read, or a log name, map name, map version or scenario id in
            it is not a safe file name. SourceError / ScenarioError: a scenario or map feature nuPlan's
            format cannot hold (the message names it).
    """
    runner = get_executor(executor, workers) if isinstance(executor, str) else executor
    dataset = open_dataset(data)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"{out}: exists and is not a directory")
    with exclusive_lock(out):
        logs_dir, maps_dir = _prepare(out, overwrite, options.split_dir)
        return _export(_ExportRun(dataset, out, logs_dir, maps_dir, options, on_scenario), runner)


@dataclass(frozen=True)
class _ExportRun:
    """One export, once OUT is locked and prepared: what it reads, where it writes, how."""

    dataset: Dataset
    out: Path
    logs_dir: Path
    maps_dir: Path
    options: ExportOptions
    on_scenario: Callable[[str], None] | None


def _scenario_paths(dataset: Dataset, scenario: Scenario, logs_dir: Path, maps_dir: Path) -> tuple[Path, Path]:
    """Where a scenario's log and its map go; DatasetError naming the field if a name is not a safe file name."""
    meta = scenario.meta
    where = f"{dataset.path}: scenario {meta.scenario_id!r}"
    for name in ("scenario_id", "log_name", "map_name", "map_version"):
        check_name(getattr(meta, name), f"{where}: {name}", DatasetError)
    log_path = inside(logs_dir, f"{log_file_name(scenario)}.db", f"{where}: log file", DatasetError)
    map_path = inside(maps_dir, f"{meta.map_name}/{meta.map_version}/map.gpkg", f"{where}: map file", DatasetError)
    return log_path, map_path


@dataclass(frozen=True)
class PartExport:
    """What one part's task returns: its logs' index entries, its maps and their features (first copy of
    each, in the order the part's scenarios hold them) and the part's scenario ids (in order)."""

    part_index: int
    logs: dict[str, dict[str, str]]
    maps: dict[str, tuple[dict[str, Any], str]]  # map name -> ({"version", "location"}, map path)
    features: dict[str, dict[tuple[str, str], MapFeature]]
    scenario_ids: list[str]


def export_part(dataset_path: str, part_index: int, logs_dir: str, maps_dir: str) -> PartExport:
    """Write the log of every scenario of one dataset part (a task: it runs wherever the executor puts it)."""
    dataset = open_dataset(dataset_path)
    logs: dict[str, dict[str, str]] = {}
    maps: dict[str, tuple[dict[str, Any], str]] = {}
    features: dict[str, dict[tuple[str, str], MapFeature]] = {}
    scenario_ids = []
    for scenario in scenarios_from_tables(dataset.read_part(part_index)):
        meta = scenario.meta
        log_path, map_path = _scenario_paths(dataset, scenario, Path(logs_dir), Path(maps_dir))
        write_scenario_log(log_path, scenario, epsg=SYNTHETIC_EPSG)
        logs[log_path.stem] = {"scenario_id": meta.scenario_id, "split": meta.split, "map_name": meta.map_name}
        merged = features.setdefault(meta.map_name, {})
        for feature in scenario.map_features:
            merged.setdefault((feature.layer, feature.feature_id), feature)  # write_map_gpkg checks copies agree
        maps.setdefault(meta.map_name, ({"version": meta.map_version, "location": meta.location}, str(map_path)))
        scenario_ids.append(meta.scenario_id)
    return PartExport(part_index, logs, maps, features, scenario_ids)


def _write_map(path: str, features: list[MapFeature], epsg: int, storage: MapStorage) -> str:
    """Write one map.gpkg (a task)."""
    directory = Path(path).parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{directory}: cannot create ({exc.strerror or exc})") from None
    write_map_gpkg(path, features, utm_epsg=epsg, storage=storage)
    return path


def _export_task(kind: str, *args: Any) -> PartExport | None:
    """One task of the export: a part's logs ("part": `export_part`) or one map ("map": `_write_map`)."""
    if kind == "part":
        return export_part(*args)
    _write_map(*args)
    return None


def _task_label(args: tuple[Any, ...]) -> str:
    return f"export of part {args[2]}" if args[0] == "part" else f"map {args[1]}"


def _maps_ending_at(dataset: Dataset) -> dict[int, list[str]]:
    """Part index -> the maps no later part uses (their last scenario is in it), from the map_name column of each
    part's scenarios table alone. The files are checked as every read of the dataset checks them, then read as
    single Parquet files: `Dataset.read_file` goes through pyarrow.dataset, whose import (it brings pandas) would
    add ~50 MB to the driver, which otherwise reads no table."""
    dataset.verify(("scenarios",))
    last: dict[str, int] = {}
    for k, path in enumerate(dataset.table_files("scenarios")):
        try:
            names = pq.ParquetFile(path).read(columns=["map_name"]).column("map_name").to_pylist()
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(f"{path}: not a readable Parquet file ({' '.join(str(exc).split())})") from None
        for name in names:
            last[name] = k
    ending: dict[int, list[str]] = {}
    for name, k in last.items():
        ending.setdefault(k, []).append(name)
    return ending


class _MapMerger:
    """The driver's side of the export stream: merges the parts' results in part order and queues each map's
    write as soon as the last part that uses it is merged, so the driver holds only the maps still open."""

    def __init__(self, run: _ExportRun) -> None:
        self.run = run
        self.features: dict[str, dict[tuple[str, str], MapFeature]] = {}  # the maps not yet handed to a write
        self.maps: dict[str, dict[str, Any]] = {}
        self.map_paths: dict[str, Path] = {}
        self.logs: dict[str, dict[str, str]] = {}
        self.waiting: dict[int, PartExport] = {}
        self.next_part = 0
        self.ending = _maps_ending_at(run.dataset)
        self.writes: deque[tuple[Any, ...]] = deque()  # ("map", path, features, epsg, storage) of complete maps

    def tasks(self) -> Iterator[tuple[Any, ...]]:
        # The executor draws a task as a worker frees up: the writes of the maps completed by then go first.
        run = self.run
        for k in range(run.dataset.num_parts):
            while self.writes:
                yield self.writes.popleft()
            yield ("part", str(run.dataset.path), k, str(run.logs_dir), str(run.maps_dir))
        while self.writes:
            yield self.writes.popleft()

    def complete(self, name: str) -> None:
        """Queue the write of map `name`, with its features in merge order."""
        self.writes.append(("map", str(self.map_paths[name]), list(self.features.pop(name).values()), SYNTHETIC_EPSG,
                            self.run.options.map_storage))

    def add(self, result: PartExport) -> None:
        """Take one part's result; merge every part that is now next in part order."""
        if self.run.on_scenario is not None:
            for scenario_id in result.scenario_ids:
                self.run.on_scenario(scenario_id)
        self.waiting[result.part_index] = result
        while self.next_part in self.waiting:  # merged in part order: the first copy of a feature is the dataset's
            self._merge(self.waiting.pop(self.next_part))
            for name in self.ending.get(self.next_part, ()):
                if name in self.features:
                    self.complete(name)
            self.next_part += 1

    def _merge(self, part: PartExport) -> None:
        self.logs.update(part.logs)
        for name, part_features in part.features.items():
            merged = self.features.setdefault(name, {})
            for key, feature in part_features.items():
                merged.setdefault(key, feature)
        for name, (entry, path) in part.maps.items():
            self.maps.setdefault(name, entry)
            self.map_paths.setdefault(name, Path(path))


def _export(run: _ExportRun, runner: Executor) -> dict[str, Any]:
    merger = _MapMerger(run)
    for result in runner.map_unordered(_export_task, merger.tasks(), label=_task_label):
        if result is not None:  # None: a map written
            merger.add(result)
    for name in list(merger.features):  # none, unless the map_name columns missed one: it decides when, not what
        merger.complete(name)
    maps = merger.maps
    config = run.dataset.build_config
    if config.get("source") == "synthetic":
        from tiwm_data.synthetic.config import SyntheticConfig
        from tiwm_data.synthetic.log import city_frame_rotation_rad

        synthetic_config = SyntheticConfig.from_dict(config)
        for name, entry in maps.items():
            entry["frame_rotation_rad"] = city_frame_rotation_rad(synthetic_config, name)
    index = {name: entry["version"] for name, entry in maps.items()}
    for location, (version, epsg) in NUPLAN_LOCATIONS.items():
        if location not in index:
            merger.writes.append(("map", str(run.maps_dir / location / version / "map.gpkg"), [], epsg,
                                  run.options.map_storage))
            index[location] = version
    # The writes the stream above had no turn left for (the maps of its last parts), and the empty maps.
    for _ in runner.map_unordered(_export_task, merger.writes, label=_task_label):
        pass
    # Vector layers only: nuPlan reads "layers" for raster layers, which an export has none of.
    atomic_write_json(run.maps_dir / MAPS_INDEX_FILE,
                      {name: {"version": version, "layers": {}} for name, version in sorted(index.items())})
    document = {
        "format": EXPORT_FORMAT,
        "source_dataset": {"path": str(run.dataset.path), "content_hash": run.dataset.content_hash},
        "split_dir": run.options.split_dir, "epsg": SYNTHETIC_EPSG, "map_storage": run.options.map_storage,
        "logs": dict(sorted(merger.logs.items())), "maps": dict(sorted(maps.items())),
    }
    atomic_write_json(run.out / EXPORT_FILE, document)
    return document

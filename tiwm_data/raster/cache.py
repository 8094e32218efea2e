"""Building the raster cache (`tiwm-data raster`): every dataset part rasterized as a task of an
executor into one cache part, with a marker a resume checks, then cache.json. The format and the
reader are `cache_format`.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from tiwm_data.core.errors import DatasetError, OutputDirError
from tiwm_data.dataset.manifest import (
    CACHE_MANIFEST,
    CACHE_MARKERS_DIR,
    MARKER_FILE_PATTERN,
    PART_FILE_PATTERN,
    RASTER_CACHE_TREE,
)
from tiwm_data.dataset.reader import Dataset, open_dataset
from tiwm_data.dataset.samples import SampleSpec
from tiwm_data.dataset.tables import scenarios_from_tables
from tiwm_data.executors.base import Executor
from tiwm_data.executors.factory import ExecutorName, get_executor
from tiwm_data.raster.cache_format import (
    CACHE_ROOT,
    CACHE_VERSION,
    CacheManifest,
    RasterCache,
    cache_path,
    cache_schema,
    cached_views,
    encode_frame,
    encoding_for,
    read_cache_manifest,
    spec_dict,
    symlink_problem,
)
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.rasterize import ScenarioRasterizer
from tiwm_data.storage.locking import exclusive_lock
from tiwm_data.storage.writer import (
    FileRecord,
    atomic_write_bytes,
    atomic_write_json,
    discard_unfinished,
    is_temp_name,
    part_file_name,
    sha256_file,
)


def _part_metadata(config: RasterConfig, frame_shape: tuple[int, ...], frame_dtype: str) -> dict[bytes, bytes]:
    return {b"tiwm.raster_cache_version": CACHE_VERSION.encode(),
            b"tiwm.raster_config_hash": config.config_hash().encode(),
            b"tiwm.frame_shape": ",".join(map(str, frame_shape)).encode(), b"tiwm.frame_dtype": frame_dtype.encode(),
            b"tiwm.encoding": encoding_for(config).encode()}


def _marker_path(root: Path, part_index: int) -> Path:
    return root / CACHE_MARKERS_DIR / f"part-{part_index:05d}.json"


def _made_for(dataset: Dataset, config: RasterConfig, spec: SampleSpec) -> dict[str, Any]:
    """What a cache part and its marker must have been made for, to be used for this run."""
    return {"raster_config_hash": config.config_hash(), "dataset_content_hash": dataset.content_hash,
            "sample_spec": spec_dict(spec)}


def cache_part(dataset_root: str, config: RasterConfig, part_index: int, spec: SampleSpec) -> FileRecord:
    """Rasterize the sample frames of one dataset part, write its cache file, then its marker (in a worker)."""
    dataset = open_dataset(dataset_root)
    root = cache_path(dataset_root, config)
    target = root / part_file_name(part_index)
    ids, frames, views, blobs = [], [], [], []
    encoding = encoding_for(config)
    frame_shape, frame_dtype = None, None
    for scenario in scenarios_from_tables(dataset.read_part(part_index)):
        wanted, seen_from = cached_views(scenario.meta.num_frames, spec, config)
        rasters = ScenarioRasterizer(scenario, config).frames(wanted, seen_from)
        frame_shape, frame_dtype = tuple(rasters.shape[1:]), str(rasters.dtype)
        for frame, view, raster in zip(wanted, seen_from, rasters, strict=True):
            ids.append(scenario.meta.scenario_id)
            frames.append(int(frame))
            views.append(int(view))
            blobs.append(encode_frame(raster, encoding))
    columns = [pa.array(ids, pa.string()), pa.array(frames, pa.int32())]
    if config.history_frame != "own":
        columns.append(pa.array(views, pa.int32()))
    table = pa.table([*columns, pa.array(blobs, pa.binary())], schema=cache_schema(config))
    if frame_shape is not None:
        assert frame_dtype is not None  # set with frame_shape
        table = table.replace_schema_metadata(_part_metadata(config, frame_shape, frame_dtype))
    sink = pa.BufferOutputStream()
    # the blobs are compressed already; a second zstd pass would only cost time
    pq.write_table(table, sink, compression="none", row_group_size=1 << 20)
    data = sink.getvalue().to_pybytes()
    atomic_write_bytes(target, data)
    relative = f"{CACHE_ROOT}/{target.parent.name}/{target.name}"
    record = FileRecord(relative, table.num_rows, len(data), hashlib.sha256(data).hexdigest())
    atomic_write_json(_marker_path(root, part_index), {"record": record.to_dict(), **_made_for(dataset, config, spec)})
    return record


@dataclass(frozen=True)
class CacheResult:
    """Outcome of `build_raster_cache`.

    Attributes:
        path: the cache directory.
        manifest: the written (or existing) cache.json.
        parts_built: parts rasterized by this call.
        parts_reused: parts kept from an interrupted run (or all of them, for a complete cache).
    """

    path: Path
    manifest: CacheManifest
    parts_built: int
    parts_reused: int


def build_raster_cache(dataset_path: str | Path, config: RasterConfig, *,
                       executor: ExecutorName | Executor = "local",
                       workers: int | None = None, overwrite: bool = False, progress: bool = True,
                       spec: SampleSpec = SampleSpec()) -> CacheResult:
    """Cache the rasters of every sample frame of a dataset; resumes an interrupted caching run.

    A cache that is not exactly this one (another dataset version, another raster config or sample
    spec under this name, damaged) is refused unless `overwrite`, which deletes and rebuilds it (only
    if it holds nothing but what tiwm writes there).
    """
    runner = get_executor(executor, workers) if isinstance(executor, str) else executor
    dataset_root = open_dataset(dataset_path).path  # first, so no lock file lands in a non-dataset
    with exclusive_lock(dataset_root):
        return _build_locked(open_dataset(dataset_root), config, runner, overwrite, progress, spec)


def _build_locked(dataset: Dataset, config: RasterConfig, runner: Executor, overwrite: bool, progress: bool,
                  spec: SampleSpec) -> CacheResult:
    root = cache_path(dataset.path, config)
    manifest_file = root / CACHE_MANIFEST
    link = symlink_problem(root)
    if link is not None:
        raise OutputDirError(link)
    if manifest_file.exists() and not overwrite:
        try:
            existing = RasterCache(root, read_cache_manifest(manifest_file))
            problem = existing.mismatch(dataset, config, spec) or existing.size_problem()
        except DatasetError as exc:
            problem = str(exc)
        if problem is None:
            return CacheResult(root, existing.manifest, 0, len(existing.manifest.parts))
        raise OutputDirError(f"{root}: holds a raster cache that cannot be used ({problem}); "
                             "pass --overwrite to rebuild it")
    if overwrite and root.is_dir():
        foreign = RASTER_CACHE_TREE.foreign_entry(root)
        if foreign is not None:
            raise OutputDirError(f"{root}: holds {foreign.relative_to(root)}, which tiwm did not write; "
                                 "refusing to delete the cache even with --overwrite")
        RASTER_CACHE_TREE.delete_contents(root)
    try:
        (root / CACHE_MARKERS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{root}: cannot create the raster cache ({exc.strerror or exc})") from None
    made_for = _made_for(dataset, config, spec)
    records = _collect_cached(root, dataset.num_parts, made_for)
    reused = len(records)
    todo = [k for k in range(dataset.num_parts) if k not in records]
    tasks = [(str(dataset.path), config, k, spec) for k in todo]
    results = runner.map_unordered(cache_part, tasks, label=lambda args: f"raster cache part {args[2]}")
    with tqdm(total=dataset.num_parts, initial=reused, unit="part", desc="rasters", disable=not progress) as bar:
        try:
            for record in results:
                records[int(Path(record.path).stem.split("-")[1])] = record
                bar.update(1)
        except BaseException:
            close = getattr(results, "close", None)
            if close is not None:
                close()  # waits for running workers, so nothing writes while we clean up
            discard_unfinished(todo, lambda k: [root / part_file_name(k), _marker_path(root, k)],
                               lambda k: _verified_marker(root, k, made_for) is not None)
            raise
    manifest = CacheManifest(CACHE_VERSION, config.to_dict(), config.config_hash(), dataset.content_hash,
                             dataset.schema_version, spec_dict(spec), encoding_for(config), config.shape,
                             str(config.dtype), tuple(records[k] for k in range(dataset.num_parts)))
    atomic_write_json(manifest_file, manifest.to_dict())
    shutil.rmtree(root / CACHE_MARKERS_DIR, ignore_errors=True)
    return CacheResult(root, manifest, len(todo), reused)


def _verified_marker(root: Path, part_index: int, made_for: dict[str, Any]) -> FileRecord | None:
    """The record of a finished part if its marker was made for this run's config, dataset and spec
    and the part file has the recorded bytes (a resume adopts nothing else)."""
    try:
        document = json.loads(_marker_path(root, part_index).read_text(encoding="utf-8"))
        record = FileRecord.from_dict(document["record"])
        if any(document[key] != value for key, value in made_for.items()):
            return None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, TypeError, KeyError):
        return None
    file = root / part_file_name(part_index)
    if record.path != f"{CACHE_ROOT}/{root.name}/{file.name}" or file.is_symlink() or not file.is_file():
        return None
    if file.stat().st_size != record.num_bytes or sha256_file(file) != record.sha256:
        return None
    return record


def _collect_cached(root: Path, num_parts: int, made_for: dict[str, Any]) -> dict[int, FileRecord]:
    """Parts of an interrupted run that can be reused; deletes the other parts, markers and temp files."""
    records: dict[int, FileRecord] = {}
    for k in range(num_parts):
        record = _verified_marker(root, k, made_for)
        if record is not None:
            records[k] = record
    for directory, pattern in ((root, PART_FILE_PATTERN), (root / CACHE_MARKERS_DIR, MARKER_FILE_PATTERN)):
        for item in directory.iterdir():
            if item.is_symlink() or not item.is_file():
                continue
            if is_temp_name(item.name) or pattern.fullmatch(item.name) and int(item.name[5:10]) not in records:
                item.unlink()
    return records

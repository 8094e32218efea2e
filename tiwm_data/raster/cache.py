"""The raster cache: every frame that a sample uses, rasterized once, stored as compressed Parquet.

Layout, inside the dataset directory:

    rasters/<layout>-<config hash[:12]>/
        cache.json              format, cache version, raster config and its full hash, the
                                dataset's content hash and schema version, the frame shape and
                                encoding, per-part rows/size/sha256
        part-NNNNN.parquet      one row per (scenario_id, frame_index), part k of the dataset
        _parts/part-NNNNN.json  while a run is in progress: the record of each finished part, with
                                the config and dataset it was made for

Each row's `raster_zstd` is one frame, encoded losslessly and zstd-compressed on its own (so a
loader can keep a whole cache compressed in memory and decode single frames):
- encoding "packbits" (binary layers, tiwm6): `numpy.packbits` of the uint8 {0, 1} array in C order;
- encoding "halves" (nuplan4, values {0, 0.5, 1}): the array times 2 as uint8.
`frame_shape`, `frame_dtype` and `encoding` are in cache.json and in every part's footer. To read a
frame without tiwm: zstd-decompress, then unpackbits (or divide by 2) and reshape.

A run holds the lock of the dataset directory (a build or another raster run into it is refused).
Parts are written atomically; a run that is interrupted resumes from the parts whose marker matches
this config, this dataset and the part's bytes, and gives the same bytes. A cache is used only if its
cache.json matches the whole raster config, the sample spec and the dataset's content hash, and each
part's sha256 is checked as it is loaded. Only the frames samples read are cached (20 of the 241
frames of a 12 s scenario).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from tiwm_data.dataset import (
    CACHE_MANIFEST,
    CACHE_MARKERS_DIR,
    MARKER_FILE_PATTERN,
    PART_FILE_PATTERN,
    RASTER_CACHE_TREE,
    RASTERS_DIR_NAME,
    Dataset,
    file_record,
    open_dataset,
    part_path,
    require_field,
)
from tiwm_data.errors import ConfigError, DatasetError, OutputDirError
from tiwm_data.executors import Executor, get_executor
from tiwm_data.integrity import read_parquet, size_problem, verify_file
from tiwm_data.locking import exclusive_lock
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.rasterize import ScenarioRasterizer
from tiwm_data.samples import SampleSpec, input_frame_indices, sample_anchor_frames
from tiwm_data.tables import scenarios_from_tables
from tiwm_data.writer import (
    FileRecord,
    atomic_write_bytes,
    atomic_write_json,
    discard_unfinished,
    is_temp_name,
    part_file_name,
    sha256_file,
)

CACHE_ROOT: Final[str] = RASTERS_DIR_NAME
CACHE_FORMAT: Final[str] = "tiwm-raster-cache"
CACHE_VERSION: Final[str] = "1.0.0"
_REPAIR: Final[str] = "re-run `tiwm-data raster --overwrite` to rebuild the cache"
_CODEC = pa.Codec("zstd", compression_level=3)
_SCHEMA = pa.schema([("scenario_id", pa.string()), ("frame_index", pa.int32()), ("raster_zstd", pa.binary())])


def cache_path(dataset_root: str | Path, config: RasterConfig) -> Path:
    """Where the cache of `config` lives; the config hash names it."""
    return Path(dataset_root) / CACHE_ROOT / f"{config.layout}-{config.config_hash()[:12]}"


def cached_frames(num_frames: int, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Frames any sample of a scenario reads: its 4 history frames and the frame at t + step."""
    return np.unique(input_frame_indices(sample_anchor_frames(num_frames, spec), spec))


def encoding_for(config: RasterConfig) -> str:
    return "packbits" if config.layout == "tiwm6" else "halves"


def encode_frame(frame: np.ndarray, encoding: str) -> bytes:
    """Lossless, compressed bytes of one raster frame."""
    if encoding == "packbits":
        raw = np.packbits(frame.reshape(-1)).tobytes()
    else:
        raw = np.round(frame * 2.0).astype(np.uint8).tobytes()
    return _CODEC.compress(raw, asbytes=True)


def decode_frames(blobs: list[bytes], encoding: str, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `encode_frame` for several frames at once: (len(blobs), *shape), uint8 {0, 1}
    for "packbits", float32 for "halves". One output allocation: loaders call this per sample."""
    count = int(np.prod(shape))
    if encoding == "packbits":
        packed = b"".join(_CODEC.decompress(b, decompressed_size=(count + 7) // 8, asbytes=True) for b in blobs)
        if count % 8 == 0:
            return np.unpackbits(np.frombuffer(packed, np.uint8)).reshape(len(blobs), *shape)
        frames = np.frombuffer(packed, np.uint8).reshape(len(blobs), -1)
        return np.unpackbits(frames, axis=1, count=count).reshape(len(blobs), *shape)
    raw = b"".join(_CODEC.decompress(b, decompressed_size=count, asbytes=True) for b in blobs)
    return (np.frombuffer(raw, np.uint8).astype(np.float32) * 0.5).reshape(len(blobs), *shape)


def packed_frames(blobs: list[bytes], shape: tuple[int, ...]) -> np.ndarray:
    """"packbits" frames without unpacking: uint8 (len(blobs), C, H, W // 8), bits MSB first along W
    (what `numpy.packbits(frame, axis=-1)` gives; W must be a multiple of 8)."""
    count = int(np.prod(shape))
    if shape[-1] % 8:
        raise ValueError(f"packed frames need a width that is a multiple of 8, got shape {shape}")
    packed = b"".join(_CODEC.decompress(b, decompressed_size=count // 8, asbytes=True) for b in blobs)
    return np.frombuffer(packed, np.uint8).reshape(len(blobs), *shape[:-1], shape[-1] // 8).copy()


def _part_metadata(config: RasterConfig, frame_shape: tuple[int, ...], frame_dtype: str) -> dict[bytes, bytes]:
    return {b"tiwm.raster_cache_version": CACHE_VERSION.encode(),
            b"tiwm.raster_config_hash": config.config_hash().encode(),
            b"tiwm.frame_shape": ",".join(map(str, frame_shape)).encode(), b"tiwm.frame_dtype": frame_dtype.encode(),
            b"tiwm.encoding": encoding_for(config).encode()}


def _spec_dict(spec: SampleSpec) -> dict[str, Any]:
    return {"history_frames": spec.history_frames, "future_steps": spec.future_steps, "step_s": spec.step_s,
            "stride_s": spec.stride_s}


def _marker_path(root: Path, part_index: int) -> Path:
    return root / CACHE_MARKERS_DIR / f"part-{part_index:05d}.json"


def _made_for(dataset: Dataset, config: RasterConfig, spec: SampleSpec) -> dict[str, Any]:
    """What a cache part and its marker must have been made for, to be used for this run."""
    return {"raster_config_hash": config.config_hash(), "dataset_content_hash": dataset.content_hash,
            "sample_spec": _spec_dict(spec)}


def cache_part(dataset_root: str, config: RasterConfig, part_index: int, spec: SampleSpec) -> FileRecord:
    """Rasterize the sample frames of one dataset part, write its cache file, then its marker (in a worker)."""
    dataset = open_dataset(dataset_root)
    root = cache_path(dataset_root, config)
    target = root / part_file_name(part_index)
    ids, frames, blobs = [], [], []
    encoding = encoding_for(config)
    frame_shape, frame_dtype = None, None
    for scenario in scenarios_from_tables(dataset.read_part(part_index)):
        wanted = cached_frames(scenario.meta.num_frames, spec)
        rasters = ScenarioRasterizer(scenario, config).frames(wanted)
        frame_shape, frame_dtype = tuple(rasters.shape[1:]), str(rasters.dtype)
        for frame, raster in zip(wanted, rasters):
            ids.append(scenario.meta.scenario_id)
            frames.append(int(frame))
            blobs.append(encode_frame(raster, encoding))
    table = pa.table([pa.array(ids, pa.string()), pa.array(frames, pa.int32()), pa.array(blobs, pa.binary())],
                     schema=_SCHEMA)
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
    path: Path
    manifest: dict[str, Any]
    parts_built: int
    parts_reused: int


def build_raster_cache(dataset_path: str | Path, config: RasterConfig, *, executor: str | Executor = "local",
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
    link = _symlink_problem(root)
    if link is not None:
        raise OutputDirError(link)
    if manifest_file.exists() and not overwrite:
        try:
            existing = RasterCache(root, read_cache_manifest(manifest_file))
            problem = existing.mismatch(dataset, config, spec) or existing.size_problem()
        except DatasetError as exc:
            problem = str(exc)
        if problem is None:
            return CacheResult(root, existing.manifest, 0, len(existing.manifest["parts"]))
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
    manifest = {
        "format": CACHE_FORMAT,
        "cache_version": CACHE_VERSION,
        "raster_config": config.to_dict(),
        "raster_config_hash": config.config_hash(),
        "dataset_content_hash": dataset.content_hash,
        "dataset_schema_version": dataset.schema_version,
        "sample_spec": _spec_dict(spec),
        "encoding": encoding_for(config),
        "frame_shape": list(config.shape),
        "frame_dtype": str(config.dtype),
        "parts": [records[k].to_dict() for k in range(dataset.num_parts)],
    }
    atomic_write_json(manifest_file, manifest)
    shutil.rmtree(root / CACHE_MARKERS_DIR, ignore_errors=True)
    return CacheResult(root, manifest, len(todo), reused)


def _symlink_problem(root: Path) -> str | None:
    """Why the cache directory `root` must not be used: rasters/ or itself is a symlink (reading or
    writing through it would leave the dataset). None: it may."""
    for directory in (root.parent, root):
        if directory.is_symlink():
            return f"{directory}: is a symbolic link; a raster cache is read and written only inside the dataset"
    return None


def _verified_marker(root: Path, part_index: int, made_for: dict[str, Any]) -> FileRecord | None:
    """The record of a finished part if its marker was made for this run's config, dataset and spec
    and the part file has the recorded bytes (a resume adopts nothing else)."""
    try:
        document = json.loads(_marker_path(root, part_index).read_text(encoding="utf-8"))
        record = file_record(document["record"])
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


def read_cache_manifest(path: Path) -> dict[str, Any]:
    """Parse and check a cache.json: format, version, field types, and part paths of our layout that
    stay inside the dataset (DatasetError naming the file and field)."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{path}: not a readable raster cache manifest ({type(exc).__name__}: {exc})") from None
    if not isinstance(document, dict) or document.get("format") != CACHE_FORMAT:
        raise DatasetError(f"{path}: not a tiwm raster cache manifest (format is not {CACHE_FORMAT!r})")
    if str(document.get("cache_version", "")).split(".")[0] != CACHE_VERSION.split(".")[0]:
        raise DatasetError(f"{path}: raster cache version {document.get('cache_version')} is incompatible "
                           f"with this tiwm (cache version {CACHE_VERSION})")
    where = str(path)
    for key, kind in (("raster_config", dict), ("raster_config_hash", str), ("dataset_content_hash", str),
                      ("sample_spec", dict), ("encoding", str), ("frame_shape", list), ("frame_dtype", str)):
        require_field(document, key, kind, where)
    dataset_root, cache_dir = path.parents[2], path.parent.name
    for i, part in enumerate(require_field(document, "parts", list, where)):
        part_where = f"{where}: field parts[{i}]"
        if not isinstance(part, dict):
            raise DatasetError(f"{part_where}: must be an object")
        for part_key, part_kind in (("path", str), ("num_rows", int), ("num_bytes", int), ("sha256", str)):
            require_field(part, part_key, part_kind, part_where)
        part_path(dataset_root, part["path"], f"{CACHE_ROOT}/{cache_dir}/{part_file_name(i)}", f"{part_where}.path")
    return document


@dataclass(frozen=True)
class RasterCache:
    """An opened, complete cache of one raster config for one dataset (its manifest checked by
    `read_cache_manifest`; its parts checked as they are loaded)."""

    path: Path
    manifest: dict[str, Any]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.manifest["frame_shape"])

    @property
    def encoding(self) -> str:
        return str(self.manifest["encoding"])

    def part_records(self) -> list[FileRecord]:
        return [file_record(p) for p in self.manifest["parts"]]

    def part_files(self) -> list[Path]:
        return [self.path.parents[1] / record.path for record in self.part_records()]

    def mismatch(self, dataset: Dataset, config: RasterConfig, spec: SampleSpec) -> str | None:
        """Why this cache is not the cache of `config` and `spec` for `dataset` (None: it is).

        The whole config is compared, not only the name: a cache of another config (a resolution, a
        layer value) copied or renamed under this name is never used.
        """
        found = self.manifest
        if found["dataset_content_hash"] != dataset.content_hash:
            return (f"raster cache is stale (made for dataset {found['dataset_content_hash'][:12]}, this is "
                    f"{dataset.content_hash[:12]})")
        expected = {"raster_config": config.to_dict(), "raster_config_hash": config.config_hash(),
                    "sample_spec": _spec_dict(spec), "encoding": encoding_for(config),
                    "frame_shape": list(config.shape), "frame_dtype": str(config.dtype)}
        for key, value in expected.items():
            if found[key] != value:
                return f"field {key} is {found[key]!r}, not {value!r} as requested"
        if len(found["parts"]) != dataset.num_parts:
            return f"field parts has {len(found['parts'])} entries, the dataset {dataset.num_parts} parts"
        return None

    def size_problem(self) -> str | None:
        """The first part that is missing or of another size than recorded (None: all are there)."""
        for record, file in zip(self.part_records(), self.part_files()):
            problem = size_problem(file, record, CACHE_MANIFEST)  # no hash: validate and loading do that
            if problem is not None:
                return problem
        return None

    def read_part(self, part_index: int, *, recheck: bool = False) -> pa.Table:
        """One part, checked against cache.json (size, sha256, rows) and the cache schema."""
        record, file = self.part_records()[part_index], self.part_files()[part_index]
        table = read_parquet(file, record, CACHE_MANIFEST, recheck=recheck, repair=_REPAIR)
        if not table.schema.equals(_SCHEMA, check_metadata=False):
            raise DatasetError(f"{file}: columns {table.schema.names} are not a raster cache part's {_SCHEMA.names}")
        return table

    def verify(self) -> None:
        """Check the sha256 of every part not yet checked by this process (DatasetError naming the file)."""
        for record, file in zip(self.part_records(), self.part_files()):
            verify_file(file, record, CACHE_MANIFEST, repair=_REPAIR)

    def load(self) -> tuple[dict[tuple[str, int], int], list[bytes]]:
        """Every frame's compressed blob and an index (scenario_id, frame_index) -> position."""
        index: dict[tuple[str, int], int] = {}
        blobs: list[bytes] = []
        for part_index in range(len(self.manifest["parts"])):
            table = self.read_part(part_index)
            for sid, frame, blob in zip(table["scenario_id"].to_pylist(), table["frame_index"].to_pylist(),
                                        table["raster_zstd"].to_pylist()):
                index[(sid, frame)] = len(blobs)
                blobs.append(blob)
        return index, blobs

    def part_of_blob(self, position: int) -> Path:
        """The part file that holds blob `position` of `load()` (for error messages)."""
        for record, file in zip(self.part_records(), self.part_files()):
            if position < record.num_rows:
                return file
            position -= record.num_rows
        return self.path

    def validate(self) -> list[str]:
        """Problems found (empty when the cache is intact): checksums, sizes, config hash."""
        problems = []
        for part_index, file in enumerate(self.part_files()):
            try:
                table = self.read_part(part_index, recheck=True)
            except DatasetError as exc:
                problems.append(f"{exc} (raster cache part)")
                continue
            meta = table.schema.metadata or {}
            if table.num_rows and meta.get(b"tiwm.raster_config_hash", b"").decode(errors="replace") != \
                    self.manifest["raster_config_hash"]:
                problems.append(f"{file}: tiwm.raster_config_hash does not match {CACHE_MANIFEST}")
        try:
            expected = cache_path(self.path.parents[1], RasterConfig.from_dict(self.manifest["raster_config"]))
        except (ConfigError, TypeError) as exc:
            problems.append(f"{self.path / CACHE_MANIFEST}: field raster_config is not a raster config ({exc})")
        else:
            if expected.name != self.path.name:
                problems.append(f"{self.path}: directory name does not match the raster config hash")
        return problems


def open_raster_cache(dataset: Dataset, config: RasterConfig, spec: SampleSpec = SampleSpec()) -> RasterCache | None:
    """The complete cache of `config` and `spec` for this dataset, or None if there is none.

    Raises DatasetError if a cache is there but cannot be used: stale (made from another dataset
    version), of another config or spec, or with a broken cache.json.
    """
    root = cache_path(dataset.path, config)
    manifest_file = root / CACHE_MANIFEST
    link = _symlink_problem(root)
    if link is not None:
        raise DatasetError(link)
    if not manifest_file.exists():
        return None
    cache = RasterCache(root, read_cache_manifest(manifest_file))
    problem = cache.mismatch(dataset, config, spec)
    if problem is not None:
        raise DatasetError(f"{manifest_file}: {problem}; re-run `tiwm-data raster --overwrite`")
    return cache


def validate_raster_caches(dataset: Dataset) -> tuple[list[str], list[str]]:
    """(names of the caches checked, problems) for every raster cache inside a dataset directory."""
    names: list[str] = []
    problems: list[str] = []
    for manifest_file in sorted((dataset.path / CACHE_ROOT).glob(f"*/{CACHE_MANIFEST}")):
        names.append(manifest_file.parent.name)
        link = _symlink_problem(manifest_file.parent)
        if link is not None:
            problems.append(link)
            continue
        try:
            cache = RasterCache(manifest_file.parent, read_cache_manifest(manifest_file))
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        problems.extend(cache.validate())
        if cache.manifest["dataset_content_hash"] != dataset.content_hash:
            problems.append(f"{manifest_file}: field dataset_content_hash is not this dataset's "
                            "(stale cache: re-run `tiwm-data raster --overwrite`)")
    return names, problems

"""The raster cache: every frame that a sample uses, rasterized once, stored as compressed Parquet.

Layout, inside the dataset directory:

    rasters/<layout>-<config hash[:12]>/
        cache.json              format, cache version, raster config and its full hash, the
                                dataset's content hash and schema version, the frame shape and
                                encoding, per-part rows/size/sha256
        part-NNNNN.parquet      one row per (scenario_id, frame_index), part k of the dataset

Each row's `raster_zstd` is one frame, encoded losslessly and zstd-compressed on its own (so a
loader can keep a whole cache compressed in memory and decode single frames):
- encoding "packbits" (binary layers, tiwm6): `numpy.packbits` of the uint8 {0, 1} array in C order;
- encoding "halves" (nuplan4, values {0, 0.5, 1}): the array times 2 as uint8.
`frame_shape`, `frame_dtype` and `encoding` are in cache.json and in every part's footer. To read a
frame without tiwm: zstd-decompress, then unpackbits (or divide by 2) and reshape.

Parts are written atomically; a build that is interrupted resumes from the parts already there and
gives the same bytes. Only the frames samples read are cached (20 of the 241 frames of a 12 s scenario).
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

from tiwm_data.dataset import Dataset, open_dataset
from tiwm_data.errors import DatasetError, OutputDirError
from tiwm_data.executors import Executor, get_executor
from tiwm_data.raster import RasterConfig, ScenarioRasterizer
from tiwm_data.samples import SampleSpec, input_frame_indices, sample_anchor_frames
from tiwm_data.tables import scenarios_from_tables
from tiwm_data.writer import FileRecord, atomic_write_bytes, atomic_write_json, is_temp_name, sha256_file

CACHE_ROOT: Final[str] = "rasters"
CACHE_FORMAT: Final[str] = "tiwm-raster-cache"
CACHE_VERSION: Final[str] = "1.0.0"
CACHE_MANIFEST: Final[str] = "cache.json"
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
    return {b"tiwm.raster_cache_version": CACHE_VERSION.encode(), b"tiwm.raster_config_hash": config.config_hash().encode(),
            b"tiwm.frame_shape": ",".join(map(str, frame_shape)).encode(), b"tiwm.frame_dtype": frame_dtype.encode(),
            b"tiwm.encoding": encoding_for(config).encode()}


def cache_part(dataset_root: str, config: RasterConfig, part_index: int, spec: SampleSpec) -> FileRecord:
    """Rasterize the sample frames of one dataset part and write its cache file (runs in a worker)."""
    dataset = open_dataset(dataset_root)
    target = cache_path(dataset_root, config) / f"part-{part_index:05d}.parquet"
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
        table = table.replace_schema_metadata(_part_metadata(config, frame_shape, frame_dtype))
    sink = pa.BufferOutputStream()
    # the blobs are compressed already; a second zstd pass would only cost time
    pq.write_table(table, sink, compression="none", row_group_size=1 << 20)
    data = sink.getvalue().to_pybytes()
    atomic_write_bytes(target, data)
    relative = f"{CACHE_ROOT}/{target.parent.name}/{target.name}"
    return FileRecord(relative, table.num_rows, len(data), hashlib.sha256(data).hexdigest())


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

    A cache made for another version of the dataset (other content hash) is refused unless
    `overwrite`, which deletes and rebuilds it.
    """
    dataset = open_dataset(dataset_path)
    root = cache_path(dataset.path, config)
    manifest_file = root / CACHE_MANIFEST
    if manifest_file.exists():
        existing = read_cache_manifest(manifest_file)
        if existing["dataset_content_hash"] == dataset.content_hash and not overwrite:
            return CacheResult(root, existing, 0, len(existing["parts"]))
        if not overwrite:
            raise OutputDirError(f"{root}: a raster cache of another version of the dataset is there; "
                                 "pass --overwrite to rebuild it")
        shutil.rmtree(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{root}: cannot create the raster cache ({exc.strerror or exc})") from None
    for leftover in root.iterdir():
        if is_temp_name(leftover.name):
            leftover.unlink()
    done = {int(p.stem.split("-")[1]) for p in root.glob("part-*.parquet")}
    todo = [k for k in range(dataset.num_parts) if k not in done]
    records: dict[int, FileRecord] = {}
    for k in sorted(done):
        path = root / f"part-{k:05d}.parquet"
        records[k] = FileRecord(f"{CACHE_ROOT}/{root.name}/{path.name}", pq.ParquetFile(path).metadata.num_rows,
                                path.stat().st_size, sha256_file(path))
    runner = get_executor(executor, workers) if isinstance(executor, str) else executor
    tasks = [(str(dataset.path), config, k, spec) for k in todo]
    with tqdm(total=dataset.num_parts, initial=len(done), unit="part", desc="rasters", disable=not progress) as bar:
        for record in runner.map_unordered(cache_part, tasks):
            records[int(Path(record.path).stem.split("-")[1])] = record
            bar.update(1)
    first = pq.ParquetFile(root / "part-00000.parquet").schema_arrow.metadata or {}
    manifest = {
        "format": CACHE_FORMAT,
        "cache_version": CACHE_VERSION,
        "raster_config": config.to_dict(),
        "raster_config_hash": config.config_hash(),
        "dataset_content_hash": dataset.content_hash,
        "dataset_schema_version": dataset.schema_version,
        "sample_spec": {"history_frames": spec.history_frames, "future_steps": spec.future_steps,
                        "step_s": spec.step_s, "stride_s": spec.stride_s},
        "encoding": encoding_for(config),
        "frame_shape": [int(v) for v in first.get(b"tiwm.frame_shape", b"").decode().split(",") if v],
        "frame_dtype": first.get(b"tiwm.frame_dtype", b"").decode(),
        "parts": [records[k].to_dict() for k in range(dataset.num_parts)],
    }
    atomic_write_json(manifest_file, manifest)
    return CacheResult(root, manifest, len(todo), len(done))


def read_cache_manifest(path: Path) -> dict[str, Any]:
    try:
        document = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not a readable raster cache manifest ({exc})") from None
    if not isinstance(document, dict) or document.get("format") != CACHE_FORMAT:
        raise DatasetError(f"{path}: not a tiwm raster cache manifest (format is not {CACHE_FORMAT!r})")
    if str(document.get("cache_version", "")).split(".")[0] != CACHE_VERSION.split(".")[0]:
        raise DatasetError(f"{path}: raster cache version {document.get('cache_version')} is incompatible "
                           f"with this tiwm (cache version {CACHE_VERSION})")
    return document


@dataclass
class RasterCache:
    """An opened, complete cache of one raster config for one dataset."""

    path: Path
    manifest: dict[str, Any]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.manifest["frame_shape"])

    @property
    def encoding(self) -> str:
        return str(self.manifest["encoding"])

    def part_files(self) -> list[Path]:
        return [self.path.parents[1] / p["path"] for p in self.manifest["parts"]]

    def load(self) -> tuple[dict[tuple[str, int], int], list[bytes]]:
        """Every frame's compressed blob and an index (scenario_id, frame_index) -> position."""
        index: dict[tuple[str, int], int] = {}
        blobs: list[bytes] = []
        for file in self.part_files():
            table = pq.read_table(file)
            for sid, frame, blob in zip(table["scenario_id"].to_pylist(), table["frame_index"].to_pylist(),
                                        table["raster_zstd"].to_pylist()):
                index[(sid, frame)] = len(blobs)
                blobs.append(blob)
        return index, blobs

    def validate(self) -> list[str]:
        """Problems found (empty when the cache is intact): checksums, sizes, config hash."""
        problems = []
        for record, file in zip(self.manifest["parts"], self.part_files()):
            if not file.exists():
                problems.append(f"{file}: raster cache part missing")
            elif file.stat().st_size != record["num_bytes"] or sha256_file(file) != record["sha256"]:
                problems.append(f"{file}: raster cache part differs from {CACHE_MANIFEST} (truncated or modified)")
            else:
                meta = pq.ParquetFile(file).schema_arrow.metadata or {}
                if meta.get(b"tiwm.raster_config_hash", b"").decode() != self.manifest["raster_config_hash"]:
                    problems.append(f"{file}: tiwm.raster_config_hash does not match {CACHE_MANIFEST}")
        expected = cache_path(self.path.parents[1], RasterConfig.from_dict(self.manifest["raster_config"]))
        if expected.name != self.path.name:
            problems.append(f"{self.path}: directory name does not match the raster config hash")
        return problems


def open_raster_cache(dataset: Dataset, config: RasterConfig) -> RasterCache | None:
    """The complete cache of `config` for this dataset, or None if there is none.

    Raises DatasetError if a cache is there but stale (made from another dataset version).
    """
    root = cache_path(dataset.path, config)
    manifest_file = root / CACHE_MANIFEST
    if not manifest_file.exists():
        return None
    manifest = read_cache_manifest(manifest_file)
    if manifest["dataset_content_hash"] != dataset.content_hash:
        raise DatasetError(f"{root}: raster cache is stale (made for dataset {manifest['dataset_content_hash'][:12]}, "
                           f"this is {dataset.content_hash[:12]}); re-run `tiwm-data raster --overwrite`")
    return RasterCache(root, manifest)


def find_raster_caches(dataset: Dataset) -> list[RasterCache]:
    """Every complete raster cache inside a dataset directory (for `validate`)."""
    caches = []
    for manifest_file in sorted((dataset.path / CACHE_ROOT).glob(f"*/{CACHE_MANIFEST}")):
        caches.append(RasterCache(manifest_file.parent, read_cache_manifest(manifest_file)))
    return caches

"""The raster cache's format and reader: layout, frame encodings, cache.json (`CacheManifest`) and
`RasterCache`, a complete cache whose parts are checked as they are loaded (docs/raster.md, "Raster
cache"). Building a cache is `cache.py`."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias

import numpy as np
import pyarrow as pa

from tiwm_data.core.errors import ConfigError, DatasetError
from tiwm_data.dataset.manifest import CACHE_MANIFEST, RASTERS_DIR_NAME, part_path, require_field
from tiwm_data.dataset.reader import Dataset
from tiwm_data.dataset.samples import SampleSpec, input_frame_indices, sample_anchor_frames
from tiwm_data.raster.config import RasterConfig, view_frame_indices
from tiwm_data.storage.integrity import read_parquet, size_problem, verify_file
from tiwm_data.storage.writer import FileRecord, part_file_name

CACHE_ROOT: Final[str] = RASTERS_DIR_NAME
CACHE_FORMAT: Final[str] = "tiwm-raster-cache"
CACHE_VERSION: Final[str] = "1.0.0"
REPAIR: Final[str] = "re-run `tiwm-data raster --overwrite` to rebuild the cache"
#: Each frame's bytes are compressed on their own, so that a loader can decode single frames.
CODEC: Final[pa.Codec] = pa.Codec("zstd", compression_level=3)
CACHE_SCHEMA: Final[pa.Schema] = pa.schema(
    [("scenario_id", pa.string()), ("frame_index", pa.int32()), ("raster_zstd", pa.binary())])
#: A cache of history frames drawn in the anchor's ego frame (`RasterConfig.history_frame` "anchor")
#: also names the frame each raster is drawn in; a frame drawn in its own has view_frame_index = frame_index.
VIEW_CACHE_SCHEMA: Final[pa.Schema] = pa.schema(
    [("scenario_id", pa.string()), ("frame_index", pa.int32()), ("view_frame_index", pa.int32()),
     ("raster_zstd", pa.binary())])
#: How a frame is stored before zstd: "packbits" (`numpy.packbits` of the uint8 {0, 1} array in C
#: order, tiwm6) or "halves" (the {0, 0.5, 1} values times 2 as uint8, nuplan4).
Encoding: TypeAlias = Literal["packbits", "halves"]


@dataclass(frozen=True)
class CacheManifest:
    """cache.json: what a raster cache was made from and its parts (`read_cache_manifest` checks it).

    Attributes:
        cache_version: the cache format version that wrote it (same major version as CACHE_VERSION).
        raster_config: `RasterConfig.to_dict()` of the config it was made with.
        raster_config_hash: that config's `config_hash()`.
        dataset_content_hash: the content hash of the dataset it was made from.
        dataset_schema_version: that dataset's schema version (None when the file has no text there).
        sample_spec: the sample spec whose frames it holds (`spec_dict`).
        encoding: the frame encoding, as recorded (`RasterCache.mismatch` checks it against the config).
        frame_shape: the shape of one frame, as recorded (checked likewise).
        frame_dtype: the numpy dtype name of a decoded frame.
        parts: the record of each part file, in dataset part order.
    """

    cache_version: str
    raster_config: dict[str, Any]
    raster_config_hash: str
    dataset_content_hash: str
    dataset_schema_version: str | None
    sample_spec: dict[str, Any]
    encoding: str
    frame_shape: tuple[int, ...]
    frame_dtype: str
    parts: tuple[FileRecord, ...]

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of cache.json."""
        return {
            "format": CACHE_FORMAT,
            "cache_version": self.cache_version,
            "raster_config": self.raster_config,
            "raster_config_hash": self.raster_config_hash,
            "dataset_content_hash": self.dataset_content_hash,
            "dataset_schema_version": self.dataset_schema_version,
            "sample_spec": self.sample_spec,
            "encoding": self.encoding,
            "frame_shape": list(self.frame_shape),
            "frame_dtype": self.frame_dtype,
            "parts": [record.to_dict() for record in self.parts],
        }


def cache_path(dataset_root: str | Path, config: RasterConfig) -> Path:
    """Where the cache of `config` lives; the config hash names it."""
    return Path(dataset_root) / CACHE_ROOT / f"{config.layout}-{config.config_hash()[:12]}"


def cached_views(num_frames: int, spec: SampleSpec, config: RasterConfig) -> tuple[np.ndarray, np.ndarray]:
    """(frame, view frame) of every raster the samples of a scenario read, int64 (n,) each, sorted by
    frame then view: each frame a sample reads (its 4 history frames and the frame at t + step) in its
    own ego frame, and under "anchor" history also every history frame in the ego frame of each anchor
    that reads it."""
    anchors = sample_anchor_frames(num_frames, spec)
    frames = input_frame_indices(anchors, spec).reshape(-1)
    views = view_frame_indices(anchors, spec, config.history_frame).reshape(-1)
    pairs: np.ndarray = np.unique(np.stack([frames, views], axis=1), axis=0) if frames.size \
        else np.zeros((0, 2), np.int64)
    return pairs[:, 0], pairs[:, 1]


def cache_schema(config: RasterConfig) -> pa.Schema:
    """The columns of a cache part of `config`."""
    return CACHE_SCHEMA if config.history_frame == "own" else VIEW_CACHE_SCHEMA


def encoding_for(config: RasterConfig) -> Encoding:
    return "packbits" if config.layout == "tiwm6" else "halves"


def encode_frame(frame: np.ndarray, encoding: Encoding) -> bytes:
    """Lossless, compressed bytes of one raster frame."""
    if encoding == "packbits":
        raw = np.packbits(frame.reshape(-1)).tobytes()
    else:
        raw = np.round(frame * 2.0).astype(np.uint8).tobytes()
    compressed: bytes = CODEC.compress(raw, asbytes=True)
    return compressed


def decode_frames(blobs: list[bytes], encoding: Encoding, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `encode_frame` for several frames at once: (len(blobs), *shape), uint8 {0, 1}
    for "packbits", float32 for "halves". One output allocation: loaders call this per sample."""
    count = int(np.prod(shape))
    if encoding == "packbits":
        packed = b"".join(CODEC.decompress(b, decompressed_size=(count + 7) // 8, asbytes=True) for b in blobs)
        if count % 8 == 0:
            return np.unpackbits(np.frombuffer(packed, np.uint8)).reshape(len(blobs), *shape)
        frames = np.frombuffer(packed, np.uint8).reshape(len(blobs), -1)
        return np.unpackbits(frames, axis=1, count=count).reshape(len(blobs), *shape)
    raw = b"".join(CODEC.decompress(b, decompressed_size=count, asbytes=True) for b in blobs)
    return (np.frombuffer(raw, np.uint8).astype(np.float32) * 0.5).reshape(len(blobs), *shape)


def packed_frames(blobs: list[bytes], shape: tuple[int, ...]) -> np.ndarray:
    """"packbits" frames without unpacking: uint8 (len(blobs), C, H, W // 8), bits MSB first along W
    (what `numpy.packbits(frame, axis=-1)` gives; W must be a multiple of 8)."""
    count = int(np.prod(shape))
    if shape[-1] % 8:
        raise ValueError(f"packed frames need a width that is a multiple of 8, got shape {shape}")
    packed = b"".join(CODEC.decompress(b, decompressed_size=count // 8, asbytes=True) for b in blobs)
    frames: np.ndarray = np.frombuffer(packed, np.uint8).reshape(len(blobs), *shape[:-1], shape[-1] // 8).copy()
    return frames


def spec_dict(spec: SampleSpec) -> dict[str, Any]:
    return {"history_frames": spec.history_frames, "future_steps": spec.future_steps, "step_s": spec.step_s,
            "stride_s": spec.stride_s}


def symlink_problem(root: Path) -> str | None:
    """Why the cache directory `root` must not be used: rasters/ or itself is a symlink (reading or
    writing through it would leave the dataset). None: it may."""
    for directory in (root.parent, root):
        if directory.is_symlink():
            return f"{directory}: is a symbolic link; a raster cache is read and written only inside the dataset"
    return None


def read_cache_manifest(path: Path) -> CacheManifest:
    """Parse and check a cache.json: format, version, field types, and part paths of our layout that
    stay inside the dataset (DatasetError naming the file and field)."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{path}: not a readable raster cache manifest ({type(exc).__name__}: {exc})") from None
    if not isinstance(document, dict) or document.get("format") != CACHE_FORMAT:
        raise DatasetError(f"{path}: not a tiwm raster cache manifest (format is not {CACHE_FORMAT!r})")
    cache_version = str(document.get("cache_version", ""))
    if cache_version.split(".")[0] != CACHE_VERSION.split(".")[0]:
        raise DatasetError(f"{path}: raster cache version {document.get('cache_version')} is incompatible "
                           f"with this tiwm (cache version {CACHE_VERSION})")
    where = str(path)
    for key, kind in (("raster_config", dict), ("raster_config_hash", str), ("dataset_content_hash", str),
                      ("sample_spec", dict), ("encoding", str), ("frame_shape", list), ("frame_dtype", str)):
        require_field(document, key, kind, where)
    dataset_root, cache_dir = path.parents[2], path.parent.name
    records = []
    for i, part in enumerate(require_field(document, "parts", list, where)):
        part_where = f"{where}: field parts[{i}]"
        if not isinstance(part, dict):
            raise DatasetError(f"{part_where}: must be an object")
        for part_key, part_kind in (("path", str), ("num_rows", int), ("num_bytes", int), ("sha256", str)):
            require_field(part, part_key, part_kind, part_where)
        part_path(dataset_root, part["path"], f"{CACHE_ROOT}/{cache_dir}/{part_file_name(i)}", f"{part_where}.path")
        records.append(FileRecord.from_dict(part))
    schema_version = document.get("dataset_schema_version")
    return CacheManifest(
        cache_version, document["raster_config"], document["raster_config_hash"], document["dataset_content_hash"],
        schema_version if isinstance(schema_version, str) else None, document["sample_spec"], document["encoding"],
        tuple(document["frame_shape"]), document["frame_dtype"], tuple(records))


@dataclass(frozen=True)
class RasterCache:
    """An opened, complete cache of one raster config for one dataset (its manifest checked by
    `read_cache_manifest`; its parts checked as they are loaded)."""

    path: Path
    manifest: CacheManifest

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return self.manifest.frame_shape

    @property
    def encoding(self) -> Encoding:
        """The frame encoding (`open_raster_cache` has compared the recorded one with the config's)."""
        return "packbits" if self.manifest.encoding == "packbits" else "halves"

    def part_records(self) -> list[FileRecord]:
        return list(self.manifest.parts)

    def part_files(self) -> list[Path]:
        return [self.path.parents[1] / record.path for record in self.part_records()]

    def mismatch(self, dataset: Dataset, config: RasterConfig, spec: SampleSpec) -> str | None:
        """Why this cache is not the cache of `config` and `spec` for `dataset` (None: it is).

        The whole config is compared, not only the name: a cache of another config (a resolution, a
        layer value) copied or renamed under this name is never used.
        """
        made_for = self.manifest.dataset_content_hash
        if made_for != dataset.content_hash:
            return (f"raster cache is stale (made for dataset {made_for[:12]}, this is "
                    f"{dataset.content_hash[:12]})")
        found = self.manifest.to_dict()
        expected = {"raster_config": config.to_dict(), "raster_config_hash": config.config_hash(),
                    "sample_spec": spec_dict(spec), "encoding": encoding_for(config),
                    "frame_shape": list(config.shape), "frame_dtype": str(config.dtype)}
        for key, value in expected.items():
            if found[key] != value:
                return f"field {key} is {found[key]!r}, not {value!r} as requested"
        if len(self.manifest.parts) != dataset.num_parts:
            return f"field parts has {len(self.manifest.parts)} entries, the dataset {dataset.num_parts} parts"
        return None

    def size_problem(self) -> str | None:
        """The first part that is missing or of another size than recorded (None: all are there)."""
        for record, file in zip(self.part_records(), self.part_files(), strict=True):
            problem = size_problem(file, record, CACHE_MANIFEST)  # no hash: validate and loading do that
            if problem is not None:
                return problem
        return None

    def read_part(self, part_index: int, *, recheck: bool = False) -> pa.Table:
        """One part, checked against cache.json (size, sha256, rows) and the cache schema."""
        record, file = self.part_records()[part_index], self.part_files()[part_index]
        table = read_parquet(file, record, CACHE_MANIFEST, recheck=recheck, repair=REPAIR)
        own = self.manifest.raster_config.get("history_frame", "own") == "own"
        schema = CACHE_SCHEMA if own else VIEW_CACHE_SCHEMA
        if not table.schema.equals(schema, check_metadata=False):
            raise DatasetError(f"{file}: columns {table.schema.names} are not a raster cache part's {schema.names}")
        return table

    def verify(self) -> None:
        """Check the sha256 of every part not yet checked by this process (DatasetError naming the file)."""
        for record, file in zip(self.part_records(), self.part_files(), strict=True):
            verify_file(file, record, CACHE_MANIFEST, repair=REPAIR)

    def load(self) -> tuple[dict[tuple[str, int, int], int], list[bytes]]:
        """Every raster's compressed blob and an index (scenario_id, frame_index, view_frame_index) ->
        position (a raster drawn in its own frame has view_frame_index = frame_index)."""
        index: dict[tuple[str, int, int], int] = {}
        blobs: list[bytes] = []
        for part_index in range(len(self.manifest.parts)):
            table = self.read_part(part_index)
            frames = table["frame_index"].to_pylist()
            views = table["view_frame_index"].to_pylist() if "view_frame_index" in table.column_names else frames
            for sid, frame, view, blob in zip(table["scenario_id"].to_pylist(), frames, views,
                                              table["raster_zstd"].to_pylist(), strict=True):
                index[(sid, frame, view)] = len(blobs)
                blobs.append(blob)
        return index, blobs

    def part_of_blob(self, position: int) -> Path:
        """The part file that holds blob `position` of `load()` (for error messages)."""
        for record, file in zip(self.part_records(), self.part_files(), strict=True):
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
                    self.manifest.raster_config_hash:
                problems.append(f"{file}: tiwm.raster_config_hash does not match {CACHE_MANIFEST}")
        try:
            expected = cache_path(self.path.parents[1], RasterConfig.from_dict(self.manifest.raster_config))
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
    link = symlink_problem(root)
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
        link = symlink_problem(manifest_file.parent)
        if link is not None:
            problems.append(link)
            continue
        try:
            cache = RasterCache(manifest_file.parent, read_cache_manifest(manifest_file))
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        problems.extend(cache.validate())
        if cache.manifest.dataset_content_hash != dataset.content_hash:
            problems.append(f"{manifest_file}: field dataset_content_hash is not this dataset's "
                            "(stale cache: re-run `tiwm-data raster --overwrite`)")
    return names, problems

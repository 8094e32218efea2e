"""The dataset directory's layout and its manifest (`Manifest`): what a build writes last and every
reader checks first (docs/data-safety.md, "The dataset directory")."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from tiwm_data.core.checks import is_int
from tiwm_data.core.constants import LAYOUTS
from tiwm_data.core.errors import DatasetError
from tiwm_data.core.version import written_by
from tiwm_data.storage.integrity import size_problem
from tiwm_data.storage.safe_paths import inside
from tiwm_data.storage.schema import SCHEMA_VERSION, TABLE_NAMES, TableName, check_version_compatible
from tiwm_data.storage.writer import FileRecord, OwnedTree, part_file_name

MANIFEST_NAME: Final[str] = "manifest.json"
BUILD_DIR_NAME: Final[str] = "_build"
#: Raster caches live in DIR/rasters/<layout>-<first 12 hex digits of the config hash>/, with their
#: cache.json written last and _parts/part-NNNNN.json per finished part while a run is in progress.
RASTERS_DIR_NAME: Final[str] = "rasters"
CACHE_MANIFEST: Final[str] = "cache.json"
CACHE_MARKERS_DIR: Final[str] = "_parts"
PART_FILE_PATTERN: Final[re.Pattern[str]] = re.compile(r"part-\d{5}\.parquet")
MARKER_FILE_PATTERN: Final[re.Pattern[str]] = re.compile(r"part-\d{5}\.json")
#: What a raster run writes under DIR/rasters/, so that --overwrite deletes nothing else.
RASTER_CACHE_TREE: Final[OwnedTree] = OwnedTree(
    re.compile(rf"{re.escape(CACHE_MANIFEST)}|{PART_FILE_PATTERN.pattern}"),
    {re.compile(CACHE_MARKERS_DIR): OwnedTree(MARKER_FILE_PATTERN)},
)
RASTERS_TREE: Final[OwnedTree] = OwnedTree(
    dirs={re.compile(rf"({'|'.join(LAYOUTS)})-[0-9a-f]{{12}}"): RASTER_CACHE_TREE})
DATASET_FORMAT: Final[str] = "tiwm-dataset"
DATASET_FORMAT_VERSION: Final[int] = 1


def content_hash(files: list[FileRecord]) -> str:
    """sha256 over "<path> <sha256>\\n" of every part, in the given (table, part) order."""
    digest = hashlib.sha256()
    for record in files:
        digest.update(f"{record.path} {record.sha256}\n".encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class TableRecord:
    """What the manifest records about one table.

    Attributes:
        schema_version: the schema version the table's parts were written with.
        num_rows: rows over all parts as recorded; None when the file holds no integer there
            (`manifest_problems` reports it).
        num_bytes: bytes over all parts as recorded; None likewise.
        parts: the record of each part file, in part order.
    """

    schema_version: str
    num_rows: int | None
    num_bytes: int | None
    parts: tuple[FileRecord, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"schema_version": self.schema_version, "num_rows": self.num_rows, "num_bytes": self.num_bytes,
                "parts": [record.to_dict() for record in self.parts]}


@dataclass(frozen=True)
class SkippedPart:
    """A part that `on_error="skip"` wrote empty: its index and the error of its input."""

    part: int
    error: str

    def to_dict(self) -> dict[str, Any]:
        return {"part": self.part, "error": self.error}


@dataclass(frozen=True)
class Manifest:
    """manifest.json, parsed and checked (`read_manifest_file`) or made by a build (`make_manifest`).

    The directory layout, the content hash and what opening checks are described in docs/data-safety.md.

    Attributes:
        schema_version: the shard schema version of the dataset.
        content_hash: sha256 over "<path> <sha256>\\n" of every part, tables in TABLE_NAMES order.
        num_parts: parts per table.
        num_scenarios: rows of the scenarios table.
        build_config: the source's config (`ScenarioSource.config_dict`), as JSON.
        source_fingerprint: what identifies the source's inputs beyond the config, as JSON.
        written_by: tiwm's and the writing libraries' versions ({} when the file has none).
        tables: name -> record, for every name of TABLE_NAMES, in that order.
        skipped_parts: the parts `on_error="skip"` wrote empty, in part order.
    """

    schema_version: str
    content_hash: str
    num_parts: int
    num_scenarios: int
    build_config: dict[str, Any]
    source_fingerprint: dict[str, Any]
    written_by: dict[str, Any]
    tables: dict[TableName, TableRecord]
    skipped_parts: tuple[SkippedPart, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The JSON document of manifest.json (a build writes it with `storage.writer.json_bytes`)."""
        document: dict[str, Any] = {
            "format": DATASET_FORMAT,
            "format_version": DATASET_FORMAT_VERSION,
            "schema_version": self.schema_version,
            "content_hash": self.content_hash,
            "num_parts": self.num_parts,
            "num_scenarios": self.num_scenarios,
            "build_config": self.build_config,
            "source_fingerprint": self.source_fingerprint,
            "written_by": self.written_by,
            "tables": {name: table.to_dict() for name, table in self.tables.items()},
        }
        if self.skipped_parts:
            document["skipped_parts"] = [skipped.to_dict() for skipped in self.skipped_parts]
        return document


def make_manifest(
    build_config: dict[str, Any],
    source_fingerprint: dict[str, Any],
    parts: list[dict[TableName, FileRecord]],
    num_scenarios: int,
    skipped_parts: tuple[SkippedPart, ...] = (),
) -> Manifest:
    """The manifest of a build; `parts[k]` maps table name -> record of part k. No wall-clock times."""
    tables: dict[TableName, TableRecord] = {}
    for name in TABLE_NAMES:
        records = tuple(part[name] for part in parts)
        tables[name] = TableRecord(SCHEMA_VERSION, sum(r.num_rows for r in records),
                                   sum(r.num_bytes for r in records), records)
    ordered = [record for table in tables.values() for record in table.parts]
    return Manifest(SCHEMA_VERSION, content_hash(ordered), len(parts), num_scenarios, build_config,
                    source_fingerprint, written_by(), tables, skipped_parts)


def require_field(document: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """`document[key]` if present and of `kind` (an int also >= 0), else DatasetError naming `where` and the field."""
    if key not in document:
        raise DatasetError(f"{where}: missing field {key!r}")
    value = document[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is int:
        raise DatasetError(f"{where}: field {key!r} has the wrong type ({type(value).__name__})")
    if kind is int and isinstance(value, int) and value < 0:
        raise DatasetError(f"{where}: field {key!r} is negative ({value})")
    return value


def _read_document(path: Path) -> dict[str, Any]:
    """The JSON object of a manifest file whose format is ours; DatasetError naming the file otherwise."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: corrupted, not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (RecursionError, ValueError) as exc:  # absurd nesting, or an integer of >4300 digits
        raise DatasetError(f"{path}: corrupted, not JSON this reader accepts ({type(exc).__name__})") from None
    if not isinstance(document, dict) or document.get("format") != DATASET_FORMAT:
        raise DatasetError(
            f"{path}: not a tiwm dataset manifest (expected \"format\": \"{DATASET_FORMAT}\")"
        )
    return document


def _recorded_count(entry: dict[str, Any], key: str) -> int | None:
    value = entry.get(key)
    return value if is_int(value) else None


def _read_table(tables: dict[str, Any], name: TableName, num_parts: int, where: str) -> TableRecord:
    """One entry of the manifest's "tables", checked: its schema version and every part's fields."""
    entry = require_field(tables, name, dict, f"{where}: tables")
    schema_version = require_field(entry, "schema_version", str, f"{where}: tables.{name}")
    check_version_compatible(schema_version, f"{where}: tables.{name}")
    parts = require_field(entry, "parts", list, f"{where}: tables.{name}")
    if len(parts) != num_parts:
        raise DatasetError(f"{where}: tables.{name}.parts has {len(parts)} entries, num_parts is {num_parts}")
    records = []
    for i, part in enumerate(parts):
        part_where = f"{where}: tables.{name}.parts[{i}]"
        if not isinstance(part, dict):
            raise DatasetError(f"{part_where}: must be an object")
        records.append(FileRecord(require_field(part, "path", str, part_where),
                                  require_field(part, "num_rows", int, part_where),
                                  require_field(part, "num_bytes", int, part_where),
                                  require_field(part, "sha256", str, part_where)))
    return TableRecord(schema_version, _recorded_count(entry, "num_rows"), _recorded_count(entry, "num_bytes"),
                       tuple(records))


def _read_skipped(document: dict[str, Any], where: str) -> tuple[SkippedPart, ...]:
    if "skipped_parts" not in document:
        return ()
    skipped = []
    for i, entry in enumerate(require_field(document, "skipped_parts", list, where)):
        entry_where = f"{where}: skipped_parts[{i}]"
        if not isinstance(entry, dict):
            raise DatasetError(f"{entry_where}: must be an object")
        skipped.append(SkippedPart(require_field(entry, "part", int, entry_where),
                                   require_field(entry, "error", str, entry_where)))
    return tuple(skipped)


def read_manifest_file(path: Path) -> Manifest:
    """Parse and structurally check a manifest; DatasetError / SchemaError naming the file and field."""
    document = _read_document(path)
    where = str(path)
    format_version = require_field(document, "format_version", int, where)
    if format_version != DATASET_FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {format_version} is not supported (this tiwm reads "
            f"{DATASET_FORMAT_VERSION})"
        )
    schema_version = require_field(document, "schema_version", str, where)
    check_version_compatible(schema_version, where)
    hash_hex = require_field(document, "content_hash", str, where)
    num_parts = require_field(document, "num_parts", int, where)
    num_scenarios = require_field(document, "num_scenarios", int, where)
    build_config = require_field(document, "build_config", dict, where)
    source_fingerprint = require_field(document, "source_fingerprint", dict, where)
    tables = require_field(document, "tables", dict, where)
    records = {name: _read_table(tables, name, num_parts, where) for name in TABLE_NAMES}
    versions = document.get("written_by")
    return Manifest(schema_version, hash_hex, num_parts, num_scenarios, build_config, source_fingerprint,
                    versions if isinstance(versions, dict) else {}, records, _read_skipped(document, where))


def part_path(root: Path, relative: str, expected: str, where: str) -> Path:
    """`root / relative` if `relative` is the `expected` path of our layout and stays inside `root`.

    A crafted manifest ('../x', '/abs/x', a symlink out of the dataset) is refused before anything
    is opened: DatasetError naming `where` (the manifest and field).
    """
    path = inside(root, relative, where, DatasetError)
    if relative != expected:
        raise DatasetError(f"{where}: {relative!r} is not the part file of this position ({expected!r})")
    return path


@dataclass(frozen=True)
class ManifestProblem:
    """One way the directory does not match its manifest.

    Attributes:
        message: one line naming the file and field.
        table: the table of the part at fault (None: the manifest as a whole).
        part_index: its part index (None: the manifest as a whole).
    """

    message: str
    table: TableName | None = None
    part_index: int | None = None


def manifest_problems(root: Path, manifest: Manifest) -> list[ManifestProblem]:
    """Everything that opening checks without reading a part: paths, presence, sizes, totals, content hash."""
    manifest_path = root / MANIFEST_NAME
    problems: list[ManifestProblem] = []
    ordered: list[FileRecord] = []
    for name, table in manifest.tables.items():
        ordered.extend(table.parts)
        for index, record in enumerate(table.parts):
            where = f"{manifest_path}: field tables.{name}.parts[{index}].path"
            try:
                file = part_path(root, record.path, f"{name}/{part_file_name(index)}", where)
            except DatasetError as exc:
                problems.append(ManifestProblem(str(exc), name, index))
                continue
            problem = size_problem(file, record, MANIFEST_NAME)
            if problem is not None:
                problems.append(ManifestProblem(problem, name, index))
        if sum(r.num_rows for r in table.parts) != table.num_rows:
            problems.append(ManifestProblem(
                f"{manifest_path}: field tables.{name}.num_rows is not the sum of its parts"))
    if content_hash(ordered) != manifest.content_hash:
        problems.append(ManifestProblem(f"{manifest_path}: field content_hash does not match the part checksums"))
    num_scenarios = sum(r.num_rows for r in manifest.tables["scenarios"].parts)
    if num_scenarios != manifest.num_scenarios:
        problems.append(ManifestProblem(f"{manifest_path}: field num_scenarios differs from the scenarios rows"))
    return problems

"""The dataset directory's layout and manifest: what a build writes last and every reader checks first.

Layout:
    DIR/manifest.json                      written last; its presence means "complete"
    DIR/<table>/part-NNNNN.parquet         one file per table and source part
    DIR/_build/                            only while a build is in progress (see build.py)
    DIR/rasters/<layout>-<config hash>/    raster caches (see raster/cache.py)
    DIR/.tiwm-lock                         the lock of the command writing into DIR (see locking.py)

Part k of every table holds the rows of the same scenarios (those of source part k). The manifest
records, per table and part, rows, bytes and sha256; the content hash is the sha256 of the lines
"<path> <sha256>\\n" over all parts in table order, then part order.

Opening checks the manifest against the directory (paths of our layout that stay inside it, every
part present with its recorded size, totals and content hash); every read then checks the part's
sha256 the first time this process reads it (integrity.py). Nothing is ever read from outside DIR.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from tiwm_data.core.constants import LAYOUTS
from tiwm_data.core.errors import DatasetError
from tiwm_data.core.version import written_by
from tiwm_data.storage.integrity import size_problem
from tiwm_data.storage.safe_paths import inside
from tiwm_data.storage.schema import SCHEMA_VERSION, TABLE_NAMES, check_version_compatible
from tiwm_data.storage.writer import FileRecord, OwnedTree, part_file_name

if TYPE_CHECKING:
    pass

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


def make_manifest(
    build_config: dict[str, Any],
    source_fingerprint: dict[str, Any],
    parts: list[dict[str, FileRecord]],
    num_scenarios: int,
) -> dict[str, Any]:
    """The manifest document; `parts[k]` maps table name -> record of part k. No wall-clock times."""
    tables: dict[str, Any] = {}
    ordered: list[FileRecord] = []
    for name in TABLE_NAMES:
        records = [part[name] for part in parts]
        ordered.extend(records)
        tables[name] = {
            "schema_version": SCHEMA_VERSION,
            "num_rows": sum(r.num_rows for r in records),
            "num_bytes": sum(r.num_bytes for r in records),
            "parts": [r.to_dict() for r in records],
        }
    return {
        "format": DATASET_FORMAT,
        "format_version": DATASET_FORMAT_VERSION,
        "schema_version": SCHEMA_VERSION,
        "content_hash": content_hash(ordered),
        "num_parts": len(parts),
        "num_scenarios": num_scenarios,
        "build_config": build_config,
        "source_fingerprint": source_fingerprint,
        "written_by": written_by(),
        "tables": tables,
    }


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


def read_manifest_file(path: Path) -> dict[str, Any]:
    """Parse and structurally check a manifest; DatasetError / SchemaError naming the file and field."""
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
    where = str(path)
    format_version = require_field(document, "format_version", int, where)
    if format_version != DATASET_FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {format_version} is not supported (this tiwm reads "
            f"{DATASET_FORMAT_VERSION})"
        )
    check_version_compatible(require_field(document, "schema_version", str, where), where)
    require_field(document, "content_hash", str, where)
    num_parts = require_field(document, "num_parts", int, where)
    require_field(document, "num_scenarios", int, where)
    require_field(document, "build_config", dict, where)
    require_field(document, "source_fingerprint", dict, where)
    tables = require_field(document, "tables", dict, where)
    for name in TABLE_NAMES:
        entry = require_field(tables, name, dict, f"{where}: tables")
        check_version_compatible(
            require_field(entry, "schema_version", str, f"{where}: tables.{name}"), f"{where}: tables.{name}"
        )
        parts = require_field(entry, "parts", list, f"{where}: tables.{name}")
        if len(parts) != num_parts:
            raise DatasetError(f"{where}: tables.{name}.parts has {len(parts)} entries, num_parts is {num_parts}")
        for i, part in enumerate(parts):
            part_where = f"{where}: tables.{name}.parts[{i}]"
            if not isinstance(part, dict):
                raise DatasetError(f"{part_where}: must be an object")
            require_field(part, "path", str, part_where)
            require_field(part, "num_rows", int, part_where)
            require_field(part, "num_bytes", int, part_where)
            require_field(part, "sha256", str, part_where)
    return document


def file_record(part: dict[str, Any]) -> FileRecord:
    """The record of one manifest part entry (extra keys ignored; `read_manifest_file` checked the types)."""
    return FileRecord(path=part["path"], num_rows=part["num_rows"], num_bytes=part["num_bytes"],
                      sha256=part["sha256"])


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
    table: str | None = None
    part_index: int | None = None


def manifest_problems(root: Path, manifest: dict[str, Any]) -> list[ManifestProblem]:
    """Everything that opening checks without reading a part: paths, presence, sizes, totals, content hash."""
    manifest_path = root / MANIFEST_NAME
    problems: list[ManifestProblem] = []
    ordered: list[FileRecord] = []
    for name in TABLE_NAMES:
        records = [file_record(p) for p in manifest["tables"][name]["parts"]]
        ordered.extend(records)
        for index, record in enumerate(records):
            where = f"{manifest_path}: field tables.{name}.parts[{index}].path"
            try:
                file = part_path(root, record.path, f"{name}/{part_file_name(index)}", where)
            except DatasetError as exc:
                problems.append(ManifestProblem(str(exc), name, index))
                continue
            problem = size_problem(file, record, MANIFEST_NAME)
            if problem is not None:
                problems.append(ManifestProblem(problem, name, index))
        if sum(r.num_rows for r in records) != manifest["tables"][name].get("num_rows"):
            problems.append(ManifestProblem(
                f"{manifest_path}: field tables.{name}.num_rows is not the sum of its parts"))
    if content_hash(ordered) != manifest["content_hash"]:
        problems.append(ManifestProblem(f"{manifest_path}: field content_hash does not match the part checksums"))
    num_scenarios = sum(p["num_rows"] for p in manifest["tables"]["scenarios"]["parts"])
    if num_scenarios != manifest["num_scenarios"]:
        problems.append(ManifestProblem(f"{manifest_path}: field num_scenarios differs from the scenarios rows"))
    return problems

"""The dataset directory: layout, manifest, and the reader.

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
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import pyarrow as pa

from tiwm_data.errors import DatasetError
from tiwm_data.integrity import read_parquet, size_problem, verify_file
from tiwm_data.raster.config import LAYOUTS
from tiwm_data.safe_paths import inside
from tiwm_data.scenario import Scenario
from tiwm_data.schema import SCHEMA_VERSION, TABLE_NAMES, arrow_schema, check_version_compatible
from tiwm_data.tables import scenarios_from_tables
from tiwm_data.version import written_by
from tiwm_data.writer import FileRecord, OwnedTree, part_file_name

if TYPE_CHECKING:
    import polars as pl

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


@dataclass(frozen=True)
class Dataset:
    """A complete dataset directory whose manifest matches its part files' paths and sizes.

    Every read (`read_table`, `scan`, `read_part`, `iter_scenarios`) checks each file's sha256 the
    first time this process reads it, so corrupted data is a DatasetError naming the file.

    Attributes:
        path: the dataset root.
        manifest: the parsed manifest.json.
    """

    path: Path
    manifest: dict[str, Any]

    @property
    def schema_version(self) -> str:
        return str(self.manifest["schema_version"])

    @property
    def content_hash(self) -> str:
        return str(self.manifest["content_hash"])

    @property
    def build_config(self) -> dict[str, Any]:
        return dict(self.manifest["build_config"])

    @property
    def num_parts(self) -> int:
        return int(self.manifest["num_parts"])

    @property
    def num_scenarios(self) -> int:
        return int(self.manifest["num_scenarios"])

    def part_records(self, table: str) -> list[FileRecord]:
        if table not in TABLE_NAMES:
            raise DatasetError(f"{self.path}: unknown table {table!r}; tables: {', '.join(TABLE_NAMES)}")
        return [file_record(p) for p in self.manifest["tables"][table]["parts"]]

    def table_files(self, table: str) -> list[Path]:
        """Part files of one table, in part order (paths only: read them through this class, which checks them)."""
        return [self.path / r.path for r in self.part_records(table)]

    def num_rows(self, table: str) -> int:
        return int(self.manifest["tables"][table]["num_rows"])

    def read_file(self, table: str, part_index: int, columns: list[str] | None = None, *,
                  recheck: bool = False) -> pa.Table:
        """One part file, checked against the manifest (see `integrity.read_parquet`)."""
        record = self.part_records(table)[part_index]
        return read_parquet(self.path / record.path, record, MANIFEST_NAME, columns, recheck=recheck)

    def read_table(self, table: str, columns: list[str] | None = None) -> pa.Table:
        """The whole table as one pyarrow Table (parts concatenated in order)."""
        parts = [self.read_file(table, k, columns) for k in range(self.num_parts)]
        if not parts:
            empty = arrow_schema(table).empty_table()
            return empty.select(columns) if columns else empty
        return pa.concat_tables(parts)

    def verify(self, tables: tuple[str, ...] = TABLE_NAMES) -> None:
        """Check the sha256 of every part of `tables` not yet checked by this process (DatasetError)."""
        for table in tables:
            for record in self.part_records(table):
                verify_file(self.path / record.path, record, MANIFEST_NAME)

    def scan(self, table: str) -> pl.LazyFrame:
        """A polars LazyFrame over every part of one table (each part verified first)."""
        import polars as pl  # here only: nothing else of the dataset needs polars (a GPU box may lack it)

        self.verify((table,))
        files = [str(f) for f in self.table_files(table)]
        if not files:
            return pl.from_arrow(arrow_schema(table).empty_table()).lazy()  # type: ignore[union-attr]
        return pl.scan_parquet(files)

    def read_part(self, part_index: int) -> dict[str, pa.Table]:
        """The five tables of one part."""
        if not 0 <= part_index < self.num_parts:
            raise DatasetError(f"{self.path}: part {part_index} out of range [0, {self.num_parts})")
        return {name: self.read_file(name, part_index) for name in TABLE_NAMES}

    def iter_scenarios(self) -> Iterator[Scenario]:
        """Every scenario, part by part: memory holds one part at a time."""
        for part_index in range(self.num_parts):
            yield from scenarios_from_tables(self.read_part(part_index))


def load_dataset(path: str | Path) -> tuple[Dataset, list[ManifestProblem]]:
    """The dataset at `path` and what does not match its manifest (`validate` reports those).

    Raises DatasetError / SchemaError only when there is no manifest to check against: no directory,
    an incomplete build, a missing, unreadable or foreign manifest, an incompatible version.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    manifest_path = root / MANIFEST_NAME
    if not manifest_path.exists():
        if (root / BUILD_DIR_NAME).is_dir():
            raise DatasetError(f"{root}: build incomplete: re-run the build to resume")
        raise DatasetError(f"{root}: not a tiwm dataset (no {MANIFEST_NAME})")
    manifest = read_manifest_file(manifest_path)
    return Dataset(root, manifest), manifest_problems(root, manifest)


def open_dataset(path: str | Path) -> Dataset:
    """Open a complete dataset: the manifest, schema versions, every part's path, presence and size,
    the totals and the content hash. Checksums are checked as each part is first read.

    Raises DatasetError (not a dataset, build incomplete, corrupted, missing or escaping files) or
    SchemaError (incompatible schema version).
    """
    dataset, problems = load_dataset(path)
    if problems:
        more = f" (and {len(problems) - 1} more problems: run `tiwm-data validate`)" if len(problems) > 1 else ""
        raise DatasetError(problems[0].message + more)
    return dataset

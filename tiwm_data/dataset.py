"""The dataset directory: layout, manifest, and the reader.

Layout:
    DIR/manifest.json                      written last; its presence means "complete"
    DIR/<table>/part-NNNNN.parquet         one file per table and source part
    DIR/_build/                            only while a build is in progress (see build.py)

Part k of every table holds the rows of the same scenarios (those of source part k). The manifest
records, per table and part, rows, bytes and sha256; the content hash is the sha256 of the lines
"<path> <sha256>\\n" over all parts in table order, then part order.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_data import __version__
from tiwm_data.errors import DatasetError
from tiwm_data.scenario import Scenario
from tiwm_data.schema import SCHEMA_VERSION, TABLE_NAMES, arrow_schema, check_version_compatible
from tiwm_data.tables import scenarios_from_tables
from tiwm_data.writer import FileRecord

MANIFEST_NAME: Final[str] = "manifest.json"
BUILD_DIR_NAME: Final[str] = "_build"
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
        "written_by": {"tiwm": __version__, "pyarrow": pa.__version__},
        "tables": tables,
    }


def _require(document: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in document:
        raise DatasetError(f"{where}: missing field {key!r}")
    value = document[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is int:
        raise DatasetError(f"{where}: field {key!r} has the wrong type ({type(value).__name__})")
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
    if not isinstance(document, dict) or document.get("format") != DATASET_FORMAT:
        raise DatasetError(
            f"{path}: not a tiwm dataset manifest (expected \"format\": \"{DATASET_FORMAT}\")"
        )
    where = str(path)
    format_version = _require(document, "format_version", int, where)
    if format_version != DATASET_FORMAT_VERSION:
        raise DatasetError(
            f"{path}: dataset format version {format_version} is not supported (this tiwm reads "
            f"{DATASET_FORMAT_VERSION})"
        )
    check_version_compatible(_require(document, "schema_version", str, where), where)
    _require(document, "content_hash", str, where)
    num_parts = _require(document, "num_parts", int, where)
    _require(document, "num_scenarios", int, where)
    _require(document, "build_config", dict, where)
    _require(document, "source_fingerprint", dict, where)
    tables = _require(document, "tables", dict, where)
    for name in TABLE_NAMES:
        entry = _require(tables, name, dict, f"{where}: tables")
        check_version_compatible(
            _require(entry, "schema_version", str, f"{where}: tables.{name}"), f"{where}: tables.{name}"
        )
        parts = _require(entry, "parts", list, f"{where}: tables.{name}")
        if len(parts) != num_parts:
            raise DatasetError(f"{where}: tables.{name}.parts has {len(parts)} entries, num_parts is {num_parts}")
        for i, part in enumerate(parts):
            part_where = f"{where}: tables.{name}.parts[{i}]"
            if not isinstance(part, dict):
                raise DatasetError(f"{part_where}: must be an object")
            _require(part, "path", str, part_where)
            _require(part, "num_rows", int, part_where)
            _require(part, "num_bytes", int, part_where)
            _require(part, "sha256", str, part_where)
    return document


@dataclass(frozen=True)
class Dataset:
    """A complete dataset directory whose manifest and part files have been checked.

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
        return [FileRecord(**p) for p in self.manifest["tables"][table]["parts"]]

    def table_files(self, table: str) -> list[Path]:
        """Part files of one table, in part order."""
        return [self.path / r.path for r in self.part_records(table)]

    def num_rows(self, table: str) -> int:
        return int(self.manifest["tables"][table]["num_rows"])

    def read_table(self, table: str, columns: list[str] | None = None) -> pa.Table:
        """The whole table as one pyarrow Table (parts concatenated in order)."""
        files = self.table_files(table)
        parts = [pq.read_table(f, columns=columns) for f in files]
        if not parts:
            empty = arrow_schema(table).empty_table()
            return empty.select(columns) if columns else empty
        return pa.concat_tables(parts)

    def scan(self, table: str) -> pl.LazyFrame:
        """A polars LazyFrame over every part of one table."""
        files = [str(f) for f in self.table_files(table)]
        if not files:
            return pl.from_arrow(arrow_schema(table).empty_table()).lazy()  # type: ignore[union-attr]
        return pl.scan_parquet(files)

    def read_part(self, part_index: int) -> dict[str, pa.Table]:
        """The five tables of one part."""
        if not 0 <= part_index < self.num_parts:
            raise DatasetError(f"{self.path}: part {part_index} out of range [0, {self.num_parts})")
        return {name: pq.read_table(self.table_files(name)[part_index]) for name in TABLE_NAMES}

    def iter_scenarios(self) -> Iterator[Scenario]:
        """Every scenario, part by part: memory holds one part at a time."""
        for part_index in range(self.num_parts):
            yield from scenarios_from_tables(self.read_part(part_index))


def open_dataset(path: str | Path) -> Dataset:
    """Open a complete dataset; checks the manifest, schema versions and every part's presence and size.

    Raises DatasetError (not a dataset, build incomplete, corrupted or missing files) or SchemaError
    (incompatible schema version). Checksums are verified by `validate_dataset`, not here.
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
    for name in TABLE_NAMES:
        for record in manifest["tables"][name]["parts"]:
            file = root / record["path"]
            try:
                size = file.stat().st_size
            except FileNotFoundError:
                raise DatasetError(f"{file}: part file missing (listed in {MANIFEST_NAME})") from None
            if size != record["num_bytes"]:
                raise DatasetError(
                    f"{file}: size {size} bytes differs from the {record['num_bytes']} recorded in "
                    f"{MANIFEST_NAME} (truncated or modified)"
                )
    return Dataset(root, manifest)

"""The reader of a complete dataset directory: `open_dataset` checks the manifest against the files, and
`Dataset` reads tables, parts and scenarios, each part's sha256 checked the first time it is read."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa

from tiwm_data.core.errors import DatasetError
from tiwm_data.dataset.manifest import (
    BUILD_DIR_NAME,
    MANIFEST_NAME,
    Manifest,
    ManifestProblem,
    manifest_problems,
    read_manifest_file,
)
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.dataset.tables import scenarios_from_tables
from tiwm_data.storage.integrity import read_parquet, verify_file
from tiwm_data.storage.schema import TABLE_NAMES, TableName, arrow_schema
from tiwm_data.storage.writer import FileRecord

if TYPE_CHECKING:
    import polars as pl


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
    manifest: Manifest

    @property
    def schema_version(self) -> str:
        return self.manifest.schema_version

    @property
    def content_hash(self) -> str:
        return self.manifest.content_hash

    @property
    def build_config(self) -> dict[str, Any]:
        return dict(self.manifest.build_config)

    @property
    def num_parts(self) -> int:
        return self.manifest.num_parts

    @property
    def num_scenarios(self) -> int:
        return self.manifest.num_scenarios

    def part_records(self, table: TableName) -> list[FileRecord]:
        if table not in TABLE_NAMES:
            raise DatasetError(f"{self.path}: unknown table {table!r}; tables: {', '.join(TABLE_NAMES)}")
        return list(self.manifest.tables[table].parts)

    def table_files(self, table: TableName) -> list[Path]:
        """Part files of one table, in part order (paths only: read them through this class, which checks them)."""
        return [self.path / r.path for r in self.part_records(table)]

    def num_rows(self, table: TableName) -> int:
        """Rows of one table (opening checked that they are the manifest's total)."""
        return sum(record.num_rows for record in self.part_records(table))

    def read_file(self, table: TableName, part_index: int, columns: list[str] | None = None, *,
                  recheck: bool = False) -> pa.Table:
        """One part file, checked against the manifest (see `integrity.read_parquet`)."""
        record = self.part_records(table)[part_index]
        return read_parquet(self.path / record.path, record, MANIFEST_NAME, columns, recheck=recheck)

    def read_table(self, table: TableName, columns: list[str] | None = None) -> pa.Table:
        """The whole table as one pyarrow Table (parts concatenated in order)."""
        parts = [self.read_file(table, k, columns) for k in range(self.num_parts)]
        if not parts:
            empty = arrow_schema(table).empty_table()
            return empty.select(columns) if columns else empty
        return pa.concat_tables(parts)

    def verify(self, tables: tuple[TableName, ...] = TABLE_NAMES) -> None:
        """Check the sha256 of every part of `tables` not yet checked by this process (DatasetError)."""
        for table in tables:
            for record in self.part_records(table):
                verify_file(self.path / record.path, record, MANIFEST_NAME)

    def scan(self, table: TableName) -> pl.LazyFrame:
        """A polars LazyFrame over every part of one table (each part verified first)."""
        import polars as pl  # here only: nothing else of the dataset needs polars (a GPU box may lack it)

        self.verify((table,))
        files = [str(f) for f in self.table_files(table)]
        if not files:
            return pl.from_arrow(arrow_schema(table).empty_table()).lazy()  # type: ignore[union-attr]
        return pl.scan_parquet(files)

    def read_part(self, part_index: int) -> dict[TableName, pa.Table]:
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

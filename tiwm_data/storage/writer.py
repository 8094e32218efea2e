"""Atomic, deterministic file writes: Parquet parts, JSON documents and SQLite files.

Every file is written under a hidden temp name in its final directory, fsynced, then renamed, so a
reader or a resumed build sees either the whole file or nothing. Parquet bytes depend only on the
data and the pyarrow version (no timestamps), so equal data gives equal checksums.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sqlite3
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_data.core.errors import OutputDirError
from tiwm_data.storage.locking import LOCK_FILE
from tiwm_data.storage.schema import SCHEMA_VERSION, TableName, validate_table

#: Temp files are `.<final name>.tmp-<pid>`; a resumed build deletes leftovers.
TEMP_MARKER: Final[str] = ".tmp-"
PARQUET_COMPRESSION: Final[str] = "zstd"
#: Key-value metadata stored in every part's footer.
META_TABLE_KEY: Final[bytes] = b"tiwm.table"
META_VERSION_KEY: Final[bytes] = b"tiwm.schema_version"


@dataclass(frozen=True)
class FileRecord:
    """What the manifest records about one written file.

    Attributes:
        path: path relative to the dataset root, with "/" separators.
        num_rows: rows in the file.
        num_bytes: file size in bytes.
        sha256: hex digest of the file's bytes.
    """

    path: str
    num_rows: int
    num_bytes: int
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "num_rows": self.num_rows, "num_bytes": self.num_bytes, "sha256": self.sha256}

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> FileRecord:
        """The record of a `to_dict` document (extra keys ignored; the caller has checked the types)."""
        return cls(path=document["path"], num_rows=document["num_rows"], num_bytes=document["num_bytes"],
                   sha256=document["sha256"])


def is_temp_name(name: str) -> bool:
    return name.startswith(".") and TEMP_MARKER in name


@dataclass(frozen=True)
class OwnedTree:
    """The names tiwm writes in a directory, so that deleting it can be limited to what we wrote.

    Attributes:
        files: pattern of the file names written there (temp files and the lock file always count).
        dirs: pattern of a subdirectory's name -> what is written in it.
    """

    files: re.Pattern[str] = re.compile(r"(?!)")  # matches nothing
    dirs: Mapping[re.Pattern[str], OwnedTree] = field(default_factory=dict)

    def foreign_entry(self, directory: Path) -> Path | None:
        """The first entry under `directory` that tiwm does not write there (None: all are ours).

        A symlink is never ours: deleting through it could reach anything.
        """
        for entry in sorted(directory.iterdir()):
            name = entry.name
            if entry.is_symlink():
                return entry
            if entry.is_dir():
                subtree = next((tree for pattern, tree in self.dirs.items() if pattern.fullmatch(name)), None)
                found = entry if subtree is None else subtree.foreign_entry(entry)
            else:
                ours = entry.is_file() and (self.files.fullmatch(name) or is_temp_name(name) or name == LOCK_FILE)
                found = None if ours else entry
            if found is not None:
                return found
        return None

    def delete_contents(self, directory: Path) -> None:
        """Delete every entry of `directory` but its lock file (callers check `foreign_entry` first)."""
        for entry in directory.iterdir():
            if entry.name == LOCK_FILE:
                continue  # held by this process: deleting it would let a second holder in
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()


def discard_unfinished(parts: list[int], files_of: Callable[[int], list[Path]],
                       is_complete: Callable[[int], bool]) -> int:
    """After a failed run: for each of `parts` (those this run was writing) that `is_complete` does
    not vouch for, delete `files_of(part)` (its files and its marker) and their temp files.

    Returns how many of `parts` did complete. Nothing else is touched: parts reused from an earlier
    run and every other name stay, so a failing run never deletes what it did not write.
    """
    completed = 0
    for part in parts:
        if is_complete(part):
            completed += 1
            continue
        for file in files_of(part):
            for path in [file, *temp_files(file)]:
                if path.is_file() and not path.is_symlink():
                    path.unlink()
    return completed


def temp_files(path: Path) -> list[Path]:
    """The temp files of `path` (one of our part or marker names) left by any writer: `.<name>.tmp-<pid>`."""
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{path.name}{TEMP_MARKER}*"))


def temp_path(path: Path) -> Path:
    """Where `path` is written before its atomic rename: `.<name>.tmp-<pid>` beside it."""
    return path.with_name(f".{path.name}{TEMP_MARKER}{os.getpid()}")


def fsync_dir(directory: Path) -> None:
    """Flush a directory entry (a rename) to disk, where the platform allows it."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # Some platforms cannot open directories; the rename is still atomic there.
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (temp name in the same directory, fsync, rename)."""
    temp = temp_path(path)
    try:
        with open(temp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except OSError as exc:
        temp.unlink(missing_ok=True)
        raise OutputDirError(f"{path}: cannot write ({exc.strerror or exc})") from None
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


@contextmanager
def atomic_sqlite_file(path: Path) -> Iterator[sqlite3.Connection]:
    """A new SQLite database that appears at `path` whole or not at all.

    Yields a connection to a temporary file beside `path` (a stale one is removed first: sqlite would
    open it and add to it); on success the file is closed, fsynced and renamed over `path`; on any
    error it and its journal are deleted and OSError / sqlite errors become OutputDirError.
    """
    temp = temp_path(path)
    journal = temp.with_name(temp.name + "-journal")

    def discard() -> None:
        temp.unlink(missing_ok=True)
        journal.unlink(missing_ok=True)

    try:
        discard()
        connection = sqlite3.connect(temp, isolation_level=None)
        try:
            yield connection
        finally:
            connection.close()
        with open(temp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(temp, path)
    except (OSError, sqlite3.OperationalError) as exc:
        discard()
        raise OutputDirError(f"{path}: cannot write ({exc})") from None
    except BaseException:
        discard()
        raise
    fsync_dir(path.parent)


def json_bytes(document: Any) -> bytes:
    """Canonical JSON (sorted keys, 2-space indent, trailing newline) so equal documents give equal bytes."""
    return (json.dumps(document, indent=2, sort_keys=True) + "\n").encode("utf-8")


def atomic_write_json(path: Path, document: Any) -> None:
    atomic_write_bytes(path, json_bytes(document))


def sha256_file(path: Path, chunk_bytes: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def parquet_bytes(table_name: TableName, table: pa.Table) -> bytes:
    """Serialise one part of a table: schema-checked, zstd, table name and schema version in the footer."""
    validate_table(table_name, table)
    table = table.replace_schema_metadata(
        {META_TABLE_KEY: table_name.encode(), META_VERSION_KEY: SCHEMA_VERSION.encode()}
    )
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression=PARQUET_COMPRESSION, row_group_size=1 << 20)
    data: bytes = sink.getvalue().to_pybytes()
    return data


def write_parquet_part(root: Path, table_name: TableName, part_index: int, table: pa.Table) -> FileRecord:
    """Write `root/<table>/part-NNNNN.parquet` atomically and return its record."""
    relative = f"{table_name}/{part_file_name(part_index)}"
    data = parquet_bytes(table_name, table)
    atomic_write_bytes(root / relative, data)
    return FileRecord(relative, table.num_rows, len(data), hashlib.sha256(data).hexdigest())


def part_file_name(part_index: int) -> str:
    return f"part-{part_index:05d}.parquet"

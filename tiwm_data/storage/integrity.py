"""Integrity on read: a part file is checked against the size and sha256 its manifest records, hashed
once per process from the same buffer Parquet is parsed from (`read_parquet`; why sha256 and not Parquet
page checksums: docs/data-safety.md, "Integrity on read")."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Final

import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_data.core.errors import DatasetError
from tiwm_data.storage.writer import FileRecord

#: (path, device, inode, size, mtime_ns) of the files this process has verified.
_verified: set[tuple[str, int, int, int, int]] = set()
REBUILD_HINT: Final[str] = "run `tiwm-data validate`, and rebuild the dataset"


def _identity(path: Path, stat: os.stat_result) -> tuple[str, int, int, int, int]:
    return (str(path), stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns)


def size_problem(path: Path, record: FileRecord, listed_in: str) -> str | None:
    """Why `path` cannot be the file of `record` judging by its presence and size (None: it can)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return f"{path}: part file missing (listed in {listed_in})"
    except OSError as exc:
        return f"{path}: cannot read ({exc.strerror or exc})"
    if size != record.num_bytes:
        return (f"{path}: size {size} bytes differs from the {record.num_bytes} recorded in {listed_in} "
                "(truncated or modified)")
    return None


def _checked_stat(path: Path, record: FileRecord, listed_in: str, repair: str) -> os.stat_result:
    problem = size_problem(path, record, listed_in)
    if problem is not None:
        raise DatasetError(f"{problem}; {repair}")
    return path.stat()


def _verified_bytes(path: Path, record: FileRecord, listed_in: str, repair: str) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) != record.num_bytes or hashlib.sha256(data).hexdigest() != record.sha256:
        raise DatasetError(f"{path}: sha256 differs from {listed_in} (file modified or corrupted); {repair}")
    return data


def verify_file(path: Path, record: FileRecord, listed_in: str, *, recheck: bool = False,
                repair: str = REBUILD_HINT) -> None:
    """Check `path` against `record` unless this process already did (`recheck`: always).

    "Already did" means: this process hashed the same unchanged file (same device, inode, size and mtime).
    """
    key = _identity(path, _checked_stat(path, record, listed_in, repair))
    if recheck or key not in _verified:
        _verified_bytes(path, record, listed_in, repair)
        _verified.add(key)


def read_parquet(path: Path, record: FileRecord, listed_in: str, columns: list[str] | None = None, *,
                 recheck: bool = False, repair: str = REBUILD_HINT) -> pa.Table:
    """The Parquet file of `record`, checked (size, sha256 the first time, row count).

    Args:
        path: the file (already resolved inside its dataset).
        record: what the manifest says about it.
        listed_in: the manifest's name for messages ("manifest.json", "cache.json").
        columns: read only these columns.
        recheck: hash it even if this process has verified it before (`validate`).
        repair: what the message tells the user to do.

    Raises:
        DatasetError naming the file: missing, other size, other sha256, unreadable, other row count.
    """
    key = _identity(path, _checked_stat(path, record, listed_in, repair))
    try:
        if recheck or key not in _verified:
            table = pq.read_table(pa.BufferReader(_verified_bytes(path, record, listed_in, repair)), columns=columns)
            _verified.add(key)
        else:
            table = pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        message = " ".join(str(exc).split())
        raise DatasetError(f"{path}: not a readable Parquet file ({message})") from None
    if table.num_rows != record.num_rows:
        raise DatasetError(f"{path}: {table.num_rows} rows, {listed_in} records {record.num_rows}")
    return table


def forget_verified() -> None:
    """Forget which files were verified (tests; a process that wants to re-check everything)."""
    _verified.clear()

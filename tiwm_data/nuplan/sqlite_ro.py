"""Read-only SQLite connections to input files (nuPlan log databases, GeoPackage maps)."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Final

#: What reading a corrupt file can raise: SQLite's errors, and text (a value, a quick_check answer) that
#: is not UTF-8, which Python's sqlite3 does not always turn into an sqlite3.Error.
READ_ERRORS: Final[tuple[type[Exception], ...]] = (sqlite3.Error, UnicodeDecodeError)


def connect_read_only(path: Path) -> sqlite3.Connection:
    """A connection to the existing file `path` that cannot create or change it, whatever its path holds.

    The URI comes from pathlib, which percent-encodes '#', '?', '%', spaces and non-ASCII: in a URI built
    by hand an unescaped '#' or '?' ends the path, and SQLite then opens (and creates) another file,
    read-write, because the `mode=ro` that follows is no longer part of the query.

    Raises:
        sqlite3.Error: the file cannot be opened (the caller names the file in its error).
    """
    return sqlite3.connect(Path(path).resolve().as_uri() + "?mode=ro", uri=True)

"""One writer per output directory: an exclusive advisory lock (`flock(2)` on `<dir>/.tiwm-lock`) taken
before anything is written, released by the kernel however the holder exits (docs/data-safety.md,
"Locks"). Code that lists, empties or validates an output directory ignores `LOCK_FILE`."""

from __future__ import annotations

import datetime
import errno
import json
import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Final

from tiwm_data.core.errors import OutputDirError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory locks, the rest still works
    fcntl = None  # type: ignore[assignment]

LOCK_FILE: Final[str] = ".tiwm-lock"


def directory_entries(directory: Path) -> list[Path]:
    """The entries of `directory` (sorted), without its lock file; [] if it does not exist."""
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if p.name != LOCK_FILE)


def _holder(lock_path: Path) -> str:
    try:
        info = json.loads(lock_path.read_text(encoding="utf-8"))
        return f"pid {info['pid']} on {info['host']}, `{info['command']}`, since {info['started_utc']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"  # it may be writing the file right now


def _open_lock_file(directory: Path, lock_path: Path) -> int:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        return os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise OutputDirError(f"{directory}: cannot create the lock file {LOCK_FILE} ({exc.strerror or exc})") from None


def _flock(fd: int, directory: Path, lock_path: Path) -> None:
    if fcntl is None:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise OutputDirError(f"{directory}: cannot lock {LOCK_FILE} ({exc.strerror or exc})") from None
        raise OutputDirError(f"{directory}: in use by {_holder(lock_path)}; "
                             "wait for it to finish or choose another output directory") from None


def _same_file(fd: int, lock_path: Path) -> bool:
    try:
        return os.stat(lock_path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


@contextmanager
def exclusive_lock(directory: str | Path) -> Iterator[Path]:
    """Hold the lock of `directory` (created if missing) for the duration of the block.

    Raises:
        OutputDirError: another process holds it (the message names the directory and the holder),
            or the directory or its lock file cannot be created.
    """
    directory = Path(directory)
    lock_path = directory / LOCK_FILE
    while True:
        fd = _open_lock_file(directory, lock_path)
        try:
            _flock(fd, directory, lock_path)
        except BaseException:
            os.close(fd)
            raise
        if _same_file(fd, lock_path):
            break
        os.close(fd)  # its holder removed the file (a failed run cleaning up): lock the new one
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:200],
                "started_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
        except OSError:
            pass  # a full disk must not stop the run here; the message then says "another process"
        yield directory
    finally:
        os.close(fd)  # releases the flock

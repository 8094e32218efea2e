"""Run directories shared by every trainer (TIWM variants, the MLP baseline) and by `eval`: run.json
decides whether a directory may be reused (`plan_run_dir`), metrics.jsonl holds one JSON line per
finished epoch, and a writer holds the directory's lock and undoes its writes on failure
(`owned_output_dir`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias

from tiwm_data.core.errors import OutputDirError
from tiwm_data.storage.locking import LOCK_FILE, directory_entries, exclusive_lock
from tiwm_data.storage.writer import atomic_write_bytes

RUN_FILE: Final[str] = "run.json"
METRICS_FILE: Final[str] = "metrics.jsonl"

#: What `plan_run_dir` decides: start in an empty directory, continue the run there, or clear it first.
RunPlan: TypeAlias = Literal["fresh", "resume", "clear"]

#: run.json keys that may change without changing the result (the dataset is compared by hash).
_NOT_COMPARED: Final[frozenset[str]] = frozenset({"dataset", "profile_description"})


def seed_run_dir(base: Path, seed: int, num_seeds: int) -> Path:
    """Where the run with `seed` lives: `base` itself for one seed, `base/seed-<seed>` for several."""
    return base if num_seeds == 1 else base / f"seed-{seed}"


def comparable(identity: dict[str, Any]) -> dict[str, Any]:
    """`identity` as it reads back from JSON, minus what may change without changing the result."""
    out = {k: v for k, v in identity.items() if k not in _NOT_COMPARED}
    out["content_hash"] = (identity.get("dataset") or {}).get("content_hash")
    as_read: dict[str, Any] = json.loads(json.dumps(out))  # tuples become lists, as in the file
    return as_read


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """The metrics.jsonl lines of a run directory, oldest first ([] if there is none)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def write_metrics(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """Replace metrics.jsonl atomically with one sorted-key JSON line per record."""
    text = "".join(json.dumps(record, sort_keys=True) + "\n" for record in history)
    atomic_write_bytes(run_dir / METRICS_FILE, text.encode("utf-8"))


def plan_run_dir(run_dir: Path, identity: dict[str, Any], resume: bool, overwrite: bool,
                 epochs_done: Callable[[Path], int]) -> RunPlan:
    """Decide what to do with `run_dir` without touching it: "fresh", "resume" or "clear".

    Args:
        identity: the run.json this run would write (its "epochs" is the run's length).
        epochs_done: finished epochs of the run already in the directory (called only when its
            run.json matches).

    Raises:
        OutputDirError: the directory holds another run or other files (and not `overwrite`), or
            this run (and neither `resume` nor `overwrite`).
    """
    if run_dir.exists() and not run_dir.is_dir():
        raise OutputDirError(f"{run_dir}: exists and is not a directory")
    if not directory_entries(run_dir):  # missing, empty, or only our lock file
        return "fresh"
    if overwrite:
        return "clear"
    run_file = run_dir / RUN_FILE
    if not run_file.is_file():
        raise OutputDirError(f"{run_dir}: not empty and not a tiwm run directory (no {RUN_FILE}); "
                             "choose another --out or pass --overwrite")
    try:
        existing = json.loads(run_file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise OutputDirError(f"{run_file}: unreadable ({exc}); pass --overwrite to start over") from None
    mine, theirs = comparable(identity), comparable(existing if isinstance(existing, dict) else {})
    if mine != theirs:
        differing = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        raise OutputDirError(
            f"{run_dir}: holds a run of another config or dataset (differs in {', '.join(differing)}); "
            "choose another --out or pass --overwrite to replace it"
        )
    done, total = epochs_done(run_dir), int(identity["epochs"])
    if not resume:
        state = "a complete run" if done >= total else f"a partial run ({done} of {total} epochs)"
        raise OutputDirError(f"{run_dir}: already holds {state} of this config; "
                             "pass --resume to continue it or --overwrite to start over")
    return "resume"


class OwnedWrites:
    """What this process wrote into the output directory it holds (see `owned_output_dir`).

    Args:
        directory: the locked directory.
        created: the directories that did not exist before this process took the lock: `directory`
            and its missing parents, deepest first.
    """

    def __init__(self, directory: Path, created: list[Path]) -> None:
        self.directory = directory
        self.created = created
        self.kept = False
        self._written: list[Path] = []

    def creating(self, path: Path) -> None:
        """Call before writing `path` (a file or a directory): if it does not exist yet, this process
        creates it, and a failure before `keep()` removes it. A path that exists is not registered:
        what this process did not create is never removed."""
        if not self.kept and not path.exists() and not path.is_symlink():
            self._written.append(path)

    def keep(self) -> None:
        """From now on a failure removes nothing (the directory holds something worth resuming)."""
        self.kept = True

    def undo(self) -> None:
        """Remove the registered paths (newest first; a directory only if empty), then the created
        directories that hold nothing but the lock file. Errors are ignored: this runs while
        another error propagates, and what cannot be removed stays."""
        for path in reversed(self._written):
            try:
                if path.is_dir() and not path.is_symlink():
                    path.rmdir()
                else:
                    path.unlink(missing_ok=True)
            except OSError:
                pass
        self._written.clear()
        for directory in self.created:  # deepest first
            try:
                if directory == self.directory:
                    if directory_entries(directory):
                        return
                    (directory / LOCK_FILE).unlink(missing_ok=True)  # still held: the fd stays open
                directory.rmdir()
            except OSError:
                return


def _missing_directories(directory: Path) -> list[Path]:
    """`directory` and its parents that do not exist, deepest first."""
    missing: list[Path] = []
    current = directory
    while not current.exists() and current.parent != current:
        missing.append(current)
        current = current.parent
    return missing


def _remove_empty(directories: list[Path]) -> None:
    """rmdir each of `directories` (deepest first) until one is not empty or cannot be removed."""
    for directory in directories:
        try:
            directory.rmdir()
        except OSError:
            return


@contextmanager
def owned_output_dir(directory: str | Path) -> Iterator[OwnedWrites]:
    """Hold `directory`'s lock (creating it) for the block; on an error before `keep()`, undo this
    process's writes (`OwnedWrites.undo`) while still holding the lock, then re-raise.

    Every command that writes a directory holds its lock (on
    `tiwm_data.storage.locking.exclusive_lock`) from before its first write to its end, so a second
    process is refused with one line naming the directory and the holder. Until the writer calls
    `OwnedWrites.keep()` (a TIWM run after its first checkpoint, an MLP run after its first epoch),
    a failure removes exactly what it registered as written by this process, then the directories
    it created if they are empty: a run refused or failed before it has anything to resume leaves
    nothing behind, and nothing that this process did not write is ever removed.

    Raises:
        OutputDirError: `directory` is a file, cannot be created, or another process holds its lock
            (the message names the directory and the holder).
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise OutputDirError(f"{directory}: exists and is not a directory")
    created = _missing_directories(directory)
    lock = ExitStack()
    try:
        lock.enter_context(exclusive_lock(directory))
    except OutputDirError:
        _remove_empty(created)  # created before the lock file could be: nothing of ours is in them
        raise
    with lock:
        writes = OwnedWrites(directory, created)
        try:
            yield writes
        except BaseException:
            if not writes.kept:
                writes.undo()
            raise

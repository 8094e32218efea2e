"""Run directories shared by every trainer (TIWM variants, the MLP baseline): run.json decides
whether a directory may be reused, metrics.jsonl holds one JSON line per finished epoch."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

from tiwm_data.errors import OutputDirError
from tiwm_data.writer import atomic_write_bytes

__all__ = ["METRICS_FILE", "RUN_FILE", "plan_run_dir", "read_metrics", "seed_run_dir", "write_metrics"]

RUN_FILE: Final[str] = "run.json"
METRICS_FILE: Final[str] = "metrics.jsonl"

#: run.json keys that may change without changing the result (the dataset is compared by hash).
_NOT_COMPARED: Final[frozenset[str]] = frozenset({"dataset", "profile_description"})


def seed_run_dir(base: Path, seed: int, num_seeds: int) -> Path:
    """Where the run with `seed` lives: `base` itself for one seed, `base/seed-<seed>` for several."""
    return base if num_seeds == 1 else base / f"seed-{seed}"


def comparable(identity: dict[str, Any]) -> dict[str, Any]:
    """`identity` as it reads back from JSON, minus what may change without changing the result."""
    out = {k: v for k, v in identity.items() if k not in _NOT_COMPARED}
    out["content_hash"] = (identity.get("dataset") or {}).get("content_hash")
    return json.loads(json.dumps(out))  # tuples become lists, as in the file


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
                 epochs_done: Callable[[Path], int]) -> str:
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
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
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

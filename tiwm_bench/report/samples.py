"""The per-sample scores beside each eval.json (eval-samples.parquet), read once per report for the speed
bands and the paired tests (`load_samples`): checked against the digest their eval.json names, put in one
(scenario, anchor frame) order and averaged over a planner's seeds."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiwm_bench.evaluation.scoring import read_samples
from tiwm_bench.report.records import PlannerRecord, planner_groups
from tiwm_bench.report.significance import mean_over_seeds
from tiwm_data.core.errors import OutputDirError


@dataclass(frozen=True)
class PlannerSamples:
    """One planner's per-sample ADE (MAX, m), averaged over its seeds, sorted by (scenario, anchor frame)."""

    scenario_ids: np.ndarray
    anchor_frames: np.ndarray
    ade_m: np.ndarray
    speed_mps: np.ndarray
    dataset_hashes: tuple[str, ...]


def shown_path(path: Path, root: Path | None) -> str:
    """`path` relative to the report's root when it lies below it (reports do not depend on where root is)."""
    if root is not None:
        try:
            return str(path.relative_to(root))
        except ValueError:
            pass
    return str(path)


def load_group_samples(group: Sequence[PlannerRecord], root: Path | None) -> PlannerSamples | str:
    """The group's per-sample files, checked against their eval.json, seed-averaged; or why not."""
    keys, values, speed = None, [], None
    for record in group:
        reference = (record.document or {}).get("samples")
        if not isinstance(reference, dict) or not isinstance(reference.get("file"), str):
            return (f"{shown_path(record.path, root)} names no per-sample file (scored before they existed: "
                    "rerun `tiwm-bench eval`)")
        path = record.path.parent / Path(reference["file"]).name
        try:
            scores = read_samples(path, reference.get("sha256"))
        except OutputDirError as exc:
            return str(exc).replace(str(path), shown_path(path, root), 1)
        ids, anchors = np.array(scores.scenario_ids, dtype=str), np.asarray(scores.anchor_frames, dtype=np.int64)
        order = np.lexsort((anchors, ids))
        if keys is None:
            keys, speed = (ids[order], anchors[order]), np.asarray(scores.speed_mps, np.float64)[order]
        elif not (np.array_equal(keys[0], ids[order]) and np.array_equal(keys[1], anchors[order])):
            return f"the seeds of {record.planner} were scored on different samples"
        values.append(scores.ade_m[order])
    assert keys is not None and speed is not None  # a group holds at least one record
    return PlannerSamples(keys[0], keys[1], mean_over_seeds(values), speed,
                          tuple(sorted({r.dataset_hash or "unknown" for r in group})))


def load_samples(records: Sequence[PlannerRecord], root: str | Path | None = None) -> dict[str, PlannerSamples | str]:
    """`load_group_samples` of every planner of `records`, keyed by planner; `root` as there.

        samples = load_samples(records, root)   # {planner: PlannerSamples, or the reason there are none}
    """
    root_path = None if root is None else Path(root)
    return {group[0].planner: load_group_samples(group, root_path) for group in planner_groups(records)}

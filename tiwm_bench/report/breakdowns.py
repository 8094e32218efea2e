"""Table I broken down, the checks a reviewer asks for next to it: top-1 vs best-of-K (`mode_table`), stopped
vs moving samples (`speed_table`, from eval.json) and ADE in bands of ego speed (`speed_band_table`, from
the per-sample files).

    speed_band_table(records, root)["rows"][0]["bands"]   # [{low_mps, high_mps, num_samples, ade_m}, ...]
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from itertools import pairwise
from pathlib import Path
from typing import Any, Final

from tiwm_bench.evaluation.scoring import STOPPED_SPEED_MPS
from tiwm_bench.report.aggregate import aggregate, mean_std, row_head, unique
from tiwm_bench.report.records import PlannerRecord, as_object, planner_groups
from tiwm_bench.report.samples import PlannerSamples, load_samples
from tiwm_bench.report.tables import STD_NOTE

_MODE_NOTE: Final[str] = (
    "Both ADEs are over all waypoints (0.5 … 3 s): top-1 is the highest-weight mode, minADE_K the best of the K "
    "modes per sample (an oracle). Mode accuracy is the fraction of samples whose highest-weight mode is the "
    "best-of-K mode (smallest all-step ADE); — for K = 1, where it means nothing.")
_SPEED_NOTE: Final[str] = (
    f"Stopped: ego speed at the anchor t below {STOPPED_SPEED_MPS} m/s "
    "(tiwm_bench.evaluation.scoring.STOPPED_SPEED_MPS), taken from the logged rear-axle displacement between "
    "t - 0.5 s and t; moving: all others. n is the number of validation samples in each group. ADE and FDE "
    "are the MAX protocol's, of the highest-weight mode.")
#: Edges (m/s) of `speed_band_table`'s bands: stopped, urban speeds, arterial speeds, faster.
SPEED_BAND_EDGES_MPS: Final[tuple[float, ...]] = (STOPPED_SPEED_MPS, 6.0, 12.0)
_BAND_NOTE: Final[str] = (
    "Speed as in the stopped / moving split. Each sample's ADE is averaged over the planner's seeds first; no ± "
    "(the spread is in Table I). Read a row against constant velocity's: a learned planner that wins at low "
    "speed and loses at high speed has not learnt to read speed, or to keep it, from its input.")


def mode_table(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """Top-1 vs best-of-K per planner: all-step ADE of the highest-weight mode, minADE_K and the mode accuracy.

    Returns:
        {"caption", "notes", "rows"}; each row has the Table I head (planner, label, kind, seeds, ...),
        num_modes, top1_ade_all_steps_m, min_ade_m ({mean, std} | None, metres), top1_minus_min_ade_m
        (difference of the means | None) and mode_accuracy ({mean, std} fraction | None; None for K = 1
        and for an eval.json written before the field existed).
    """
    rows = []
    for group in planner_groups(records):
        metrics = [(r.document or {}).get("metrics") or {} for r in group]
        top1 = aggregate([mean_std(m.get("ade_all_steps_m")) for m in metrics])
        best = aggregate([mean_std(m.get("min_ade_m")) for m in metrics])
        rows.append({
            **row_head(group), "num_modes": unique([m.get("num_modes") for m in metrics]),
            "top1_ade_all_steps_m": top1, "min_ade_m": best,
            "top1_minus_min_ade_m": None if top1 is None or best is None else top1["mean"] - best["mean"],
            "mode_accuracy": aggregate([(m.get("mode_accuracy"), None) for m in metrics]),
        })
    return {"caption": "Top-1 vs best-of-K: what choosing a mode by its weight costs against the oracle.",
            "notes": [_MODE_NOTE, STD_NOTE], "rows": rows}


def speed_table(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """ADE / FDE (MAX, top-1) of the stopped and the moving samples per planner (eval.json speed_split).

    Returns:
        {"caption", "notes", "stopped_below_mps", "rows"}; each row has the Table I head and "stopped" /
        "moving": {num_samples (int, a list if the seeds differ, None if unknown), ade_m, fde_m ({mean, std} | None)}.
    """
    rows = []
    for group in planner_groups(records):
        splits = [((r.document or {}).get("metrics") or {}).get("speed_split") or {} for r in group]
        row: dict[str, Any] = row_head(group)
        for name in ("stopped", "moving"):
            parts = [as_object(s.get(name)) for s in splits]
            row[name] = {"num_samples": unique([p.get("num_samples") for p in parts]),
                         **{key: aggregate([mean_std(p.get(key)) for p in parts]) for key in ("ade_m", "fde_m")}}
        rows.append(row)
    return {"caption": f"ADE / FDE (m, MAX protocol, top-1) of stopped (ego speed at t < {STOPPED_SPEED_MPS} m/s) "
                       "and moving samples.",
            "notes": [_SPEED_NOTE, STD_NOTE], "stopped_below_mps": STOPPED_SPEED_MPS, "rows": rows}


def speed_band_table(records: Sequence[PlannerRecord], root: str | Path | None = None,
                     samples: Mapping[str, PlannerSamples | str] | None = None) -> dict[str, Any]:
    """ADE (MAX, top-1, seed-averaged per sample) of each planner in bands of ego speed at t
    (`SPEED_BAND_EDGES_MPS`), from the per-sample files: where a planner wins or loses against another.

    `samples`: `load_samples(records, root)` when the caller has it already; None reads the files.

    Returns:
        {"caption", "notes", "edges_mps", "rows"}; each row has the Table I head, "reason" (why it has no
        bands, else None) and "bands": [{"low_mps", "high_mps" (None: open), "num_samples", "ade_m" (None if
        empty)}] | None.
    """
    edges = (0.0, *SPEED_BAND_EDGES_MPS, math.inf)
    by_planner = load_samples(records, root) if samples is None else samples
    rows = []
    for group in planner_groups(records):
        planner_samples = by_planner[group[0].planner]
        row: dict[str, Any] = {**row_head(group), "reason": None, "bands": None}
        if isinstance(planner_samples, str):
            row["reason"] = planner_samples
        else:
            row["bands"] = []
            for low, high in pairwise(edges):
                mask = (planner_samples.speed_mps >= low) & (planner_samples.speed_mps < high)
                row["bands"].append({"low_mps": low, "high_mps": None if math.isinf(high) else high,
                                     "num_samples": int(mask.sum()),
                                     "ade_m": float(planner_samples.ade_m[mask].mean()) if mask.any() else None})
        rows.append(row)
    return {"caption": "ADE (m, MAX protocol, top-1) by ego speed at t; n samples per band.",
            "notes": [_BAND_NOTE], "edges_mps": list(SPEED_BAND_EDGES_MPS), "rows": rows}

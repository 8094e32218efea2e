"""Table I broken down, the checks a reviewer asks for next to it: top-1 vs best-of-K (`mode_table`), stopped
vs moving samples (`speed_table`, from eval.json) and ADE in bands of ego speed (`speed_band_table`, from
the per-sample files)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, Final

from tiwm_bench.evaluation.scoring import STOPPED_SPEED_MPS
from tiwm_bench.report.aggregate import (
    MeanStd,
    RowHead,
    aggregate,
    as_json,
    head_fields,
    mean_std,
    row_head,
    unique,
)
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


@dataclass(frozen=True)
class ModeRow(RowHead):
    """One planner's top-1 vs best-of-K: the `RowHead`, then

    Attributes:
        num_modes: K (a list if the runs differ, None if unknown).
        top1_ade_all_steps_m: all-step ADE of the highest-weight mode (metres).
        min_ade_m: minADE_K (metres).
        top1_minus_min_ade_m: the difference of the two means (None if one is missing).
        mode_accuracy: the fraction of samples whose highest-weight mode is the best-of-K mode (None
            for K = 1 and for an eval.json without the field).
    """

    num_modes: Any
    top1_ade_all_steps_m: MeanStd | None
    min_ade_m: MeanStd | None
    top1_minus_min_ade_m: float | None
    mode_accuracy: MeanStd | None


@dataclass(frozen=True)
class ModeTable:
    """Top-1 vs best-of-K, one row per planner (JSON by `to_dict`)."""

    caption: str
    notes: tuple[str, ...]
    rows: tuple[ModeRow, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one key per field, rows as objects."""
        return as_json(self)


def mode_table(records: Sequence[PlannerRecord]) -> ModeTable:
    """Top-1 vs best-of-K per planner: all-step ADE of the highest-weight mode, minADE_K and the mode accuracy."""
    rows = []
    for group in planner_groups(records):
        metrics = [(r.document or {}).get("metrics") or {} for r in group]
        top1 = aggregate([mean_std(m.get("ade_all_steps_m")) for m in metrics])
        best = aggregate([mean_std(m.get("min_ade_m")) for m in metrics])
        rows.append(ModeRow(
            **head_fields(row_head(group)), num_modes=unique([m.get("num_modes") for m in metrics]),
            top1_ade_all_steps_m=top1, min_ade_m=best,
            top1_minus_min_ade_m=None if top1 is None or best is None else top1["mean"] - best["mean"],
            mode_accuracy=aggregate([(m.get("mode_accuracy"), None) for m in metrics]),
        ))
    return ModeTable(caption="Top-1 vs best-of-K: what choosing a mode by its weight costs against the oracle.",
                     notes=(_MODE_NOTE, STD_NOTE), rows=tuple(rows))


@dataclass(frozen=True)
class SpeedGroup:
    """One planner's stopped or moving samples: their count (a list if the seeds differ, None if unknown)
    and their ADE / FDE (MAX, top-1; metres)."""

    num_samples: Any
    ade_m: MeanStd | None
    fde_m: MeanStd | None


@dataclass(frozen=True)
class SpeedRow(RowHead):
    """One planner's stopped and moving samples: the `RowHead`, then `stopped` and `moving`."""

    stopped: SpeedGroup
    moving: SpeedGroup


@dataclass(frozen=True)
class SpeedTable:
    """Stopped vs moving samples, one row per planner (JSON by `to_dict`)."""

    caption: str
    notes: tuple[str, ...]
    stopped_below_mps: float
    rows: tuple[SpeedRow, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one key per field, rows as objects."""
        return as_json(self)


def speed_table(records: Sequence[PlannerRecord]) -> SpeedTable:
    """ADE / FDE (MAX, top-1) of the stopped and the moving samples per planner (eval.json speed_split)."""
    rows = []
    for group in planner_groups(records):
        splits = [((r.document or {}).get("metrics") or {}).get("speed_split") or {} for r in group]
        parts = {name: [as_object(s.get(name)) for s in splits] for name in ("stopped", "moving")}
        groups = {name: SpeedGroup(num_samples=unique([p.get("num_samples") for p in found]),
                                   ade_m=aggregate([mean_std(p.get("ade_m")) for p in found]),
                                   fde_m=aggregate([mean_std(p.get("fde_m")) for p in found]))
                  for name, found in parts.items()}
        rows.append(SpeedRow(**head_fields(row_head(group)), stopped=groups["stopped"], moving=groups["moving"]))
    return SpeedTable(
        caption=f"ADE / FDE (m, MAX protocol, top-1) of stopped (ego speed at t < {STOPPED_SPEED_MPS} m/s) "
                "and moving samples.",
        notes=(_SPEED_NOTE, STD_NOTE), stopped_below_mps=STOPPED_SPEED_MPS, rows=tuple(rows))


@dataclass(frozen=True)
class SpeedBand:
    """One band of ego speed at t, [low_mps, high_mps) (high None: open): its samples and their mean ADE
    (None if empty)."""

    low_mps: float
    high_mps: float | None
    num_samples: int
    ade_m: float | None


@dataclass(frozen=True)
class BandRow(RowHead):
    """One planner's ADE by speed band: the `RowHead`, then its `bands` (None, with the `reason`, when it
    has no per-sample files)."""

    reason: str | None
    bands: tuple[SpeedBand, ...] | None


@dataclass(frozen=True)
class BandTable:
    """ADE by ego-speed band, one row per planner (JSON by `to_dict`); `edges_mps` are the inner band edges."""

    caption: str
    notes: tuple[str, ...]
    edges_mps: tuple[float, ...]
    rows: tuple[BandRow, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one key per field, rows as objects."""
        return as_json(self)


def _bands(samples: PlannerSamples, edges: tuple[float, ...]) -> tuple[SpeedBand, ...]:
    bands = []
    for low, high in pairwise(edges):
        mask = (samples.speed_mps >= low) & (samples.speed_mps < high)
        bands.append(SpeedBand(low_mps=low, high_mps=None if math.isinf(high) else high,
                               num_samples=int(mask.sum()),
                               ade_m=float(samples.ade_m[mask].mean()) if mask.any() else None))
    return tuple(bands)


def speed_band_table(records: Sequence[PlannerRecord], root: str | Path | None = None,
                     samples: Mapping[str, PlannerSamples | str] | None = None) -> BandTable:
    """ADE (MAX, top-1, seed-averaged per sample) of each planner in bands of ego speed at t
    (`SPEED_BAND_EDGES_MPS`), from the per-sample files: where a planner wins or loses against another.

        speed_band_table(records, root).rows[0].bands   # (SpeedBand(low_mps, high_mps, num_samples, ade_m), ...)

    `samples`: `load_samples(records, root)` when the caller has it already; None reads the files.
    """
    edges = (0.0, *SPEED_BAND_EDGES_MPS, math.inf)
    by_planner = load_samples(records, root) if samples is None else samples
    rows = []
    for group in planner_groups(records):
        planner_samples = by_planner[group[0].planner]
        if isinstance(planner_samples, str):
            rows.append(BandRow(**head_fields(row_head(group)), reason=planner_samples, bands=None))
        else:
            rows.append(BandRow(**head_fields(row_head(group)), reason=None, bands=_bands(planner_samples, edges)))
    return BandTable(caption="ADE (m, MAX protocol, top-1) by ego speed at t; n samples per band.",
                     notes=(_BAND_NOTE,), edges_mps=SPEED_BAND_EDGES_MPS, rows=tuple(rows))

"""Table I and Table II as data (`table1`, `table2`: frozen rows, JSON by `to_dict`), each with the stamp
of what it was computed from; their text forms (markdown, CSV) are `tiwm_bench.report.render`'s."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

from tiwm_bench.core.labels import COLLISION_KEYS, METRIC_KEYS_M, TOP1_MAX_PROTOCOL
from tiwm_bench.report.aggregate import (
    DASH,
    MeanStd,
    RowHead,
    aggregate,
    as_json,
    head_fields,
    mean_std,
    row_head,
    unique,
)
from tiwm_bench.report.records import PlannerRecord, as_object, planner_groups, seeds_of
from tiwm_data.core.checks import is_int
from tiwm_data.core.errors import ConfigError

#: The training settings the stamp shows per planner.
TRAIN_CONFIG_KEYS: Final[tuple[str, ...]] = ("epochs", "learning_rate", "batch_size", "weight_decay", "history_frame")
#: At most this many epochs (columns) in `default_table2_epochs`.
TABLE2_MAX_COLUMNS: Final[int] = 8

_TOP1_NOTE: Final[str] = (
    "MAX / AVG L2, ADE, FDE and collision columns score the highest-weight mode (top-1 by weight); "
    "minADE_K / minFDE_K are best-of-K over the planner's K modes (an oracle; K = 1 for single-trajectory "
    "planners, where they equal ADE all steps and FDE).")
STD_NOTE: Final[str] = (
    "± is the std over validation samples (population, ddof = 0) for one run; for n ≥ 2 seeds the value is "
    "the mean over seeds of each seed's sample mean ± the sample std (ddof = 1) across seeds.")
_COLLISION_STD_NOTE: Final[str] = "A collision rate of one run has no ± (eval.json keeps no per-sample spread)."


@dataclass(frozen=True)
class PlannerOrigin:
    """What one planner's numbers were computed from (the stamp's "planners" entry).

    Attributes:
        seeds: its runs' training seeds.
        dataset_hashes: the distinct content hashes of the data they were scored on, sorted.
        profile: the training profile, or the sorted distinct profiles when the runs differ (None: none).
        train_config: `TRAIN_CONFIG_KEYS` of the first run's training settings (None: training-free).
    """

    seeds: tuple[int, ...]
    dataset_hashes: tuple[str, ...]
    profile: Any
    train_config: dict[str, Any] | None


@dataclass(frozen=True)
class Stamp:
    """What a table's numbers were computed from.

    Attributes:
        dataset_hashes: the distinct dataset content hashes of all records, sorted.
        mixed_datasets: more than one of them (rows on different data are not comparable).
        splits: the scored splits; profiles: the training profiles (each sorted, distinct).
        planners: per planner, in Table I order, its `PlannerOrigin`.
    """

    dataset_hashes: tuple[str, ...]
    mixed_datasets: bool
    splits: tuple[str, ...]
    profiles: tuple[str, ...]
    planners: dict[str, PlannerOrigin]


def stamp(records: Sequence[PlannerRecord]) -> Stamp:
    """What the numbers were computed from: dataset hash(es), split(s), profile(s), train config, seeds."""
    planners: dict[str, PlannerOrigin] = {}
    for group in planner_groups(records):
        config = group[0].train_config
        planners[group[0].planner] = PlannerOrigin(
            seeds=seeds_of(group),
            dataset_hashes=tuple(sorted({r.dataset_hash for r in group if r.dataset_hash})),
            profile=unique([r.profile for r in group]),
            train_config=None if config is None else {k: config.get(k) for k in TRAIN_CONFIG_KEYS},
        )
    hashes = tuple(sorted({r.dataset_hash for r in records if r.dataset_hash}))
    return Stamp(
        dataset_hashes=hashes,
        mixed_datasets=len(hashes) > 1,
        splits=tuple(sorted({str(r.document.get("split")) for r in records
                             if r.document and r.document.get("split")})),
        profiles=tuple(sorted({r.profile for r in records if r.profile})),
        planners=planners,
    )


@dataclass(frozen=True)
class Table1Row(RowHead):
    """One planner's row of Table I: the `RowHead`, then

    Attributes:
        num_parameters, num_samples, num_modes: the runs' value, or the sorted distinct values when they
            differ (None: unknown).
        sources: the eval.json files of the runs.
        metrics: per `METRIC_KEYS_M` key, the cell (metres) or None.
        collision: per `COLLISION_KEYS` key, the cell (fractions) or None.
    """

    num_parameters: Any
    num_samples: Any
    num_modes: Any
    sources: tuple[str, ...]
    metrics: dict[str, MeanStd | None]
    collision: dict[str, MeanStd | None]


@dataclass(frozen=True)
class Table1:
    """Table I: one row per planner, every metric of `tiwm_bench.metrics.open_loop` (± and seeds: docs/report.md)."""

    caption: str
    units: dict[str, str]
    notes: tuple[str, ...]
    stamp: Stamp
    metric_keys_m: tuple[str, ...]
    collision_keys: tuple[str, ...]
    rows: tuple[Table1Row, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one key per field, rows and stamp as objects."""
        return as_json(self)


def table1(records: Sequence[PlannerRecord]) -> Table1:
    """Table I of `records` (from `collect`), rows in Table I order.

        doc = table1(collect("runs/abl"))       # one row per planner, every metric of eval.json
        doc.rows[0].metrics["ade_m"]            # {"mean", "std"} | None (metres)
    """
    rows = []
    for group in planner_groups(records):
        docs = [r.document or {} for r in group]
        metrics = [d.get("metrics") or {} for d in docs]
        collision = [as_object(m.get("collision")) for m in metrics]
        rows.append(Table1Row(
            **head_fields(row_head(group)),
            num_parameters=unique([d.get("num_parameters") for d in docs]),
            num_samples=unique([d.get("num_samples", m.get("num_samples"))
                                for d, m in zip(docs, metrics, strict=True)]),
            num_modes=unique([m.get("num_modes") for m in metrics]),
            sources=tuple(str(r.path) for r in group),
            metrics={key: aggregate([mean_std(m.get(key)) for m in metrics]) for key in METRIC_KEYS_M},
            collision={key: aggregate([(c.get(key), None) for c in collision]) for key in COLLISION_KEYS},
        ))
    return Table1(
        caption="Table I: open-loop planning metrics per planner.",
        units={"metrics": "m", "collision": "fraction of samples (percent in the md and csv)"},
        notes=(_TOP1_NOTE, STD_NOTE, _COLLISION_STD_NOTE),
        stamp=stamp(records),
        metric_keys_m=METRIC_KEYS_M, collision_keys=COLLISION_KEYS,
        rows=tuple(rows),
    )


def default_table2_epochs(last_epoch: int) -> list[int]:
    """Every epoch up to 10; beyond, 1, the last, and the round epochs (1-2-3-5 × 10^k) nearest to 6
    log-spaced points between (duplicates dropped): 3000 gives 1, 3, 10, 30, 100, 300, 1000, 3000."""
    if last_epoch <= 0:
        return []
    if last_epoch <= 10:
        return list(range(1, last_epoch + 1))
    round_epochs = [m * 10 ** p for p in range(len(str(last_epoch))) for m in (1, 2, 3, 5)]
    targets = [last_epoch ** (i / (TABLE2_MAX_COLUMNS - 1)) for i in range(1, TABLE2_MAX_COLUMNS - 1)]
    between = {min(round_epochs, key=lambda e: (abs(math.log(e / t)), e)) for t in targets}
    return [1, *sorted(e for e in between if 1 < e < last_epoch), last_epoch]


def _history_cell(by_epoch: Sequence[dict[int, dict[str, Any]]], epoch: int, key: str) -> MeanStd | None:
    """`key` ("val_ade_m" or "val_fde_m") at `epoch` across seeds (one {epoch: line} each); None unless
    every seed reached that epoch. One seed's ± is the sample std its "val" block recorded."""
    values = []
    for lines in by_epoch:
        line = lines.get(epoch)
        if line is None or line.get(key) is None:
            return None
        val = as_object(line.get("val"))
        values.append((line[key], mean_std(val.get(key.removeprefix("val_")))[1]))
    return aggregate(values)


@dataclass(frozen=True)
class Table2Cell:
    """One epoch of a Table II row: validation ADE and FDE, each None where not every seed reached it."""

    epoch: int
    val_ade_m: MeanStd | None
    val_fde_m: MeanStd | None


@dataclass(frozen=True)
class BestEpoch:
    """The epoch of the lowest mean validation ADE and that mean (metres)."""

    epoch: int
    mean: float


@dataclass(frozen=True)
class Table2Row(RowHead):
    """One planner's row of Table II: the `RowHead`, then

    Attributes:
        last_epoch: the last epoch every seed reached.
        best_val_ade_m: the epoch of the lowest val ADE over the epochs all seeds have (None: none).
        cells: one per column of the table.
    """

    last_epoch: int
    best_val_ade_m: BestEpoch | None
    cells: tuple[Table2Cell, ...]


@dataclass(frozen=True)
class Table2:
    """Table II: validation ADE / FDE at chosen epochs."""

    caption: str
    notes: tuple[str, ...]
    stamp: Stamp
    epochs: tuple[int, ...]
    rows: tuple[Table2Row, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one key per field, rows and stamp as objects."""
        return as_json(self)


def table2(records: Sequence[PlannerRecord], epochs: Sequence[int] | None = None) -> Table2:
    """Table II: validation ADE / FDE (MAX protocol, top-1 by weight) of every planner with a history at `epochs`.

        table2(records, epochs=[1, 10, 100])    # val ADE / FDE from the metrics.jsonl histories

    Args:
        records: from `collect`.
        epochs: the epochs (columns) to show; None: `default_table2_epochs` of the longest TIWM
            history (of the longest history when there is no TIWM run).

    Raises:
        ConfigError: an epoch is not an integer >= 1.
    """
    # A seed without history stays in its planner's group, so that planner's cells show "—", not better numbers.
    groups = [g for g in planner_groups(records) if any(r.history for r in g)]
    if epochs is None:
        # The TIWM runs set the columns: the MLP baseline's epochs are a different, much cheaper unit.
        chosen = [g for g in groups if g[0].kind == "tiwm"] or groups
        columns = default_table2_epochs(max((r.last_epoch for g in chosen for r in g), default=0))
    else:
        for epoch in epochs:
            if not is_int(epoch) or epoch < 1:
                raise ConfigError(f"table2 epochs: each must be an integer >= 1, got {epoch!r}")
        columns = sorted(set(epochs))
    rows = []
    for group in groups:
        by_epoch = [{line["epoch"]: line for line in r.history} for r in group]
        common = sorted(set.intersection(*(set(lines) for lines in by_epoch)))
        ade_cells = [(e, _history_cell(by_epoch, e, "val_ade_m")) for e in common]
        curve = [(e, cell["mean"]) for e, cell in ade_cells if cell is not None]
        best = min(curve, key=lambda item: (item[1], item[0]), default=None)
        rows.append(Table2Row(
            **head_fields(row_head(group)),
            last_epoch=min(r.last_epoch for r in group),
            best_val_ade_m=None if best is None else BestEpoch(epoch=best[0], mean=best[1]),
            cells=tuple(Table2Cell(epoch=e, val_ade_m=_history_cell(by_epoch, e, "val_ade_m"),
                                   val_fde_m=_history_cell(by_epoch, e, "val_fde_m")) for e in columns),
        ))
    return Table2(
        caption=f"Table II: validation ADE / FDE (m, {TOP1_MAX_PROTOCOL}) at chosen training epochs.",
        notes=(STD_NOTE, f"{DASH}: epoch not reached (by every seed of that planner)."),
        stamp=stamp(records), epochs=tuple(columns), rows=tuple(rows),
    )

"""How the runs of one planner become one table cell (`aggregate`: one seed's mean ± std over samples as
it is, several seeds' mean of the seed means ± their sample std) and the columns every row starts with
(`RowHead`)."""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Final, Literal, TypeAlias, TypedDict

from tiwm_bench.evaluation.run import PlannerKind
from tiwm_bench.report.records import PlannerRecord, seeds_of

#: What every table, figure footer and summary shows for a value that is missing (`aggregate`'s None).
DASH: Final[str] = "—"


class MeanStd(TypedDict):
    """A table cell: a mean and its ± (None where there is none, e.g. a collision rate of one run)."""

    mean: float
    std: float | None


def aggregate(values: Sequence[tuple[float | None, float | None]]) -> MeanStd | None:
    """One run: its (mean, std) as they are. Several: mean of the means ± their sample std (ddof = 1).

        aggregate([(0.61, 0.40)])                # {"mean": 0.61, "std": 0.40}: one run, std over samples
        aggregate([(0.61, 0.4), (0.65, 0.5)])    # {"mean": 0.63, "std": 0.028...}: std over seeds (ddof = 1)

    None if any run lacks the value: a mean over the runs that have it would silently mix populations.
    """
    if not values or any(mean is None for mean, _ in values):
        return None
    if len(values) == 1:
        mean, std = values[0]
        assert mean is not None  # checked above
        return {"mean": mean, "std": std}
    means = [float(mean) for mean, _ in values if mean is not None]  # all are (checked above)
    return {"mean": statistics.fmean(means), "std": statistics.stdev(means)}


def mean_std(cell: Any) -> tuple[float | None, float | None]:
    """(mean, std) of an eval.json cell: a {"mean", "std"} block, or a bare number (no std)."""
    if isinstance(cell, dict):
        return cell.get("mean"), cell.get("std")
    return (float(cell), None) if isinstance(cell, (int, float)) and not isinstance(cell, bool) else (None, None)


def unique(values: Sequence[Any]) -> Any:
    """The value when all runs agree, else the sorted distinct values (shown, not hidden)."""
    distinct = sorted(set(v for v in values if v is not None), key=str)
    return None if not distinct else distinct[0] if len(distinct) == 1 else distinct


#: What a row's ± is taken over: the seeds (several runs) or the samples of its one run.
StdOver: TypeAlias = Literal["seeds", "samples"]


@dataclass(frozen=True)
class RowHead:
    """The columns every table row starts with: who, which seeds, how the ± was taken, which data.

    Attributes:
        planner: variant or baseline name.
        label: its Table I row label.
        kind: what produced it (eval.json "kind").
        seeds: the runs' training seeds in order (none for training-free planners).
        num_runs: runs of the planner.
        std_over: what the row's ± is over.
        dataset_hashes: the distinct content hashes of the data its runs were scored on, sorted.
    """

    planner: str
    label: str
    kind: PlannerKind
    seeds: tuple[int, ...]
    num_runs: int
    std_over: StdOver
    dataset_hashes: tuple[str, ...]


def row_head(group: Sequence[PlannerRecord]) -> RowHead:
    """The head of the row of `group` (one planner's records)."""
    return RowHead(
        planner=group[0].planner, label=group[0].table_label, kind=group[0].kind, seeds=seeds_of(group),
        num_runs=len(group), std_over="seeds" if len(group) > 1 else "samples",
        dataset_hashes=tuple(sorted({r.dataset_hash for r in group if r.dataset_hash})),
    )


def as_json(table: Any) -> dict[str, Any]:
    """A table dataclass as the JSON object the report writes: nested dataclasses as objects, tuples as lists."""

    def lists(value: Any) -> Any:
        if isinstance(value, dict):
            return {key: lists(item) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [lists(item) for item in value]
        return value

    document: dict[str, Any] = lists(asdict(table))
    return document


def head_fields(head: RowHead) -> dict[str, Any]:
    """`head`'s fields by name, to build a row that starts with them (`Row(**head_fields(head), ...)`)."""
    return {field.name: getattr(head, field.name) for field in fields(RowHead)}

"""The report's input: one `PlannerRecord` per scored run (an eval.json and the metrics.jsonl beside
it, or a run.json + metrics.jsonl not yet scored), and the records grouped by planner in Table I order
(`collect`, `planner_groups`)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from tiwm_bench.core.labels import BASELINE_LABELS
from tiwm_bench.core.run_dir import METRICS_FILE, RUN_FILE, read_metrics
from tiwm_bench.evaluation.run import EVAL_FILE, EVAL_FORMAT, PLANNER_KINDS, PlannerKind, read_run_json
from tiwm_bench.model.variants import VARIANT_NAMES
from tiwm_data.core.checks import is_int
from tiwm_data.core.errors import OutputDirError

#: Baselines in Table I order; any other baseline follows them by name.
BASELINE_ORDER: Final[tuple[str, ...]] = tuple(BASELINE_LABELS)


@dataclass(frozen=True)
class PlannerRecord:
    """One scored run (one planner, one seed) and its training history.

    Attributes:
        planner: variant or baseline name, e.g. "future-no-intent", "constant-velocity".
        kind: what produced the planner.
        table_label: the planner's Table I row label.
        seed: training seed (None for training-free baselines).
        document: the eval.json document (None for a run read from run.json only, see `collect_run`), as
            read: free-form JSON that an older or foreign file may lack blocks of.
        history: the metrics.jsonl lines sorted by epoch (empty when there is none), as read: a TIWM
            run's `EpochRecord` or an MLP run's `MLPEpochRecord` lines.
        path: the eval.json (or run.json) the record was read from.
        dataset_hash: content hash of the dataset it was scored on (trained on, for a run.json record).
        profile: training profile (None for baselines).
        train_config: the run's training settings (None for baselines).
    """

    planner: str
    kind: PlannerKind
    table_label: str
    seed: int | None
    document: dict[str, Any] | None
    history: tuple[dict[str, Any], ...]
    path: Path
    dataset_hash: str | None
    profile: str | None
    train_config: dict[str, Any] | None

    @property
    def last_epoch(self) -> int:
        return int(self.history[-1]["epoch"]) if self.history else 0


def _read_history(run_dir: Path) -> tuple[dict[str, Any], ...]:
    path = run_dir / METRICS_FILE
    try:
        lines = read_metrics(run_dir)
    except (OSError, ValueError) as exc:
        raise OutputDirError(f"{path}: unreadable ({exc})") from None
    for number, line in enumerate(lines, start=1):
        if not isinstance(line, dict) or not is_int(line.get("epoch")):
            raise OutputDirError(f"{path}: line {number} is not an epoch record (no integer 'epoch')")
    return tuple(sorted(lines, key=lambda line: line["epoch"]))


def _train_config(config: Any) -> dict[str, Any] | None:
    """TIWM runs keep it under config.train_config; the MLP baseline's config holds the fields itself."""
    if not isinstance(config, dict):
        return None
    inner = config.get("train_config")
    if isinstance(inner, dict):
        return inner
    return config if "epochs" in config else None


def as_object(value: Any) -> dict[str, Any]:
    """`value` when it is a JSON object, else {}: a block an older or foreign file lacks reads as empty."""
    return value if isinstance(value, dict) else {}


def _record_from_eval(path: Path) -> PlannerRecord:
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise OutputDirError(f"{path}: unreadable eval file ({exc}); rerun `tiwm-bench eval` on it") from None
    if not isinstance(document, dict) or document.get("format") != EVAL_FORMAT:
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        raise OutputDirError(f"{path}: not a {EVAL_FORMAT} eval file (format {found!r})")
    for key, kind in (("planner", str), ("kind", str), ("metrics", dict)):
        if not isinstance(document.get(key), kind):
            raise OutputDirError(f"{path}: field {key!r} missing or not a {kind.__name__}")
    if document["kind"] not in PLANNER_KINDS:
        raise OutputDirError(f"{path}: field 'kind' is {document['kind']!r}, not one of {', '.join(PLANNER_KINDS)}")
    seed = document.get("seed")
    return PlannerRecord(
        planner=document["planner"], kind=document["kind"],
        table_label=str(document.get("table_label") or document["planner"]),
        seed=seed if isinstance(seed, int) else None, document=document, history=_read_history(path.parent),
        path=path, dataset_hash=as_object(document.get("dataset")).get("content_hash"), profile=document.get("profile"),
        train_config=_train_config(document.get("config")),
    )


def collect_run(run_dir: str | Path) -> PlannerRecord:
    """One run directory: its eval.json (with metrics.jsonl), or, not yet scored, run.json + metrics.jsonl.

    Raises:
        OutputDirError: neither eval.json nor run.json, an unreadable file, or (run.json only) no history.
    """
    run_dir = Path(run_dir)
    if (run_dir / EVAL_FILE).is_file():
        return _record_from_eval(run_dir / EVAL_FILE)
    identity = read_run_json(run_dir)
    history = _read_history(run_dir)
    if not history:
        raise OutputDirError(f"{run_dir}: no {EVAL_FILE} and no {METRICS_FILE}; nothing to report")
    variant = identity.get("variant")
    kind: PlannerKind
    if isinstance(variant, dict):
        planner, kind, label = str(variant.get("name")), "tiwm", str(variant.get("table_label") or variant.get("name"))
    else:
        planner = str(identity.get("planner"))
        kind, label = "mlp-baseline", BASELINE_LABELS.get(planner, planner)
    seed = identity.get("seed")
    return PlannerRecord(
        planner=planner, kind=kind, table_label=label, seed=seed if isinstance(seed, int) else None, document=None,
        history=history, path=run_dir / RUN_FILE, dataset_hash=as_object(identity.get("dataset")).get("content_hash"),
        profile=identity.get("profile"),
        train_config=_train_config({"train_config": identity.get("train_config")} if "train_config" in identity
                                   else identity.get("config")),
    )


def collect(root: str | Path) -> list[PlannerRecord]:
    """Every eval.json at or below `root`, in Table I order (then by seed).

    Raises:
        OutputDirError: `root` is not a directory, holds no eval.json, an eval.json or metrics.jsonl is
            unreadable, or two eval.json files hold the same planner and seed.
    """
    root = Path(root)
    if not root.is_dir():
        raise OutputDirError(f"{root}: not a directory")
    paths = sorted(root.rglob(EVAL_FILE))
    if not paths:
        raise OutputDirError(f"{root}: no {EVAL_FILE} here or below; score runs first with `tiwm-bench eval RUN` "
                             "or run `tiwm-bench run all-ablations`")
    records = [_record_from_eval(path) for path in paths]
    seen: dict[tuple[str, int | None], Path] = {}
    for record in records:
        key = (record.planner, record.seed)
        if key in seen:
            raise OutputDirError(
                f"{seen[key]} and {record.path}: both score planner {record.planner!r} seed {record.seed}; a report "
                "takes one eval per planner and seed (move one away or report on a narrower directory)")
        seen[key] = record.path
    return sorted(records, key=lambda r: (_order_key(r.planner, r.kind), -1 if r.seed is None else r.seed))


def _order_key(planner: str, kind: PlannerKind) -> tuple[int, int, str]:
    if kind != "tiwm":
        known = BASELINE_ORDER.index(planner) if planner in BASELINE_ORDER else len(BASELINE_ORDER)
        return (0, known, planner)
    known = VARIANT_NAMES.index(planner) if planner in VARIANT_NAMES else len(VARIANT_NAMES)
    return (1, known, planner)


def planner_groups(records: Sequence[PlannerRecord]) -> list[list[PlannerRecord]]:
    """Records grouped by planner, in Table I order; each group sorted by seed."""
    by_planner: dict[str, list[PlannerRecord]] = {}
    for record in records:
        by_planner.setdefault(record.planner, []).append(record)
    groups = [sorted(group, key=lambda r: -1 if r.seed is None else r.seed) for group in by_planner.values()]
    return sorted(groups, key=lambda group: _order_key(group[0].planner, group[0].kind))


def trained_groups(records: Sequence[PlannerRecord]) -> list[list[PlannerRecord]]:
    """`planner_groups` restricted to the records with a training history (and the planners with one)."""
    return [trained for g in planner_groups(records) if (trained := [r for r in g if r.history])]


def seeds_of(group: Sequence[PlannerRecord]) -> tuple[int, ...]:
    """The group's training seeds in its order; training-free runs have none."""
    return tuple(r.seed for r in group if r.seed is not None)

"""`tiwm-bench report RUN_DIR`: the paper's Table I, Table II, Fig. 2 and Fig. 3 from scored runs (SPEC §8).

    from tiwm_bench.report import write_report
    out_dir = write_report("runs/abl")          # runs/abl/report/

Inputs: every `eval.json` at or below RUN_DIR (`tiwm_bench.eval_run`), and the `metrics.jsonl` beside
it when there is one (a training run's per-epoch history, `tiwm_bench.train.EPOCH_FIELDS`). The same
planner may appear once per seed. Outputs, each written atomically, each stamped with the dataset
content hash(es), profile(s), train config and seeds:

    table1.md / .csv / .json    every metric of every planner (rows: baselines, then TIWM variants)
    table2.md / .csv / .json    val ADE / FDE (MAX) at chosen epochs, from the histories
    fig2.png                    val ADE and training loss vs epoch, every planner with a history
    fig3.png                    the long run of one planner: val ADE, FDE and training loss vs epoch
    report.md                   the stamp, both tables and links to both figures

Aggregation: one run (one seed) gives mean ± std over validation samples (population std, as in
`tiwm_bench.metrics`). Several seeds give the mean over seeds of each seed's sample mean ± the
*sample* std (ddof = 1) across seeds: the spread of independently trained models, not of samples.
Markdown and CSV print metres with 3 decimals and collision rates in percent with 2; JSON keeps
full floats and collision rates as fractions. The PNGs carry no timestamp or software tag, so the
same inputs give the same bytes.
"""

from __future__ import annotations

import csv
import io
import json
import math
import statistics
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from tiwm_bench.eval_run import BASELINE_LABELS, EVAL_FILE, EVAL_FORMAT, read_run_json
from tiwm_bench.run_dir import METRICS_FILE, RUN_FILE, read_metrics
from tiwm_bench.variants import VARIANT_NAMES
from tiwm_data.errors import ConfigError, OutputDirError
from tiwm_data.writer import atomic_write_bytes, atomic_write_json

__all__ = [
    "COLLISION_KEYS", "METRIC_KEYS_M", "REPORT_FILES", "PlannerRecord", "collect", "collect_run",
    "default_table2_epochs", "figure2", "figure3", "select_long_run", "stamp", "table1", "table2",
    "write_report",
]

#: Per-sample metrics of eval.json's "metrics" (metres, {"mean", "std"}), in Table I column order.
METRIC_KEYS_M: Final[tuple[str, ...]] = (
    "ade_m", "fde_m", "l2_1s_m", "l2_2s_m", "l2_3s_m", "l2_avg_1s_m", "l2_avg_2s_m", "l2_avg_3s_m",
    "ade_all_steps_m", "min_ade_m", "min_fde_m",
)
#: Rates of eval.json's "metrics"/"collision" (fractions of samples).
COLLISION_KEYS: Final[tuple[str, ...]] = ("max_1s", "max_2s", "max_3s", "avg_1s", "avg_2s", "avg_3s")
REPORT_FILES: Final[tuple[str, ...]] = (
    "table1.md", "table1.csv", "table1.json", "table2.md", "table2.csv", "table2.json", "fig2.png", "fig3.png",
    "report.md",
)
TRAIN_CONFIG_KEYS: Final[tuple[str, ...]] = ("epochs", "learning_rate", "batch_size", "weight_decay")
#: Baselines in Table I order; any other baseline follows them by name.
BASELINE_ORDER: Final[tuple[str, ...]] = tuple(BASELINE_LABELS)
TABLE2_MAX_COLUMNS: Final[int] = 8
#: Figures switch to a log epoch axis beyond this many epochs (long runs, paper Fig. 3).
LOG_EPOCH_AXIS_ABOVE: Final[int] = 50
FIGURE_DPI: Final[int] = 100
DASH: Final[str] = "—"

_TOP1_NOTE: Final[str] = (
    "MAX / AVG L2, ADE, FDE and collision columns score the highest-weight mode (top-1 by weight); "
    "minADE_K / minFDE_K are best-of-K over the planner's K modes (an oracle; K = 1 for single-trajectory "
    "planners, where they equal ADE all steps and FDE).")
_STD_NOTE: Final[str] = (
    "± is the std over validation samples (population, ddof = 0) for one run; for n ≥ 2 seeds the value is "
    "the mean over seeds of each seed's sample mean ± the sample std (ddof = 1) across seeds.")
_COLLISION_STD_NOTE: Final[str] = "A collision rate of one run has no ± (eval.json keeps no per-sample spread)."


@dataclass(frozen=True)
class PlannerRecord:
    """One scored run (one planner, one seed) and its training history.

    Attributes:
        planner: variant or baseline name, e.g. "future-no-intent", "constant-velocity".
        kind: "tiwm", "mlp-baseline" or "baseline".
        table_label: the planner's Table I row label.
        seed: training seed (None for training-free baselines).
        document: the eval.json document (None for a run read from run.json only, see `collect_run`).
        history: the metrics.jsonl lines sorted by epoch (empty when there is none).
        path: the eval.json (or run.json) the record was read from.
        dataset_hash: content hash of the dataset it was scored on (trained on, for a run.json record).
        profile: training profile (None for baselines).
        train_config: the run's training settings (None for baselines).
    """

    planner: str
    kind: str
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


# --- reading ---------------------------------------------------------------------------------

def _read_history(run_dir: Path) -> tuple[dict[str, Any], ...]:
    path = run_dir / METRICS_FILE
    try:
        lines = read_metrics(run_dir)
    except (OSError, ValueError) as exc:
        raise OutputDirError(f"{path}: unreadable ({exc})") from None
    for number, line in enumerate(lines, start=1):
        if not isinstance(line, dict) or isinstance(line.get("epoch"), bool) or not isinstance(line.get("epoch"), int):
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
    seed = document.get("seed")
    dataset = document.get("dataset") if isinstance(document.get("dataset"), dict) else {}
    return PlannerRecord(
        planner=document["planner"], kind=document["kind"],
        table_label=str(document.get("table_label") or document["planner"]),
        seed=seed if isinstance(seed, int) else None, document=document, history=_read_history(path.parent),
        path=path, dataset_hash=dataset.get("content_hash"), profile=document.get("profile"),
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
    if isinstance(variant, dict):
        planner, kind, label = str(variant.get("name")), "tiwm", str(variant.get("table_label") or variant.get("name"))
    else:
        planner = str(identity.get("planner"))
        kind, label = "mlp-baseline", BASELINE_LABELS.get(planner, planner)
    seed = identity.get("seed")
    dataset = identity.get("dataset") if isinstance(identity.get("dataset"), dict) else {}
    return PlannerRecord(
        planner=planner, kind=kind, table_label=label, seed=seed if isinstance(seed, int) else None, document=None,
        history=history, path=run_dir / RUN_FILE, dataset_hash=dataset.get("content_hash"),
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


def _order_key(planner: str, kind: str) -> tuple[int, int, str]:
    if kind != "tiwm":
        known = BASELINE_ORDER.index(planner) if planner in BASELINE_ORDER else len(BASELINE_ORDER)
        return (0, known, planner)
    known = VARIANT_NAMES.index(planner) if planner in VARIANT_NAMES else len(VARIANT_NAMES)
    return (1, known, planner)


def _groups(records: Sequence[PlannerRecord]) -> list[list[PlannerRecord]]:
    """Records grouped by planner, in Table I order; each group sorted by seed."""
    by_planner: dict[str, list[PlannerRecord]] = {}
    for record in records:
        by_planner.setdefault(record.planner, []).append(record)
    groups = [sorted(group, key=lambda r: -1 if r.seed is None else r.seed) for group in by_planner.values()]
    return sorted(groups, key=lambda group: _order_key(group[0].planner, group[0].kind))


def _trained_groups(records: Sequence[PlannerRecord]) -> list[list[PlannerRecord]]:
    """`_groups` restricted to the records with a training history (and the planners with one)."""
    return [trained for g in _groups(records) if (trained := [r for r in g if r.history])]


def _seeds(group: Sequence[PlannerRecord]) -> list[int]:
    return [r.seed for r in group if r.seed is not None]


# --- aggregation -----------------------------------------------------------------------------

def _aggregate(values: Sequence[tuple[float | None, float | None]]) -> dict[str, float | None] | None:
    """One run: its (mean, std) as they are. Several: mean of the means ± their sample std (ddof = 1).

    None if any run lacks the value: a mean over the runs that have it would silently mix populations.
    """
    if not values or any(mean is None for mean, _ in values):
        return None
    if len(values) == 1:
        return {"mean": values[0][0], "std": values[0][1]}
    means = [float(mean) for mean, _ in values]
    return {"mean": statistics.fmean(means), "std": statistics.stdev(means)}


def _mean_std(cell: Any) -> tuple[float | None, float | None]:
    if isinstance(cell, dict):
        return cell.get("mean"), cell.get("std")
    return (float(cell), None) if isinstance(cell, (int, float)) and not isinstance(cell, bool) else (None, None)


def _unique(values: Sequence[Any]) -> Any:
    """The value when all runs agree, else the sorted distinct values (shown, not hidden)."""
    distinct = sorted(set(v for v in values if v is not None), key=str)
    return None if not distinct else distinct[0] if len(distinct) == 1 else distinct


def _row_head(group: Sequence[PlannerRecord]) -> dict[str, Any]:
    """The columns every table row starts with: who, which seeds, how the ± was taken, which data."""
    return {
        "planner": group[0].planner, "label": group[0].table_label, "kind": group[0].kind,
        "seeds": _seeds(group), "num_runs": len(group), "std_over": "seeds" if len(group) > 1 else "samples",
        "dataset_hashes": sorted({r.dataset_hash for r in group if r.dataset_hash}),
    }


def stamp(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """What the numbers were computed from: dataset hash(es), split(s), profile(s), train config, seeds."""
    planners: dict[str, Any] = {}
    for group in _groups(records):
        config = group[0].train_config
        planners[group[0].planner] = {
            "seeds": _seeds(group),
            "dataset_hashes": sorted({r.dataset_hash for r in group if r.dataset_hash}),
            "profile": _unique([r.profile for r in group]),
            "train_config": None if config is None else {k: config.get(k) for k in TRAIN_CONFIG_KEYS},
        }
    hashes = sorted({r.dataset_hash for r in records if r.dataset_hash})
    return {
        "dataset_hashes": hashes,
        "mixed_datasets": len(hashes) > 1,
        "splits": sorted({str(r.document.get("split")) for r in records if r.document and r.document.get("split")}),
        "profiles": sorted({r.profile for r in records if r.profile}),
        "planners": planners,
    }


def table1(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """Table I: one row per planner, every SPEC §8 metric (see the module docstring for ± and seeds).

    Returns:
        {"caption", "units", "notes", "stamp", "metric_keys_m", "collision_keys", "rows"}; each row has planner,
        label, kind, seeds, num_runs, std_over ("samples" or "seeds"), num_parameters, num_samples,
        num_modes, dataset_hashes, sources, "metrics" {key: {mean, std} | None} (metres) and
        "collision" {key: {mean, std} | None} (fractions).
    """
    rows = []
    for group in _groups(records):
        docs = [r.document or {} for r in group]
        metrics = [d.get("metrics") or {} for d in docs]
        collision = [m.get("collision") if isinstance(m.get("collision"), dict) else {} for m in metrics]
        rows.append({
            **_row_head(group),
            "num_parameters": _unique([d.get("num_parameters") for d in docs]),
            "num_samples": _unique([d.get("num_samples", m.get("num_samples")) for d, m in zip(docs, metrics)]),
            "num_modes": _unique([m.get("num_modes") for m in metrics]),
            "sources": [str(r.path) for r in group],
            "metrics": {key: _aggregate([_mean_std(m.get(key)) for m in metrics]) for key in METRIC_KEYS_M},
            "collision": {key: _aggregate([(c.get(key), None) for c in collision]) for key in COLLISION_KEYS},
        })
    return {
        "caption": "Table I: open-loop planning metrics per planner.",
        "units": {"metrics": "m", "collision": "fraction of samples (percent in the md and csv)"},
        "notes": [_TOP1_NOTE, _STD_NOTE, _COLLISION_STD_NOTE],
        "stamp": stamp(records),
        "metric_keys_m": list(METRIC_KEYS_M), "collision_keys": list(COLLISION_KEYS),
        "rows": rows,
    }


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


def _history_cell(by_epoch: Sequence[dict[int, dict[str, Any]]], epoch: int, key: str) -> dict[str, Any] | None:
    """`key` ("val_ade_m" or "val_fde_m") at `epoch` across seeds (one {epoch: line} each); None unless
    every seed reached that epoch. One seed's ± is the sample std its "val" block recorded."""
    values = []
    for lines in by_epoch:
        line = lines.get(epoch)
        if line is None or line.get(key) is None:
            return None
        val = line.get("val") if isinstance(line.get("val"), dict) else {}
        values.append((line[key], _mean_std(val.get(key.removeprefix("val_")))[1]))
    return _aggregate(values)


def table2(records: Sequence[PlannerRecord], epochs: Sequence[int] | None = None) -> dict[str, Any]:
    """Table II: validation ADE / FDE (MAX protocol, top-1 by weight) of every planner with a history at `epochs`.

    Args:
        records: from `collect`.
        epochs: the epochs (columns) to show; None: `default_table2_epochs` of the longest TIWM
            history (of the longest history when there is no TIWM run).

    Returns:
        {"caption", "notes", "stamp", "epochs", "rows"}; each row has planner, label, kind, seeds,
        num_runs, std_over, last_epoch, best_val_ade_m ({epoch, mean} | None) and "cells": one
        {epoch, val_ade_m, val_fde_m} per epoch, each {mean, std} or None where not every seed reached it.

    Raises:
        ConfigError: an epoch is not an integer >= 1.
    """
    # A seed without history stays in its planner's group, so that planner's cells show "—", not better numbers.
    groups = [g for g in _groups(records) if any(r.history for r in g)]
    if epochs is None:
        # The TIWM runs set the columns: the MLP baseline's epochs are a different, much cheaper unit.
        chosen = [g for g in groups if g[0].kind == "tiwm"] or groups
        columns = default_table2_epochs(max((r.last_epoch for g in chosen for r in g), default=0))
    else:
        for epoch in epochs:
            if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 1:
                raise ConfigError(f"table2 epochs: each must be an integer >= 1, got {epoch!r}")
        columns = sorted(set(epochs))
    rows = []
    for group in groups:
        by_epoch = [{line["epoch"]: line for line in r.history} for r in group]
        common = sorted(set.intersection(*(set(lines) for lines in by_epoch)))
        curve = [(e, _history_cell(by_epoch, e, "val_ade_m")) for e in common]
        curve = [(e, cell["mean"]) for e, cell in curve if cell is not None]
        best = min(curve, key=lambda item: (item[1], item[0]), default=None)
        rows.append({
            **_row_head(group),
            "last_epoch": min(r.last_epoch for r in group),
            "best_val_ade_m": None if best is None else {"epoch": best[0], "mean": best[1]},
            "cells": [{"epoch": e, "val_ade_m": _history_cell(by_epoch, e, "val_ade_m"),
                       "val_fde_m": _history_cell(by_epoch, e, "val_fde_m")} for e in columns],
        })
    return {
        "caption": "Table II: validation ADE / FDE (m, MAX protocol, highest-weight mode) at chosen training epochs.",
        "notes": [_STD_NOTE, f"{DASH}: epoch not reached (by every seed of that planner)."],
        "stamp": stamp(records), "epochs": columns, "rows": rows,
    }


# --- Markdown and CSV ------------------------------------------------------------------------

def _fmt(value: float | None, scale: float, decimals: int) -> str:
    return DASH if value is None else f"{value * scale:.{decimals}f}"


def _fmt_cell(cell: dict[str, Any] | None, scale: float = 1.0, decimals: int = 3) -> str:
    if cell is None:
        return DASH
    text = _fmt(cell["mean"], scale, decimals)
    return text if cell.get("std") is None else f"{text} ± {_fmt(cell['std'], scale, decimals)}"


def _fmt_params(value: Any) -> str:
    if isinstance(value, list):
        return " / ".join(_fmt_params(v) for v in value)
    if not isinstance(value, int):
        return DASH
    return f"{value / 1e6:.2f} M" if value >= 1_000_000 else f"{value / 1e3:.1f} k" if value >= 1000 else str(value)


def _joined(values: Any) -> str:
    if values is None or values == []:
        return ""
    return ";".join(str(v) for v in values) if isinstance(values, list) else str(values)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    return lines + ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]


def _train_text(config: dict[str, Any] | None) -> str:
    if config is None:
        return "training-free"
    return (f"epochs {config.get('epochs')}, lr {config.get('learning_rate')}, batch {config.get('batch_size')}, "
            f"weight decay {config.get('weight_decay')}")


def _stamp_md(stamp_doc: dict[str, Any]) -> list[str]:
    hashes, planners = stamp_doc["dataset_hashes"], stamp_doc["planners"]
    lines = ["**Stamp**", ""]
    if len(hashes) <= 1:
        lines.append(f"- Dataset content hash: `{hashes[0] if hashes else 'unknown'}`")
    else:
        lines.append(f"- **Scored on {len(hashes)} different datasets: rows on different data are not comparable.**")
        for h in hashes:
            names = [p for p, info in planners.items() if h in info["dataset_hashes"]]
            lines.append(f"  - `{h}`: {', '.join(names)}")
    lines.append(f"- Split: {', '.join(stamp_doc['splits']) or 'unknown'}")
    lines.append(f"- Profile: {', '.join(stamp_doc['profiles']) or DASH}")
    by_config: dict[str, list[str]] = {}
    for name, info in planners.items():
        by_config.setdefault(_train_text(info["train_config"]), []).append(name)
    lines.append("- Training: " + "; ".join(f"{text} ({', '.join(names)})" for text, names in by_config.items()))
    seeds = [f"{name} {', '.join(map(str, info['seeds'])) or DASH}" for name, info in planners.items()]
    lines.append("- Seeds: " + "; ".join(seeds))
    return lines + [""]


def _table1_md_body(doc: dict[str, Any]) -> list[str]:
    def label(row: dict[str, Any]) -> str:
        return f"{row['label']} (`{row['planner']}`)"

    def n(row: dict[str, Any]) -> str:
        return f"{row['num_runs']} seeds" if row["std_over"] == "seeds" else "1"

    rows = doc["rows"]
    max_rows = [[label(r), n(r), _joined(r["seeds"]).replace(";", ", ") or DASH, _fmt_params(r["num_parameters"])]
                + [_fmt_cell(r["metrics"][k]) for k in ("l2_1s_m", "l2_2s_m", "l2_3s_m", "ade_m", "fde_m")]
                + [_fmt_cell(r["collision"][k], 100, 2) for k in ("max_1s", "max_2s", "max_3s")] for r in rows]
    avg_rows = [[label(r), str(r["num_modes"]) if r["num_modes"] is not None else DASH]
                + [_fmt_cell(r["metrics"][k]) for k in ("l2_avg_1s_m", "l2_avg_2s_m", "l2_avg_3s_m",
                                                        "ade_all_steps_m", "min_ade_m", "min_fde_m")]
                + [_fmt_cell(r["collision"][k], 100, 2) for k in ("avg_1s", "avg_2s", "avg_3s")] for r in rows]
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), "", "**MAX protocol** (UniAD / SSR; top-1 by weight)", ""]
    lines += _md_table(["Planner", "n", "Seeds", "Params", "L2 1 s (m)", "L2 2 s (m)", "L2 3 s (m)", "ADE (m)",
                        "FDE (m)", "Coll. 1 s (%)", "Coll. 2 s (%)", "Coll. 3 s (%)"], max_rows)
    lines += ["", "**AVG protocol** (ST-P3 / VAD; top-1 by weight) and **best-of-K**", ""]
    lines += _md_table(["Planner", "K", "L2 1 s (m)", "L2 2 s (m)", "L2 3 s (m)", "ADE all steps (m)",
                        "minADE_K (m, best-of-K)", "minFDE_K (m, best-of-K)", "Coll. 1 s (%)", "Coll. 2 s (%)",
                        "Coll. 3 s (%)"], avg_rows)
    return lines + [""]


def _table2_md_body(doc: dict[str, Any]) -> list[str]:
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""]
    if not doc["rows"]:
        return lines + ["No training history (metrics.jsonl) found: Table II needs trained runs.", ""]
    for key, title in (("val_ade_m", "Validation ADE (m)"), ("val_fde_m", "Validation FDE (m)")):
        header = ["Planner", "Seeds"] + [f"epoch {e}" for e in doc["epochs"]]
        if key == "val_ade_m":
            header.append("best ADE (epoch)")
        body = []
        for row in doc["rows"]:
            cells = [f"{row['label']} (`{row['planner']}`)", ", ".join(map(str, row["seeds"])) or DASH]
            cells += [_fmt_cell(cell[key]) for cell in row["cells"]]
            if key == "val_ade_m":
                best = row["best_val_ade_m"]
                cells.append(DASH if best is None else f"{best['mean']:.3f} ({best['epoch']})")
            body.append(cells)
        lines += [f"**{title}**", ""] + _md_table(header, body) + [""]
    return lines


def _csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    return buffer.getvalue()


def _csv_stamp(row: dict[str, Any], stamp_doc: dict[str, Any]) -> list[str]:
    return [_joined(row["dataset_hashes"]), _joined(stamp_doc["planners"][row["planner"]]["profile"])]


def _row_ids(row: dict[str, Any]) -> list[Any]:
    return [row["planner"], row["label"], row["kind"], _joined(row["seeds"]), row["num_runs"], row["std_over"]]


def _table1_csv(doc: dict[str, Any]) -> str:
    header = ["dataset_hash", "profile", "planner", "label", "kind", "seeds", "num_runs", "std_over",
              "num_parameters", "num_samples", "num_modes"]
    header += [f"{k}_{stat}" for k in METRIC_KEYS_M for stat in ("mean", "std")]
    header += [f"collision_{k}_pct_{stat}" for k in COLLISION_KEYS for stat in ("mean", "std")]
    rows = []
    for row in doc["rows"]:
        values = _csv_stamp(row, doc["stamp"]) + _row_ids(row)
        values += [_joined(row["num_parameters"]), _joined(row["num_samples"]), _joined(row["num_modes"])]
        for key in METRIC_KEYS_M:
            cell = row["metrics"][key] or {}
            values += [None if cell.get(s) is None else _fmt(cell[s], 1, 3) for s in ("mean", "std")]
        for key in COLLISION_KEYS:
            cell = row["collision"][key] or {}
            values += [None if cell.get(s) is None else _fmt(cell[s], 100, 2) for s in ("mean", "std")]
        rows.append(values)
    return _csv_text(header, rows)


def _table2_csv(doc: dict[str, Any]) -> str:
    """Long form (one line per planner and epoch) so the columns keep one type each."""
    header = ["dataset_hash", "profile", "planner", "label", "kind", "seeds", "num_runs", "std_over", "epoch",
              "val_ade_m_mean", "val_ade_m_std", "val_fde_m_mean", "val_fde_m_std"]
    rows = []
    for row in doc["rows"]:
        for cell in row["cells"]:
            values = _csv_stamp(row, doc["stamp"]) + _row_ids(row) + [cell["epoch"]]
            for key in ("val_ade_m", "val_fde_m"):
                c = cell[key] or {}
                values += [None if c.get(s) is None else _fmt(c[s], 1, 3) for s in ("mean", "std")]
            rows.append(values)
    return _csv_text(header, rows)


# --- figures ---------------------------------------------------------------------------------

def _color(planner: str, index: int) -> str:
    """Fixed colours for the known planners so a variant keeps its colour across reports."""
    if planner in VARIANT_NAMES:
        return f"C{VARIANT_NAMES.index(planner)}"
    if planner in BASELINE_ORDER:
        return f"C{len(VARIANT_NAMES) + BASELINE_ORDER.index(planner)}"
    return f"C{(len(VARIANT_NAMES) + len(BASELINE_ORDER) + index) % 10}"


def _series(group: Sequence[PlannerRecord], key: str) -> tuple[list[int], list[float], list[float], list[float]]:
    """(epochs, mean, min, max) of `key` over the epochs where every seed has a value."""
    tables = [{line["epoch"]: line.get(key) for line in r.history} for r in group]
    epochs = sorted(e for e in set.intersection(*(set(t) for t in tables)) if all(t[e] is not None for t in tables))
    values = [[float(t[e]) for t in tables] for e in epochs]
    return epochs, [statistics.fmean(v) for v in values], [min(v) for v in values], [max(v) for v in values]


def _plot_series(ax: Any, group: Sequence[PlannerRecord], key: str, label: str, color: str, style: str = "-") -> int:
    epochs, mean, low, high = _series(group, key)
    if not epochs:
        return 0
    marker = "o" if len(epochs) <= 20 else None  # a few epochs would otherwise be an invisible line
    ax.plot(epochs, mean, style, color=color, label=label, marker=marker, markersize=3, linewidth=1.4)
    if len(group) > 1:
        ax.fill_between(epochs, low, high, color=color, alpha=0.18, linewidth=0)
    return epochs[-1]


def _footer(records: Sequence[PlannerRecord]) -> str:
    hashes = sorted({r.dataset_hash[:12] for r in records if r.dataset_hash}) or ["unknown"]
    profiles = sorted({r.profile for r in records if r.profile}) or [DASH]
    seeds = "; ".join(f"{g[0].planner} {','.join(map(str, _seeds(g))) or DASH}" for g in _groups(records))
    trained = sorted({r.last_epoch for r in records if r.history})
    epochs = DASH if not trained else str(trained[0]) if len(trained) == 1 else f"{trained[0]}–{trained[-1]}"
    return (f"data {'/'.join(hashes)}{' (MIXED)' if len(hashes) > 1 else ''} | profile {'/'.join(profiles)} | "
            f"epochs {epochs} | seeds: {seeds}")


def _new_figure(title: str, footer: str) -> tuple[Any, Any, Any]:
    from matplotlib.figure import Figure  # no pyplot: no global state, Agg canvas on savefig

    fig = Figure(figsize=(12.0, 4.8), dpi=FIGURE_DPI)
    left, right = fig.subplots(1, 2)
    fig.suptitle(title, fontsize=11)
    fig.text(0.01, 0.01, "\n".join(textwrap.wrap(footer, 230)), fontsize=7, color="0.35", ha="left", va="bottom")
    fig.subplots_adjust(left=0.06, right=0.98, top=0.88, bottom=0.18, wspace=0.22)
    from matplotlib.ticker import MaxNLocator

    for ax in (left, right):
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
        ax.grid(True, alpha=0.3)
    return fig, left, right


def _finish(fig: Any, axes: Sequence[Any], last_epoch: int, path: Path) -> Path:
    for ax in axes:
        if last_epoch > LOG_EPOCH_AXIS_ABOVE:
            ax.set_xscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    buffer = io.BytesIO()
    # No "Software" tag and no timestamp: the same inputs give the same bytes.
    fig.savefig(buffer, format="png", dpi=FIGURE_DPI, metadata={"Software": None})
    atomic_write_bytes(Path(path), buffer.getvalue())
    return Path(path)


def _no_history_note(ax: Any) -> None:
    ax.text(0.5, 0.5, "no training history (metrics.jsonl)", ha="center", va="center", transform=ax.transAxes,
            color="0.4")


def figure2(records: Sequence[PlannerRecord], path: str | Path) -> Path:
    """Fig. 2: validation ADE (MAX, m) and training loss vs epoch, one line per TIWM variant (mean over
    seeds, min–max band); the baselines but stationary as horizontal lines at their eval ADE. Returns `path`."""
    import matplotlib.style

    # Curves for the TIWM runs; the baselines (their epochs and losses are other units) as lines at
    # their eval ADE. With no TIWM run, every history is a curve.
    trained = [g for g in _trained_groups(records) if g[0].kind == "tiwm"] or _trained_groups(records)
    curves = {g[0].planner for g in trained}
    with matplotlib.style.context("default"):  # ignore the user's matplotlibrc: same inputs, same image
        fig, ade_ax, loss_ax = _new_figure("Validation ADE and training loss vs epoch", _footer(records))
        last = 0
        for index, group in enumerate(trained):
            color = _color(group[0].planner, index)
            style = "-" if group[0].kind == "tiwm" else ":"
            name = group[0].table_label + (f" ({len(group)} seeds)" if len(group) > 1 else "")
            last = max(last, _plot_series(ade_ax, group, "val_ade_m", name, color, style))
            _plot_series(loss_ax, group, "train_loss", name, color, style)
        for index, group in enumerate(g for g in _groups(records) if g[0].kind != "tiwm" and g[0].planner not in curves):
            ade = _aggregate([_mean_std((r.document or {}).get("metrics", {}).get("ade_m")) for r in group])
            if ade is not None and group[0].planner != "stationary":  # far above the others: it would squash them
                ade_ax.axhline(ade["mean"], linestyle=("--", ":", "-.")[index % 3],
                               color=_color(group[0].planner, index), linewidth=1.2,
                               label=f"{group[0].table_label} (eval ADE {ade['mean']:.3f} m)")
        if not trained:
            _no_history_note(loss_ax)
        ade_ax.set_ylabel("validation ADE (MAX protocol, m)")
        loss_ax.set_ylabel("training loss")
        return _finish(fig, (ade_ax, loss_ax), last, Path(path))


def select_long_run(records: Sequence[PlannerRecord], planner: str | None = None) -> list[PlannerRecord]:
    """The records (one per seed) Fig. 3 shows: `planner`'s, or the TIWM variant with the lowest final
    val ADE (mean over seeds), or, with no TIWM history, the planner with the longest history. [] if none.

    Raises:
        ConfigError: `planner` has no record with a history.
    """
    trained = _trained_groups(records)
    if planner is not None:
        chosen = [g for g in trained if g[0].planner == planner]
        if not chosen:
            known = ", ".join(g[0].planner for g in trained) or "none"
            raise ConfigError(f"figure3 planner {planner!r}: no run with a training history (have: {known})")
        return chosen[0]
    def final_val_ade_m(group: list[PlannerRecord]) -> float:
        finals = [r.history[-1].get("val_ade_m") for r in group]
        return statistics.fmean(math.inf if v is None else float(v) for v in finals)

    tiwm = [g for g in trained if g[0].kind == "tiwm"]
    if tiwm:
        return min(tiwm, key=final_val_ade_m)  # ties: the first in Table I order
    return max(trained, key=lambda g: max(r.last_epoch for r in g), default=[])


def figure3(records: Sequence[PlannerRecord], path: str | Path, planner: str | None = None) -> Path:
    """Fig. 3: one planner's long run (`select_long_run`): val ADE and FDE, and training loss, vs epoch
    (log epoch axis beyond 50 epochs); the lowest val ADE is marked. Returns `path`."""
    import matplotlib.style

    group = select_long_run(records, planner)
    with matplotlib.style.context("default"):
        title = f"Training dynamics: {group[0].table_label}" if group else "Training dynamics"
        if len(group) > 1:
            title += f" (mean and min–max of {len(group)} seeds)"
        fig, val_ax, loss_ax = _new_figure(title, _footer(group))
        last = 0
        if group:
            last = _plot_series(val_ax, group, "val_ade_m", "val ADE (MAX)", "C0")
            _plot_series(val_ax, group, "val_fde_m", "val FDE (MAX)", "C1")
            epochs, mean, _, _ = _series(group, "val_ade_m")
            if epochs:
                best = min(range(len(epochs)), key=lambda i: (mean[i], epochs[i]))
                val_ax.plot([epochs[best]], [mean[best]], "v", color="k", markersize=6,
                            label=f"min ADE {mean[best]:.3f} m at epoch {epochs[best]}")
            _plot_series(loss_ax, group, "train_loss", "total", "C2")
            if any(line.get("train_intent_loss") is not None for r in group for line in r.history):
                _plot_series(loss_ax, group, "train_traj_loss", "trajectory", "C3", "--")
                _plot_series(loss_ax, group, "train_intent_loss", "intent", "C4", ":")
        else:
            _no_history_note(val_ax)
        val_ax.set_ylabel("validation error (m)")
        loss_ax.set_ylabel("training loss")
        return _finish(fig, (val_ax, loss_ax), last, Path(path))


# --- the report ------------------------------------------------------------------------------

def _md_bytes(lines: Sequence[str]) -> bytes:
    return ("\n".join(lines).rstrip("\n") + "\n").encode("utf-8")


def write_report(root: str | Path, out_dir: str | Path | None = None, long_run: str | Path | None = None,
                 table2_epochs: Sequence[int] | None = None) -> Path:
    """Write Table I, Table II (md, csv, json), Fig. 2, Fig. 3 (png) and report.md for the runs under `root`.

    Args:
        root: a directory holding eval.json files at any depth (`tiwm-bench run all-ablations`, or one run).
        out_dir: where to write (default root/report); created if needed; files there are replaced.
        long_run: a run directory (eval.json, or run.json + metrics.jsonl) whose history Fig. 3 shows
            instead of the default choice (`select_long_run`).
        table2_epochs: Table II's epochs (default `default_table2_epochs`).

    Returns:
        the output directory.

    Raises:
        OutputDirError: nothing to report under `root`, an unreadable input, or `out_dir` cannot be written.
        ConfigError: a bad Table II epoch.
    """
    root = Path(root)
    records = collect(root)
    out = root / "report" if out_dir is None else Path(out_dir)
    t1, t2 = table1(records), table2(records, table2_epochs)
    fig3_records = [collect_run(long_run)] if long_run is not None else select_long_run(records)
    if long_run is not None and not fig3_records[0].history:
        raise OutputDirError(f"{long_run}: no {METRICS_FILE}; Fig. 3 (--long) needs a training history")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirError(f"{out}: cannot create ({exc.strerror or exc})") from None
    stamp_md = _stamp_md(t1["stamp"])
    atomic_write_bytes(out / "table1.md", _md_bytes(["# Table I", "", *stamp_md, *_table1_md_body(t1)]))
    atomic_write_bytes(out / "table1.csv", _table1_csv(t1).encode("utf-8"))
    atomic_write_json(out / "table1.json", t1)
    atomic_write_bytes(out / "table2.md", _md_bytes(["# Table II", "", *stamp_md, *_table2_md_body(t2)]))
    atomic_write_bytes(out / "table2.csv", _table2_csv(t2).encode("utf-8"))
    atomic_write_json(out / "table2.json", t2)
    figure2(records, out / "fig2.png")
    figure3(fig3_records, out / "fig3.png")
    fig3_what = (f"{fig3_records[0].table_label} (`{fig3_records[0].planner}`)"
                 + (f", from {long_run}" if long_run is not None else "")) if fig3_records else "no training history"
    report = ["# TIWM benchmark report", "", *stamp_md, "## Table I", "", *_table1_md_body(t1),
              "## Table II", "", *_table2_md_body(t2),
              "## Fig. 2", "", "Validation ADE (MAX, m) and training loss vs epoch, every trained planner.", "",
              "![Fig. 2: validation ADE and training loss vs epoch](fig2.png)", "",
              "## Fig. 3", "", f"Long run: {fig3_what}. Stamp: {_footer(fig3_records)}.", "",
              "![Fig. 3: training dynamics of the long run](fig3.png)"]
    atomic_write_bytes(out / "report.md", _md_bytes(report))
    return out

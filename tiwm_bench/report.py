"""`tiwm-bench report RUN_DIR`: the paper's Table I, Table II, Fig. 2 and Fig. 3 from scored runs.

    from tiwm_bench.report import write_report
    out_dir = write_report("runs/abl")          # runs/abl/report/

Inputs: every `eval.json` at or below RUN_DIR (`tiwm_bench.eval_run`), and the `metrics.jsonl` beside
it when there is one (a training run's per-epoch history, `tiwm_bench.train.EPOCH_FIELDS`). The same
planner may appear once per seed. Outputs, each written atomically, each stamped with the dataset
content hash(es), profile(s), train config and seeds:

    table1.md / .csv / .json    every metric of every planner (rows: baselines, then TIWM variants);
                                table1.json also holds top1_vs_best_of_k, speed_split, speed_bands,
                                significance and claims (below)
    table2.md / .csv / .json    val ADE / FDE (MAX) at chosen epochs, from the histories
    fig2.png                    val ADE and training loss vs epoch, every planner with a history
    fig3.png                    the long run of one planner: val ADE, FDE and training loss vs epoch
    report.md                   the stamp, both tables, the checks below and links to both figures

Checks a reviewer asks for, next to Table I: top-1 ADE vs minADE_K and the mode accuracy
(`mode_table`); ADE / FDE of stopped and moving samples (`speed_table`) and ADE in bands of ego speed
(`speed_band_table`, from the per-sample files); for every TIWM variant the
ADE difference to `future-no-intent` and to `constant-velocity` with a 95 % scenario-bootstrap
interval, and the paper's three claims answered from such intervals (`significance_tables`, from
the eval-samples.parquet beside each eval.json; a pair without them is listed as not tested).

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

import numpy as np

from tiwm_bench.eval_run import BASELINE_LABELS, EVAL_FILE, EVAL_FORMAT, read_run_json
from tiwm_bench.evaluation import STOPPED_SPEED_MPS, read_samples
from tiwm_bench.run_dir import METRICS_FILE, RUN_FILE, read_metrics
from tiwm_bench.significance import (
    DEFAULT_CONFIDENCE,
    DEFAULT_NUM_RESAMPLES,
    DEFAULT_SEED,
    mean_over_seeds,
    paired_bootstrap,
)
from tiwm_bench.variants import VARIANT_NAMES
from tiwm_data.checks import is_int
from tiwm_data.errors import ConfigError, OutputDirError
from tiwm_data.writer import atomic_write_bytes, atomic_write_json

__all__ = [
    "COLLISION_KEYS", "METRIC_KEYS_M", "PAPER_CLAIMS", "REPORT_FILES", "SIGNIFICANCE_REFERENCES", "PlannerRecord",
    "collect", "collect_run", "default_table2_epochs", "figure2", "figure3", "mode_table", "select_long_run",
    "summary_lines",
    "significance_tables", "speed_table", "stamp", "table1", "table2", "write_report",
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
    "report.md", "summary.txt",
)
TRAIN_CONFIG_KEYS: Final[tuple[str, ...]] = ("epochs", "learning_rate", "batch_size", "weight_decay")
#: Baselines in Table I order; any other baseline follows them by name.
BASELINE_ORDER: Final[tuple[str, ...]] = tuple(BASELINE_LABELS)
TABLE2_MAX_COLUMNS: Final[int] = 8
#: Figures switch to a log epoch axis beyond this many epochs (long runs, paper Fig. 3).
LOG_EPOCH_AXIS_ABOVE: Final[int] = 50
FIGURE_DPI: Final[int] = 100
DASH: Final[str] = "—"
#: The planners every TIWM variant is compared with in the significance table.
SIGNIFICANCE_REFERENCES: Final[tuple[str, ...]] = ("future-no-intent", "constant-velocity")
#: The paper's three principles (abstract) as paired tests: (id, claim, the paper's words, the test,
#: ((planner, reference, expected sign of ADE(planner) - ADE(reference)), ...)).
PAPER_CLAIMS: Final[tuple[tuple[int, str, str, str, tuple[tuple[str, str, str], ...]], ...]] = (
    (1, "Current tokens alone are strong",
     "(1) sparse intent tokens alone achieve 0.487 m ADE, demonstrating strong performance without future "
     "prediction",
     "current-no-intent (the decoder reads the current tokens T_t only, no intent loss) has a lower mean ADE "
     "than constant velocity on the same samples: yes if the 95 % interval of ADE(current-no-intent) - "
     "ADE(constant-velocity) lies below 0, no if it lies above 0, not significant if it contains 0.",
     (("current-no-intent", "constant-velocity", "lower"),)),
    (2, "Future-conditioned decoding helps",
     "(2) conditioning trajectory decoding on predicted future tokens reduces ADE to 0.382 m, a 21.6% improvement",
     "future-no-intent (the decoder also reads the predicted future tokens I_{t+1}) has a lower mean ADE than "
     "current-no-intent: yes if the 95 % interval of ADE(future-no-intent) - ADE(current-no-intent) lies below "
     "0, no if above 0, not significant if it contains 0.",
     (("future-no-intent", "current-no-intent", "lower"),)),
    (3, "The intent loss hurts",
     "(3) explicit reconstruction loss degrades performance",
     "adding the intent loss (λ = 100) raises the mean ADE, with future tokens and with current tokens: "
     "ADE(future-intent) - ADE(future-no-intent) > 0 and ADE(current-intent) - ADE(current-no-intent) > 0. "
     "Each pair is answered like the claims above; the claim is yes only if both intervals lie above 0, no if "
     "both lie below, not significant if both contain 0, and mixed otherwise.",
     (("future-intent", "future-no-intent", "higher"), ("current-intent", "current-no-intent", "higher"))),
)

_TOP1_NOTE: Final[str] = (
    "MAX / AVG L2, ADE, FDE and collision columns score the highest-weight mode (top-1 by weight); "
    "minADE_K / minFDE_K are best-of-K over the planner's K modes (an oracle; K = 1 for single-trajectory "
    "planners, where they equal ADE all steps and FDE).")
_STD_NOTE: Final[str] = (
    "± is the std over validation samples (population, ddof = 0) for one run; for n ≥ 2 seeds the value is "
    "the mean over seeds of each seed's sample mean ± the sample std (ddof = 1) across seeds.")
_COLLISION_STD_NOTE: Final[str] = "A collision rate of one run has no ± (eval.json keeps no per-sample spread)."
_MODE_NOTE: Final[str] = (
    "Both ADEs are over all waypoints (0.5 … 3 s): top-1 is the highest-weight mode, minADE_K the best of the K "
    "modes per sample (an oracle). Mode accuracy is the fraction of samples whose highest-weight mode is the "
    "best-of-K mode (smallest all-step ADE); — for K = 1, where it means nothing.")
_SPEED_NOTE: Final[str] = (
    f"Stopped: ego speed at the anchor t below {STOPPED_SPEED_MPS} m/s (tiwm_bench.evaluation.STOPPED_SPEED_MPS), "
    "taken from the logged rear-axle displacement between t - 0.5 s and t; moving: all others. n is the number "
    "of validation samples in each group. ADE and FDE are the MAX protocol's, of the highest-weight mode.")
#: Edges (m/s) of `speed_band_table`'s bands: stopped, urban speeds, arterial speeds, faster.
SPEED_BAND_EDGES_MPS: Final[tuple[float, ...]] = (STOPPED_SPEED_MPS, 6.0, 12.0)
_BAND_NOTE: Final[str] = (
    "Speed as in the stopped / moving split. Each sample's ADE is averaged over the planner's seeds first; no ± "
    "(the spread is in Table I). Read a row against constant velocity's: a learned planner that wins at low "
    "speed and loses at high speed has not learnt to read speed, or to keep it, from its input.")
_SIGNIFICANCE_NOTES: Final[tuple[str, ...]] = (
    "Δ ADE = mean over the same validation samples of ADE(planner) - ADE(reference); ADE is Table I's (MAX "
    "protocol, highest-weight mode). Negative: the planner is better.",
    f"95 % interval: percentile interval of a paired bootstrap that resamples whole scenarios with replacement "
    f"(samples of one scenario are correlated), {DEFAULT_NUM_RESAMPLES} resamples, numpy seed {DEFAULT_SEED}; "
    "each scenario weighs its number of samples, as the mean over samples does (tiwm_bench.significance).",
    "Several seeds: each sample's ADE is averaged over the planner's seeds first; the interval then shows the "
    "scenario-to-scenario variation of the seed-averaged model, not the spread between seeds (Table I's ± "
    "across seeds).",
    "lower / higher: the interval lies below / above 0; not significant: it contains 0. Each interval is 95 % "
    "on its own (no correction for the number of comparisons).",
    "not run: a planner has no eval.json here; not tested: a per-sample file (eval-samples.parquet) is missing "
    "or stale, or the two planners were scored on different samples.",
)
_CLAIM_NOTE: Final[str] = (
    "yes / no: the interval lies on the claimed / the opposite side of 0; not significant: it contains 0; "
    "not run: a planner the claim needs has no eval.json here; not tested: its per-sample files are missing.")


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
    """Table I: one row per planner, every metric of `tiwm_bench.metrics` (see the module docstring for ± and seeds).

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
            if not is_int(epoch) or epoch < 1:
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


# --- top-1 vs best-of-K, stopped / moving, significance and the paper's claims ------------------

def mode_table(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """Top-1 vs best-of-K per planner: all-step ADE of the highest-weight mode, minADE_K and the mode accuracy.

    Returns:
        {"caption", "notes", "rows"}; each row has the Table I head (planner, label, kind, seeds, ...),
        num_modes, top1_ade_all_steps_m, min_ade_m ({mean, std} | None, metres), top1_minus_min_ade_m
        (difference of the means | None) and mode_accuracy ({mean, std} fraction | None; None for K = 1
        and for an eval.json written before the field existed).
    """
    rows = []
    for group in _groups(records):
        metrics = [(r.document or {}).get("metrics") or {} for r in group]
        top1 = _aggregate([_mean_std(m.get("ade_all_steps_m")) for m in metrics])
        best = _aggregate([_mean_std(m.get("min_ade_m")) for m in metrics])
        rows.append({
            **_row_head(group), "num_modes": _unique([m.get("num_modes") for m in metrics]),
            "top1_ade_all_steps_m": top1, "min_ade_m": best,
            "top1_minus_min_ade_m": None if top1 is None or best is None else top1["mean"] - best["mean"],
            "mode_accuracy": _aggregate([(m.get("mode_accuracy"), None) for m in metrics]),
        })
    return {"caption": "Top-1 vs best-of-K: what choosing a mode by its weight costs against the oracle.",
            "notes": [_MODE_NOTE, _STD_NOTE], "rows": rows}


def speed_table(records: Sequence[PlannerRecord]) -> dict[str, Any]:
    """ADE / FDE (MAX, top-1) of the stopped and the moving samples per planner (eval.json speed_split).

    Returns:
        {"caption", "notes", "stopped_below_mps", "rows"}; each row has the Table I head and "stopped" /
        "moving": {num_samples (int, a list if the seeds differ, None if unknown), ade_m, fde_m ({mean, std} | None)}.
    """
    rows = []
    for group in _groups(records):
        splits = [((r.document or {}).get("metrics") or {}).get("speed_split") or {} for r in group]
        row: dict[str, Any] = _row_head(group)
        for name in ("stopped", "moving"):
            parts = [s.get(name) if isinstance(s.get(name), dict) else {} for s in splits]
            row[name] = {"num_samples": _unique([p.get("num_samples") for p in parts]),
                         **{key: _aggregate([_mean_std(p.get(key)) for p in parts]) for key in ("ade_m", "fde_m")}}
        rows.append(row)
    return {"caption": f"ADE / FDE (m, MAX protocol, top-1) of stopped (ego speed at t < {STOPPED_SPEED_MPS} m/s) "
                       "and moving samples.",
            "notes": [_SPEED_NOTE, _STD_NOTE], "stopped_below_mps": STOPPED_SPEED_MPS, "rows": rows}


@dataclass(frozen=True)
class _PlannerSamples:
    """One planner's per-sample ADE (MAX, m), averaged over its seeds, sorted by (scenario, anchor frame)."""

    scenario_ids: np.ndarray
    anchor_frames: np.ndarray
    ade_m: np.ndarray
    speed_mps: np.ndarray
    dataset_hashes: tuple[str, ...]


def _shown(path: Path, root: Path | None) -> str:
    """`path` relative to the report's root when it lies below it (reports do not depend on where root is)."""
    if root is not None:
        try:
            return str(path.relative_to(root))
        except ValueError:
            pass
    return str(path)


def _load_samples(group: Sequence[PlannerRecord], root: Path | None) -> _PlannerSamples | str:
    """The group's per-sample files, checked against their eval.json, seed-averaged; or why not."""
    keys, values, speed = None, [], None
    for record in group:
        reference = (record.document or {}).get("samples")
        if not isinstance(reference, dict) or not isinstance(reference.get("file"), str):
            return (f"{_shown(record.path, root)} names no per-sample file (scored before they existed: "
                    "rerun `tiwm-bench eval`)")
        path = record.path.parent / Path(reference["file"]).name
        try:
            scores = read_samples(path, reference.get("sha256"))
        except OutputDirError as exc:
            return str(exc).replace(str(path), _shown(path, root), 1)
        ids, anchors = np.array(scores.scenario_ids, dtype=str), np.asarray(scores.anchor_frames, dtype=np.int64)
        order = np.lexsort((anchors, ids))
        if keys is None:
            keys, speed = (ids[order], anchors[order]), np.asarray(scores.speed_mps, np.float64)[order]
        elif not (np.array_equal(keys[0], ids[order]) and np.array_equal(keys[1], anchors[order])):
            return f"the seeds of {record.planner} were scored on different samples"
        values.append(scores.ade_m[order])
    assert keys is not None and speed is not None  # a group holds at least one record
    return _PlannerSamples(keys[0], keys[1], mean_over_seeds(values), speed,
                           tuple(sorted({r.dataset_hash or "unknown" for r in group})))


def speed_band_table(records: Sequence[PlannerRecord], root: str | Path | None = None) -> dict[str, Any]:
    """ADE (MAX, top-1, seed-averaged per sample) of each planner in bands of ego speed at t
    (`SPEED_BAND_EDGES_MPS`), from the per-sample files: where a planner wins or loses against another.

    Returns:
        {"caption", "notes", "edges_mps", "rows"}; each row has the Table I head, "reason" (why it has no
        bands, else None) and "bands": [{"low_mps", "high_mps" (None: open), "num_samples", "ade_m" (None if
        empty)}] | None.
    """
    edges = (0.0, *SPEED_BAND_EDGES_MPS, math.inf)
    rows = []
    for group in _groups(records):
        samples = _load_samples(group, None if root is None else Path(root))
        row: dict[str, Any] = {**_row_head(group), "reason": None, "bands": None}
        if isinstance(samples, str):
            row["reason"] = samples
        else:
            row["bands"] = []
            for low, high in zip(edges, edges[1:]):
                mask = (samples.speed_mps >= low) & (samples.speed_mps < high)
                row["bands"].append({"low_mps": low, "high_mps": None if math.isinf(high) else high,
                                     "num_samples": int(mask.sum()),
                                     "ade_m": float(samples.ade_m[mask].mean()) if mask.any() else None})
        rows.append(row)
    return {"caption": "ADE (m, MAX protocol, top-1) by ego speed at t; n samples per band.",
            "notes": [_BAND_NOTE], "edges_mps": list(SPEED_BAND_EDGES_MPS), "rows": rows}


class _PairedTests:
    """Paired bootstraps between the planners of `records`, each planner's samples loaded once."""

    def __init__(self, records: Sequence[PlannerRecord], num_resamples: int, seed: int, root: Path | None) -> None:
        self.groups = {g[0].planner: g for g in _groups(records)}
        self.num_resamples, self.seed, self.root = num_resamples, seed, root
        self._samples: dict[str, _PlannerSamples | str] = {}

    def samples(self, planner: str) -> _PlannerSamples | str:
        if planner not in self._samples:
            self._samples[planner] = _load_samples(self.groups[planner], self.root)
        return self._samples[planner]

    def pair(self, planner: str, reference: str) -> dict[str, Any]:
        """ADE(planner) - ADE(reference) on their common samples: status "tested", "not run" or "not tested"."""
        row: dict[str, Any] = {
            "planner": planner, "reference": reference,
            "seeds": _seeds(self.groups.get(planner, [])), "reference_seeds": _seeds(self.groups.get(reference, [])),
            "status": "tested", "reason": None, "mean_difference_m": None, "ci_low_m": None, "ci_high_m": None,
            "confidence": DEFAULT_CONFIDENCE, "num_resamples": self.num_resamples, "seed": self.seed,
            "num_samples": None, "num_scenarios": None, "verdict": None}
        missing = [name for name in (planner, reference) if name not in self.groups]
        if missing:
            return {**row, "status": "not run", "reason": f"{' and '.join(missing)} not run"}
        a, b = self.samples(planner), self.samples(reference)
        reason = a if isinstance(a, str) else b if isinstance(b, str) else None
        if reason is None and a.dataset_hashes != b.dataset_hashes:
            reason = f"{planner} and {reference} were scored on different datasets"
        elif reason is None and not (np.array_equal(a.scenario_ids, b.scenario_ids)
                                     and np.array_equal(a.anchor_frames, b.anchor_frames)):
            reason = (f"{planner} and {reference} were scored on different samples "
                      f"({a.ade_m.size} and {b.ade_m.size})")
        if reason is not None:
            return {**row, "status": "not tested", "reason": reason}
        result = paired_bootstrap(a.ade_m, b.ade_m, a.scenario_ids, num_resamples=self.num_resamples,
                                  seed=self.seed)
        return {**row, "mean_difference_m": result.mean_difference, "ci_low_m": result.ci_low,
                "ci_high_m": result.ci_high, "confidence": result.confidence, "num_samples": result.num_samples,
                "num_scenarios": result.num_scenarios, "verdict": result.verdict()}


def _answer(pair: dict[str, Any], expected: str) -> str:
    """yes: the interval lies on the `expected` side of 0 ("lower" or "higher"); no: on the other side."""
    if pair["status"] != "tested":
        return pair["status"]
    return "not significant" if pair["verdict"] == "not significant" else "yes" if pair["verdict"] == expected else "no"


def _claim_answer(answers: Sequence[str]) -> str:
    if len(answers) == 1:
        return answers[0]
    for missing in ("not run", "not tested"):
        if missing in answers:
            return missing
    return answers[0] if len(set(answers)) == 1 else "mixed"


def significance_tables(records: Sequence[PlannerRecord], num_resamples: int = DEFAULT_NUM_RESAMPLES,
                        seed: int = DEFAULT_SEED, root: str | Path | None = None) -> dict[str, Any]:
    """The significance table and the paper's claims, from the per-sample files beside each eval.json.

    `root` (optional): paths in the reasons are shown relative to it.

    Returns:
        {"significance": {"caption", "notes", "references", "rows"}, "claims": {"caption", "notes", "rows"}}.
        A significance row compares one TIWM variant (any kind "tiwm" planner) with a reference
        (`SIGNIFICANCE_REFERENCES`): planner, reference, seeds, reference_seeds, status ("tested",
        "not run", "not tested"), reason, mean_difference_m, ci_low_m, ci_high_m, confidence,
        num_resamples, seed, num_samples, num_scenarios, verdict ("lower", "higher", "not significant").
        A claim row: id, claim, paper, test, parts (the pairs it reads, each with expected and answer)
        and answer ("yes", "no", "not significant", "mixed", "not run" or "not tested").
    """
    tests = _PairedTests(records, num_resamples, seed, None if root is None else Path(root))
    rows = [tests.pair(group[0].planner, reference) for group in _groups(records) if group[0].kind == "tiwm"
            for reference in SIGNIFICANCE_REFERENCES if reference != group[0].planner]
    claims = []
    for number, claim, paper, test, pairs in PAPER_CLAIMS:
        parts = [{**tests.pair(a, b), "expected": expected} for a, b, expected in pairs]
        for part in parts:
            part["answer"] = _answer(part, part["expected"])
        claims.append({"id": number, "claim": claim, "paper": paper, "test": test, "parts": parts,
                       "answer": _claim_answer([part["answer"] for part in parts])})
    return {
        "significance": {"caption": "Significance: ADE difference of every TIWM variant to "
                                    + " and to ".join(f"`{r}`" for r in SIGNIFICANCE_REFERENCES) + ".",
                         "notes": list(_SIGNIFICANCE_NOTES), "references": list(SIGNIFICANCE_REFERENCES),
                         "rows": rows},
        "claims": {"caption": "Claims of the paper, answered from the 95 % intervals above.",
                   "notes": [_CLAIM_NOTE], "rows": claims},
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


def _label(row: dict[str, Any]) -> str:
    return f"{row['label']} (`{row['planner']}`)"


def _fmt_count(value: Any) -> str:
    if isinstance(value, list):
        return " / ".join(_fmt_count(v) for v in value)
    return DASH if value is None else str(value)


def _fmt_diff(value: float | None) -> str:
    """A signed difference in metres, 3 decimals; one that rounds to zero is 0.000 (no sign, no -0.000)."""
    if value is None:
        return DASH
    text = f"{value:+.3f}"
    return "0.000" if text in ("+0.000", "-0.000") else text


def _seeds_text(seeds: Sequence[int]) -> str:
    return ", ".join(map(str, seeds)) or DASH


def _modes_md_body(doc: dict[str, Any]) -> list[str]:
    body = [[_label(r), _fmt_count(r["num_modes"]), _seeds_text(r["seeds"]), _fmt_cell(r["top1_ade_all_steps_m"]),
             _fmt_cell(r["min_ade_m"]), _fmt(r["top1_minus_min_ade_m"], 1, 3), _fmt_cell(r["mode_accuracy"], 100, 1)]
            for r in doc["rows"]]
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""]
    return lines + _md_table(["Planner", "K", "Seeds", "ADE all steps, top-1 (m)", "minADE_K (m, best-of-K)",
                              "top-1 - minADE_K (m)", "Mode accuracy (%)"], body) + [""]


def _speed_md_body(doc: dict[str, Any]) -> list[str]:
    body = [[_label(r), _seeds_text(r["seeds"])]
            + [text for name in ("stopped", "moving") for text in (
                _fmt_count(r[name]["num_samples"]), _fmt_cell(r[name]["ade_m"]), _fmt_cell(r[name]["fde_m"]))]
            for r in doc["rows"]]
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""]
    return lines + _md_table(["Planner", "Seeds", "n stopped", "ADE stopped (m)", "FDE stopped (m)", "n moving",
                              "ADE moving (m)", "FDE moving (m)"], body) + [""]


def _bands_md_body(doc: dict[str, Any]) -> list[str]:
    first = next((r["bands"] for r in doc["rows"] if r["bands"]), None)
    if first is None:
        return [f"*{doc['caption']}* No planner has per-sample files.", ""]
    header = ["Planner", "Seeds"] + [
        f"{band['low_mps']:g}–{band['high_mps']:g} m/s" if band["high_mps"] is not None
        else f"≥ {band['low_mps']:g} m/s"
        for band in first]
    body = []
    for r in doc["rows"]:
        if r["bands"] is None:
            body.append([_label(r), _seeds_text(r["seeds"])] + [DASH] * len(first))
        else:
            body.append([_label(r), _seeds_text(r["seeds"])]
                        + [f"{_fmt(b['ade_m'], 1, 3)} (n {b['num_samples']})" for b in r["bands"]])
    return [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""] + _md_table(header, body) + [""]


def _interval_text(pair: dict[str, Any]) -> str:
    return f"[{_fmt_diff(pair['ci_low_m'])}, {_fmt_diff(pair['ci_high_m'])}]"


def _significance_md_body(doc: dict[str, Any]) -> list[str]:
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""]
    if not doc["rows"]:
        return lines + ["No TIWM variant here: nothing to compare.", ""]
    body = []
    for r in doc["rows"]:
        tested = r["status"] == "tested"
        body.append([f"`{r['planner']}`", f"`{r['reference']}`",
                     f"{_seeds_text(r['seeds'])} / {_seeds_text(r['reference_seeds'])}",
                     _fmt_diff(r["mean_difference_m"]), _interval_text(r) if tested else DASH,
                     _fmt_count(r["num_scenarios"]), _fmt_count(r["num_samples"]),
                     r["verdict"] if tested else f"{r['status']}: {r['reason']}"])
    return lines + _md_table(["Planner", "Reference", "Seeds (planner / reference)", "Δ ADE (m)", "95 % CI (m)",
                              "Scenarios", "Samples", "Result"], body) + [""]


def _claims_md_body(doc: dict[str, Any]) -> list[str]:
    lines = [f"*{doc['caption']}* " + " ".join(doc["notes"]), ""]
    for claim in doc["rows"]:
        lines.append(f"- **({claim['id']}) {claim['claim']}: {claim['answer']}.** Paper: “{claim['paper']}”. "
                     f"Tested as: {claim['test']}")
        for part in claim["parts"]:
            what = f"ADE({part['planner']}) - ADE({part['reference']})"
            if part["status"] == "tested":
                lines.append(f"  - {what} = {_fmt_diff(part['mean_difference_m'])} m, 95 % CI {_interval_text(part)} "
                             f"({part['num_scenarios']} scenarios, {part['num_samples']} samples): {part['answer']}")
            else:
                lines.append(f"  - {what}: {part['answer']} ({part['reason']})")
    return lines + [""]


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
        references = (g for g in _groups(records) if g[0].kind != "tiwm" and g[0].planner not in curves)
        for index, group in enumerate(references):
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


def summary_lines(table1_doc: dict[str, Any], reference: str = "constant-velocity",
                  floor: str = "mean-trajectory") -> list[str]:
    """A short terminal table of Table I: planner, seeds, MAX ADE and FDE, and ADE relative to
    `reference` (negative = better), in Table I order; then how many TIWM variants are below `floor`."""
    rows = table1_doc["rows"]
    ref = next((r["metrics"]["ade_m"] for r in rows if r["planner"] == reference and r["metrics"]["ade_m"]), None)
    width = max([len(r["planner"]) for r in rows] + [len("planner")])
    lines = [f"{'planner':<{width}}  {'seeds':>5}  {'ADE (m)':>15}  {'FDE (m)':>15}  {'vs ' + reference:>22}"]
    for row in rows:
        ade, fde = row["metrics"]["ade_m"], row["metrics"]["fde_m"]
        spread = row["std_over"] == "seeds"

        def cell(value: dict[str, Any] | None) -> str:
            if value is None or value["mean"] is None:
                return DASH
            return f"{value['mean']:.3f} ± {value['std']:.3f}" if spread and value["std"] is not None \
                else f"{value['mean']:.3f}"

        relative = f"{100.0 * (ade['mean'] / ref['mean'] - 1.0):+.1f} %" if ade and ref and ref["mean"] else DASH
        lines.append(f"{row['planner']:<{width}}  {len(row['seeds']) or '—':>5}  {cell(ade):>15}  {cell(fde):>15}  "
                     f"{relative:>22}")
    return lines + _floor_line(rows, floor)


def _floor_line(rows: list[dict[str, Any]], floor: str) -> list[str]:
    """One line saying which TIWM variants score below `floor` (the no-information baseline), so a
    reader sees at a glance whether the variants learned anything; [] when `floor` was not scored."""
    floor_ade = next((r["metrics"]["ade_m"] for r in rows if r["planner"] == floor and r["metrics"]["ade_m"]), None)
    variants = [r for r in rows if r["kind"] == "tiwm" and r["metrics"]["ade_m"]]
    if floor_ade is None or floor_ade["mean"] is None or not variants:
        return []
    below = [r["planner"] for r in variants if r["metrics"]["ade_m"]["mean"] < floor_ade["mean"]]
    return [f"TIWM variants below the no-information floor ({floor}, ADE {floor_ade['mean']:.3f} m): "
            f"{len(below)} of {len(variants)}" + (f" ({', '.join(below)})" if 0 < len(below) < len(variants) else "")]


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
    modes, speeds, tests = mode_table(records), speed_table(records), significance_tables(records, root=root)
    bands = speed_band_table(records, root)
    stamp_md = _stamp_md(t1["stamp"])
    atomic_write_bytes(out / "table1.md", _md_bytes(["# Table I", "", *stamp_md, *_table1_md_body(t1)]))
    atomic_write_bytes(out / "table1.csv", _table1_csv(t1).encode("utf-8"))
    atomic_write_json(out / "table1.json", {**t1, "top1_vs_best_of_k": modes, "speed_split": speeds,
                                             "speed_bands": bands, **tests})
    atomic_write_bytes(out / "table2.md", _md_bytes(["# Table II", "", *stamp_md, *_table2_md_body(t2)]))
    atomic_write_bytes(out / "table2.csv", _table2_csv(t2).encode("utf-8"))
    atomic_write_json(out / "table2.json", t2)
    figure2(records, out / "fig2.png")
    figure3(fig3_records, out / "fig3.png")
    fig3_what = (f"{fig3_records[0].table_label} (`{fig3_records[0].planner}`)"
                 + (f", from {long_run}" if long_run is not None else "")) if fig3_records else "no training history"
    report = ["# TIWM benchmark report", "", *stamp_md, "## Table I", "", *_table1_md_body(t1),
              "## Top-1 vs best-of-K", "", *_modes_md_body(modes),
              "## Stopped and moving samples", "", *_speed_md_body(speeds),
              "## ADE by ego speed", "", *_bands_md_body(bands),
              "## Significance", "", *_significance_md_body(tests["significance"]),
              "## Claims of the paper", "", *_claims_md_body(tests["claims"]),
              "## Table II", "", *_table2_md_body(t2),
              "## Fig. 2", "", "Validation ADE (MAX, m) and training loss vs epoch, every trained planner.", "",
              "![Fig. 2: validation ADE and training loss vs epoch](fig2.png)", "",
              "## Fig. 3", "", f"Long run: {fig3_what}. Stamp: {_footer(fig3_records)}.", "",
              "![Fig. 3: training dynamics of the long run](fig3.png)"]
    atomic_write_bytes(out / "report.md", _md_bytes(report))
    atomic_write_bytes(out / "summary.txt", _md_bytes(summary_lines(t1)))
    return out

"""The report's tables as text: markdown sections of report.md and table1/2.md (`md_bytes([*stamp_md(doc.stamp),
*table1_md_body(doc)])`), the CSV files, and the short terminal summary of Table I (summary.txt). Metres with 3
decimals, collision rates in percent with 2."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from typing import Any

from tiwm_bench.core.labels import COLLISION_KEYS, METRIC_KEYS_M
from tiwm_bench.report.aggregate import DASH, MeanStd, RowHead
from tiwm_bench.report.breakdowns import BandTable, ModeTable, SpeedGroup, SpeedTable
from tiwm_bench.report.claims import ClaimsTable, PairRow, SignificanceTable
from tiwm_bench.report.tables import Stamp, Table1, Table1Row, Table2, Table2Cell


def _fmt(value: float | None, scale: float, decimals: int) -> str:
    return DASH if value is None else f"{value * scale:.{decimals}f}"


def _fmt_cell(cell: MeanStd | None, scale: float = 1.0, decimals: int = 3) -> str:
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
    if values is None:
        return ""
    return ";".join(str(v) for v in values) if isinstance(values, (list, tuple)) else str(values)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    return lines + ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]


def _label(row: RowHead) -> str:
    return f"{row.label} (`{row.planner}`)"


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


def _train_text(config: dict[str, Any] | None) -> str:
    if config is None:
        return "training-free"
    return (f"epochs {config.get('epochs')}, lr {config.get('learning_rate')}, batch {config.get('batch_size')}, "
            f"weight decay {config.get('weight_decay')}")


def stamp_md(stamp_doc: Stamp) -> list[str]:
    hashes, planners = stamp_doc.dataset_hashes, stamp_doc.planners
    lines = ["**Stamp**", ""]
    if len(hashes) <= 1:
        lines.append(f"- Dataset content hash: `{hashes[0] if hashes else 'unknown'}`")
    else:
        lines.append(f"- **Scored on {len(hashes)} different datasets: rows on different data are not comparable.**")
        for h in hashes:
            names = [p for p, info in planners.items() if h in info.dataset_hashes]
            lines.append(f"  - `{h}`: {', '.join(names)}")
    lines.append(f"- Split: {', '.join(stamp_doc.splits) or 'unknown'}")
    lines.append(f"- Profile: {', '.join(stamp_doc.profiles) or DASH}")
    by_config: dict[str, list[str]] = {}
    for name, info in planners.items():
        by_config.setdefault(_train_text(info.train_config), []).append(name)
    lines.append("- Training: " + "; ".join(f"{text} ({', '.join(names)})" for text, names in by_config.items()))
    seeds = [f"{name} {', '.join(map(str, info.seeds)) or DASH}" for name, info in planners.items()]
    lines.append("- Seeds: " + "; ".join(seeds))
    return lines + [""]


def table1_md_body(doc: Table1) -> list[str]:
    def n(row: Table1Row) -> str:
        return f"{row.num_runs} seeds" if row.std_over == "seeds" else "1"

    rows = doc.rows
    max_rows = [[_label(r), n(r), _joined(r.seeds).replace(";", ", ") or DASH, _fmt_params(r.num_parameters)]
                + [_fmt_cell(r.metrics[k]) for k in ("l2_1s_m", "l2_2s_m", "l2_3s_m", "ade_m", "fde_m")]
                + [_fmt_cell(r.collision[k], 100, 2) for k in ("max_1s", "max_2s", "max_3s")] for r in rows]
    avg_rows = [[_label(r), str(r.num_modes) if r.num_modes is not None else DASH]
                + [_fmt_cell(r.metrics[k]) for k in ("l2_avg_1s_m", "l2_avg_2s_m", "l2_avg_3s_m",
                                                     "ade_all_steps_m", "min_ade_m", "min_fde_m")]
                + [_fmt_cell(r.collision[k], 100, 2) for k in ("avg_1s", "avg_2s", "avg_3s")] for r in rows]
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), "", "**MAX protocol** (UniAD / SSR; top-1 by weight)", ""]
    lines += _md_table(["Planner", "n", "Seeds", "Params", "L2 1 s (m)", "L2 2 s (m)", "L2 3 s (m)", "ADE (m)",
                        "FDE (m)", "Coll. 1 s (%)", "Coll. 2 s (%)", "Coll. 3 s (%)"], max_rows)
    lines += ["", "**AVG protocol** (ST-P3 / VAD; top-1 by weight) and **best-of-K**", ""]
    lines += _md_table(["Planner", "K", "L2 1 s (m)", "L2 2 s (m)", "L2 3 s (m)", "ADE all steps (m)",
                        "minADE_K (m, best-of-K)", "minFDE_K (m, best-of-K)", "Coll. 1 s (%)", "Coll. 2 s (%)",
                        "Coll. 3 s (%)"], avg_rows)
    return lines + [""]


def _epoch_cell(cell: Table2Cell, key: str) -> MeanStd | None:
    return cell.val_ade_m if key == "val_ade_m" else cell.val_fde_m


def table2_md_body(doc: Table2) -> list[str]:
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), ""]
    if not doc.rows:
        return lines + ["No training history (metrics.jsonl) found: Table II needs trained runs.", ""]
    for key, title in (("val_ade_m", "Validation ADE (m)"), ("val_fde_m", "Validation FDE (m)")):
        header = ["Planner", "Seeds"] + [f"epoch {e}" for e in doc.epochs]
        if key == "val_ade_m":
            header.append("best ADE (epoch)")
        body = []
        for row in doc.rows:
            cells = [_label(row), _seeds_text(row.seeds)]
            cells += [_fmt_cell(_epoch_cell(cell, key)) for cell in row.cells]
            if key == "val_ade_m":
                best = row.best_val_ade_m
                cells.append(DASH if best is None else f"{best.mean:.3f} ({best.epoch})")
            body.append(cells)
        lines += [f"**{title}**", ""] + _md_table(header, body) + [""]
    return lines


def modes_md_body(doc: ModeTable) -> list[str]:
    body = [[_label(r), _fmt_count(r.num_modes), _seeds_text(r.seeds), _fmt_cell(r.top1_ade_all_steps_m),
             _fmt_cell(r.min_ade_m), _fmt(r.top1_minus_min_ade_m, 1, 3), _fmt_cell(r.mode_accuracy, 100, 1)]
            for r in doc.rows]
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), ""]
    return lines + _md_table(["Planner", "K", "Seeds", "ADE all steps, top-1 (m)", "minADE_K (m, best-of-K)",
                              "top-1 - minADE_K (m)", "Mode accuracy (%)"], body) + [""]


def _speed_cells(group: SpeedGroup) -> list[str]:
    return [_fmt_count(group.num_samples), _fmt_cell(group.ade_m), _fmt_cell(group.fde_m)]


def speed_md_body(doc: SpeedTable) -> list[str]:
    body = [[_label(r), _seeds_text(r.seeds), *_speed_cells(r.stopped), *_speed_cells(r.moving)] for r in doc.rows]
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), ""]
    return lines + _md_table(["Planner", "Seeds", "n stopped", "ADE stopped (m)", "FDE stopped (m)", "n moving",
                              "ADE moving (m)", "FDE moving (m)"], body) + [""]


def bands_md_body(doc: BandTable) -> list[str]:
    first = next((r.bands for r in doc.rows if r.bands), None)
    if first is None:
        return [f"*{doc.caption}* No planner has per-sample files.", ""]
    header = ["Planner", "Seeds"] + [
        f"{band.low_mps:g}–{band.high_mps:g} m/s" if band.high_mps is not None
        else f"≥ {band.low_mps:g} m/s"
        for band in first]
    body = []
    for r in doc.rows:
        if r.bands is None:
            body.append([_label(r), _seeds_text(r.seeds)] + [DASH] * len(first))
        else:
            body.append([_label(r), _seeds_text(r.seeds)]
                        + [f"{_fmt(b.ade_m, 1, 3)} (n {b.num_samples})" for b in r.bands])
    return [f"*{doc.caption}* " + " ".join(doc.notes), ""] + _md_table(header, body) + [""]


def _interval_text(pair: PairRow) -> str:
    return f"[{_fmt_diff(pair.ci_low_m)}, {_fmt_diff(pair.ci_high_m)}]"


def significance_md_body(doc: SignificanceTable) -> list[str]:
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), ""]
    if not doc.rows:
        return lines + ["No TIWM variant here: nothing to compare.", ""]
    body = []
    for r in doc.rows:
        tested = r.status == "tested"
        body.append([f"`{r.planner}`", f"`{r.reference}`",
                     f"{_seeds_text(r.seeds)} / {_seeds_text(r.reference_seeds)}",
                     _fmt_diff(r.mean_difference_m), _interval_text(r) if tested else DASH,
                     _fmt_count(r.num_scenarios), _fmt_count(r.num_samples),
                     str(r.verdict) if tested else f"{r.status}: {r.reason}"])
    return lines + _md_table(["Planner", "Reference", "Seeds (planner / reference)", "Δ ADE (m)", "95 % CI (m)",
                              "Scenarios", "Samples", "Result"], body) + [""]


def claims_md_body(doc: ClaimsTable) -> list[str]:
    lines = [f"*{doc.caption}* " + " ".join(doc.notes), ""]
    for claim in doc.rows:
        lines.append(f"- **({claim.id}) {claim.claim}: {claim.answer}.** Paper: “{claim.paper}”. "
                     f"Tested as: {claim.test}")
        for part in claim.parts:
            what = f"ADE({part.planner}) - ADE({part.reference})"
            if part.status == "tested":
                lines.append(f"  - {what} = {_fmt_diff(part.mean_difference_m)} m, 95 % CI {_interval_text(part)} "
                             f"({part.num_scenarios} scenarios, {part.num_samples} samples): {part.answer}")
            else:
                lines.append(f"  - {what}: {part.answer} ({part.reason})")
    return lines + [""]


def _csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    return buffer.getvalue()


def _csv_stamp(row: RowHead, stamp_doc: Stamp) -> list[str]:
    return [_joined(row.dataset_hashes), _joined(stamp_doc.planners[row.planner].profile)]


def _row_ids(row: RowHead) -> list[Any]:
    return [row.planner, row.label, row.kind, _joined(row.seeds), row.num_runs, row.std_over]


def table1_csv(doc: Table1) -> str:
    header = ["dataset_hash", "profile", "planner", "label", "kind", "seeds", "num_runs", "std_over",
              "num_parameters", "num_samples", "num_modes"]
    header += [f"{k}_{stat}" for k in METRIC_KEYS_M for stat in ("mean", "std")]
    header += [f"collision_{k}_pct_{stat}" for k in COLLISION_KEYS for stat in ("mean", "std")]
    rows = []
    for row in doc.rows:
        values = _csv_stamp(row, doc.stamp) + _row_ids(row)
        values += [_joined(row.num_parameters), _joined(row.num_samples), _joined(row.num_modes)]
        for key in METRIC_KEYS_M:
            values += _csv_cell(row.metrics[key], 1)
        for key in COLLISION_KEYS:
            values += _csv_cell(row.collision[key], 100, 2)
        rows.append(values)
    return _csv_text(header, rows)


def _csv_cell(cell: MeanStd | None, scale: float, decimals: int = 3) -> list[str | None]:
    """The mean and the std of `cell` (None: empty), formatted."""
    if cell is None:
        return [None, None]
    return [None if value is None else _fmt(value, scale, decimals) for value in (cell["mean"], cell["std"])]


def table2_csv(doc: Table2) -> str:
    """Long form (one line per planner and epoch) so the columns keep one type each."""
    header = ["dataset_hash", "profile", "planner", "label", "kind", "seeds", "num_runs", "std_over", "epoch",
              "val_ade_m_mean", "val_ade_m_std", "val_fde_m_mean", "val_fde_m_std"]
    rows = []
    for row in doc.rows:
        for cell in row.cells:
            values = _csv_stamp(row, doc.stamp) + _row_ids(row) + [cell.epoch]
            values += _csv_cell(cell.val_ade_m, 1) + _csv_cell(cell.val_fde_m, 1)
            rows.append(values)
    return _csv_text(header, rows)


def md_bytes(lines: Sequence[str]) -> bytes:
    return ("\n".join(lines).rstrip("\n") + "\n").encode("utf-8")


def summary_lines(rows: Sequence[Table1Row], reference: str = "constant-velocity",
                  floor: str = "mean-trajectory", stamp: Stamp | None = None) -> list[str]:
    """A short terminal table of Table I's rows: planner, seeds, MAX ADE and FDE, and ADE relative to
    `reference` (negative = better), in Table I order; then how many TIWM variants are below `floor`
    and, with the `stamp`, which frame the TIWM runs drew their history rasters in."""
    ref = next((r.metrics["ade_m"] for r in rows if r.planner == reference and r.metrics["ade_m"]), None)
    width = max([len(r.planner) for r in rows] + [len("planner")])
    lines = [f"{'planner':<{width}}  {'seeds':>5}  {'ADE (m)':>15}  {'FDE (m)':>15}  {'vs ' + reference:>22}"]
    for row in rows:
        ade, fde = row.metrics["ade_m"], row.metrics["fde_m"]
        spread = row.std_over == "seeds"

        def cell(value: MeanStd | None, spread: bool = spread) -> str:
            if value is None or value["mean"] is None:
                return DASH
            return f"{value['mean']:.3f} ± {value['std']:.3f}" if spread and value["std"] is not None \
                else f"{value['mean']:.3f}"

        relative = f"{100.0 * (ade['mean'] / ref['mean'] - 1.0):+.1f} %" if ade and ref and ref["mean"] else DASH
        lines.append(f"{row.planner:<{width}}  {len(row.seeds) or DASH:>5}  {cell(ade):>15}  {cell(fde):>15}  "
                     f"{relative:>22}")
    return lines + _floor_line(rows, floor) + _history_line(rows, stamp)


def _history_line(rows: Sequence[Table1Row], stamp: Stamp | None) -> list[str]:
    """Which frame the TIWM runs drew their history rasters in; [] without a TIWM run."""
    if stamp is None:
        return []
    configs = [stamp.planners[row.planner].train_config for row in rows if row.kind == "tiwm"]
    frames = sorted({str(config.get("history_frame") or "own") for config in configs if config is not None})
    drawn = {"own": "each around its own ego pose", "anchor": "all in the ego frame at t"}
    return [f"TIWM history frames: {frame} ({drawn.get(frame, frame)})" for frame in frames]


def _floor_line(rows: Sequence[Table1Row], floor: str) -> list[str]:
    """One line saying which TIWM variants score below `floor` (the no-information baseline), so a
    reader sees at a glance whether the variants learned anything; [] when `floor` was not scored."""
    floor_ade = next((r.metrics["ade_m"] for r in rows if r.planner == floor and r.metrics["ade_m"]), None)
    variants = [(r.planner, ade) for r in rows if r.kind == "tiwm" and (ade := r.metrics["ade_m"])]
    if floor_ade is None or floor_ade["mean"] is None or not variants:
        return []
    below = [planner for planner, ade in variants if ade["mean"] < floor_ade["mean"]]
    return [f"TIWM variants below the no-information floor ({floor}, ADE {floor_ade['mean']:.3f} m): "
            f"{len(below)} of {len(variants)}" + (f" ({', '.join(below)})" if 0 < len(below) < len(variants) else "")]

"""`write_report`: every file of a report directory (`REPORT_FILES`), each written atomically, from the
scored runs under a root: the tables as md / csv / json, the figures, report.md and summary.txt.

    out_dir = write_report("runs/abl")          # runs/abl/report/
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Final

from tiwm_bench.core.run_dir import METRICS_FILE
from tiwm_bench.report.breakdowns import mode_table, speed_band_table, speed_table
from tiwm_bench.report.claims import significance_tables
from tiwm_bench.report.figures import figure2, figure3, figure_footer, select_long_run
from tiwm_bench.report.records import collect, collect_run
from tiwm_bench.report.render import (
    bands_md_body,
    claims_md_body,
    md_bytes,
    modes_md_body,
    significance_md_body,
    speed_md_body,
    stamp_md,
    summary_lines,
    table1_csv,
    table1_md_body,
    table2_csv,
    table2_md_body,
)
from tiwm_bench.report.samples import load_samples
from tiwm_bench.report.tables import table1, table2
from tiwm_data.core.errors import OutputDirError
from tiwm_data.storage.writer import atomic_write_bytes, atomic_write_json

#: The files `write_report` writes, each replaced if it is there.
REPORT_FILES: Final[tuple[str, ...]] = (
    "table1.md", "table1.csv", "table1.json", "table2.md", "table2.csv", "table2.json", "fig2.png", "fig3.png",
    "report.md", "summary.txt",
)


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
    samples = load_samples(records, root)  # read once: the significance tests and the speed bands need them
    modes, speeds = mode_table(records), speed_table(records)
    tests = significance_tables(records, root=root, samples=samples)
    bands = speed_band_table(records, root, samples=samples)
    stamp_lines = stamp_md(t1.stamp)
    atomic_write_bytes(out / "table1.md", md_bytes(["# Table I", "", *stamp_lines, *table1_md_body(t1)]))
    atomic_write_bytes(out / "table1.csv", table1_csv(t1).encode("utf-8"))
    atomic_write_json(out / "table1.json", {**t1.to_dict(), "top1_vs_best_of_k": modes.to_dict(),
                                             "speed_split": speeds.to_dict(), "speed_bands": bands.to_dict(),
                                             **tests.to_dict()})
    atomic_write_bytes(out / "table2.md", md_bytes(["# Table II", "", *stamp_lines, *table2_md_body(t2)]))
    atomic_write_bytes(out / "table2.csv", table2_csv(t2).encode("utf-8"))
    atomic_write_json(out / "table2.json", t2.to_dict())
    figure2(records, out / "fig2.png")
    figure3(fig3_records, out / "fig3.png")
    fig3_what = (f"{fig3_records[0].table_label} (`{fig3_records[0].planner}`)"
                 + (f", from {long_run}" if long_run is not None else "")) if fig3_records else "no training history"
    report = ["# TIWM benchmark report", "", *stamp_lines, "## Table I", "", *table1_md_body(t1),
              "## Top-1 vs best-of-K", "", *modes_md_body(modes),
              "## Stopped and moving samples", "", *speed_md_body(speeds),
              "## ADE by ego speed", "", *bands_md_body(bands),
              "## Significance", "", *significance_md_body(tests.significance),
              "## Claims of the paper", "", *claims_md_body(tests.claims),
              "## Table II", "", *table2_md_body(t2),
              "## Fig. 2", "", "Validation ADE (MAX, m) and training loss vs epoch, every trained planner.", "",
              "![Fig. 2: validation ADE and training loss vs epoch](fig2.png)", "",
              "## Fig. 3", "", f"Long run: {fig3_what}. Stamp: {figure_footer(fig3_records)}.", "",
              "![Fig. 3: training dynamics of the long run](fig3.png)"]
    atomic_write_bytes(out / "report.md", md_bytes(report))
    atomic_write_bytes(out / "summary.txt", md_bytes(summary_lines(t1.rows, stamp=t1.stamp)))
    return out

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

Modules (each imports the others directly, never this __init__):

    records.py      PlannerRecord; collect / collect_run read eval.json, run.json, metrics.jsonl; grouping
    aggregate.py    a planner's runs -> one cell (mean ± std over samples or over seeds); row heads; DASH
    tables.py       Table I, Table II and the stamp as data
    samples.py      the per-sample files, checked and seed-averaged, loaded once per report
    breakdowns.py   top-1 vs best-of-K, stopped / moving, ADE by ego-speed band
    claims.py       the significance table and the paper's three claims (paired scenario bootstrap)
    render.py       markdown, CSV and the terminal summary of those tables
    figures.py      Fig. 2 and Fig. 3 (matplotlib, imported when drawn)
    write.py        write_report: every file of the report directory
"""

from __future__ import annotations

from tiwm_bench.labels import COLLISION_KEYS, METRIC_KEYS_M
from tiwm_bench.report.aggregate import DASH
from tiwm_bench.report.breakdowns import SPEED_BAND_EDGES_MPS, mode_table, speed_band_table, speed_table
from tiwm_bench.report.claims import PAPER_CLAIMS, SIGNIFICANCE_REFERENCES, significance_tables
from tiwm_bench.report.figures import FIGURE_DPI, LOG_EPOCH_AXIS_ABOVE, figure2, figure3, select_long_run
from tiwm_bench.report.records import BASELINE_ORDER, PlannerRecord, collect, collect_run
from tiwm_bench.report.render import summary_lines
from tiwm_bench.report.tables import TABLE2_MAX_COLUMNS, TRAIN_CONFIG_KEYS, default_table2_epochs, stamp, table1, table2
from tiwm_bench.report.write import REPORT_FILES, write_report

__all__ = [
    "BASELINE_ORDER", "COLLISION_KEYS", "DASH", "FIGURE_DPI", "LOG_EPOCH_AXIS_ABOVE", "METRIC_KEYS_M", "PAPER_CLAIMS",
    "REPORT_FILES", "SIGNIFICANCE_REFERENCES", "SPEED_BAND_EDGES_MPS", "TABLE2_MAX_COLUMNS", "TRAIN_CONFIG_KEYS",
    "PlannerRecord", "collect", "collect_run", "default_table2_epochs", "figure2", "figure3", "mode_table",
    "select_long_run", "significance_tables", "speed_band_table", "speed_table", "stamp", "summary_lines", "table1",
    "table2", "write_report",
]

"""The names under which planners and metrics are shown: one home for the labels that the terminal
(`tiwm_bench.evaluation.run.format_eval`, `tiwm-bench`) and the report (`tiwm_bench.report`) both print.
TIWM variants carry their Table I label in their spec (`tiwm_bench.model.variants.VariantSpec.table_label`)."""

from __future__ import annotations

from typing import Final

#: Table I labels of the planners that are not TIWM variants, in Table I order
#: (`tiwm_bench.report.records.BASELINE_ORDER`).
BASELINE_LABELS: Final[dict[str, str]] = {
    "constant-velocity": "Constant velocity (last 0.5 s)",
    "constant-acceleration": "Constant acceleration (last 1 s)",
    "linear-fit": "Linear fit of past poses (1.5 s)",
    "stationary": "Stationary",
    "mean-trajectory": "Mean training trajectory (no information)",
    "mlp-ego-history": "MLP on ego past poses",
}

#: eval.json "metrics" field -> its row in `tiwm-bench eval`'s table (metres, mean ± std over samples),
#: in Table I column order.
METRIC_LABELS: Final[dict[str, str]] = {
    "ade_m": "ADE  (MAX: mean of L2@1,2,3 s)",
    "fde_m": "FDE  (MAX: L2@3 s)",
    "l2_1s_m": "L2@1s  MAX",
    "l2_2s_m": "L2@2s  MAX",
    "l2_3s_m": "L2@3s  MAX",
    "l2_avg_1s_m": "L2@1s  AVG",
    "l2_avg_2s_m": "L2@2s  AVG",
    "l2_avg_3s_m": "L2@3s  AVG",
    "ade_all_steps_m": "ADE  all steps",
    "min_ade_m": "minADE_K  (best of K)",
    "min_fde_m": "minFDE_K  (best of K)",
}
#: eval.json "metrics"/"collision" field (a fraction of samples) -> its row in `tiwm-bench eval`'s table.
COLLISION_LABELS: Final[dict[str, str]] = {
    "max_1s": "collision@1s  MAX", "max_2s": "collision@2s  MAX", "max_3s": "collision@3s  MAX",
    "avg_1s": "collision@1s  AVG", "avg_2s": "collision@2s  AVG", "avg_3s": "collision@3s  AVG",
}
#: Per-sample metrics of eval.json's "metrics" (metres, {"mean", "std"}), in Table I column order.
METRIC_KEYS_M: Final[tuple[str, ...]] = tuple(METRIC_LABELS)
#: Rates of eval.json's "metrics"/"collision" (fractions of samples), in Table I column order.
COLLISION_KEYS: Final[tuple[str, ...]] = tuple(COLLISION_LABELS)

#: What a headline ADE / FDE scores: the MAX protocol on the plan of the highest-weight mode.
TOP1_MAX_PROTOCOL: Final[str] = "MAX protocol, highest-weight mode"

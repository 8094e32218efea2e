"""Table I / II, Fig. 2 / 3 and report.md from small hand-written eval.json + metrics.jsonl trees; the
top-1 vs best-of-K, stopped / moving, significance and claims sections from synthetic per-sample files."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import polars as pl
import pytest
from PIL import Image

from tiwm_bench.evaluation.scoring import SampleScores, samples_parquet_bytes, write_samples
from tiwm_bench.report.breakdowns import mode_table, speed_band_table, speed_table
from tiwm_bench.report.claims import significance_tables
from tiwm_bench.report.figures import figure3, select_long_run
from tiwm_bench.report.records import collect, collect_run
from tiwm_bench.report.render import summary_lines
from tiwm_bench.report.tables import Table1Row, default_table2_epochs, table1, table2
from tiwm_bench.report.write import REPORT_FILES, write_report
from tiwm_data.core.errors import ConfigError, OutputDirError

HASH = "f3ec4cc2e5e5003694b680585aff7c6b4c3aa621767e74714ce15f46f2addd49"
OTHER_HASH = "ab12cd34ef56ab12cd34ef56ab12cd34ef56ab12cd34ef56ab12cd34ef56ab12"
METRIC_KEYS = ("ade_m", "fde_m", "l2_1s_m", "l2_2s_m", "l2_3s_m", "l2_avg_1s_m", "l2_avg_2s_m", "l2_avg_3s_m",
               "ade_all_steps_m", "min_ade_m", "min_fde_m")
TRAIN_CONFIG = {"epochs": 12, "learning_rate": 1e-4, "batch_size": 32, "weight_decay": 1e-4, "seed": 0}


def eval_doc(planner: str, kind: str, seed: int | None, ade_m: float, collision_max_1s: float,
             dataset_hash: str = HASH, num_modes: int = 6) -> dict[str, Any]:
    """An eval.json whose every metric is ade_m plus a fixed per-key offset, std 0.1 · (1 + offset)."""
    metrics: dict[str, Any] = {
        key: {"mean": ade_m + 0.01 * i, "std": 0.1 * (1 + i)} for i, key in enumerate(METRIC_KEYS)}
    metrics.update(num_samples=50, step_s=0.5, num_modes=num_modes, collision={
        "num_samples": 50, "max_1s": collision_max_1s, "max_2s": 2 * collision_max_1s, "max_3s": 0.0,
        "avg_1s": collision_max_1s, "avg_2s": 0.0, "avg_3s": 0.0, "counted_1s": 50, "counted_2s": 50,
        "counted_3s": 50})
    trained = kind != "baseline"
    return {
        "format": "tiwm-eval-1", "planner": planner, "kind": kind, "table_label": f"Label of {planner}",
        "run_dir": None, "checkpoint_epoch": 12 if trained else None, "seed": seed,
        "profile": "cpu" if kind == "tiwm" else None, "num_parameters": 1_200_000 if kind == "tiwm" else 0,
        "dataset": {"path": "data/synth", "content_hash": dataset_hash}, "split": "val", "num_samples": 50,
        "trained_on": dataset_hash if trained else None,
        "config": ({"model_config": {}, "train_config": {**TRAIN_CONFIG, "seed": seed}} if kind == "tiwm"
                   else {"epochs": 8, "learning_rate": 1e-3, "batch_size": 32, "weight_decay": 1e-4}
                   if kind == "mlp-baseline" else {"baseline": planner, "step_s": 0.5}),
        "protocol": {"step_s": 0.5, "future_steps": 6, "horizons_s": [1.0, 2.0, 3.0]},
        "metrics": metrics,
    }


def history(num_epochs: int, ade_at_1_m: float, intent: bool = False) -> list[dict[str, Any]]:
    """val ADE falls as ade_at_1_m / sqrt(epoch); FDE is twice ADE."""
    lines = []
    for epoch in range(1, num_epochs + 1):
        ade = ade_at_1_m / math.sqrt(epoch)
        lines.append({"epoch": epoch, "train_loss": 3.0 / epoch, "train_traj_loss": 2.0 / epoch,
                      "train_intent_loss": 0.01 / epoch if intent else None, "val_ade_m": ade, "val_fde_m": 2 * ade,
                      "val": {"ade_m": {"mean": ade, "std": 0.5}, "fde_m": {"mean": 2 * ade, "std": 0.9}}})
    return lines


def write_run(directory: Path, document: dict[str, Any] | None, lines: list[dict[str, Any]] | None = None) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    if document is not None:
        (directory / "eval.json").write_text(json.dumps(document), encoding="utf-8")
    if lines is not None:
        (directory / "metrics.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")
    return directory


# The tree: constant velocity, the MLP (8 epochs), future-no-intent (6 epochs), future-intent with
# seeds 0, 1 (12 epochs) and 2 (10 epochs). Alphabetical order differs from Table I order on purpose.
FI_ADE_M = (0.5, 0.6, 0.8)
FI_COLLISION = (0.01, 0.02, 0.03)


def build_tree(root: Path) -> Path:
    write_run(root / "baselines" / "constant-velocity", eval_doc("constant-velocity", "baseline", None, 1.5, 0.05))
    write_run(root / "baselines" / "mlp-ego-history", eval_doc("mlp-ego-history", "mlp-baseline", 0, 1.1, 0.04),
              history(8, 2.0))
    write_run(root / "future-no-intent", eval_doc("future-no-intent", "tiwm", 0, 0.7, 0.02), history(6, 1.6))
    for seed, (ade, coll) in enumerate(zip(FI_ADE_M, FI_COLLISION, strict=True)):
        write_run(root / "future-intent" / f"seed-{seed}", eval_doc("future-intent", "tiwm", seed, ade, coll),
                  history(12 if seed < 2 else 10, 1.0 + 0.1 * seed, intent=True))
    return root


@pytest.fixture(scope="module")
def tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_tree(tmp_path_factory.mktemp("abl"))


@pytest.fixture(scope="module")
def reports(tree: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The report written twice (default out dir, then another) for the determinism check."""
    first = write_report(tree)
    second = write_report(tree, out_dir=tmp_path_factory.mktemp("again"))
    return first, second


def test_collect_reads_every_run_in_table_order(tree: Path) -> None:
    records = collect(tree)
    assert [(r.planner, r.seed) for r in records] == [
        ("constant-velocity", None), ("mlp-ego-history", 0), ("future-no-intent", 0),
        ("future-intent", 0), ("future-intent", 1), ("future-intent", 2)]
    assert [len(r.history) for r in records] == [0, 8, 6, 12, 12, 10]
    assert records[0].path == tree / "baselines" / "constant-velocity" / "eval.json"
    assert records[2].dataset_hash == HASH and records[2].profile == "cpu"
    assert records[2].train_config["epochs"] == 12 and records[1].train_config["learning_rate"] == 1e-3


def test_table1_rows_follow_baselines_then_variant_order(tree: Path) -> None:
    # stationary and an unknown baseline slot in after constant velocity, an unknown variant last.
    extra = build_tree(tree.parent / "extra")
    write_run(extra / "stationary", eval_doc("stationary", "baseline", None, 2.0, 0.0))
    write_run(extra / "aaa-baseline", eval_doc("aaa-baseline", "baseline", None, 2.0, 0.0))
    write_run(extra / "current-no-intent", eval_doc("current-no-intent", "tiwm", 0, 0.9, 0.0))
    write_run(extra / "zz-variant", eval_doc("aaa-variant", "tiwm", 0, 0.9, 0.0))
    rows = table1(collect(extra)).to_dict()["rows"]
    assert [row["planner"] for row in rows] == [
        "constant-velocity", "stationary", "mlp-ego-history", "aaa-baseline",
        "current-no-intent", "future-no-intent", "future-intent", "aaa-variant"]


def test_table1_aggregates_seeds_by_hand(tree: Path) -> None:
    rows = {row["planner"]: row for row in table1(collect(tree)).to_dict()["rows"]}
    fi = rows["future-intent"]
    mean = sum(FI_ADE_M) / 3
    sample_std = math.sqrt(sum((a - mean) ** 2 for a in FI_ADE_M) / (3 - 1))  # ddof = 1 across seeds
    assert fi["seeds"] == [0, 1, 2] and fi["num_runs"] == 3 and fi["std_over"] == "seeds"
    assert fi["metrics"]["ade_m"]["mean"] == pytest.approx(mean, abs=1e-12)
    assert fi["metrics"]["ade_m"]["std"] == pytest.approx(sample_std, abs=1e-12)
    assert fi["metrics"]["min_fde_m"]["mean"] == pytest.approx(mean + 0.10, abs=1e-12)
    assert fi["collision"]["max_1s"] == pytest.approx({"mean": 0.02, "std": 0.01}, abs=1e-12)
    assert fi["num_parameters"] == 1_200_000 and fi["num_modes"] == 6 and fi["num_samples"] == 50
    # One run: the sample mean ± sample std of its eval.json, as they are; no ± on a collision rate.
    fni = rows["future-no-intent"]
    assert fni["std_over"] == "samples" and fni["metrics"]["fde_m"] == {"mean": 0.71, "std": 0.2}
    assert fni["collision"]["max_2s"] == {"mean": 0.04, "std": None}
    assert rows["constant-velocity"]["seeds"] == [] and rows["constant-velocity"]["num_runs"] == 1


def test_summary_lines_give_ade_fde_and_the_ratio_to_constant_velocity(tree: Path) -> None:
    lines = summary_lines(table1(collect(tree)).rows)
    assert lines[0].split()[:3] == ["planner", "seeds", "ADE"]
    rows = {line.split()[0]: line for line in lines[1:]}
    assert list(rows) == ["constant-velocity", "mlp-ego-history", "future-no-intent", "future-intent"]
    # one run: mean only; (0.7 / 1.5 - 1) = -53.3 %
    assert rows["future-no-intent"].split()[1:] == ["1", "0.700", "0.710", "-53.3", "%"]
    assert rows["constant-velocity"].split()[1:] == ["—", "1.500", "1.510", "+0.0", "%"]
    # three seeds: mean ± std across seeds
    mean = sum(FI_ADE_M) / 3
    std = math.sqrt(sum((a - mean) ** 2 for a in FI_ADE_M) / 2)
    assert f"{mean:.3f} ± {std:.3f}" in rows["future-intent"]
    assert f"{100 * (mean / 1.5 - 1):+.1f} %" in rows["future-intent"]


@pytest.mark.parametrize(("last_epoch", "expected"), [
    (0, []), (1, [1]), (7, list(range(1, 8))), (10, list(range(1, 11))), (12, [1, 2, 3, 5, 10, 12]),
    (100, [1, 2, 3, 10, 30, 50, 100]), (3000, [1, 3, 10, 30, 100, 300, 1000, 3000]),
], ids=["none", "one", "seven", "ten-all", "twelve", "hundred", "paper-long-run"])
def test_default_table2_epochs(last_epoch: int, expected: list[int]) -> None:
    assert default_table2_epochs(last_epoch) == expected


@pytest.mark.parametrize("last_epoch", [11, 57, 999, 3000, 123_456])
def test_default_table2_epochs_beyond_ten_has_at_most_8_increasing_columns(last_epoch: int) -> None:
    epochs = default_table2_epochs(last_epoch)
    assert 3 <= len(epochs) <= 8 and epochs[0] == 1 and epochs[-1] == last_epoch
    assert epochs == sorted(set(epochs))


def test_table2_default_epochs_and_unreached(tree: Path) -> None:
    doc = table2(collect(tree)).to_dict()
    assert doc["epochs"] == [1, 2, 3, 5, 10, 12]  # longest history: 12 epochs
    rows = {row["planner"]: row for row in doc["rows"]}
    assert list(rows) == ["mlp-ego-history", "future-no-intent", "future-intent"]  # no history, no row
    fni = {cell["epoch"]: cell for cell in rows["future-no-intent"]["cells"]}
    assert fni[5]["val_ade_m"] == {"mean": pytest.approx(1.6 / math.sqrt(5)), "std": 0.5}
    assert fni[10]["val_ade_m"] is None and fni[12]["val_fde_m"] is None  # stopped at epoch 6
    fi = {cell["epoch"]: cell for cell in rows["future-intent"]["cells"]}
    per_seed = [(1.0 + 0.1 * s) / math.sqrt(10) for s in range(3)]
    assert fi[10]["val_ade_m"]["mean"] == pytest.approx(sum(per_seed) / 3)
    assert fi[10]["val_ade_m"]["std"] == pytest.approx(float(np.std(per_seed, ddof=1)))
    assert fi[12]["val_ade_m"] is None  # seed 2 stopped at 10
    assert rows["future-intent"]["best_val_ade_m"]["epoch"] == 10
    chosen = table2(collect(tree), epochs=[3, 1, 500]).to_dict()
    assert chosen["epochs"] == [1, 3, 500]
    assert [c["val_ade_m"] is None for c in chosen["rows"][0]["cells"]] == [False, False, True]


def test_table2_columns_follow_the_tiwm_runs_not_the_longer_mlp(tmp_path: Path) -> None:
    write_run(tmp_path / "baselines" / "mlp-ego-history", eval_doc("mlp-ego-history", "mlp-baseline", 0, 1.1, 0.0),
              history(30, 2.0))
    write_run(tmp_path / "future-no-intent", eval_doc("future-no-intent", "tiwm", 0, 0.7, 0.0), history(5, 1.6))
    assert table2(collect(tmp_path)).to_dict()["epochs"] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("bad", [0, -3, 2.5, True], ids=["zero", "negative", "float", "bool"])
def test_table2_rejects_bad_epochs(tree: Path, bad: Any) -> None:
    with pytest.raises(ConfigError, match="table2 epochs"):
        table2(collect(tree), epochs=[1, bad])


def test_report_writes_every_file_with_stamp(reports: tuple[Path, Path], tree: Path) -> None:
    out, _ = reports
    assert out == tree / "report"
    assert sorted(p.name for p in out.iterdir()) == sorted(REPORT_FILES)
    for name in ("table1.md", "table2.md", "report.md"):
        text = (out / name).read_text(encoding="utf-8")
        assert HASH in text and "- Profile: cpu" in text
        assert "epochs 12, lr 0.0001, batch 32, weight decay 0.0001 (future-no-intent, future-intent)" in text
        assert "future-intent 0, 1, 2" in text
    t1 = (out / "table1.md").read_text(encoding="utf-8")
    assert "0.633 ± 0.153" in t1  # hand value above, 3 decimals
    assert "2.00 ± 1.00" in t1  # collision 2 % ± 1 % across seeds
    assert "top-1 by weight" in t1 and "best-of-K" in t1 and "ddof = 1" in t1
    t2 = (out / "table2.md").read_text(encoding="utf-8")
    assert "| epoch 12 |" in t2 and "—" in t2
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "](fig2.png)" in report and "](fig3.png)" in report and "## Table II" in report
    for name in ("table1.json", "table2.json"):
        doc = json.loads((out / name).read_text(encoding="utf-8"))
        assert doc["stamp"]["dataset_hashes"] == [HASH] and doc["stamp"]["mixed_datasets"] is False
        assert doc["stamp"]["planners"]["future-intent"]["seeds"] == [0, 1, 2]
    full = json.loads((out / "table1.json").read_text(encoding="utf-8"))
    assert full["rows"][-1]["metrics"]["ade_m"]["mean"] == pytest.approx(sum(FI_ADE_M) / 3, abs=1e-15)


def test_csv_reads_back_with_polars_and_duckdb(reports: tuple[Path, Path]) -> None:
    out, _ = reports
    t1 = pl.read_csv(out / "table1.csv")
    assert t1.columns[:3] == ["dataset_hash", "profile", "planner"]
    assert t1["dataset_hash"].to_list() == [HASH] * 4
    assert t1["planner"].to_list() == ["constant-velocity", "mlp-ego-history", "future-no-intent", "future-intent"]
    assert t1["ade_m_mean"].dtype == pl.Float64 and t1["ade_m_mean"][3] == 0.633
    assert t1["collision_max_1s_pct_mean"][3] == 2.0 and t1["collision_max_1s_pct_std"][0] is None
    t2 = pl.read_csv(out / "table2.csv")
    assert t2.height == 3 * 6 and t2["val_ade_m_mean"].null_count() == 5  # mlp, fni at 10, 12; fi at 12
    for name, rows in (("table1.csv", 4), ("table2.csv", 18)):
        relation = duckdb.sql(f"SELECT * FROM read_csv('{out / name}', header = true)")
        assert relation.columns[:2] == ["dataset_hash", "profile"] and len(relation.fetchall()) == rows
    mean = duckdb.sql(f"SELECT ade_m_mean FROM read_csv('{out / 'table1.csv'}') WHERE planner = 'future-intent'")
    assert mean.fetchall() == [(0.633,)]


@pytest.mark.parametrize("name", ["fig2.png", "fig3.png"])
def test_figures_are_pngs_with_data_in_the_plot_area(reports: tuple[Path, Path], name: str) -> None:
    image = Image.open(reports[0] / name)
    assert image.format == "PNG" and image.size == (1200, 480)
    rgb = np.asarray(image.convert("RGB")).astype(int)
    height, width, _ = rgb.shape
    for x0, x1 in ((0.07, 0.49), (0.57, 0.98)):  # both panels
        panel = rgb[int(0.14 * height):int(0.78 * height), int(x0 * width):int(x1 * width)]
        coloured = (panel.max(axis=2) - panel.min(axis=2)) > 60  # the curves; axes and text are grey
        assert coloured.sum() > 200, f"{name}: no curve in panel {x0}"


def test_report_is_byte_identical_when_written_twice(reports: tuple[Path, Path]) -> None:
    first, second = reports
    for name in REPORT_FILES:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name


def test_empty_root_says_what_to_run(tmp_path: Path) -> None:
    with pytest.raises(OutputDirError, match="tiwm-bench eval.*tiwm-bench run all-ablations"):
        collect(tmp_path)
    with pytest.raises(OutputDirError, match="not a directory"):
        write_report(tmp_path / "missing")


def test_corrupt_inputs_are_named(tmp_path: Path) -> None:
    root = build_tree(tmp_path / "abl")
    bad = root / "future-no-intent" / "eval.json"
    bad.write_text('{"format": "tiwm-eval-1", "planner": ', encoding="utf-8")
    with pytest.raises(OutputDirError, match=f"{bad}: unreadable"):
        write_report(root)
    assert not (root / "report").exists()  # nothing half-written
    bad.write_text(json.dumps({"format": "other"}), encoding="utf-8")
    with pytest.raises(OutputDirError, match="not a tiwm-eval-1 eval file"):
        collect(root)
    write_run(root / "future-no-intent", eval_doc("future-no-intent", "tiwm", 0, 0.7, 0.0))
    history_file = root / "future-no-intent" / "metrics.jsonl"
    history_file.write_text('{"epoch": 1}\n{"epoch": 2, \n', encoding="utf-8")
    with pytest.raises(OutputDirError, match=f"{history_file}: unreadable"):
        collect(root)


def test_same_planner_and_seed_twice_is_refused(tmp_path: Path) -> None:
    root = build_tree(tmp_path / "abl")
    write_run(root / "copy", eval_doc("future-no-intent", "tiwm", 0, 0.7, 0.0))
    with pytest.raises(OutputDirError, match="both score planner 'future-no-intent' seed 0"):
        collect(root)


def test_mixed_datasets_are_listed_and_flagged(tmp_path: Path) -> None:
    root = build_tree(tmp_path / "abl")
    write_run(root / "baselines" / "stationary", eval_doc("stationary", "baseline", None, 2.0, 0.0, OTHER_HASH))
    out = write_report(root, out_dir=tmp_path / "out")
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "Scored on 2 different datasets" in text and f"`{OTHER_HASH}`: stationary" in text
    stamp = json.loads((out / "table1.json").read_text(encoding="utf-8"))["stamp"]
    assert stamp["mixed_datasets"] is True and stamp["dataset_hashes"] == sorted([HASH, OTHER_HASH])
    assert set(pl.read_csv(out / "table1.csv")["dataset_hash"]) == {HASH, OTHER_HASH}


def test_long_run_from_run_json_and_fig3_choice(tmp_path: Path, tree: Path) -> None:
    # Default Fig. 3: the TIWM variant with the lowest final val ADE (future-intent: 1.1/sqrt(10) ...).
    assert select_long_run(collect(tree))[0].planner == "future-intent"
    with pytest.raises(ConfigError, match="no run with a training history"):
        select_long_run(collect(tree), planner="constant-velocity")
    run = tmp_path / "long"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({
        "format": "tiwm-run-1", "variant": {"name": "future-no-intent", "table_label": "Future token without intent"},
        "profile": "paper", "seed": 7, "train_config": {**TRAIN_CONFIG, "epochs": 80},
        "dataset": {"path": "d", "content_hash": HASH}}), encoding="utf-8")
    write_run(run, None, history(80, 1.0))
    record = collect_run(run)
    assert (record.planner, record.seed, record.profile, record.last_epoch) == ("future-no-intent", 7, "paper", 80)
    assert record.document is None and record.train_config["epochs"] == 80
    out = write_report(tree, out_dir=tmp_path / "out", long_run=run, table2_epochs=[1, 12])
    assert "Long run: Future token without intent (`future-no-intent`), from" in (out / "report.md").read_text()
    assert Image.open(out / "fig3.png").size == (1200, 480)
    assert figure3([record], tmp_path / "f3.png").is_file()
    with pytest.raises(OutputDirError, match="not a run directory"):
        write_report(tree, out_dir=tmp_path / "out", long_run=tmp_path / "nowhere")


def test_baselines_only_still_gives_every_file(tmp_path: Path) -> None:
    """A root of reference planners only: Table II and the figures say there is no history."""
    write_run(tmp_path / "cv", eval_doc("constant-velocity", "baseline", None, 1.5, 0.05, num_modes=1))
    out = write_report(tmp_path)
    assert sorted(p.name for p in out.iterdir()) == sorted(REPORT_FILES)
    assert "No training history" in (out / "table2.md").read_text(encoding="utf-8")
    assert json.loads((out / "table2.json").read_text(encoding="utf-8"))["rows"] == []
    assert pl.read_csv(out / "table2.csv").height == 0
    assert Image.open(out / "fig3.png").size == (1200, 480)


def test_a_seed_without_history_is_shown_not_dropped(tmp_path: Path) -> None:
    root = build_tree(tmp_path / "abl")
    (root / "future-no-intent" / "metrics.jsonl").unlink()
    write_run(root / "fni-seed-1", eval_doc("future-no-intent", "tiwm", 1, 0.8, 0.0), history(6, 1.0))
    rows = {row["planner"]: row for row in table2(collect(root)).to_dict()["rows"]}
    assert rows["future-no-intent"]["seeds"] == [0, 1]
    assert all(cell["val_ade_m"] is None for cell in rows["future-no-intent"]["cells"])
    with pytest.raises(OutputDirError, match="no metrics.jsonl; Fig. 3"):
        write_report(root, out_dir=tmp_path / "out", long_run=root / "future-no-intent")


# --- top-1 vs best-of-K, stopped / moving, significance and claims ------------------------------
# Per-sample trees: 12 scenarios of 8 samples. Every planner's ADE is a shared per-sample difficulty
# plus a planner offset, so the paired differences are known in closed form.

NUM_SCENARIOS, PER_SCENARIO = 12, 8
NUM = NUM_SCENARIOS * PER_SCENARIO
_RNG = np.random.default_rng(0)
DIFFICULTY_M = (np.repeat(_RNG.gamma(2.0, 0.5, NUM_SCENARIOS), PER_SCENARIO) + _RNG.uniform(0.0, 0.2, NUM))
#: +0.1 m in even scenarios, -0.1 m in odd ones: a mean difference of 0 that no interval excludes.
ALTERNATING_M = np.repeat(np.where(np.arange(NUM_SCENARIOS) % 2 == 0, 0.1, -0.1), PER_SCENARIO)


def synthetic_scores(ade_m: np.ndarray, num_modes: int = 6, num_samples: int = NUM) -> SampleScores:
    """Scores whose top-1 error is ade_m at every waypoint (so MAX ADE = all-step ADE = ade_m), minADE_K
    0.8 · ade_m, best-of-K mode 1 in every second sample (mode accuracy 1/2 for K > 1) and a stopped
    ego (speed 0) in every fourth sample (24 stopped, 72 moving)."""
    index = np.arange(num_samples)
    ade = np.asarray(ade_m, dtype=np.float64)[:num_samples]
    return SampleScores(
        scenario_ids=[f"s-{i // PER_SCENARIO:03d}" for i in index],
        anchor_frames=30 + 10 * (index % PER_SCENARIO), top1_l2_m=np.repeat(ade[:, None], 6, axis=1),
        min_ade_m=0.8 * ade, min_fde_m=0.8 * ade, collides=np.zeros((num_samples, 6), dtype=bool),
        gt_collides=np.zeros((num_samples, 6), dtype=bool), num_modes=num_modes, step_s=0.5,
        top1_mode=np.zeros(num_samples, dtype=np.int64),
        best_mode=(index % 2 if num_modes > 1 else np.zeros(num_samples)).astype(np.int64),
        speed_mps=np.where(index % 4 == 0, 0.0, 8.0))


def write_scored_run(directory: Path, planner: str, kind: str, seed: int | None, scores: SampleScores) -> Path:
    """An eval.json as `tiwm-bench eval` writes it: metrics from the scores, the samples file beside it."""
    directory.mkdir(parents=True, exist_ok=True)
    document = eval_doc(planner, kind, seed, 0.0, 0.0, num_modes=scores.num_modes)
    document.update(metrics=scores.summary(), num_samples=len(scores.scenario_ids),
                    samples=write_samples(directory / "eval-samples.parquet", scores))
    return write_run(directory, document)


#: The default design: (planner, kind, seed, offset in m, added to DIFFICULTY_M).
DESIGN: tuple[tuple[str, str, int | None, Any], ...] = (
    ("constant-velocity", "baseline", None, 1.0),
    ("current-no-intent", "tiwm", 0, 0.5),
    ("current-intent", "tiwm", 0, 0.5 + ALTERNATING_M),  # no real change: not significant
    ("future-no-intent", "tiwm", 0, 0.2),
    ("future-intent", "tiwm", 0, 0.3),  # seeds average to +0.4: 0.2 above future-no-intent
    ("future-intent", "tiwm", 1, 0.5),
    ("future-no-intent-ego-status", "tiwm", 0, 0.1),  # a variant not from the paper: handled like any other
)


def build_scored_tree(root: Path, design: tuple[tuple[str, str, int | None, Any], ...] = DESIGN) -> Path:
    for planner, kind, seed, offset in design:
        where = root / planner / ("" if seed is None else f"seed-{seed}")
        write_scored_run(where, planner, kind, seed, synthetic_scores(DIFFICULTY_M + offset,
                                                                      num_modes=1 if kind == "baseline" else 6))
    return root


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_scored_tree(tmp_path_factory.mktemp("scored"))


def _pairs(doc: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(row["planner"], row["reference"]): row for row in doc["significance"]["rows"]}


def test_mode_and_speed_tables(scored: Path) -> None:
    records = collect(scored)
    modes = {row["planner"]: row for row in mode_table(records).to_dict()["rows"]}
    fi = modes["future-intent"]
    mean_ade = float(np.mean(DIFFICULTY_M)) + 0.4  # seeds +0.3 and +0.5
    assert fi["seeds"] == [0, 1] and fi["num_modes"] == 6
    assert fi["top1_ade_all_steps_m"]["mean"] == pytest.approx(mean_ade)
    assert fi["min_ade_m"]["mean"] == pytest.approx(0.8 * mean_ade)
    assert fi["top1_minus_min_ade_m"] == pytest.approx(0.2 * mean_ade)
    assert fi["mode_accuracy"] == {"mean": 0.5, "std": 0.0}
    assert modes["future-no-intent"]["mode_accuracy"] == {"mean": 0.5, "std": None}
    assert modes["constant-velocity"]["mode_accuracy"] is None and modes["constant-velocity"]["num_modes"] == 1
    # The old fixtures' eval.json has no mode_accuracy: shown as missing, not as 0.
    old = mode_table(collect(build_tree(scored.parent / "old"))).to_dict()
    assert all(row["mode_accuracy"] is None for row in old["rows"])

    doc = speed_table(records).to_dict()
    assert doc["stopped_below_mps"] == 0.5
    for row in doc["rows"]:
        assert row["stopped"]["num_samples"] == 24 and row["moving"]["num_samples"] == 72
    cnd = {row["planner"]: row for row in doc["rows"]}["current-no-intent"]
    stopped = np.arange(NUM) % 4 == 0
    assert cnd["stopped"]["ade_m"]["mean"] == pytest.approx(float(np.mean(DIFFICULTY_M[stopped])) + 0.5)
    assert cnd["moving"]["fde_m"]["mean"] == pytest.approx(float(np.mean(DIFFICULTY_M[~stopped])) + 0.5)


def test_speed_band_table(scored: Path, tmp_path: Path) -> None:
    doc = speed_band_table(collect(scored)).to_dict()
    assert doc["edges_mps"] == [0.5, 6.0, 12.0]
    rows = {row["planner"]: row for row in doc["rows"]}
    stopped = np.arange(NUM) % 4 == 0  # speed 0; the others 8 m/s
    fi = rows["future-intent"]["bands"]  # seeds +0.3 and +0.5, averaged per sample
    assert [(b["low_mps"], b["high_mps"], b["num_samples"]) for b in fi] == [
        (0.0, 0.5, 24), (0.5, 6.0, 0), (6.0, 12.0, 72), (12.0, None, 0)]
    assert fi[0]["ade_m"] == pytest.approx(float(np.mean(DIFFICULTY_M[stopped])) + 0.4)
    assert fi[2]["ade_m"] == pytest.approx(float(np.mean(DIFFICULTY_M[~stopped])) + 0.4)
    assert fi[1]["ade_m"] is None and fi[3]["ade_m"] is None
    old = speed_band_table(collect(build_tree(tmp_path / "old"))).to_dict()  # eval.json without per-sample files
    assert all(row["bands"] is None and "per-sample file" in row["reason"] for row in old["rows"])


def test_significance_rows_and_claims(scored: Path) -> None:
    doc = significance_tables(collect(scored)).to_dict()
    pairs = _pairs(doc)
    variants = ["current-no-intent", "current-intent", "future-no-intent", "future-intent",
                "future-no-intent-ego-status"]
    assert list(pairs) == [(v, r) for v in variants for r in ("future-no-intent", "constant-velocity")
                           if v != r]
    expected_m = {("current-no-intent", "constant-velocity"): -0.5, ("future-no-intent", "constant-velocity"): -0.8,
                  ("current-no-intent", "future-no-intent"): 0.3, ("future-intent", "future-no-intent"): 0.2,
                  ("future-no-intent-ego-status", "future-no-intent"): -0.1}
    for key, value in expected_m.items():
        row = pairs[key]
        assert row["status"] == "tested" and row["reason"] is None
        assert row["mean_difference_m"] == pytest.approx(value, abs=1e-12)
        assert row["ci_low_m"] == pytest.approx(value, abs=1e-12)
        assert row["ci_high_m"] == pytest.approx(value, abs=1e-12)
        assert row["verdict"] == ("lower" if value < 0 else "higher")
        assert (row["num_samples"], row["num_scenarios"], row["num_resamples"], row["seed"]) == (NUM, 12, 2000, 0)
    noisy = pairs[("current-intent", "future-no-intent")]
    assert noisy["ci_low_m"] < noisy["mean_difference_m"] < noisy["ci_high_m"] and noisy["verdict"] == "higher"
    assert pairs[("future-intent", "constant-velocity")]["seeds"] == [0, 1]
    assert pairs[("future-intent", "constant-velocity")]["reference_seeds"] == []

    claims = {claim["id"]: claim for claim in doc["claims"]["rows"]}
    assert [claims[i]["answer"] for i in (1, 2, 3)] == ["yes", "yes", "mixed"]
    assert claims[2]["parts"][0]["mean_difference_m"] == pytest.approx(-0.3, abs=1e-12)
    intent = {(p["planner"], p["reference"]): p for p in claims[3]["parts"]}
    assert intent[("future-intent", "future-no-intent")]["answer"] == "yes"
    current = intent[("current-intent", "current-no-intent")]
    assert current["answer"] == "not significant" and current["expected"] == "higher"
    assert current["ci_low_m"] < 0.0 < current["ci_high_m"]
    assert current["mean_difference_m"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(("future_intent", "current_intent", "answer"), [
    (0.2, 0.2, "yes"), (-0.2, -0.2, "no"), (0.0, 0.0, "not significant"), (0.2, -0.2, "mixed")],
    ids=["both-higher", "both-lower", "both-zero", "opposite"])
def test_claim_3_needs_both_pairs(tmp_path: Path, future_intent: float, current_intent: float, answer: str) -> None:
    design = (("current-no-intent", "tiwm", 0, 0.5), ("current-intent", "tiwm", 0, 0.5 + current_intent),
              ("future-no-intent", "tiwm", 0, 0.2), ("future-intent", "tiwm", 0, 0.2 + future_intent))
    claims = significance_tables(collect(build_scored_tree(tmp_path, design))).to_dict()["claims"]["rows"]
    assert claims[2]["answer"] == answer
    assert claims[0]["answer"] == "not run"  # no constant velocity here
    assert claims[0]["parts"][0]["reason"] == "constant-velocity not run"
    assert claims[1]["answer"] == "yes"


def test_claims_no_when_the_opposite_is_significant(tmp_path: Path) -> None:
    design = (("constant-velocity", "baseline", None, 0.0), ("current-no-intent", "tiwm", 0, 0.3),
              ("future-no-intent", "tiwm", 0, 0.3 + ALTERNATING_M))
    claims = significance_tables(collect(build_scored_tree(tmp_path, design))).to_dict()["claims"]["rows"]
    assert [c["answer"] for c in claims] == ["no", "not significant", "not run"]
    assert claims[2]["parts"][0]["reason"] == "future-intent not run"
    assert claims[2]["parts"][1]["reason"] == "current-intent not run"


def test_missing_stale_and_mismatched_samples_are_skipped_and_said(tmp_path: Path) -> None:
    root = build_scored_tree(tmp_path / "abl")
    (root / "future-no-intent" / "seed-0" / "eval-samples.parquet").unlink()
    stale = root / "current-no-intent" / "seed-0" / "eval-samples.parquet"
    stale.write_bytes(samples_parquet_bytes(synthetic_scores(DIFFICULTY_M)))  # other bytes than eval.json names
    write_scored_run(root / "current-intent" / "seed-0", "current-intent", "tiwm", 0,
                     synthetic_scores(DIFFICULTY_M, num_samples=NUM - 8))  # one scenario fewer
    doc = significance_tables(collect(root), root=root).to_dict()
    pairs = _pairs(doc)
    missing = pairs[("future-intent", "future-no-intent")]
    assert missing["status"] == "not tested" and missing["verdict"] is None and missing["mean_difference_m"] is None
    assert missing["reason"] == ("future-no-intent/seed-0/eval-samples.parquet: no per-sample file; rerun "
                                 "`tiwm-bench eval` on its run")
    assert "current-no-intent/seed-0/eval-samples.parquet: not the file its eval.json was written with" in (
        pairs[("current-no-intent", "constant-velocity")]["reason"])
    assert pairs[("current-intent", "constant-velocity")]["reason"] == (
        "current-intent and constant-velocity were scored on different samples (88 and 96)")
    assert pairs[("future-intent", "constant-velocity")]["status"] == "tested"  # unaffected pairs still run
    claims = {c["id"]: c for c in doc["claims"]["rows"]}
    assert claims[1]["answer"] == "not tested" and claims[3]["answer"] == "not tested"
    out = write_report(root, out_dir=tmp_path / "out")
    text = (out / "report.md").read_text(encoding="utf-8")
    assert "not tested: future-no-intent/seed-0/eval-samples.parquet: no per-sample file" in text
    assert str(tmp_path) not in text.split("## Significance")[1].split("## Table II")[0]  # paths relative to root


def test_seeds_scored_on_different_samples_are_not_averaged(tmp_path: Path) -> None:
    root = build_scored_tree(tmp_path)
    write_scored_run(root / "future-intent" / "seed-1", "future-intent", "tiwm", 1,
                     synthetic_scores(DIFFICULTY_M, num_samples=NUM - 8))
    row = _pairs(significance_tables(collect(root)).to_dict())[("future-intent", "constant-velocity")]
    assert row["reason"] == "the seeds of future-intent were scored on different samples"


def test_a_different_dataset_is_not_compared(tmp_path: Path) -> None:
    root = build_scored_tree(tmp_path, DESIGN[:2])
    document = json.loads((root / "constant-velocity" / "eval.json").read_text())
    document["dataset"]["content_hash"] = OTHER_HASH
    (root / "constant-velocity" / "eval.json").write_text(json.dumps(document))
    row = _pairs(significance_tables(collect(root)).to_dict())[("current-no-intent", "constant-velocity")]
    assert row["reason"] == "current-no-intent and constant-velocity were scored on different datasets"


def test_report_holds_the_checks_and_is_deterministic(scored: Path, tmp_path: Path) -> None:
    first, second = write_report(scored, out_dir=tmp_path / "a"), write_report(scored, out_dir=tmp_path / "b")
    for name in REPORT_FILES:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    text = (first / "report.md").read_text(encoding="utf-8")
    order = [text.index(h) for h in ("## Table I", "## Top-1 vs best-of-K", "## Stopped and moving samples",
                                     "## Significance", "## Claims of the paper", "## Table II")]
    assert order == sorted(order)
    assert "| Label of future-intent (`future-intent`) | 6 | 0, 1 |" in text and "| 50.0 ± 0.0 |" in text
    assert "| Label of constant-velocity (`constant-velocity`) | — | 24 |" in text
    assert ("| `current-no-intent` | `constant-velocity` | 0 / — | -0.500 | [-0.500, -0.500] | 12 | 96 | lower |"
            in text)
    assert "ADE(current-intent) - ADE(current-no-intent) = 0.000 m, 95 % CI [-0.050, +0.050]" in text
    assert "| `future-no-intent-ego-status` | `future-no-intent` | 0 / 0 | -0.100 |" in text
    assert "- **(1) Current tokens alone are strong: yes.**" in text
    assert "lies below 0, no if it lies above 0, not significant if it contains 0" in text
    assert "- **(2) Future-conditioned decoding helps: yes.**" in text
    assert "- **(3) The intent loss hurts: mixed.**" in text
    assert ("  - ADE(future-intent) - ADE(future-no-intent) = +0.200 m, 95 % CI [+0.200, +0.200] "
            "(12 scenarios, 96 samples): yes") in text
    doc = json.loads((first / "table1.json").read_text(encoding="utf-8"))
    assert {"top1_vs_best_of_k", "speed_split", "significance", "claims", "rows"} <= set(doc)
    assert [c["answer"] for c in doc["claims"]["rows"]] == ["yes", "yes", "mixed"]
    assert doc["significance"]["references"] == ["future-no-intent", "constant-velocity"]
    assert doc["speed_split"]["rows"][0]["moving"]["num_samples"] == 72


def test_summary_ends_with_the_tiwm_variants_below_the_no_information_floor() -> None:
    def row(planner: str, kind: str, ade: float) -> Table1Row:
        return Table1Row(planner=planner, label=planner, kind=kind, seeds=(0,), num_runs=1, std_over="samples",
                         dataset_hashes=(), num_parameters=None, num_samples=None, num_modes=None, sources=(),
                         metrics={"ade_m": {"mean": ade, "std": 0.0}, "fde_m": {"mean": ade, "std": 0.0}},
                         collision={})

    rows = [row("constant-velocity", "baseline", 2.0), row("mean-trajectory", "baseline", 6.5),
            row("future-intent", "tiwm", 2.5), row("current-intent", "tiwm", 7.0)]
    assert summary_lines(rows)[-1] == ("TIWM variants below the no-information floor (mean-trajectory, ADE 6.500 m): "
                                       "1 of 2 (future-intent)")
    rows[3] = row("current-intent", "tiwm", 3.0)
    assert summary_lines(rows)[-1].endswith(": 2 of 2")
    rows.pop(1)  # no floor scored: no line
    assert summary_lines(rows)[-1].startswith("current-intent")

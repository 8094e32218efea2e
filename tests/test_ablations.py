"""`tiwm-bench run all-ablations`, `eval` and `report` end to end on a tiny dataset (smoke profile)."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import pytest
from factories import assert_one_line_error

from tiwm_bench import cli
from tiwm_bench.evaluation.run import EvalOptions, evaluate_run
from tiwm_bench.experiments.ablations import AblationOptions, run_all_ablations
from tiwm_bench.model.variants import VARIANT_NAMES
from tiwm_bench.training.train import TrainOptions, train_variant

BASELINE_DIRS = ("mean-trajectory", "stationary", "constant-velocity", "constant-acceleration", "linear-fit",
                 "mlp-ego-history")
REPORT_FILES = ("report.md", "table1.md", "table1.csv", "table1.json", "table2.md", "table2.csv", "table2.json",
                "fig2.png", "fig3.png")


def _run_main(*argv: str) -> tuple[int, str, str]:
    """Run the CLI in-process, capturing stdout and stderr (usable in module-scoped fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(list(argv))
        except SystemExit as exc:  # argparse's own errors
            code = int(exc.code)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def ablation(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The smoke all-ablations from the command line, one epoch, seed 0."""
    out = tmp_path_factory.mktemp("abl") / "abl"
    code, stdout, err = _run_main("run", "all-ablations", "--data", str(small_synth), "--profile", "smoke",
                                  "--out", str(out), "--epochs", "1", "--no-progress")
    assert code == 0, err
    return out, stdout


def test_all_ablations_writes_every_run_and_the_report(ablation: tuple[Path, str]) -> None:
    out, stdout = ablation
    for name in VARIANT_NAMES:
        document = json.loads((out / name / "eval.json").read_text())
        assert document["planner"] == name and document["kind"] == "tiwm" and document["seed"] == 0
        assert document["checkpoint_epoch"] == 1 and document["profile"] == "smoke"
        assert (out / name / "metrics.jsonl").is_file()
    for name in BASELINE_DIRS:
        assert json.loads((out / "baselines" / name / "eval.json").read_text())["planner"] == name
    for name in REPORT_FILES:
        assert (out / "report" / name).stat().st_size > 0, name
    rows = json.loads((out / "report" / "table1.json").read_text())["rows"]
    assert {row["planner"] for row in rows} == set(VARIANT_NAMES) | set(BASELINE_DIRS)
    # the short terminal table: one line per planner, ADE and FDE, relative to constant velocity
    table = {line.split()[0]: line for line in stdout.splitlines() if line.split() and line.split()[0] in
             {row["planner"] for row in rows}}
    assert set(table) == {row["planner"] for row in rows}
    assert "vs constant-velocity" in stdout and "+0.0 %" in table["constant-velocity"]
    assert "TIWM history frames: own (each around its own ego pose)" in stdout
    assert "report.md" in stdout


def test_eval_cli_matches_the_run_and_writes_per_epoch_files(ablation: tuple[Path, str], small_synth: Path) -> None:
    out, _ = ablation
    run_dir = out / "future-no-intent"
    before = json.loads((run_dir / "eval.json").read_text())
    code, stdout, err = _run_main("eval", str(run_dir), "--data", str(small_synth))
    assert code == 0, err
    assert json.loads((run_dir / "eval.json").read_text()) == before  # scoring is deterministic
    assert "top-1 by weight of 6 modes" in stdout and "collision@3s  MAX" in stdout
    # The last epoch's validation in metrics.jsonl scored the same samples with the same weights. It
    # compares with the loader's float32 targets, eval with the scenarios' float64 poses: rounding a
    # 10-30 m target to float32 moves it by up to 1e-6 m, so the two means agree to about 1e-8
    # (measured 7e-9 on the 2.0.0 city, 6e-10 on 1.0.0's); other weights or samples differ by far more.
    last = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()][-1]
    assert before["metrics"]["ade_m"]["mean"] == pytest.approx(last["val_ade_m"], rel=1e-7)

    code, _, err = _run_main("eval", str(run_dir), "--data", str(small_synth), "--checkpoint", "1")
    assert code == 0, err
    assert (run_dir / "eval-epoch-001.json").is_file()
    code, _, err = _run_main("eval", str(run_dir), "--data", str(small_synth), "--checkpoint", "7")
    assert_one_line_error(code, err, "tiwm-bench", "epoch-007.pt: cannot read tiwm training checkpoint (No such file")


def test_eval_without_raster_cache_rasterizes_on_the_fly(ablation: tuple[Path, str], small_synth: Path,
                                                         tmp_path: Path) -> None:
    out, _ = ablation
    bare = tmp_path / "bare"
    shutil.copytree(small_synth, bare, ignore=shutil.ignore_patterns("rasters"))
    document = evaluate_run(out / "current-intent", bare, EvalOptions(write=False))
    cached = json.loads((out / "current-intent" / "eval.json").read_text())
    assert document["raster_source"] == "onthefly" and cached["raster_source"] == "cache"
    assert document["metrics"] == cached["metrics"]
    code, _, err = _run_main("eval", str(out / "current-intent"), "--data", str(bare))
    assert code == 0 and "has no tiwm6 raster cache; rasterizing on the fly" in err


def test_report_cli(ablation: tuple[Path, str], tmp_path: Path) -> None:
    out, _ = ablation
    code, stdout, err = _run_main("report", str(out), "--out", str(tmp_path / "rep"))
    assert code == 0, err
    for name in REPORT_FILES:
        assert (tmp_path / "rep" / name).is_file(), name
    assert (tmp_path / "rep" / "table1.md").read_text() == (out / "report" / "table1.md").read_text()
    code, _, err = _run_main("report", str(tmp_path / "nothing"))
    assert code == 2 and err.count("\n") == 1


def test_seeds_layout_and_aggregation(small_synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "seeds"
    result = run_all_ablations(small_synth, "smoke", out, AblationOptions(
        seeds=2, epochs=1, variants=("future-intent",), progress=False, log=lambda message: None))
    assert (out / "future-intent" / "seed-0" / "eval.json").is_file()
    assert (out / "future-intent" / "seed-1" / "eval.json").is_file()
    assert (out / "baselines" / "mlp-ego-history" / "seed-1" / "eval.json").is_file()
    rows = {row["planner"]: row for row in json.loads((result.report_dir / "table1.json").read_text())["rows"]}
    assert rows["future-intent"]["seeds"] == [0, 1] and rows["constant-velocity"]["seeds"] == []


def test_refusals(small_synth: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "r"
    train_variant(small_synth, "current-intent", "smoke", run_dir, TrainOptions(epochs=1, progress=False))
    # Another config in the same directory: refused, nothing changed.
    code, _, err = _run_main("run", "current-intent", "--data", str(small_synth), "--profile", "smoke",
                             "--out", str(run_dir), "--epochs", "2", "--no-progress")
    assert_one_line_error(code, err, "tiwm-bench", "holds a run of another config or dataset (differs in epochs")
    code, _, err = _run_main("run", "bogus", "--data", str(small_synth), "--out", str(run_dir))
    assert code == 2 and "all-ablations" in err and "future-intent" in err and "mlp-ego-history" in err
    code, _, err = _run_main("run", "all-ablations", "--data", str(small_synth), "--profile", "laptop",
                             "--out", str(tmp_path / "x"))
    assert code == 2 and "paper" in err and "smoke" in err and not (tmp_path / "x").exists()
    (tmp_path / "empty").mkdir()
    code, _, err = _run_main("eval", str(tmp_path / "empty"), "--data", str(small_synth))
    assert_one_line_error(code, err, "tiwm-bench", "no run directory (run.json) here or below")

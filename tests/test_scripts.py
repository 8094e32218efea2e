"""Every script in scripts/: `--help` prints its usage and exits 0, and a tiny real run (seconds, on a
6-scenario dataset built here) prints and writes what the script promises. Each runs as its own process,
as a user runs it. Every `scripts/...` path that the docs, docstrings and CI name exists."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tiwm_bench.evaluation.run import evaluate_reference
from tiwm_bench.report.breakdowns import SPEED_BAND_EDGES_MPS
from tiwm_data.build.builder import build_dataset
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.cache_format import cache_path
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"
#: Every script, by purpose; each has a run test below (a new script is added here and tested).
ALL_SCRIPTS = (
    "benchmarks/bench_build.py", "benchmarks/bench_integrity.py", "benchmarks/bench_nuplan.py",
    "benchmarks/bench_raster.py", "benchmarks/bench_train.py", "benchmarks/gpu_check.sh",
    "investigations/ablate_grouping.py", "investigations/ablate_speed_cues.py", "investigations/raster_odometry.py",
    "investigations/speed_readout.py", "investigations/split_fast_samples.py",
    "tools/devkit_check.py", "tools/results_doc.py",
)
#: A wide terminal, so that argparse does not wrap the description the help test looks for.
ENV = {**os.environ, "COLUMNS": "250"}


def run_script(script: str, *args: str | Path, expect: int = 0) -> subprocess.CompletedProcess[str]:
    """Run scripts/`script` with `args` from the repository root; its exit status must be `expect`."""
    path = SCRIPTS / script
    argv = ["bash", str(path)] if path.suffix == ".sh" else [sys.executable, str(path)]
    done = subprocess.run([*argv, *map(str, args)], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=600)
    assert done.returncode == expect, f"exit {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def finite_positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 synthetic scenarios in 2 logs of 3 (train, val; 48 samples each: more than the one batch of 32 that
    bench_raster.py's loader timing leaves out) with a tiwm6 raster cache. Read only."""
    out = tmp_path_factory.mktemp("tiny") / "synth"
    config = SyntheticConfig(num_scenarios=6, scenarios_per_log=3, logs_per_part=1, val_every_n_logs=2)
    build_dataset(SyntheticSource(config), out, executor="sequential", progress=False)
    build_raster_cache(out, RasterConfig(), executor="sequential", progress=False)
    return out


@pytest.fixture(scope="module")
def scored(tiny: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory of scored runs as all-ablations writes them: two reference planners on `tiny`'s val split."""
    root = tmp_path_factory.mktemp("scored") / "abl"
    for name in ("constant-velocity", "stationary"):
        evaluate_reference(name, tiny, out_dir=root / "baselines" / name)
    return root


def test_the_script_folders_hold_exactly_the_tested_scripts() -> None:
    found = sorted(str(p.relative_to(SCRIPTS)) for p in SCRIPTS.rglob("*") if p.suffix in (".py", ".sh"))
    assert found == sorted(ALL_SCRIPTS)


@pytest.mark.parametrize("script", ALL_SCRIPTS)
def test_help_prints_the_usage_and_exits_0(script: str) -> None:
    done = run_script(script, "--help")
    assert done.stdout.startswith("usage: "), done.stdout[:300]
    text = (SCRIPTS / script).read_text(encoding="utf-8")
    # the first line of the module docstring, or of the header comment
    first = text.splitlines()[1].removeprefix("# ") if script.endswith(".sh") else re.match(r'"""(.*)', text).group(1)
    assert " ".join(first.split()) in " ".join(done.stdout.split())


def test_every_scripts_path_the_docs_name_exists() -> None:
    """README, CONTRIBUTING, docs/, pyproject, CI, the packages, the tests and the scripts name real files."""
    named = re.compile(r"scripts/[\w./-]*\w")
    texts = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", ROOT / "pyproject.toml", ROOT / ".ci" / "run",
             *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("tiwm_*/**/*.py")),
             *sorted((ROOT / "tests").glob("*.py")), *sorted(SCRIPTS.rglob("*.py")), *sorted(SCRIPTS.rglob("*.sh"))]
    missing = [f"{path.relative_to(ROOT)}: {name}" for path in texts if path.is_file()
               for name in named.findall(path.read_text(encoding="utf-8")) if not (ROOT / name).exists()]
    assert missing == []


# --- benchmarks ---------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_bench_build_compares_executors_and_stages(tmp_path: Path) -> None:
    out = tmp_path / "bench_build.json"
    done = run_script("benchmarks/bench_build.py", "--parts", "compare", "stages", "--compare-size", "2",
                      "--compare-stages", "build", "raster", "--executors", "local", "--compare-workers", "1", "2",
                      "--sizes", "2", "3", "--stages", "convert", "--workers", "1", "--no-warm-up",
                      "--work", tmp_path / "work", "--out", out)
    assert f"wrote {out}" in done.stdout
    result = read_json(out)
    assert result["benchmark"] == "bench_build" and result["total_wall_s"] > 0
    assert {"cpu_model", "cpus", "ram_gib", "python", "tiwm"} <= set(result["machine"])
    compare, stages = result["comparison"], result["stages"]
    assert [(r["stage"], r["executor"], r["workers"]) for r in compare["rows"]] == [
        ("build", "local", 1), ("raster", "local", 1), ("build", "local", 2), ("raster", "local", 2)]
    assert [(r["stage"], r["compare"]) for r in compare["ratios"]] == [
        ("build", "speed-up 2 / 1 workers"), ("raster", "speed-up 2 / 1 workers")]
    # convert reads the export, which reads the build: all three run, at both sizes
    assert [(r["stage"], r["num_scenarios"]) for r in stages["rows"]] == [
        ("build", 2), ("export", 2), ("convert", 2), ("build", 3), ("export", 3), ("convert", 3)]
    assert [(r["stage"], r["compare"]) for r in stages["ratios"]] == [
        (stage, "3 / 2 scenarios") for stage in ("build", "export", "convert")]
    for row in compare["rows"] + stages["rows"]:
        assert all(finite_positive(row[key]) for key in ("wall_s", "cpu_s", "peak_rss_mb", "peak_pss_mb",
                                                         "output_bytes", "lidar_pc_frames")), row
        assert row["processes_seen"] >= 2 and row["lingering_processes"] == [], row  # the command and its worker
    assert not (tmp_path / "work").exists() or not any((tmp_path / "work").iterdir())  # scratch removed


@pytest.mark.slow
def test_bench_nuplan_exports_and_converts(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench_nuplan.json"
    done = run_script("benchmarks/bench_nuplan.py", "--data", tiny, "--work", tmp_path / "work", "--workers", "1",
                      "--out", out)
    logs = sorted((tmp_path / "work" / "synth-nuplan" / "splits" / "mini").glob("*.db"))  # one per scenario
    assert f"{len(logs)} logs" in done.stdout and f"wrote {out}" in done.stdout
    document = read_json(out)
    dataset = open_dataset(tiny)
    assert (document["benchmark"], document["content_hash"]) == ("bench_nuplan", dataset.content_hash)
    results = document["results"]
    assert results["num_logs"] == len(logs) == dataset.num_scenarios
    assert results["lidar_pc_frames"] == dataset.num_rows("ego")
    assert (tmp_path / "work" / "rt" / "manifest.json").is_file()  # the conversion back
    for step in ("export", "convert"):
        assert all(finite_positive(results[step][key]) for key in ("wall_s", "peak_rss_mb", "lidar_pc_per_s"))
    assert results["convert"]["workers"] == 1 and results["export_bytes"] > 0 and results["largest_log_mb"] > 0


def test_bench_integrity_reads_every_part_four_ways(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "integrity.json"
    run_script("benchmarks/bench_integrity.py", "--data", tiny, "--passes", "1", "--flips", "4", "--out", out)
    result = read_json(out)
    assert result["benchmark"] == "integrity_on_read"
    assert result["raster_caches"] == [cache_path(tiny, RasterConfig()).name]
    assert result["files"] == len([*tiny.glob("*/part-*.parquet"), *tiny.glob("rasters/*/part-*.parquet")])
    assert set(result["seconds"]) == {"plain", "sha256", "page_checksums_plain", "page_checksums"}
    assert all(finite_positive(v) for v in [*result["seconds"].values(), *result["ratio_to_plain"].values()])
    detected = result["detection_in_largest_part"]
    assert detected["flips"] == 4 and detected["sha256"] == 4  # sha256 notices every flipped byte


@pytest.mark.slow
def test_bench_raster_measures_caching_loading_and_the_rasterizer(tiny: Path, tmp_path: Path) -> None:
    data = tmp_path / "synth"  # caching renames the dataset's cache aside and back: a private copy
    shutil.copytree(tiny, data)
    out = tmp_path / "bench_raster.json"
    run_script("benchmarks/bench_raster.py", "--data", data, "--frames", "8", "--scenarios", "2", "--repeats", "1",
               "--samples", "16", "--out", out)
    results = read_json(out)["results"]
    assert [(r["layout"], r["frames"] > 0) for r in results["caching"]] == [("tiwm6", True), ("nuplan4", True)]
    assert [(r["source"], r["packed"], r["num_workers"]) for r in results["dataset"]] == [
        ("cache", False, 0), ("cache", False, 2), ("cache", True, 0), ("cache", True, 2), ("onthefly", False, 0),
        ("onthefly", False, 2)]
    assert all(finite_positive(r["samples_per_s"]) for r in results["dataset"])
    assert [(r["layout"], r["frames"]) for r in results["raster"]] == [("tiwm6", 8), ("nuplan4", 8)]
    assert all(finite_positive(r["frames_per_s_median"]) for r in results["raster"])


@pytest.mark.slow
def test_bench_train_measures_each_grouping(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "bench_train.json"
    done = run_script("benchmarks/bench_train.py", "--device", "cpu", "--data", tiny, "--profiles", "smoke",
                      "--variants", "future-intent", "--groups", "1", "8", "--samples", "smoke=16", "--epochs", "1",
                      "--workers", "0", "--out", out)
    assert done.stdout.count("samples/s on cpu") == 2
    document = read_json(out)
    assert (document["benchmark"], document["device"], document["epochs"]) == ("bench_train", "cpu", 1)
    records = document["results"]
    assert [(r["profile"], r["variant"], r["anchors_per_group"]) for r in records] == [
        ("smoke", "future-intent", 1), ("smoke", "future-intent", 8)]
    for record in records:
        assert record["train_samples"] == 16 and finite_positive(record["samples_per_s"])
        assert 0 <= record["data_wait_share"] < 1 and record["settings"]["precision"] == "fp32"
        assert len(record["epoch_samples_per_s"]) == 1 and record["num_parameters"] > 0


def test_bench_train_refuses_a_bad_override_in_one_line(tiny: Path, tmp_path: Path) -> None:
    done = run_script("benchmarks/bench_train.py", "--device", "cpu", "--data", tiny, "--profiles", "smoke",
                      "--models", "bad:no_such_field=1", "--out", tmp_path / "x.json", expect=1)
    assert "--models / --perf for profile smoke:" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "x.json").exists()


def test_gpu_check_names_scripts_and_tests_that_exist() -> None:
    """Its `run` step needs a GPU (or minutes on the CPU): what runs here is its usage and the paths it names."""
    run_script("benchmarks/gpu_check.sh", "no-such-step", expect=2)
    text = (SCRIPTS / "benchmarks" / "gpu_check.sh").read_text(encoding="utf-8")
    named = re.findall(r"(?:scripts|tests)/[\w/]+\.(?:py|sh)(?:::\w+)?", text)
    assert "scripts/benchmarks/bench_train.py" in named and "tests/test_cuda.py" in named
    for name in named:
        path, _, test = name.partition("::")
        assert (ROOT / path).is_file(), name
        assert not test or f"def {test}(" in (ROOT / path).read_text(encoding="utf-8"), name


# --- investigations -----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_ablate_grouping_compares_equal_steps(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "ablate_grouping.json"
    done = run_script("investigations/ablate_grouping.py", "--data", tiny, "--profile", "smoke", "--epochs", "1",
                      "--seeds", "0", "--out", out)
    assert "seed 0: shuffled" in done.stdout
    summary = read_json(out)
    (row,) = summary["runs"]
    assert row["shuffled_steps"] == row["grouped_steps"] > 0  # the same optimizer steps, batches composed otherwise
    assert finite_positive(row["shuffled_val_ade_m"]) and finite_positive(row["grouped_val_ade_m"])
    assert row["grouped_minus_shuffled_m"] == pytest.approx(row["grouped_val_ade_m"] - row["shuffled_val_ade_m"])
    assert summary["mean_difference_m"] == pytest.approx(row["grouped_minus_shuffled_m"])


@pytest.fixture(scope="module")
def speed_cue_runs(tiny: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(runs directory, JSON) of `ablate_speed_cues.py` with the recipe alone, 1 smoke epoch on `tiny`."""
    work = tmp_path_factory.mktemp("speed-cues")
    run_script("investigations/ablate_speed_cues.py", "--data", tiny, "--profile", "smoke", "--epochs", "1",
               "--cues", "recipe", "--runs", work / "runs", "--out", work / "cues.json")
    return work / "runs", work / "cues.json"


@pytest.mark.slow
def test_ablate_speed_cues_keeps_one_run_per_cue(speed_cue_runs: tuple[Path, Path]) -> None:
    runs, out = speed_cue_runs
    summary = read_json(out)
    assert (summary["benchmark"], summary["epochs"]) == ("ablate_speed_cues", 1)
    (row,) = summary["runs"]
    assert row["cue"] == "recipe" and Path(row["run"]) == runs / "recipe"
    assert (runs / "recipe" / "run.json").is_file() and (runs / "recipe" / "last.pt").is_file()
    assert finite_positive(row["val_ade_m"]) and 0 <= row["val_mode_accuracy"] <= 1 and row["parameters"] > 0


@pytest.mark.slow
def test_speed_readout_reads_a_run_by_band_and_view(speed_cue_runs: tuple[Path, Path], tiny: Path,
                                                    tmp_path: Path) -> None:
    runs, _ = speed_cue_runs
    out = tmp_path / "readout.json"
    done = run_script("investigations/speed_readout.py", runs / "recipe", "--data", tiny, "--train-samples", "16",
                      "--by-view", "--json", out)
    assert "speed probe: fitted on 16 training samples" in done.stdout
    table = read_json(out)
    num_val = len(RasterSampleDataset(tiny, split="val"))
    assert len(table["bands"]) == len(SPEED_BAND_EDGES_MPS) + 1
    assert sum(band["num_samples"] for band in table["bands"]) == num_val
    fast = sum(band["num_samples"] for band in table["bands"] if band["low_mps"] >= 6.0)
    assert sum(view["num_samples"] for view in table["views"].values()) == fast
    assert math.isfinite(table["probe_r2"])


def test_raster_odometry_reads_the_speed_from_the_rasters(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "odometry.json"
    done = run_script("investigations/raster_odometry.py", "--data", tiny, "--by-view", "--json", out)
    num_val = len(RasterSampleDataset(tiny, split="val"))
    assert done.stdout.startswith(f"{num_val} validation samples")
    table = read_json(out)
    assert table["crop_px"] == 128 and 0 <= table["ambiguous_share"] <= 1
    assert sum(band["num_samples"] for band in table["bands"]) == num_val
    fast = sum(band["num_samples"] for band in table["bands"] if band["low_mps"] >= 6.0)
    assert sum(view["num_samples"] for view in table["views"].values()) == fast


def test_split_fast_samples_prints_each_planners_ade_per_group(scored: Path, tiny: Path) -> None:
    done = run_script("investigations/split_fast_samples.py", scored, "--data", tiny, "--min-speed", "0")
    lines = done.stdout.splitlines()
    assert lines[0] == "validation samples at >= 0 m/s, mean ADE (m) per planner"
    assert lines[1].split()[-2:] == ["constant-velocity", "stationary"]
    counts = [int(re.search(r" (\d+) +[\d.]+ +[\d.]+$", line).group(1)) for line in lines[2:]]
    assert sum(counts) == len(RasterSampleDataset(tiny, split="val")) and len(counts) >= 1


# --- tools --------------------------------------------------------------------------------------------------------


def test_results_doc_writes_the_document_and_keeps_the_reading(scored: Path, tmp_path: Path) -> None:
    run = tmp_path / "abl"
    shutil.copytree(scored, run)  # the report is written into the run directory
    out = tmp_path / "docs" / "results.md"
    done = run_script("tools/results_doc.py", run, "--machine", "a test machine", "--out", out)
    assert done.stdout.strip() == f"wrote {out}"
    text = out.read_text(encoding="utf-8")
    assert text.startswith("# Results: ") and "Machine: a test machine." in text
    assert "## Choices the paper does not fix (ours)" in text and "(images/results-cpu-fig2.png)" in text
    assert (out.parent / "images" / "results-cpu-fig2.png").is_file()
    assert (out.parent / "images" / "results-cpu-fig3.png").is_file()
    marker = "<!-- hand-written reading below: kept when this file is regenerated -->"
    assert text.endswith(f"{marker}\n\n## Reading it\n")
    out.write_text(text.replace("## Reading it\n", "## Reading it\n\nOurs, by hand.\n"), encoding="utf-8")
    run_script("tools/results_doc.py", run, "--machine", "another machine", "--out", out)
    again = out.read_text(encoding="utf-8")
    assert "Machine: another machine." in again and again.endswith(f"{marker}\n\n## Reading it\n\nOurs, by hand.\n")


def test_devkit_check_without_a_devkit_is_one_line(tmp_path: Path) -> None:
    """Its checks need the nuplan-devkit, which is not on the package index: what runs here is the refusal of a
    --devkit without one, or with one that does not import."""
    done = run_script("tools/devkit_check.py", tmp_path, "--devkit", tmp_path / "none", expect=2)
    assert done.stderr.strip().splitlines()[-1] == (
        f"devkit_check.py: error: --devkit {tmp_path / 'none'}: no nuplan package there "
        "(a nuplan-devkit checkout holds nuplan/)")
    broken = tmp_path / "broken-devkit"
    (broken / "nuplan").mkdir(parents=True)
    (broken / "nuplan" / "__init__.py").write_text("")
    done = run_script("tools/devkit_check.py", tmp_path, "--devkit", broken, expect=2)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"devkit_check.py: error: the nuplan-devkit in {broken} does not "
                                                   "import (ModuleNotFoundError: No module named 'nuplan.common'")

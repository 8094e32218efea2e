"""The tiwm-bench command line, end to end on a tiny built dataset; every bad input is a one-line error."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from factories import FakeSource, assert_one_line_error, run_cli

from tiwm_bench import cli
from tiwm_data.build.builder import build_dataset


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 straight-driving scenarios of 101 frames (2 samples each); scenario 9 is the only val one."""
    out = tmp_path_factory.mktemp("bench") / "ds"
    build_dataset(FakeSource(num_parts=2, scenarios_per_part=5, num_frames=101), out,
                  executor="sequential", progress=False)
    return out


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    return run_cli(cli.main, capsys, *argv)


def _assert_one_line_error(code: int, err: str, expected: str) -> None:
    assert_one_line_error(code, err, "tiwm-bench", expected)


def _row(out: str, label: str) -> list[str]:
    """The words after `label` on the one table line that starts with it."""
    (line,) = [line for line in out.splitlines() if line.startswith(label)]
    return line[len(label):].split()


def test_stationary_on_val_table_and_json(dataset_dir: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out_json = tmp_path / "stationary.json"
    code, out, err = _run(capsys, "baseline", "stationary", "--data", str(dataset_dir), "--json", str(out_json))
    assert code == 0, err
    assert "split     val, 2 samples, top-1 by weight of 1 mode" in out
    # 10 m/s straight ahead, plan stays put: e_k = 5 k metres.
    assert _row(out, "ADE  (MAX: mean of L2@1,2,3 s)") == ["20.000", "±", "0.000"]
    assert _row(out, "FDE  (MAX: L2@3 s)") == ["30.000", "±", "0.000"]
    assert _row(out, "L2@1s  MAX") == ["10.000", "±", "0.000"]
    assert _row(out, "L2@2s  AVG") == ["12.500", "±", "0.000"]
    assert _row(out, "ADE  all steps") == ["17.500", "±", "0.000"]

    assert _row(out, "minADE_K  (best of K)") == ["17.500", "±", "0.000"]
    # The pedestrian walking west reaches the front of the ego left standing at frame 40 by frame 100
    # (x0 + 30 - 0.06·100 - 0.3 < x0 + 20 + 4.049), not the one left at frame 30: one sample of two.
    assert _row(out, "collision@3s  MAX") == ["50.00", "%"]
    assert _row(out, "collision@2s  MAX") == ["0.00", "%"]

    report = json.loads(out_json.read_text())
    assert report["format"] == "tiwm-eval-1" and report["kind"] == "baseline"
    assert report["planner"] == "stationary" and report["split"] == "val"
    assert report["dataset"]["path"] == str(dataset_dir) and len(report["dataset"]["content_hash"]) == 64
    assert report["protocol"] == {"step_s": 0.5, "future_steps": 6, "horizons_s": [1.0, 2.0, 3.0]}
    metrics = report["metrics"]
    assert metrics["num_samples"] == 2
    assert metrics["l2_3s_m"] == metrics["fde_m"] == {"mean": pytest.approx(30.0), "std": pytest.approx(0.0)}
    assert metrics["l2_avg_1s_m"]["mean"] == pytest.approx(7.5)
    assert metrics["collision"]["max_3s"] == 0.5 and metrics["num_modes"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["stationary.json"]  # no temporary left behind


@pytest.mark.parametrize(("split", "num_samples"), [("train", 18), ("all", 20)])
def test_constant_velocity_is_perfect_on_straight_driving(dataset_dir: Path, split: str, num_samples: int,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "baseline", "constant-velocity", "--data", str(dataset_dir), "--split", split)
    assert code == 0, err
    assert f"split     {split}, {num_samples} samples" in out
    assert _row(out, "ADE  (MAX: mean of L2@1,2,3 s)") == ["0.000", "±", "0.000"]
    assert err == ""


@pytest.mark.parametrize("name", ["constant-acceleration", "linear-fit"])
def test_history_baselines_are_perfect_on_straight_driving(dataset_dir: Path, name: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "baseline", name, "--data", str(dataset_dir))
    assert code == 0, err
    assert f"planner   {name}" in out and "split     val, 2 samples" in out
    assert _row(out, "FDE  (MAX: L2@3 s)") == ["0.000", "±", "0.000"]


def test_mean_trajectory_is_fitted_on_train_and_recorded(dataset_dir: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    out_json = tmp_path / "mean.json"
    code, out, err = _run(capsys, "baseline", "mean-trajectory", "--data", str(dataset_dir), "--json", str(out_json))
    assert code == 0, err
    # Every sample drives straight at 10 m/s, so the training mean is the val future: 5 m per 0.5 s.
    assert _row(out, "ADE  (MAX: mean of L2@1,2,3 s)") == ["0.000", "±", "0.000"]
    report = json.loads(out_json.read_text())
    assert report["kind"] == "baseline" and report["planner"] == "mean-trajectory"
    assert report["table_label"] == "Mean training trajectory (no information)"
    assert report["config"]["fitted_on_split"] == "train" and report["num_parameters"] == 12
    assert report["config"]["mean_xy_m"] == [[pytest.approx(5.0 * k), pytest.approx(0.0, abs=1e-9)]
                                             for k in range(1, 7)]
    assert report["trained_on"] == report["dataset"]["content_hash"]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], "the following arguments are required: COMMAND"),
        (["baseline", "mlp", "--data", "X"],
         "argument BASELINE: invalid choice: 'mlp' (choose from constant-acceleration, constant-velocity, "
         "linear-fit, mean-trajectory, stationary)"),
        (["baseline", "stationary"], "the following arguments are required: --data"),
        (["baseline", "stationary", "--data", "X", "--split", "test"], "argument --split: invalid choice: 'test'"),
        (["baseline", "stationary", "--data", "X", "--bogus"], "unrecognized arguments: --bogus"),
    ],
    ids=["no-command", "unknown-baseline", "no-data", "bad-split", "unknown-option"],
)
def test_bad_options(argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, *argv)
    # argparse's quoting of choices differs across Python versions; compare without quotes.
    _assert_one_line_error(code, err.replace("'", ""), expected.replace("'", ""))


def test_not_a_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "baseline", "stationary", "--data", str(tmp_path / "nowhere"))
    _assert_one_line_error(code, err, "nowhere: no such dataset directory")
    code, _, err = _run(capsys, "baseline", "stationary", "--data", str(tmp_path))
    _assert_one_line_error(code, err, "not a tiwm dataset (no manifest.json)")


def test_split_without_samples(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    short = tmp_path / "short"
    build_dataset(FakeSource(num_parts=1, scenarios_per_part=2, num_frames=8), short,
                  executor="sequential", progress=False)
    code, _, err = _run(capsys, "baseline", "constant-velocity", "--data", str(short), "--split", "val")
    _assert_one_line_error(code, err, f"{short} split 'val': scenarios: no samples to score in 0 scenarios")
    code, _, err = _run(capsys, "baseline", "constant-velocity", "--data", str(short), "--split", "all")
    _assert_one_line_error(code, err, "no samples to score in 2 scenarios (a sample needs 91 frames)")


def test_unwritable_json(dataset_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "missing-dir" / "out.json"
    code, out, err = _run(capsys, "baseline", "stationary", "--data", str(dataset_dir), "--json", str(target))
    _assert_one_line_error(code, err, f"{target}: cannot write")
    assert out == "" and not target.parent.exists()


def test_console_module_entry_point(dataset_dir: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "tiwm_bench.cli", "baseline", "stationary", "--data", str(dataset_dir),
         "--split", "all"],
        capture_output=True, text=True,
    )
    assert done.returncode == 0, done.stderr
    assert "split     all, 20 samples" in done.stdout

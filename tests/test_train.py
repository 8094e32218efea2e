"""Training on a tiny synthetic dataset (smoke profile): files, determinism, resume, refusals, NaN stop, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from factories import assert_one_line_error, crash_in_epoch_2, run_cli

from tiwm_bench import cli
from tiwm_bench.core.checkpoint import checkpoint_name, load_checkpoint
from tiwm_bench.core.run_dir import read_metrics
from tiwm_bench.evaluation.run import EvalOptions, evaluate_run
from tiwm_bench.metrics.open_loop import MetricInputError
from tiwm_bench.model.inference import DeviceSettings
from tiwm_bench.model.losses import TrajectoryLoss
from tiwm_bench.model.profiles import get_profile
from tiwm_bench.model.variants import build_model
from tiwm_bench.training import epoch as train_epoch
from tiwm_bench.training import train
from tiwm_bench.training.epoch import EPOCH_FIELDS, TrainingError
from tiwm_bench.training.train import WALL_CLOCK_FIELDS, TrainOptions, train_variant
from tiwm_data.core.errors import ConfigError, OutputDirError
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.config import RasterConfig
from tiwm_data.storage.locking import LOCK_FILE

# Small enough for seconds per run: 2 steps of 32 per epoch, 16 validation samples.
LIMITS: dict[str, Any] = {"max_train_samples": 64, "max_val_samples": 16, "progress": False}
VARIANT = "future-intent"  # both loss terms


@pytest.fixture(scope="module")
def straight_run(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 uninterrupted epochs of the smoke profile, seed 0."""
    out = tmp_path_factory.mktemp("runs") / "straight"
    result = train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, **LIMITS))
    assert result.start_epoch == 0 and result.epochs == 2 and result.final.epoch == 2
    return out


def _without_wall_clock(lines: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in line.items() if k not in WALL_CLOCK_FIELDS} for line in lines]


def _assert_same_weights(run_a: Path, run_b: Path) -> None:
    a = load_checkpoint(run_a / "last.pt")["model"]
    b = load_checkpoint(run_b / "last.pt")["model"]
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_run_directory_layout(straight_run: Path, small_synth: Path) -> None:
    lines = read_metrics(straight_run)
    assert [line["epoch"] for line in lines] == [1, 2]
    for line in lines:
        assert set(line) == set(EPOCH_FIELDS)
        for key in ("train_loss", "train_traj_loss", "train_intent_loss", "val_ade_m", "val_fde_m",
                    "val_l2_1s_m", "val_l2_2s_m", "val_l2_3s_m", "samples_per_s", "wall_s"):
            assert math.isfinite(line[key]) and line[key] >= 0, key
        assert line["train_loss"] == pytest.approx(line["train_traj_loss"] + line["train_intent_loss"])
        assert line["train_samples"] == 64 and line["val"]["num_samples"] == 16
        # MAX protocol: ADE is the mean of L2 at 1, 2, 3 s; FDE is L2 at 3 s.
        assert line["val_ade_m"] == pytest.approx((line["val_l2_1s_m"] + line["val_l2_2s_m"] + line["val_l2_3s_m"]) / 3)
        assert line["val_fde_m"] == line["val_l2_3s_m"]
    assert lines[1]["steps"] == 4 and lines[1]["learning_rate"] == pytest.approx(0.0, abs=1e-12)  # cosine to 0

    run = json.loads((straight_run / "run.json").read_text())
    assert run["variant"]["name"] == VARIANT and run["profile"] == "smoke"
    assert run["epochs"] == 2 and run["seed"] == 0 and run["train_config"]["batch_size"] == 32
    smoke = get_profile("smoke").train
    assert run["train_config"]["learning_rate"] == smoke.learning_rate and run["train_config"]["weight_decay"] == 1e-4
    assert run["train_config"]["warmup_fraction"] == smoke.warmup_fraction
    assert run["train_config"]["intent_target"] == "ema"
    assert run["train_config"]["intent_loss_reduction"] == "element_mse"
    norm = run["normalization"]  # the training-split statistics the model normalizes with
    assert len(norm["target_mean_xy_m"]) == 6 and all(sx == sy > 0 for sx, sy in norm["target_std_xy_m"])
    assert run["dataset"]["path"] == str(small_synth) and len(run["dataset"]["content_hash"]) == 64

    checkpoints = sorted(p.name for p in (straight_run / "checkpoints").iterdir())
    assert checkpoints == [checkpoint_name(1), checkpoint_name(2)] == ["epoch-001.pt", "epoch-002.pt"]
    last = straight_run / "last.pt"
    assert not last.is_symlink()
    assert last.read_bytes() == (straight_run / "checkpoints" / "epoch-002.pt").read_bytes()
    checkpoint = load_checkpoint(last)
    assert checkpoint["epoch"] == 2 and {"model", "optimizer", "scheduler", "rng", "intent_target"} <= set(checkpoint)
    assert checkpoint["intent_target"] is not None  # the EMA weights, for an exact resume
    # no temp files left; the lock file stays (the kernel releases the lock, the file names the last holder)
    assert [p.name for p in straight_run.rglob("*") if p.name.startswith(".")] == [LOCK_FILE]


def test_same_seed_same_curve_other_seed_other_curve(straight_run: Path, small_synth: Path, tmp_path: Path) -> None:
    train_variant(small_synth, VARIANT, "smoke", tmp_path / "again", TrainOptions(epochs=2, seed=0, **LIMITS))
    assert _without_wall_clock(read_metrics(tmp_path / "again")) == _without_wall_clock(read_metrics(straight_run))
    _assert_same_weights(straight_run, tmp_path / "again")

    train_variant(small_synth, VARIANT, "smoke", tmp_path / "seed1", TrainOptions(epochs=2, seed=1, **LIMITS))
    assert read_metrics(tmp_path / "seed1")[0]["train_loss"] != read_metrics(straight_run)[0]["train_loss"]


def test_ego_motion_term_is_trained_and_logged(small_synth: Path, tmp_path: Path) -> None:
    smoke = get_profile("smoke")
    prof = dataclasses.replace(smoke, model=dataclasses.replace(smoke.model, ego_motion_head=True),
                               train=dataclasses.replace(smoke.train, ego_motion_loss_weight=0.5))
    train_variant(small_synth, VARIANT, prof, tmp_path / "motion", TrainOptions(epochs=2, seed=0, **LIMITS))
    lines = read_metrics(tmp_path / "motion")
    for line in lines:
        assert line["train_ego_motion_loss"] > 0
        assert line["train_loss"] == pytest.approx(line["train_traj_loss"] + line["train_intent_loss"]
                                                   + line["train_ego_motion_loss"])
    assert lines[1]["train_ego_motion_loss"] < lines[0]["train_ego_motion_loss"]
    run = json.loads((tmp_path / "motion" / "run.json").read_text())
    assert run["model_config"]["ego_motion_head"] and run["train_config"]["ego_motion_loss_weight"] == 0.5
    assert any(k.startswith("ego_motion.") for k in load_checkpoint(tmp_path / "motion" / "last.pt")["model"])


def test_resume_after_a_crash_matches_the_uninterrupted_run(straight_run: Path, small_synth: Path,
                                                          tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "crashed"
    crash_in_epoch_2(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, **LIMITS))
    monkeypatch.undo()
    assert [line["epoch"] for line in read_metrics(out)] == [1]
    assert load_checkpoint(out / "last.pt")["epoch"] == 1

    with pytest.raises(OutputDirError, match=r"partial run \(1 of 2 epochs\).*--resume.*--overwrite"):
        train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, **LIMITS))

    result = train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, resume=True, **LIMITS))
    assert result.start_epoch == 1 and result.final.epoch == 2
    assert _without_wall_clock(read_metrics(out)) == _without_wall_clock(read_metrics(straight_run))
    _assert_same_weights(straight_run, out)


def test_grouped_batches_are_deterministic_resumable_and_share_frames(small_synth: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    smoke = get_profile("smoke")
    grouped = dataclasses.replace(smoke, train=dataclasses.replace(smoke.train, anchors_per_group=4))
    train_variant(small_synth, VARIANT, grouped, tmp_path / "a", TrainOptions(epochs=2, seed=0, **LIMITS))
    encoded: list[int] = []
    real_batch_frames = train_epoch.batch_frames

    def counting(*args: Any, **kwargs: Any) -> Any:
        frames, index = real_batch_frames(*args, **kwargs)
        encoded.append(len(frames))
        return frames, index

    crash_in_epoch_2(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_variant(small_synth, VARIANT, grouped, tmp_path / "b", TrainOptions(epochs=2, seed=0, **LIMITS))
    monkeypatch.undo()
    monkeypatch.setattr(train_epoch, "batch_frames", counting)
    train_variant(small_synth, VARIANT, grouped, tmp_path / "b", TrainOptions(epochs=2, seed=0, resume=True, **LIMITS))
    assert _without_wall_clock(read_metrics(tmp_path / "b")) == _without_wall_clock(read_metrics(tmp_path / "a"))
    _assert_same_weights(tmp_path / "a", tmp_path / "b")
    # 8 groups of 4 consecutive anchors per batch: at most 8 * (4 + 3 + 1) = 64 distinct frames, not 32 * 5
    assert encoded and max(encoded) <= 64
    # the EMA target moved with the steps: it is neither the online weights nor the initial ones
    checkpoint = load_checkpoint(tmp_path / "b" / "last.pt")
    ema, online = checkpoint["intent_target"], checkpoint["model"]
    torch.manual_seed(0)
    initial = build_model(grouped.model, VARIANT).state_dict()
    name = "projection.weight"
    assert not torch.equal(ema[name], online[name]) and not torch.equal(ema[name], initial[name])


def test_anchor_history_trains_records_itself_and_encodes_each_anchors_history(
        small_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = tmp_path / "synth"
    shutil.copytree(small_synth, data)
    build_raster_cache(data, RasterConfig(history_frame="anchor"), executor="sequential", progress=False)
    smoke = get_profile("smoke")
    grouped = dataclasses.replace(smoke, train=dataclasses.replace(smoke.train, anchors_per_group=4))
    encoded: list[int] = []
    real_batch_frames = train_epoch.batch_frames

    def counting(*args: Any, **kwargs: Any) -> Any:
        frames, index = real_batch_frames(*args, **kwargs)
        encoded.append(len(frames))
        return frames, index

    monkeypatch.setattr(train_epoch, "batch_frames", counting)
    # every validation sample, so that eval scores the same ones
    result = train_variant(data, VARIANT, grouped, tmp_path / "run", TrainOptions(
        epochs=1, seed=0, history_frame="anchor", **{**LIMITS, "max_val_samples": None}))
    # a group of 4 consecutive anchors shares its frames t and t + 0.5 s (4 + 1), but each anchor's
    # 3 earlier frames are drawn in its own frame: 8 groups * (4 * 3 + 5) = 136 rasters, not 64
    assert max(encoded) == 8 * (4 * 3 + 5)
    identity = json.loads((tmp_path / "run" / "run.json").read_text())
    assert identity["train_config"]["history_frame"] == "anchor"
    document = evaluate_run(tmp_path / "run", data, EvalOptions())
    assert document["raster_source"] == "cache"  # the anchor cache, not the own one
    assert document["metrics"]["ade_m"]["mean"] == pytest.approx(result.final.val_ade_m, rel=1e-6)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(small_synth: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "nan"
    real_loss = train_epoch.trajectory_loss
    calls = {"n": 0}

    def poisoned(*args: Any, **kwargs: Any) -> TrajectoryLoss:
        calls["n"] += 1
        loss = real_loss(*args, **kwargs)
        if calls["n"] == 4:  # epoch 2 (2 steps per epoch), step 2
            return TrajectoryLoss(loss.total * float("nan"), loss.regression, loss.classification, loss.best_mode)
        return loss

    monkeypatch.setattr(train_epoch, "trajectory_loss", poisoned)
    with pytest.raises(TrainingError, match=r"non-finite loss at epoch 2, step 2/2.*last good checkpoint is epoch 1"):
        train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, **LIMITS))
    assert load_checkpoint(out / "last.pt")["epoch"] == 1
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch-001.pt"]
    assert [line["epoch"] for line in read_metrics(out)] == [1]


def test_refusals_and_overwrite(straight_run: Path, small_synth: Path, tmp_path: Path) -> None:
    # A complete run of this config: refused without --resume; with it, nothing is retrained.
    with pytest.raises(OutputDirError, match=r"complete run of this config.*--resume.*--overwrite"):
        train_variant(small_synth, VARIANT, "smoke", straight_run, TrainOptions(epochs=2, seed=0, **LIMITS))
    before = (straight_run / "last.pt").read_bytes()
    result = train_variant(small_synth, VARIANT, "smoke", straight_run,
                           TrainOptions(epochs=2, seed=0, resume=True, **LIMITS))
    assert result.start_epoch == 2 and result.final.to_dict() == read_metrics(straight_run)[-1]
    assert (straight_run / "last.pt").read_bytes() == before

    # Another config (seed, epochs, variant) in the same directory: refused, even with --resume.
    copy = tmp_path / "copy"
    shutil.copytree(straight_run, copy)
    for kwargs, field in (({"seed": 3}, "seed"), ({"epochs": 3}, "epochs")):
        with pytest.raises(OutputDirError, match=f"another config or dataset.*{field}.*--overwrite"):
            train_variant(small_synth, VARIANT, "smoke", copy, TrainOptions(**{"epochs": 2, "seed": 0, **kwargs},
                          resume=True, **LIMITS))
    with pytest.raises(OutputDirError, match="variant"):
        train_variant(small_synth, "current-no-intent", "smoke", copy, TrainOptions(epochs=2, seed=0, **LIMITS))

    # --overwrite replaces it.
    result = train_variant(small_synth, "current-no-intent", "smoke", copy,
                           TrainOptions(epochs=1, seed=0, overwrite=True, **LIMITS))
    assert result.final.epoch == 1 and result.final.train_intent_loss is None
    assert [line["epoch"] for line in read_metrics(copy)] == [1]
    assert sorted(p.name for p in (copy / "checkpoints").iterdir()) == ["epoch-001.pt"]
    assert json.loads((copy / "run.json").read_text())["variant"]["name"] == "current-no-intent"

    # A directory with other files is not a run directory.
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(OutputDirError, match="not a tiwm run directory"):
        train_variant(small_synth, VARIANT, "smoke", other, TrainOptions(epochs=1, **LIMITS))


def test_bad_options(small_synth: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="known variants are current-no-intent"):
        train_variant(small_synth, "no-such-variant", "smoke", tmp_path / "a")
    with pytest.raises(ConfigError, match="known profiles are paper, cpu, smoke"):
        train_variant(small_synth, VARIANT, "laptop", tmp_path / "a")
    with pytest.raises(ConfigError, match="epochs"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a", TrainOptions(epochs=0))
    with pytest.raises(ConfigError, match="not both"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a", TrainOptions(resume=True, overwrite=True))
    with pytest.raises(ConfigError, match="max_train_samples"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a", TrainOptions(max_train_samples=0))
    with pytest.raises(ConfigError, match=r"performance: .*'fp16'; known: precision, channels_last"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a", TrainOptions(performance={"fp16": True}))
    with pytest.raises(ConfigError, match="PerformanceConfig.precision: unknown precision 'fp16'"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a", TrainOptions(performance={"precision": "fp16"}))
    assert not (tmp_path / "a").exists()


def test_cli_run(small_synth: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = ("run", "current-no-intent", "--data", str(small_synth), "--profile", "smoke", "--out", str(out),
            "--epochs", "1", "--seed", "2", "--no-progress")
    code, stdout, err = run_cli(cli.main, capsys, *argv)
    assert code == 0, err
    assert f"run       {out}" in stdout
    final = read_metrics(out)[-1]
    assert f"val ADE   {final['val_ade_m']:.3f} m" in stdout and f"val FDE   {final['val_fde_m']:.3f} m" in stdout
    assert err == ""  # --no-progress: nothing on stderr

    code, _, err = run_cli(cli.main, capsys, *argv)
    assert_one_line_error(code, err, "tiwm-bench", "pass --resume to continue it or --overwrite")
    code, stdout, err = run_cli(cli.main, capsys, *argv, "--resume")
    assert code == 0 and "already complete" in stdout, err


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (("run", "bogus", "--data", "d", "--out", "o"), "invalid choice: 'bogus' (choose from 'current-no-intent'"),
        (("run", "future-intent", "--data", "d", "--out", "o", "--profile", "huge"),
         "invalid choice: 'huge' (choose from 'paper', 'cpu', 'smoke')"),
        (("run", "future-intent", "--data", "d", "--out", "o", "--epochs", "0"), "expected an integer >= 1"),
        (("run", "future-intent", "--out", "o"), "--data"),
        (("run", "future-intent", "--data", "d", "--out", "o", "--resume", "--overwrite"), "not allowed with"),
    ],
    ids=["unknown-variant", "unknown-profile", "zero-epochs", "no-data", "resume-and-overwrite"],
)
def test_cli_bad_input_is_one_line(argv: tuple[str, ...], expected: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(cli.main, capsys, *argv)
    assert_one_line_error(code, err, "tiwm-bench", expected)


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (("--device", "tpu9"), "device: 'tpu9' is not a torch device (cpu, cuda, cuda:N)"),
        (("--device", "cuda:7"), "device: 'cuda:7', but this machine has"),
        (("--precision", "fp16"), "argument --precision: invalid choice: 'fp16' (choose from 'fp32', 'bf16')"),
        (("--compile", "yes"), "unrecognized arguments: yes"),
    ],
    ids=["unknown-device", "missing-gpu", "unknown-precision", "flag-with-value"],
)
def test_cli_device_and_performance_refusals(options: tuple[str, ...], expected: str, small_synth: Path,
                                             tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(cli.main, capsys, "run", VARIANT, "--data", str(small_synth), "--profile", "smoke",
                           "--out", str(tmp_path / "o"), "--no-progress", *options)
    assert_one_line_error(code, err, "tiwm-bench", expected)
    assert not (tmp_path / "o").exists()


def test_cli_performance_flags_apply_on_cpu(small_synth: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """--channels-last --packed-transfer on CPU: the flags reach the run (packed batches arrive), and
    the results are the plain run's up to float rounding (unpacking is exact; channels-last changes
    the order of the convolutions' sums: 6e-4 relative on the epoch's loss here, where a wrong layout
    would be far off). `eval --device cpu` scores it."""
    plain, flagged = tmp_path / "plain", tmp_path / "flagged"
    common = ("run", "current-no-intent", "--data", str(small_synth), "--profile", "smoke", "--epochs", "1",
              "--seed", "2", "--no-progress", "--device", "cpu")
    assert run_cli(cli.main, capsys, *common, "--out", str(plain))[0] == 0
    code, _, err = run_cli(cli.main, capsys, *common, "--out", str(flagged), "--channels-last", "--packed-transfer",
                           "--no-compile")
    assert code == 0, err
    a, b = read_metrics(plain)[-1], read_metrics(flagged)[-1]
    assert b["train_loss"] != a["train_loss"]  # channels-last did run
    assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-2)
    assert b["val_ade_m"] == pytest.approx(a["val_ade_m"], rel=1e-2)
    assert (flagged / "run.json").read_text() == (plain / "run.json").read_text().replace(str(plain), str(flagged))
    code, stdout, err = run_cli(cli.main, capsys, "eval", str(flagged), "--data", str(small_synth), "--device", "cpu")
    assert code == 0 and "ADE" in stdout, err


def test_cli_missing_dataset_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(cli.main, capsys, "run", "future-intent", "--data", str(tmp_path / "none"),
                           "--out", str(tmp_path / "o"), "--profile", "smoke", "--no-progress")
    assert_one_line_error(code, err, "tiwm-bench", "no such dataset directory")


def test_non_finite_predictions_in_validation_stop_the_run(small_synth: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    def diverged(*args: Any, **kwargs: Any) -> None:
        raise MetricInputError("pred_xy_m: not finite (NaN or inf) at index (0, 0, 0)")

    monkeypatch.setattr(train_epoch, "evaluate_planning", diverged)
    with pytest.raises(TrainingError, match=r"validation after epoch 1: pred_xy_m: not finite"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "diverged", TrainOptions(epochs=1, **LIMITS))
    assert not (tmp_path / "diverged").exists()  # failed before its first checkpoint: nothing left behind


# -- device performance settings, on CPU ------------------------------------------------------------


def test_cpu_runs_record_no_precision_and_time_the_data_wait(straight_run: Path) -> None:
    assert "precision" not in json.loads((straight_run / "run.json").read_text())  # fp32: run.json as before
    assert "data_wait_s" in EPOCH_FIELDS and "data_wait_s" in WALL_CLOCK_FIELDS
    for line in read_metrics(straight_run):
        assert 0 <= line["data_wait_s"] <= line["train_wall_s"]
    # whatever a profile asks of a GPU (the paper's bf16, channels-last, packed transfer) is off on CPU
    cpu = torch.device("cpu")
    assert train.resolve_settings(get_profile("paper"), cpu) == DeviceSettings(cpu)


def test_packed_transfer_gives_the_same_run_bit_for_bit(straight_run: Path, small_synth: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The GPU's transfer path asked for on CPU: the loader ships bit-packed rasters, the step and
    validation unpack them before pooling; metrics, weights and run.json are the unpacked run's."""
    widths: set[int] = set()
    real_batch_frames = train_epoch.batch_frames

    def spying(batch: dict[str, torch.Tensor], *args: Any, **kwargs: Any) -> Any:
        widths.add(batch["rasters"].shape[-1])
        return real_batch_frames(batch, *args, **kwargs)

    monkeypatch.setattr(train_epoch, "batch_frames", spying)
    train_variant(small_synth, VARIANT, "smoke", tmp_path / "packed", TrainOptions(epochs=2, seed=0,
                  performance={"packed_transfer": True}, **LIMITS))
    assert widths == {256 // 8}  # the batches did arrive packed
    assert _without_wall_clock(read_metrics(tmp_path / "packed")) == _without_wall_clock(read_metrics(straight_run))
    _assert_same_weights(straight_run, tmp_path / "packed")
    assert (tmp_path / "packed" / "run.json").read_text() == (straight_run / "run.json").read_text()


def test_bf16_run_records_its_precision_and_resumes_only_in_bf16(
        straight_run: Path, small_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The autocast path asked for on CPU (where a profile never takes it): the losses run on the
    bf16 forward's outputs cast to float32, the run says "precision": "bf16", and resuming it in
    fp32 is refused; in bf16 it resumes."""
    bf16 = {"precision": "bf16"}
    out = tmp_path / "bf16"
    crash_in_epoch_2(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, performance=bf16, **LIMITS))
    monkeypatch.undo()
    assert json.loads((out / "run.json").read_text())["precision"] == "bf16"
    first, reference = read_metrics(out)[0], read_metrics(straight_run)[0]
    assert first["train_loss"] != reference["train_loss"]  # autocast was on
    assert first["train_loss"] == pytest.approx(reference["train_loss"], rel=0.05)
    assert all(p.dtype == torch.float32 for p in load_checkpoint(out / "last.pt")["model"].values()
               if p.is_floating_point())  # float32 master weights
    with pytest.raises(OutputDirError, match="differs in precision"):
        train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=2, seed=0, resume=True, **LIMITS))
    result = train_variant(small_synth, VARIANT, "smoke", out,
                           TrainOptions(epochs=2, seed=0, resume=True, performance=bf16, **LIMITS))
    assert result.start_epoch == 1 and math.isfinite(result.final.val_ade_m)
    # scoring uses the run's precision (eval.json says so), whatever the device
    document = evaluate_run(out, small_synth, EvalOptions(device="cpu", write=False))
    assert document["precision"] == "bf16" and math.isfinite(document["metrics"]["ade_m"]["mean"])
    assert "precision" not in evaluate_run(straight_run, small_synth, EvalOptions(device="cpu", write=False))


@pytest.mark.slow
def test_torchrun_two_processes_shard_every_epoch(small_synth: Path, tmp_path: Path) -> None:
    # Two gloo processes on the CPU: each epoch's 128 samples are split between them, so an epoch is
    # 2 steps of 32 per process instead of 4; rank 0 alone writes the run and validates it.
    out = tmp_path / "ddp"
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
         "tiwm_bench.cli", "run", VARIANT, "--data", str(small_synth), "--profile", "smoke", "--epochs", "2",
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("val ADE") == 1  # rank 0 reports
    lines = read_metrics(out)
    assert [(line["epoch"], line["steps"], line["train_samples"]) for line in lines] == [(1, 2, 128), (2, 4, 128)]
    assert math.isfinite(lines[-1]["val_ade_m"])
    assert load_checkpoint(out / "last.pt")["epoch"] == 2
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch-001.pt", "epoch-002.pt"]


@pytest.mark.slow
def test_torchrun_with_the_gpu_settings_on_cpu(small_synth: Path, tmp_path: Path) -> None:
    """The paper profile's GPU settings under DDP, as far as CPU allows: two gloo processes with
    bf16 autocast, channels-last weights and frames and packed rasters train an epoch; DDP's
    gradient buckets match the channels-last gradients (no stride-mismatch warning, which would
    mean a copy of every gradient on each step)."""
    out = tmp_path / "ddp-gpu-settings"
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
         "tiwm_bench.cli", "run", VARIANT, "--data", str(small_synth), "--profile", "smoke", "--epochs", "1",
         "--out", str(out), "--no-progress", "--precision", "bf16", "--channels-last", "--packed-transfer"],
        capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "strides do not match" not in done.stderr, done.stderr[-2000:]
    assert json.loads((out / "run.json").read_text())["precision"] == "bf16"
    (line,) = read_metrics(out)
    assert (line["steps"], line["train_samples"]) == (2, 128) and math.isfinite(line["val_ade_m"])


def test_eval_refuses_a_run_json_with_an_unknown_precision(straight_run: Path, small_synth: Path,
                                                           tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(straight_run, run)
    identity = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**identity, "precision": "fp16"}))
    with pytest.raises(OutputDirError, match=r"run.json: not a usable tiwm run file \(precision 'fp16'; known: "
                                             r"fp32, bf16\)"):
        evaluate_run(run, small_synth, EvalOptions(device="cpu"))
    assert not (run / "eval.json").exists()

"""Data safety of tiwm-bench (issue 10): checkpoints that cannot run code, one writer per directory,
and runs that leave nothing behind when refused.

Every refusal is one line naming the file or directory, exit 2 from the CLI. Foreign checkpoints
carry a `__reduce__` that would create a marker file when unpickled: the marker must never appear.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pickle
import random
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from factories import assert_one_line_error, lock_held, run_cli, written_files

from tiwm_bench import cli
from tiwm_bench.core.checkpoint import (
    CHECKPOINT_FORMAT,
    check_plain,
    checkpoint_bytes,
    load_checkpoint,
    load_plain_file,
    restore_rng_states,
    rng_states,
)
from tiwm_bench.core.run_dir import owned_output_dir, read_metrics
from tiwm_bench.model.profiles import get_profile
from tiwm_bench.training import mlp_baseline, train
from tiwm_bench.training.epoch import TrainingError
from tiwm_bench.training.mlp_baseline import MLPBaselineConfig, train_mlp_baseline
from tiwm_bench.training.resume import clear_run
from tiwm_bench.training.train import TrainOptions, train_variant
from tiwm_data.core.errors import ConfigError, DatasetError, OutputDirError
from tiwm_data.storage.locking import directory_entries

VARIANT = "current-no-intent"  # the cheapest variant
#: The CLI arguments that reproduce `trained_run` (same identity, so --resume applies).
RUN_ARGS = ("--profile", "smoke", "--epochs", "1", "--seed", "0", "--no-progress")
SMALL_MLP = MLPBaselineConfig(hidden_widths=(8,), epochs=2)


class _WritesMarker:
    """Unpickling this calls Path.write_text(marker, ...): proof that a loader ran foreign code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Callable[..., Any], tuple[Any, ...]]:
        return Path.write_text, (self.marker, "foreign code ran")


@pytest.fixture(scope="module")
def trained_run(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One smoke epoch of `VARIANT`, seed 0 (read only: tests copy it)."""
    out = tmp_path_factory.mktemp("safety") / "run"
    train_variant(small_synth, VARIANT, "smoke", out, TrainOptions(epochs=1, seed=0, progress=False))
    return out


@pytest.fixture(scope="module")
def mlp_run(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("safety-mlp") / "mlp"
    train_mlp_baseline(small_synth, out, SMALL_MLP)
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    copy = tmp_path / run.name
    shutil.copytree(run, copy)
    return copy


# --- checkpoints: tensors and plain data only ------------------------------------------------

def _zip_pickle(document: Any) -> bytes:
    buffer = io.BytesIO()
    torch.save(document, buffer)
    return buffer.getvalue()


def _flip_a_weight_byte(data: bytes) -> bytes:
    """`data` (a torch zip) with one byte inside the largest tensor record inverted (same size)."""
    archive = zipfile.ZipFile(io.BytesIO(data))
    member = max((info for info in archive.infolist() if "/data/" in info.filename), key=lambda info: info.file_size)
    start = member.header_offset + 30 + len(member.filename.encode()) + len(member.extra)
    flipped = bytearray(data)
    flipped[start + member.file_size // 2] ^= 0xFF
    return bytes(flipped)


def _bad_files(trained: Path, marker: Path) -> dict[str, bytes]:
    """Files that are not a current tiwm checkpoint, by case name."""
    good = (trained / "last.pt").read_bytes()
    rng = np.random.default_rng(0)
    return {
        "foreign-object-zip": _zip_pickle({"format": CHECKPOINT_FORMAT, "model": _WritesMarker(marker)}),
        "foreign-object-bare-pickle": pickle.dumps({"format": CHECKPOINT_FORMAT, "x": _WritesMarker(marker)}),
        "random-bytes": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(),
        "truncated-half": good[: len(good) // 2],
        "truncated-tail": good[:-16],
        "flipped-byte": _flip_a_weight_byte(good),
        "empty": b"",
        # the old format kept numpy's RNG state as an ndarray: only the unsafe loader could read it
        "old-format-numpy-objects": _zip_pickle({"format": "tiwm-checkpoint-1",
                                                 "rng": {"numpy": np.random.get_state()}}),
        "old-format-tag": _zip_pickle({"format": "tiwm-checkpoint-1", "epoch": 1}),
        "not-a-dict": _zip_pickle(torch.zeros(3)),
        "other-format": _zip_pickle({"format": "someone-else-1"}),
        "missing-fields": _zip_pickle({"format": CHECKPOINT_FORMAT, "epoch": 1}),
        "dtype-object": _zip_pickle({"format": CHECKPOINT_FORMAT, "model": {"w": torch.float32}}),
    }


BAD_CASES = ("foreign-object-zip", "foreign-object-bare-pickle", "random-bytes", "truncated-half", "truncated-tail",
             "flipped-byte", "empty", "old-format-numpy-objects", "old-format-tag", "not-a-dict", "other-format",
             "missing-fields",
             "dtype-object")
#: What the one-line message says per case (beside the file's path).
EXPECTED = {
    "foreign-object-zip": "which is not a tensor or plain data (an older, unsafe tiwm checkpoint format or a foreign",
    "foreign-object-bare-pickle": "not a torch zip archive",
    "random-bytes": "not a torch zip archive",
    "truncated-half": "not a torch zip archive",
    "truncated-tail": "not a torch zip archive",
    "flipped-byte": "fails its CRC-32 check",
    "empty": "not a torch zip archive",
    "old-format-numpy-objects": "numpy._core.multiarray._reconstruct, which is not a tensor or plain data (an older",
    "old-format-tag": "older, unsafe format tiwm-checkpoint-1",
    "not-a-dict": "holds a Tensor, not a dict",
    "other-format": "format 'someone-else-1', expected 'tiwm-checkpoint-2'",
    "missing-fields": "field 'model' is missing",
    "dtype-object": "model.w: a torch.dtype, not a tensor or plain data",
}


def test_checkpoint_holds_only_tensors_and_plain_data(trained_run: Path) -> None:
    for path in (trained_run / "last.pt", trained_run / "checkpoints" / "epoch-001.pt"):
        document = torch.load(path, weights_only=True)  # the strict loader reads it as it is
        check_plain(document)
        assert document["format"] == CHECKPOINT_FORMAT == "tiwm-checkpoint-2"
        assert type(document["model"]) is dict and type(document["optimizer"]) is dict
        assert isinstance(document["rng"]["numpy"]["keys"], torch.Tensor)
    assert load_checkpoint(trained_run / "last.pt")["epoch"] == 1


def test_online_intent_target_checkpoints_no_ema(small_synth: Path, tmp_path: Path) -> None:
    smoke = get_profile("smoke")
    online = dataclasses.replace(smoke, train=dataclasses.replace(smoke.train, intent_target="online"))
    train_variant(small_synth, "future-intent", online, tmp_path / "run", TrainOptions(epochs=1, max_train_samples=32,
                  max_val_samples=8, progress=False))
    checkpoint = load_checkpoint(tmp_path / "run" / "last.pt")
    assert checkpoint["intent_target"] is None and checkpoint["epoch"] == 1


def test_rng_states_round_trip_exactly(tmp_path: Path) -> None:
    random.seed(7)
    random.gauss(0.0, 1.0)  # leaves Python's gauss_next set
    np.random.seed(7)
    np.random.standard_normal(3)  # an odd count leaves numpy's Gaussian cached
    torch.manual_seed(7)
    torch.rand(5)
    path = tmp_path / "rng.pt"
    path.write_bytes(checkpoint_bytes({"rng": rng_states()}))
    assert random.getstate()[2] is not None and np.random.get_state()[3] == 1

    def draws() -> tuple[Any, ...]:
        return (random.gauss(0.0, 1.0), random.random(), np.random.standard_normal(3).tolist(),
                np.random.randint(0, 1 << 30, 4).tolist(), torch.rand(4).tolist(), torch.randn(2).tolist())

    expected = draws()
    state_after = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    random.seed(99)
    np.random.seed(99)
    torch.manual_seed(99)
    restore_rng_states(load_plain_file(path, "test file")["rng"])
    assert draws() == expected
    assert random.getstate() == state_after[0]
    numpy_now = np.random.get_state()
    assert numpy_now[0] == state_after[1][0] and np.array_equal(numpy_now[1], state_after[1][1])
    assert numpy_now[2:] == state_after[1][2:]
    assert torch.equal(torch.get_rng_state(), state_after[2])


def test_bad_rng_states_are_refused() -> None:
    with pytest.raises(ValueError, match="rng states"):
        restore_rng_states({"python": {"version": 3, "state": [1, 2], "gauss_next": None}})


@pytest.mark.parametrize("case", BAD_CASES)
def test_load_checkpoint_refuses_what_is_not_a_checkpoint(case: str, trained_run: Path, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    path = tmp_path / "last.pt"
    path.write_bytes(_bad_files(trained_run, marker)[case])
    with pytest.raises(OutputDirError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message and EXPECTED[case] in message, message
    assert not marker.exists()


@pytest.mark.parametrize("case", ["foreign-object-zip", "random-bytes", "truncated-half", "flipped-byte",
                                  "old-format-numpy-objects"])
def test_eval_refuses_a_foreign_checkpoint(case: str, trained_run: Path, small_synth: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    run = _copy(trained_run, tmp_path)
    marker = tmp_path / "marker"
    bad = _bad_files(trained_run, marker)[case]
    (run / "last.pt").write_bytes(bad)
    (run / "checkpoints" / "epoch-001.pt").write_bytes(bad)
    for extra in ((), ("--checkpoint", "1")):
        code, out, err = run_cli(cli.main, capsys, "eval", str(run), "--data", str(small_synth), *extra)
        name = "last.pt" if not extra else "checkpoints/epoch-001.pt"
        assert_one_line_error(code, err, "tiwm-bench", f"{run / name}: ")
        assert out == "" and not marker.exists()
    assert not (run / "eval.json").exists() and not (run / "eval-epoch-001.json").exists()


@pytest.mark.parametrize("case", ["foreign-object-zip", "foreign-object-bare-pickle", "truncated-tail",
                                  "old-format-numpy-objects", "old-format-tag"])
def test_run_resume_refuses_a_foreign_checkpoint(case: str, trained_run: Path, small_synth: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run = _copy(trained_run, tmp_path)
    marker = tmp_path / "marker"
    (run / "last.pt").write_bytes(_bad_files(trained_run, marker)[case])
    before = written_files(run)
    code, _, err = run_cli(cli.main, capsys, "run", VARIANT, "--data", str(small_synth), "--out", str(run),
                           *RUN_ARGS, "--resume")
    assert_one_line_error(code, err, "tiwm-bench", f"{run / 'last.pt'}: ")
    assert EXPECTED[case] in err
    assert not marker.exists() and written_files(run) == before  # refused before anything was written


def test_resume_refuses_a_checkpoint_of_another_model(trained_run: Path, small_synth: Path, tmp_path: Path) -> None:
    run = _copy(trained_run, tmp_path)
    checkpoint = load_checkpoint(run / "last.pt")
    checkpoint["model"] = {"bogus.weight": torch.zeros(2)}
    (run / "last.pt").write_bytes(checkpoint_bytes(checkpoint))
    before = written_files(run)
    with pytest.raises(OutputDirError, match=r"last.pt: does not fit this run \(Error\(s\) in loading state_dict"):
        train_variant(small_synth, VARIANT, "smoke", run, TrainOptions(epochs=1, seed=0, resume=True, progress=False))
    assert written_files(run) == before


def test_mlp_model_refusals(mlp_run: Path, small_synth: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    run = _copy(mlp_run, tmp_path)
    check_plain(torch.load(run / "model.pt", weights_only=True))
    marker = tmp_path / "marker"
    for payload, expected in ((_zip_pickle({"format": mlp_baseline.MODEL_FORMAT, "x": _WritesMarker(marker)}),
                               "which is not a tensor or plain data"),
                              (b"\x00" * 100, "not a torch zip archive"),
                              (_zip_pickle({"format": mlp_baseline.MODEL_FORMAT, "state_dict": {}, "config": {},
                                            "history_frames": 4, "future_steps": 6}), "not a usable")):
        (run / "model.pt").write_bytes(payload)
        code, _, err = run_cli(cli.main, capsys, "eval", str(run), "--data", str(small_synth))
        assert_one_line_error(code, err, "tiwm-bench", f"{run / 'model.pt'}: ")
        assert expected in err and not marker.exists()


def test_eval_refuses_an_unusable_run_json(trained_run: Path, small_synth: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    run = _copy(trained_run, tmp_path)
    identity = json.loads((run / "run.json").read_text())
    for change, expected in (({"model_config": {"bogus": 1}}, "not a usable tiwm run file"),
                             ({"variant": None}, "field 'variant' missing or not a dict"),
                             ({"format": ["x"]}, "unknown run format")):
        (run / "run.json").write_text(json.dumps({**identity, **change}))
        code, _, err = run_cli(cli.main, capsys, "eval", str(run), "--data", str(small_synth))
        assert_one_line_error(code, err, "tiwm-bench", f"{run / 'run.json'}: ")
        assert expected in err


# --- one writer per directory ----------------------------------------------------------------

def _assert_refused_by_holder(code: int, err: str, directory: Path, pid: int) -> None:
    assert_one_line_error(code, err, "tiwm-bench", f"{directory}: in use by pid {pid}")


def test_run_is_refused_while_another_process_holds_the_directory(small_synth: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    with lock_held(out) as pid:
        code, _, err = run_cli(cli.main, capsys, "run", VARIANT, "--data", str(small_synth), "--out", str(out),
                               *RUN_ARGS)
        _assert_refused_by_holder(code, err, out, pid)
        assert directory_entries(out) == []  # nothing written


def test_resume_and_eval_are_refused_while_the_run_is_held(trained_run: Path, small_synth: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    run = _copy(trained_run, tmp_path)
    before = written_files(run)
    with lock_held(run) as pid:
        code, _, err = run_cli(cli.main, capsys, "run", VARIANT, "--data", str(small_synth), "--out", str(run),
                               *RUN_ARGS, "--resume")
        _assert_refused_by_holder(code, err, run, pid)
        code, _, err = run_cli(cli.main, capsys, "eval", str(run), "--data", str(small_synth))
        _assert_refused_by_holder(code, err, run, pid)
    assert written_files(run) == before and not (run / "eval.json").exists()
    code, _, err = run_cli(cli.main, capsys, "eval", str(run), "--data", str(small_synth))  # released
    assert code == 0, err
    assert (run / "eval.json").is_file()


def test_mlp_and_all_ablations_are_refused_while_held(small_synth: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    mlp = tmp_path / "mlp"
    with lock_held(mlp) as pid:
        code, _, err = run_cli(cli.main, capsys, "run", "mlp-ego-history", "--data", str(small_synth),
                               "--out", str(mlp), "--epochs", "1")
        _assert_refused_by_holder(code, err, mlp, pid)
    assert directory_entries(mlp) == []
    ablation = tmp_path / "abl"
    with lock_held(ablation) as pid:
        code, _, err = run_cli(cli.main, capsys, "run", "all-ablations", "--data", str(small_synth),
                               "--out", str(ablation), *RUN_ARGS)
        _assert_refused_by_holder(code, err, ablation, pid)
    assert directory_entries(ablation) == []
    # a run directory inside the ablation that another process writes: refused when the ablation gets there
    inner = tmp_path / "abl2" / "current-no-intent"
    with lock_held(inner) as pid:
        code, _, err = run_cli(cli.main, capsys, "run", "all-ablations", "--data", str(small_synth),
                               "--out", str(tmp_path / "abl2"), *RUN_ARGS)
        progress, error = err.strip().splitlines()  # all-ablations says which run it starts
        assert progress.startswith("[all-ablations] train current-no-intent")
        _assert_refused_by_holder(code, error + "\n", inner, pid)
    assert [p.name for p in directory_entries(tmp_path / "abl2")] == ["current-no-intent"]  # the holder's


def test_eval_reference_into_a_held_directory_is_refused(small_synth: Path, tmp_path: Path) -> None:
    from tiwm_bench.evaluation.run import evaluate_reference

    out = tmp_path / "cv"
    with lock_held(out) as pid, pytest.raises(OutputDirError, match=f"in use by pid {pid}"):
        evaluate_reference("constant-velocity", small_synth, out_dir=out)
    assert directory_entries(out) == []


# --- a refused or failed start leaves nothing behind -----------------------------------------

def _fail_building_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise ConfigError("simulated: this model cannot be built")

    monkeypatch.setattr(train, "build_model", refuse)


def test_refused_before_training_leaves_nothing(small_synth: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    # a missing dataset: refused before any directory exists
    code, _, err = run_cli(cli.main, capsys, "run", VARIANT, "--data", str(tmp_path / "none"),
                           "--out", str(tmp_path / "a" / "b"), *RUN_ARGS)
    assert_one_line_error(code, err, "tiwm-bench", "no such dataset directory")
    code, _, err = run_cli(cli.main, capsys, "run", "all-ablations", "--data", str(tmp_path / "none"),
                           "--out", str(tmp_path / "a" / "b"), *RUN_ARGS)
    assert_one_line_error(code, err, "tiwm-bench", "no such dataset directory")
    assert not (tmp_path / "a").exists()

    # refused after the lock was taken (here: the model): the directories this call created are gone
    _fail_building_the_model(monkeypatch)
    with pytest.raises(ConfigError, match="simulated"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "a" / "b" / "run",
                      TrainOptions(epochs=1, progress=False))
    assert not (tmp_path / "a").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(ConfigError, match="simulated"):
        train_variant(small_synth, VARIANT, "smoke", existing, TrainOptions(epochs=1, progress=False))
    assert existing.is_dir() and directory_entries(existing) == []  # it stays, empty (but for the lock file)
    code, _, err = run_cli(cli.main, capsys, "run", "all-ablations", "--data", str(small_synth),
                           "--out", str(tmp_path / "abl"), *RUN_ARGS)
    assert_one_line_error(code, err.strip().splitlines()[-1], "tiwm-bench", "simulated")  # after its progress line
    assert not (tmp_path / "abl").exists()


def test_failure_in_the_first_epoch_leaves_nothing(small_synth: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(epoch: int, *args: Any, **kwargs: Any) -> dict[str, Any]:
        raise TrainingError(f"simulated: non-finite loss at epoch {epoch}")

    monkeypatch.setattr(train, "run_epoch", fail)
    with pytest.raises(TrainingError, match="simulated"):
        train_variant(small_synth, VARIANT, "smoke", tmp_path / "run", TrainOptions(epochs=1, progress=False))
    assert not (tmp_path / "run").exists()


def test_refused_overwrite_keeps_the_old_run(trained_run: Path, small_synth: Path, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    run = _copy(trained_run, tmp_path)
    before = written_files(run)
    _fail_building_the_model(monkeypatch)
    with pytest.raises(ConfigError, match="simulated"):
        train_variant(small_synth, "future-intent", "smoke", run,
                      TrainOptions(epochs=1, overwrite=True, progress=False))
    assert written_files(run) == before  # the old run is replaced only once the new one can start
    # a directory of another config is still refused, and left as it was
    monkeypatch.undo()
    with pytest.raises(OutputDirError, match="another config or dataset .differs in epochs"):
        train_variant(small_synth, VARIANT, "smoke", run, TrainOptions(epochs=3, seed=0, resume=True, progress=False))
    assert written_files(run) == before


def test_overwrite_removes_only_run_files(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("run.json", "metrics.jsonl", "last.pt", "notes.txt", "checkpoints/epoch-001.pt",
                 "checkpoints/epoch-012.pt", "checkpoints/mine.pt"):
        (run / name).write_text("x")
    clear_run(run)
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == ["checkpoints", "checkpoints/mine.pt",
                                                                      "notes.txt"]


def test_undo_removes_only_what_this_process_created(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "theirs.txt").write_text("theirs")
    with pytest.raises(RuntimeError, match="boom"), owned_output_dir(out) as owned:
        owned.creating(out / "theirs.txt")  # exists: not ours
        owned.creating(out / "sub")
        (out / "sub").mkdir()
        owned.creating(out / "sub" / "mine.txt")
        (out / "sub" / "mine.txt").write_text("mine")
        raise RuntimeError("boom")
    assert [p.name for p in directory_entries(out)] == ["theirs.txt"]
    with pytest.raises(RuntimeError, match="boom"), owned_output_dir(tmp_path / "new" / "deeper") as owned:
        owned.creating(tmp_path / "new" / "deeper" / "f")
        (tmp_path / "new" / "deeper" / "f").write_text("f")
        raise RuntimeError("boom")
    assert not (tmp_path / "new").exists()
    with owned_output_dir(tmp_path / "kept") as owned:  # no error: everything stays
        owned.creating(tmp_path / "kept" / "f")
        (tmp_path / "kept" / "f").write_text("f")
    assert (tmp_path / "kept" / "f").is_file()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputDirError, match="exists and is not a directory"), owned_output_dir(tmp_path / "file"):
        pass


def test_mlp_refused_or_failed_before_its_first_epoch_leaves_nothing(small_synth: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    def unreadable(*args: Any, **kwargs: Any) -> Any:
        raise DatasetError("simulated: a corrupt part")

    monkeypatch.setattr(mlp_baseline, "load_sample_poses", unreadable)
    with pytest.raises(DatasetError, match="simulated"):
        train_mlp_baseline(small_synth, tmp_path / "a" / "mlp", SMALL_MLP)
    assert not (tmp_path / "a").exists()
    monkeypatch.undo()

    def diverged(*args: Any, **kwargs: Any) -> Any:
        raise TrainingError("simulated: validation after epoch 1: not finite")

    monkeypatch.setattr(mlp_baseline, "_validate", diverged)
    with pytest.raises(TrainingError, match="simulated"):
        train_mlp_baseline(small_synth, tmp_path / "b", SMALL_MLP)
    assert not (tmp_path / "b").exists()


def test_resume_still_matches_after_a_refused_attempt(trained_run: Path, small_synth: Path, tmp_path: Path) -> None:
    """A refused resume changes nothing: the run then resumes to the same result as a straight one."""
    run = _copy(trained_run, tmp_path)
    with pytest.raises(OutputDirError, match="another config"):
        train_variant(small_synth, VARIANT, "smoke", run, TrainOptions(epochs=1, seed=5, resume=True, progress=False))
    result = train_variant(small_synth, VARIANT, "smoke", run,
                           TrainOptions(epochs=1, seed=0, resume=True, progress=False))
    assert result.start_epoch == 1 and read_metrics(run) == read_metrics(trained_run)
    assert os.listdir(run / "checkpoints") == ["epoch-001.pt"]


@pytest.mark.slow
def test_torchrun_with_a_held_directory_stops_every_rank(small_synth: Path, tmp_path: Path) -> None:
    """Rank 0 is refused the lock; rank 1 must stop too (one line each) instead of waiting at a collective."""
    out = tmp_path / "ddp"
    with lock_held(out) as pid:
        done = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m",
             "tiwm_bench.cli", "run", VARIANT, "--data", str(small_synth), "--out", str(out), *RUN_ARGS],
            capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300,
        )
    assert done.returncode != 0
    errors = [line for line in done.stderr.splitlines() if line.startswith("tiwm-bench: error: ")]
    assert len(errors) == 2, done.stderr[-2000:]
    assert any(f"{out}: in use by pid {pid}" in line for line in errors)
    assert any("another process of this torchrun job could not start the run" in line for line in errors)
    assert directory_entries(out) == []

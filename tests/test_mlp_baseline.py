"""The ego-history MLP baseline on a tiny synthetic dataset: samples, training, determinism, refusals, predict."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tiwm_bench.core.run_dir import read_metrics
from tiwm_bench.metrics.open_loop import evaluate_planning
from tiwm_bench.model.inputs import history_features
from tiwm_bench.training.mlp_baseline import (
    EPOCH_FIELDS,
    PLANNER,
    RUN_FORMAT,
    EgoHistoryMLP,
    MLPBaselineConfig,
    MLPRunResult,
    load_sample_poses,
    num_parameters,
    predict_mlp,
    train_mlp_baseline,
)
from tiwm_data.core.errors import ConfigError, OutputDirError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import (
    SampleSpec,
    future_poses_in_ego_frame_batch,
    history_poses_in_ego_frame_batch,
    sample_anchor_frames,
)
from tiwm_data.storage.locking import directory_entries

# Tiny and fast (4 steps of 32 per epoch, ~0.3 s a run): enough epochs at a higher rate for the loss to drop 5x.
SMALL = MLPBaselineConfig(hidden_widths=(32, 32), epochs=20, learning_rate=3e-3)


@pytest.fixture(scope="module")
def trained(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, MLPRunResult]:
    run_dir = tmp_path_factory.mktemp("mlp-runs") / "a"
    return run_dir, train_mlp_baseline(small_synth, run_dir, SMALL)


def _without_wall_clock(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in line.items() if k != "wall_s"} for line in lines]


def test_sample_poses_match_the_scenarios_in_loader_order(small_synth: Path) -> None:
    spec = SampleSpec()
    for split in ("train", "val"):
        poses = load_sample_poses(small_synth, split)
        ids, anchors, history, targets = [], [], [], []
        for scenario in open_dataset(small_synth).iter_scenarios():  # independent of the loader's index
            a = sample_anchor_frames(len(scenario.ego), spec)
            if scenario.meta.split != split or a.size == 0:
                continue
            ids += [scenario.meta.scenario_id] * a.size
            anchors.append(a)
            history.append(history_poses_in_ego_frame_batch(scenario.ego, a, spec))
            targets.append(future_poses_in_ego_frame_batch(scenario.ego, a, spec))
        assert len(poses) == {"train": 128, "val": 32}[split]
        assert poses.scenario_ids == ids
        assert poses.anchor_frames.dtype == np.int64
        assert poses.anchor_frames.tolist() == np.concatenate(anchors).tolist()
        assert poses.history_poses.dtype == np.float32 and poses.history_poses.shape == (len(poses), 4, 3)
        assert poses.target_poses.dtype == np.float32 and poses.target_poses.shape == (len(poses), 6, 3)
        np.testing.assert_allclose(poses.history_poses, np.concatenate(history), atol=1e-4)
        np.testing.assert_allclose(poses.target_poses, np.concatenate(targets), atol=1e-4)


def test_features_and_model_shapes() -> None:
    history = torch.zeros(5, 4, 3)
    history[:, 0, 2] = torch.pi / 2
    features = history_features(history)
    assert features.shape == (5, 12)
    assert torch.allclose(features[0, :4], torch.tensor([0.0, 0.0, 1.0, 0.0]), atol=1e-6)  # x, y, sin, cos
    model = EgoHistoryMLP(4, 6, (16, 8))
    assert model(history).shape == (5, 6, 2)
    assert sum(p.numel() for p in model.parameters()) == num_parameters(4, 6, (16, 8))


@pytest.mark.parametrize("field, value", [
    ("hidden_widths", ()), ("hidden_widths", [32]), ("hidden_widths", (32, 0)), ("epochs", 0),
    ("batch_size", True), ("learning_rate", -1e-3), ("weight_decay", float("nan")), ("seed", -1),
    ("min_learning_rate", 1.0),
])
def test_config_is_validated(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"MLPBaselineConfig.{field}"):
        MLPBaselineConfig(**{field: value})


def test_run_files_and_the_loss_drops(trained: tuple[Path, MLPRunResult], small_synth: Path) -> None:
    run_dir, result = trained
    assert [p.name for p in directory_entries(run_dir)] == ["metrics.jsonl", "model.pt", "run.json"]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["format"] == RUN_FORMAT and run["planner"] == PLANNER and run["seed"] == 0
    assert run["config"]["hidden_widths"] == [32, 32]
    assert run["dataset"]["content_hash"] == open_dataset(small_synth).content_hash
    lines = read_metrics(run_dir)
    assert [line["epoch"] for line in lines] == list(range(1, SMALL.epochs + 1))
    assert all(tuple(line) == tuple(sorted(EPOCH_FIELDS)) for line in lines)
    assert lines[-1]["val"]["num_samples"] == 32 and lines[-1]["val_fde_m"] == lines[-1]["val"]["fde_m"]["mean"]
    assert lines[-1]["train_loss"] < 0.5 * lines[0]["train_loss"]
    assert result.trained and result.final.to_dict() == lines[-1]
    assert result.num_parameters == num_parameters(4, 6, (32, 32))


def test_same_seed_same_metrics(trained: tuple[Path, MLPRunResult], small_synth: Path, tmp_path: Path) -> None:
    run_dir, _ = trained
    train_mlp_baseline(small_synth, tmp_path / "b", SMALL)
    assert _without_wall_clock(read_metrics(tmp_path / "b")) == _without_wall_clock(read_metrics(run_dir))


def test_refusals_resume_and_overwrite(trained: tuple[Path, MLPRunResult], small_synth: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "c"
    first = train_mlp_baseline(small_synth, run_dir, SMALL)
    other = MLPBaselineConfig(hidden_widths=(32, 32), epochs=2, learning_rate=3e-3)
    with pytest.raises(OutputDirError, match="another config or dataset .differs in config"):
        train_mlp_baseline(small_synth, run_dir, other)
    with pytest.raises(OutputDirError, match="already holds a complete run of this config"):
        train_mlp_baseline(small_synth, run_dir, SMALL)
    with pytest.raises(ConfigError, match="resume and overwrite"):
        train_mlp_baseline(small_synth, run_dir, SMALL, overwrite=True, resume=True)
    model_bytes = (run_dir / "model.pt").read_bytes()
    again = train_mlp_baseline(small_synth, run_dir, SMALL, resume=True)
    assert not again.trained and again.final == first.final
    assert (run_dir / "model.pt").read_bytes() == model_bytes  # not retrained
    # a run interrupted before model.pt is a partial run, retrained from scratch on resume
    (run_dir / "model.pt").unlink()
    with pytest.raises(OutputDirError, match=r"a partial run \(19 of 20 epochs\)"):
        train_mlp_baseline(small_synth, run_dir, SMALL)
    assert train_mlp_baseline(small_synth, run_dir, SMALL, resume=True).trained
    assert _without_wall_clock(read_metrics(run_dir)) == _without_wall_clock([*read_metrics(trained[0])])
    replaced = train_mlp_baseline(small_synth, run_dir, other, overwrite=True)
    assert replaced.trained and len(read_metrics(run_dir)) == 2
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(OutputDirError, match="not a tiwm run directory"):
        train_mlp_baseline(small_synth, tmp_path / "foreign", SMALL)


def test_predict_reproduces_the_logged_val_metrics(trained: tuple[Path, MLPRunResult], small_synth: Path) -> None:
    run_dir, result = trained
    val = load_sample_poses(small_synth, "val")
    pred = predict_mlp(run_dir, val.history_poses)
    assert pred.dtype == np.float64 and pred.shape == (32, 6, 2)
    metrics = evaluate_planning(pred, val.target_poses[..., :2].astype(np.float64)).to_dict()
    assert metrics == result.final.val
    with pytest.raises(ConfigError, match="history_poses"):
        predict_mlp(run_dir, val.history_poses[:, :3])

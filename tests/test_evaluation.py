"""Scoring planners on scenarios: closed-form errors, agent boxes in the anchor frame, collisions
with the ground-truth exclusion, best-of-K and mode choice, ego speed and the stopped / moving split,
precomputed predictions, bad planner output, and the per-sample Parquet file beside eval.json."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from factories import make_scenario

from tiwm_bench.evaluation.run import evaluate_reference
from tiwm_bench.evaluation.scoring import (
    SAMPLES_FORMAT,
    STOPPED_SPEED_MPS,
    anchor_speed_mps,
    baseline_planner,
    evaluate_planner,
    future_agent_boxes,
    lookup_planner,
    read_samples,
    samples_parquet_bytes,
    samples_path,
    write_samples,
)
from tiwm_bench.metrics.open_loop import MetricInputError
from tiwm_bench.planners.baselines import constant_velocity, stationary
from tiwm_data.build.builder import build_dataset
from tiwm_data.core.errors import OutputDirError
from tiwm_data.dataset.scenario import AgentTracks
from tiwm_data.storage.locking import directory_entries
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource


def _only_agent(scenario, x_world_m: float, y_world_m: float, length_m: float = 4.0, width_m: float = 2.0):
    """`scenario` with one parked vehicle at (x, y), heading 0, in every frame."""
    n = len(scenario.ego)
    agents = AgentTracks(
        frame_index=np.arange(n, dtype=np.int32), track_token=np.array(["parked"] * n, dtype=object),
        category=np.array(["vehicle"] * n, dtype=object), x_world_m=np.full(n, x_world_m),
        y_world_m=np.full(n, y_world_m), heading_world_rad=np.zeros(n), length_m=np.full(n, length_m),
        width_m=np.full(n, width_m), vx_world_mps=np.zeros(n), vy_world_mps=np.zeros(n))
    return dataclasses.replace(scenario, agents=agents)


def test_closed_form_errors() -> None:
    # make_scenario drives straight east at 10 m/s: constant velocity is perfect, stationary errs 5 m per 0.5 s.
    scenarios = [make_scenario(f"s-{i}", num_frames=101, seed=i) for i in range(3)]
    cv = evaluate_planner(scenarios, baseline_planner(constant_velocity))
    assert cv.scenario_ids == ["s-0", "s-0", "s-1", "s-1", "s-2", "s-2"]
    assert cv.anchor_frames.tolist() == [30, 40] * 3
    summary = cv.summary()
    assert summary["num_samples"] == 6 and summary["num_modes"] == 1
    assert summary["ade_m"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert summary["min_ade_m"]["mean"] == pytest.approx(0.0, abs=1e-9)

    still = evaluate_planner(iter(scenarios), baseline_planner(stationary)).summary()
    expected = {"l2_1s_m": 10.0, "l2_2s_m": 20.0, "l2_3s_m": 30.0, "ade_m": 20.0, "fde_m": 30.0,
                "l2_avg_1s_m": 7.5, "l2_avg_2s_m": 12.5, "l2_avg_3s_m": 17.5, "ade_all_steps_m": 17.5,
                "min_ade_m": 17.5, "min_fde_m": 30.0}
    for name, value in expected.items():
        assert still[name]["mean"] == pytest.approx(value), name
        assert still[name]["std"] == pytest.approx(0.0, abs=1e-9), name


def test_another_frame_rate() -> None:
    # The same ego rows declared at 10 Hz: 5 m/s, samples cut every 5 frames.
    scenario = make_scenario(num_frames=101)
    scenario = dataclasses.replace(scenario, meta=dataclasses.replace(scenario.meta, frame_interval_us=100_000))
    scores = evaluate_planner([scenario], baseline_planner(stationary))
    assert scores.anchor_frames.tolist() == list(range(15, 71, 5))
    assert scores.summary()["fde_m"]["mean"] == pytest.approx(15.0)


def test_without_samples() -> None:
    with pytest.raises(MetricInputError, match=r"no samples to score in 2 scenarios \(a sample needs 91 frames\)"):
        evaluate_planner([make_scenario("a", num_frames=90), make_scenario("b", num_frames=8)],
                         baseline_planner(constant_velocity))


def test_future_agent_boxes_in_anchor_frame() -> None:
    scenario = make_scenario(num_frames=101)
    boxes = future_agent_boxes(scenario, np.array([30, 40]))
    assert boxes.x_m.shape == (2, 6, 2)
    # Anchor 30 looks at frames 40 … 90; the pedestrian exists from frame 50 on.
    assert boxes.valid[0].sum(axis=1).tolist() == [1, 2, 2, 2, 2, 2]
    assert boxes.valid[1].all()
    # The lead car keeps 20 m ahead at the same speed: at t + 0.5 k s it is 20 + 5 k m ahead of the ego at t.
    np.testing.assert_allclose(boxes.x_m[0, :, 0], 20.0 + 5.0 * np.arange(1, 7), atol=1e-9)
    np.testing.assert_allclose(boxes.y_m[0, :, 0], 0.0, atol=0.05)
    # Pedestrian at frame 50: world x0 + 30 - 0.06·50, ego at frame 30: x0 + 15, so 12 m ahead, facing back.
    assert boxes.x_m[0, 1, 1] == pytest.approx(12.0)
    assert boxes.heading_rad[0, 1, 1] == pytest.approx(np.pi)
    assert not boxes.valid[0, 0, 1]


def test_rotated_anchor_frame() -> None:
    scenario = _only_agent(make_scenario(num_frames=101), 0.0, 0.0)
    ego = dataclasses.replace(scenario.ego, x_world_m=np.zeros(101), y_world_m=np.zeros(101) - 10.0,
                              heading_world_rad=np.full(101, np.pi / 2))
    boxes = future_agent_boxes(dataclasses.replace(scenario, ego=ego), np.array([30]))
    # The ego faces north 10 m south of the agent: the agent is 10 m straight ahead, turned -90°.
    np.testing.assert_allclose(boxes.x_m, 10.0, atol=1e-9)
    np.testing.assert_allclose(boxes.y_m, 0.0, atol=1e-9)
    np.testing.assert_allclose(boxes.heading_rad, -np.pi / 2, atol=1e-12)


def test_collisions_and_ground_truth_exclusion() -> None:
    base = make_scenario(num_frames=101)
    x0 = float(base.ego.x_world_m[30])
    # A parked car on the ego's box centre at frame 30 (1.461 m ahead of the rear axle). The stationary
    # plan of anchor 30 sits on it at every step; the logged ego has left it (5 m ahead after 0.5 s), and
    # by anchor 40 the ego is past it.
    scenario = _only_agent(base, x0 + 1.461, 1.5)
    still = evaluate_planner([scenario], baseline_planner(stationary))
    assert still.collides.tolist() == [[True] * 6, [False] * 6]
    assert not still.gt_collides.any()
    rates = still.summary()["collision"]
    assert rates["max_1s"] == rates["max_3s"] == rates["avg_2s"] == pytest.approx(0.5)

    # make_scenario's pedestrian walks into the logged ego around frames 50-56: at anchor 40 the logged
    # future collides at t + 0.5 s, so the perfect constant-velocity plan collides there too, but that
    # step is not counted (UniAD's rule).
    cv = evaluate_planner([base], baseline_planner(constant_velocity))
    assert cv.gt_collides[1, 0] and cv.collides[1, 0]
    np.testing.assert_array_equal(cv.collides, cv.gt_collides)
    rates = cv.summary()["collision"]
    assert rates["max_1s"] == rates["max_2s"] == rates["max_3s"] == 0.0


def test_best_of_k_and_lookup() -> None:
    scenario = make_scenario(num_frames=101)
    truth = evaluate_planner([scenario], baseline_planner(constant_velocity))
    perfect = constant_velocity(scenario.ego, truth.anchor_frames)
    # Mode 0: 1 m to the left of the truth with weight 0.7; mode 1: the truth with weight 0.3.
    modes = np.stack([perfect + [0.0, 1.0], perfect], axis=1)
    weights = np.array([[0.7, 0.3], [0.7, 0.3]])
    planner = lookup_planner(["s-0000", "s-0000"], truth.anchor_frames, modes, weights)
    summary = evaluate_planner([scenario], planner).summary()
    assert summary["num_modes"] == 2
    assert summary["ade_m"]["mean"] == pytest.approx(1.0) and summary["fde_m"]["mean"] == pytest.approx(1.0)
    assert summary["min_ade_m"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert summary["min_fde_m"]["mean"] == pytest.approx(0.0, abs=1e-9)

    missing = lookup_planner(["s-0000"], truth.anchor_frames[:1], modes[:1], weights[:1])
    with pytest.raises(MetricInputError, match="scenario s-0000: no prediction for anchor frame 40"):
        evaluate_planner([scenario], missing)


def test_bad_planner_output() -> None:
    scenario = make_scenario(num_frames=101)
    with pytest.raises(MetricInputError, match=r"modes of shape \(2, 6, 2\), expected \(2, K, 6, 2\)"):
        evaluate_planner([scenario], lambda s, a, spec: (np.zeros((2, 6, 2)), np.ones((2, 1))))
    with pytest.raises(MetricInputError, match=r"mode weights of shape \(2,\), expected \(2, 1\)"):
        evaluate_planner([scenario], lambda s, a, spec: (np.zeros((2, 1, 6, 2)), np.ones(2)))
    with pytest.raises(MetricInputError, match="not finite|NaN|non-finite"):
        evaluate_planner([scenario], lambda s, a, spec: (np.full((2, 1, 6, 2), np.nan), np.ones((2, 1))))


def _with_ego_x(scenario, x_world_m: np.ndarray, y_world_m: np.ndarray | None = None):
    n = len(scenario.ego)
    ego = dataclasses.replace(scenario.ego, x_world_m=np.asarray(x_world_m, dtype=np.float64),
                              y_world_m=np.zeros(n) if y_world_m is None else np.asarray(y_world_m, dtype=np.float64))
    return dataclasses.replace(scenario, ego=ego)


def test_anchor_speed_from_the_last_half_second() -> None:
    scenario = make_scenario(num_frames=101)  # 10 m/s east
    np.testing.assert_allclose(anchor_speed_mps(scenario.ego, np.array([30, 40])), [10.0, 10.0])
    # 3-4-5 diagonal: 0.15 m east and 0.2 m north per 50 ms frame, 5 m/s; then standing still from frame 35 on.
    frames = np.minimum(np.arange(101), 35)
    moved = _with_ego_x(scenario, 0.15 * frames, 0.2 * frames)
    np.testing.assert_allclose(anchor_speed_mps(moved.ego, np.array([30, 40, 45, 50])), [5.0, 2.5, 0.0, 0.0],
                               atol=1e-12)
    # Only the frames t - 0.5 s and t count: a detour in between does not.
    detour = _with_ego_x(scenario, np.where(np.arange(101) == 25, 100.0, 0.5 * np.arange(101)))
    assert anchor_speed_mps(detour.ego, np.array([30]))[0] == pytest.approx(10.0)


def test_mode_choice_and_speed_split() -> None:
    # A standing scenario (speed 0) and a moving one (10 m/s). Mode 0 (weight 0.7): the truth shifted
    # 1 m left; mode 1 (0.3): the truth. The top-1 mode is 0, the best-of-K mode 1, accuracy 0.
    moving = make_scenario("moving", num_frames=101)
    standing = _with_ego_x(make_scenario("standing", num_frames=101), np.full(101, 5.0))
    truth = [evaluate_planner([s], baseline_planner(constant_velocity)) for s in (moving, standing)]
    anchors = truth[0].anchor_frames
    perfect = np.concatenate([constant_velocity(s.ego, anchors) for s in (moving, standing)])
    modes = np.stack([perfect + [0.0, 1.0], perfect], axis=1)
    weights = np.tile([0.7, 0.3], (4, 1))
    planner = lookup_planner(["moving", "moving", "standing", "standing"], np.tile(anchors, 2), modes, weights)
    scores = evaluate_planner([moving, standing], planner)
    assert scores.top1_mode.tolist() == [0, 0, 0, 0] and scores.best_mode.tolist() == [1, 1, 1, 1]
    assert scores.top1_mode.dtype == np.int64 and scores.best_mode.dtype == np.int64
    np.testing.assert_allclose(scores.speed_mps, [10.0, 10.0, 0.0, 0.0])
    summary = scores.summary()
    assert summary["mode_accuracy"] == 0.0
    assert summary["speed_split"] == {
        "stopped_below_mps": STOPPED_SPEED_MPS,
        "stopped": {"num_samples": 2, "ade_m": {"mean": pytest.approx(1.0), "std": pytest.approx(0.0, abs=1e-9)},
                    "fde_m": {"mean": pytest.approx(1.0), "std": pytest.approx(0.0, abs=1e-9)}},
        "moving": {"num_samples": 2, "ade_m": {"mean": pytest.approx(1.0), "std": pytest.approx(0.0, abs=1e-9)},
                   "fde_m": {"mean": pytest.approx(1.0), "std": pytest.approx(0.0, abs=1e-9)}}}
    # Swap the weights: the top-1 mode is the best one everywhere.
    swapped = evaluate_planner([moving, standing], lookup_planner(
        ["moving", "moving", "standing", "standing"], np.tile(anchors, 2), modes, weights[:, ::-1]))
    assert swapped.mode_accuracy() == 1.0 and swapped.top1_mode.tolist() == [1, 1, 1, 1]


def test_speed_split_closed_form_and_single_mode() -> None:
    # Stationary plan: 0 error while standing; 10 / 20 / 30 m at 1 / 2 / 3 s while driving at 10 m/s.
    moving = make_scenario("moving", num_frames=101)
    standing = _with_ego_x(make_scenario("standing", num_frames=101), np.full(101, 5.0))
    scores = evaluate_planner([standing, moving, moving], baseline_planner(stationary))
    assert scores.stopped.tolist() == [True, True, False, False, False, False]
    np.testing.assert_allclose(scores.ade_m, [0, 0, 20, 20, 20, 20], atol=1e-9)
    np.testing.assert_allclose(scores.fde_m, [0, 0, 30, 30, 30, 30], atol=1e-9)
    split = scores.summary()["speed_split"]
    assert split["stopped"]["num_samples"] == 2 and split["moving"]["num_samples"] == 4
    assert split["stopped"]["ade_m"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert split["moving"]["ade_m"]["mean"] == pytest.approx(20.0)
    assert split["moving"]["fde_m"]["mean"] == pytest.approx(30.0)
    assert scores.summary()["mode_accuracy"] is None  # K = 1
    only_moving = evaluate_planner([moving], baseline_planner(stationary)).speed_split()
    assert only_moving["stopped"] == {"num_samples": 0, "ade_m": None, "fde_m": None}


def test_samples_file_round_trip_and_bytes(tmp_path: Path) -> None:
    base = make_scenario(num_frames=101)
    scenario = _only_agent(base, float(base.ego.x_world_m[30]) + 1.461, 1.5)  # collides at anchor 30 (see above)
    scores = evaluate_planner([scenario, make_scenario("s-0001", num_frames=101, seed=1)], baseline_planner(stationary))
    reference = write_samples(tmp_path / "eval-samples.parquet", scores)
    data = (tmp_path / "eval-samples.parquet").read_bytes()
    assert reference == {"file": "eval-samples.parquet", "format": SAMPLES_FORMAT, "num_rows": 4,
                         "num_bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert samples_parquet_bytes(scores) == data  # deterministic bytes
    assert [p.name for p in tmp_path.iterdir()] == ["eval-samples.parquet"]  # no temp file left
    table = pq.read_table(tmp_path / "eval-samples.parquet")
    steps = [f"l2_step{k}_m" for k in range(1, 7)]
    assert table.column_names == ["scenario_id", "anchor_frame", *steps, "ade_m", "fde_m", "min_ade_m", "min_fde_m",
                                  "top1_mode", "best_mode", "speed_mps",
                                  *[f"collides_step{k}" for k in range(1, 7)],
                                  *[f"gt_collides_step{k}" for k in range(1, 7)]]
    assert table.column("scenario_id").to_pylist() == ["s-0000", "s-0000", "s-0001", "s-0001"]
    assert table.column("collides_step1").to_pylist() == [True, False, False, False]
    np.testing.assert_allclose(table.column("fde_m").to_numpy(), 30.0)
    ade = duckdb.sql(f"SELECT avg(ade_m) FROM '{tmp_path / 'eval-samples.parquet'}'").fetchall()[0][0]
    assert ade == pytest.approx(scores.summary()["ade_m"]["mean"])

    back = read_samples(tmp_path / "eval-samples.parquet", reference["sha256"])
    assert back.scenario_ids == scores.scenario_ids and (back.num_modes, back.step_s) == (1, 0.5)
    for name in ("anchor_frames", "top1_l2_m", "min_ade_m", "min_fde_m", "collides", "gt_collides", "top1_mode",
                 "best_mode", "speed_mps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(scores, name), err_msg=name)
    assert back.summary() == scores.summary()


def test_samples_file_refuses_stale_missing_and_foreign_files(tmp_path: Path) -> None:
    scores = evaluate_planner([make_scenario(num_frames=101)], baseline_planner(stationary))
    path = tmp_path / "eval-samples.parquet"
    reference = write_samples(path, scores)
    with pytest.raises(OutputDirError, match="sha256 differs"):
        read_samples(path, "0" * 64)
    with pytest.raises(OutputDirError, match="no per-sample file"):
        read_samples(tmp_path / "missing.parquet")
    path.write_bytes(b"not parquet")
    with pytest.raises(OutputDirError, match="unreadable Parquet"):
        read_samples(path)
    pq.write_table(pa.table({"scenario_id": ["a"]}), path)
    with pytest.raises(OutputDirError, match=f"not a {SAMPLES_FORMAT} file"):
        read_samples(path)
    assert reference["num_rows"] == 2
    assert samples_path(tmp_path / "eval.json") == tmp_path / "eval-samples.parquet"
    assert samples_path(tmp_path / "eval-epoch-003.json") == tmp_path / "eval-epoch-003-samples.parquet"


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 synthetic scenarios (64 samples in all), no raster cache: enough for the reference planners."""
    out = tmp_path_factory.mktemp("tiny-synth") / "synth"
    config = SyntheticConfig(num_scenarios=4, logs_per_part=1, val_every_n_logs=2)
    build_dataset(SyntheticSource(config), out, executor="sequential", progress=False)
    return out


def test_evaluate_reference_writes_the_samples_beside_eval_json(tiny_dataset: Path, tmp_path: Path) -> None:
    document = evaluate_reference("constant-velocity", tiny_dataset, split="all", out_dir=tmp_path / "cv")
    assert [p.name for p in directory_entries(tmp_path / "cv")] == ["eval-samples.parquet", "eval.json"]
    on_disk = json.loads((tmp_path / "cv" / "eval.json").read_text())
    assert on_disk == json.loads(json.dumps(document))
    data = (tmp_path / "cv" / "eval-samples.parquet").read_bytes()
    assert on_disk["samples"]["sha256"] == hashlib.sha256(data).hexdigest()
    assert on_disk["samples"]["num_rows"] == on_disk["num_samples"] == 64
    scores = read_samples(tmp_path / "cv" / "eval-samples.parquet", on_disk["samples"]["sha256"])
    assert json.loads(json.dumps(scores.summary())) == on_disk["metrics"]
    metrics = on_disk["metrics"]
    assert metrics["mode_accuracy"] is None  # one mode
    split = metrics["speed_split"]
    assert split["stopped"]["num_samples"] + split["moving"]["num_samples"] == 64
    # Scoring again gives the same bytes; without out_dir nothing is written and no samples are named.
    evaluate_reference("constant-velocity", tiny_dataset, split="all", out_dir=tmp_path / "again")
    assert (tmp_path / "again" / "eval-samples.parquet").read_bytes() == data
    assert "samples" not in evaluate_reference("constant-velocity", tiny_dataset, split="all")

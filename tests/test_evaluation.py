"""Scoring planners on scenarios: closed-form errors, agent boxes in the anchor frame, collisions
with the ground-truth exclusion, best-of-K, precomputed predictions, bad planner output."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from factories import make_scenario

from tiwm_bench.baselines import constant_velocity, stationary
from tiwm_bench.evaluation import baseline_planner, evaluate_planner, future_agent_boxes, lookup_planner
from tiwm_bench.metrics import MetricInputError
from tiwm_data.scenario import AgentTracks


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

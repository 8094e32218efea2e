"""Reference planners: closed-form plans, no leakage of future frames, vectorisation, scoring."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tiwm_bench.baselines import BASELINES, constant_velocity, get_baseline, stationary
from tiwm_data.errors import ConfigError, ScenarioError
from tiwm_data.samples import SampleSpec, future_poses_in_ego_frame_batch, sample_anchor_frames, wrap_angle_rad
from tiwm_data.scenario import EgoTrack

DT_S = 0.05  # 20 Hz
SPEC = SampleSpec()


def ego_from_poses(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray) -> EgoTrack:
    """An ego track with the given world poses; the dynamics fields are deliberately wrong (unused)."""
    n = len(x_m)
    return EgoTrack(
        timestamp_us=np.arange(n, dtype=np.int64) * 50_000,
        x_world_m=np.asarray(x_m, dtype=np.float64).copy(),
        y_world_m=np.asarray(y_m, dtype=np.float64).copy(),
        heading_world_rad=wrap_angle_rad(np.broadcast_to(heading_rad, (n,))).copy(),
        vx_body_mps=np.full(n, -99.0),
        vy_body_mps=np.full(n, 42.0),
        ax_body_mps2=np.zeros(n),
        ay_body_mps2=np.zeros(n),
        yaw_rate_radps=np.zeros(n),
    )


def straight_ego(num_frames: int, speed_mps: float, heading_rad: float, course_rad: float | None = None) -> EgoTrack:
    """Uniform straight motion along `course_rad` (default: the heading) from (1000, -500)."""
    course = heading_rad if course_rad is None else course_rad
    s = speed_mps * DT_S * np.arange(num_frames)
    return ego_from_poses(1000.0 + s * np.cos(course), -500.0 + s * np.sin(course), np.full(num_frames, heading_rad))


@pytest.mark.parametrize(
    "heading_rad", [0.0, np.pi / 2, 3 * np.pi / 4, -2.0, np.pi], ids=["east", "north", "nw", "ssw", "west"]
)
def test_constant_velocity_is_exact_on_uniform_straight_motion(heading_rad: float) -> None:
    ego = straight_ego(121, 8.0, heading_rad)
    anchors = sample_anchor_frames(len(ego))
    plan = constant_velocity(ego, anchors, SPEC)
    assert plan.shape == (anchors.size, 6, 2) and plan.dtype == np.float64
    expected_x = 8.0 * 0.5 * np.arange(1, 7)  # 4, 8, ..., 24 m straight ahead
    np.testing.assert_allclose(plan[..., 0], np.broadcast_to(expected_x, (anchors.size, 6)), atol=1e-9)
    np.testing.assert_allclose(plan[..., 1], 0.0, atol=1e-9)
    target = future_poses_in_ego_frame_batch(ego, anchors, SPEC)[..., :2]
    np.testing.assert_allclose(plan, target, atol=1e-9)


def test_constant_velocity_in_the_ego_frame_keeps_sideways_motion() -> None:
    # Heading east but moving north-east (crabbing): 1 m/s forward and 1 m/s left in the ego frame.
    ego = straight_ego(61, np.sqrt(2.0), 0.0, course_rad=np.pi / 4)
    plan = constant_velocity(ego, np.array([10, 40]), SPEC)
    np.testing.assert_allclose(plan[0], np.outer(0.5 * np.arange(1, 7), [1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(plan[1], plan[0], atol=1e-12)


def test_constant_velocity_uses_only_frames_t_and_t_minus_half_a_second() -> None:
    rng = np.random.default_rng(3)
    n = 120
    ego = ego_from_poses(np.cumsum(rng.uniform(0, 1, n)), np.cumsum(rng.normal(0, 0.2, n)), rng.uniform(-3, 3, n))
    t = 50
    plan = constant_velocity(ego, np.array([t]), SPEC)[0]
    # Hand computation: the displacement over 0.5 s rotated into the frame at t, repeated k times.
    dx, dy = ego.x_world_m[t] - ego.x_world_m[t - 10], ego.y_world_m[t] - ego.y_world_m[t - 10]
    h = ego.heading_world_rad[t]
    step = np.array([np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy])
    np.testing.assert_allclose(plan, np.arange(1, 7)[:, None] * step, atol=1e-12)

    # Frames after t (the future), and frames strictly between t-10 and t, do not matter.
    touched = dataclasses.replace(
        ego,
        x_world_m=ego.x_world_m.copy(), y_world_m=ego.y_world_m.copy(),
        heading_world_rad=ego.heading_world_rad.copy(), vx_body_mps=ego.vx_body_mps + 5.0,
    )
    for frames in (slice(t + 1, None), slice(t - 9, t)):
        touched.x_world_m[frames] += 100.0
        touched.y_world_m[frames] -= 50.0
        touched.heading_world_rad[frames] = 1.0
    np.testing.assert_array_equal(constant_velocity(touched, np.array([t]), SPEC)[0], plan)
    # ... while the pose 0.5 s before t does.
    touched.x_world_m[t - 10] += 1.0
    assert not np.allclose(constant_velocity(touched, np.array([t]), SPEC)[0], plan)


def test_constant_velocity_needs_no_future() -> None:
    ego = straight_ego(11, 10.0, 0.0)  # frames 0..10: an anchor at the very last frame
    np.testing.assert_allclose(constant_velocity(ego, np.array([10]), SPEC)[0, -1], [30.0, 0.0], atol=1e-9)


def test_vectorised_equals_one_anchor_at_a_time() -> None:
    rng = np.random.default_rng(7)
    n = 200
    ego = ego_from_poses(np.cumsum(rng.uniform(0, 1, n)), np.cumsum(rng.normal(0, 0.3, n)), rng.uniform(-3, 3, n))
    anchors = np.array([10, 11, 57, 199, 30])
    batch = constant_velocity(ego, anchors, SPEC)
    for row, anchor in enumerate(anchors):
        np.testing.assert_array_equal(batch[row], constant_velocity(ego, np.array([anchor]), SPEC)[0])
    assert constant_velocity(ego, np.zeros(0, dtype=np.int64), SPEC).shape == (0, 6, 2)


def test_spec_sets_step_and_number_of_points() -> None:
    ego = straight_ego(100, 10.0, 0.0)
    spec = SampleSpec(history_frames=3, future_steps=8, step_s=0.25)
    plan = constant_velocity(ego, np.array([20]), spec)
    np.testing.assert_allclose(plan[0, :, 0], 2.5 * np.arange(1, 9), atol=1e-9)
    assert stationary(ego, np.array([20, 21]), spec).shape == (2, 8, 2)


@pytest.mark.parametrize("baseline", [constant_velocity, stationary], ids=["constant-velocity", "stationary"])
def test_anchor_off_the_track(baseline) -> None:
    ego = straight_ego(50, 10.0, 0.0)
    with pytest.raises(ScenarioError, match=r"anchors: frame 50 is outside \[\d+, 50\)"):
        baseline(ego, np.array([20, 50]), SPEC)
    with pytest.raises(ScenarioError, match="anchors: frame -1 is outside"):
        baseline(ego, np.array([-1]), SPEC)


def test_constant_velocity_needs_half_a_second_of_history() -> None:
    ego = straight_ego(50, 10.0, 0.0)
    with pytest.raises(ScenarioError, match=r"anchors: frame 9 is outside \[10, 50\)"):
        constant_velocity(ego, np.array([9]), SPEC)


def test_stationary_is_zeros() -> None:
    ego = straight_ego(50, 10.0, 1.0)
    plan = stationary(ego, np.array([0, 10, 49]), SPEC)
    assert plan.shape == (3, 6, 2) and not plan.any()


def test_registry() -> None:
    assert BASELINES == {"constant-velocity": constant_velocity, "stationary": stationary}
    assert get_baseline("stationary") is stationary
    with pytest.raises(ConfigError, match="baseline: unknown name 'mlp'; known: constant-velocity, stationary"):
        get_baseline("mlp")

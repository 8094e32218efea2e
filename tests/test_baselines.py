"""Reference planners: closed-form plans, no leakage of future frames, frame invariance, vectorisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from factories import ego_track, straight_ego

from tiwm_bench.planners.baselines import (
    BASELINE_NAMES,
    BASELINES,
    FITTED_BASELINES,
    constant_acceleration,
    constant_velocity,
    fit_mean_trajectory,
    get_baseline,
    linear_fit,
    mean_trajectory,
    stationary,
)
from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.dataset.samples import SampleSpec, future_poses_in_ego_frame_batch, sample_anchor_frames
from tiwm_data.dataset.scenario import EgoTrack

DT_S = 0.05  # 20 Hz
SPEC = SampleSpec()
MEAN_XY_M = np.array([[2.0, 0.1], [4.1, 0.3], [6.0, 0.6], [7.8, 1.0], [9.5, 1.5], [11.0, 2.1]])
# Every baseline, the fitted one with a fixed mean; ids are the registry names.
ALL_BASELINES = {**BASELINES, "mean-trajectory": mean_trajectory(MEAN_XY_M)}


#: Body velocities no planner may read (the planners plan from poses only): deliberately wrong.
WRONG_VELOCITY = {"vx_mps": -99.0, "vy_mps": 42.0}
#: These tests' straight tracks start at (1000, -500), far from the origin, with WRONG_VELOCITY.
AWAY = {"x0_m": 1000.0, "y0_m": -500.0, **WRONG_VELOCITY}


@pytest.mark.parametrize(
    "heading_rad", [0.0, np.pi / 2, 3 * np.pi / 4, -2.0, np.pi], ids=["east", "north", "nw", "ssw", "west"]
)
def test_constant_velocity_is_exact_on_uniform_straight_motion(heading_rad: float) -> None:
    ego = straight_ego(121, 8.0, heading_rad, **AWAY)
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
    ego = straight_ego(61, np.sqrt(2.0), 0.0, course_rad=np.pi / 4, **AWAY)
    plan = constant_velocity(ego, np.array([10, 40]), SPEC)
    np.testing.assert_allclose(plan[0], np.outer(0.5 * np.arange(1, 7), [1.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(plan[1], plan[0], atol=1e-12)


def _random_ego(seed: int, n: int = 120) -> EgoTrack:
    """A random walk with random headings: no baseline is exact on it."""
    rng = np.random.default_rng(seed)
    return ego_track(np.cumsum(rng.uniform(0, 1, n)), np.cumsum(rng.normal(0, 0.2, n)), rng.uniform(-3, 3, n),
                     **WRONG_VELOCITY)


def test_constant_velocity_uses_only_frames_t_and_t_minus_half_a_second() -> None:
    ego = _random_ego(3)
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
    ego = straight_ego(11, 10.0, 0.0, **AWAY)  # frames 0..10: an anchor at the very last frame
    np.testing.assert_allclose(constant_velocity(ego, np.array([10]), SPEC)[0, -1], [30.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("name", sorted(ALL_BASELINES))
def test_vectorised_equals_one_anchor_at_a_time(name: str) -> None:
    baseline = ALL_BASELINES[name]
    rng = np.random.default_rng(7)
    n = 200
    ego = ego_track(np.cumsum(rng.uniform(0, 1, n)), np.cumsum(rng.normal(0, 0.3, n)), rng.uniform(-3, 3, n),
                    **WRONG_VELOCITY)
    anchors = np.array([30, 31, 57, 199, 30])
    batch = baseline(ego, anchors, SPEC)
    assert batch.shape == (5, 6, 2) and batch.dtype == np.float64
    for row, anchor in enumerate(anchors):
        np.testing.assert_array_equal(batch[row], baseline(ego, np.array([anchor]), SPEC)[0])
    assert baseline(ego, np.zeros(0, dtype=np.int64), SPEC).shape == (0, 6, 2)


def test_spec_sets_step_and_number_of_points() -> None:
    ego = straight_ego(100, 10.0, 0.0, **AWAY)
    spec = SampleSpec(history_frames=3, future_steps=8, step_s=0.25)
    plan = constant_velocity(ego, np.array([20]), spec)
    np.testing.assert_allclose(plan[0, :, 0], 2.5 * np.arange(1, 9), atol=1e-9)
    assert stationary(ego, np.array([20, 21]), spec).shape == (2, 8, 2)


@pytest.mark.parametrize("name", sorted(ALL_BASELINES))
def test_anchor_off_the_track(name: str) -> None:
    baseline = ALL_BASELINES[name]
    ego = straight_ego(50, 10.0, 0.0, **AWAY)
    with pytest.raises(ScenarioError, match=r"anchors: frame 50 is outside \[\d+, 50\)"):
        baseline(ego, np.array([30, 50]), SPEC)
    with pytest.raises(ScenarioError, match="anchors: frame -1 is outside"):
        baseline(ego, np.array([-1]), SPEC)


def test_constant_velocity_needs_half_a_second_of_history() -> None:
    ego = straight_ego(50, 10.0, 0.0, **AWAY)
    with pytest.raises(ScenarioError, match=r"anchors: frame 9 is outside \[10, 50\)"):
        constant_velocity(ego, np.array([9]), SPEC)


def test_stationary_is_zeros() -> None:
    ego = straight_ego(50, 10.0, 1.0, **AWAY)
    plan = stationary(ego, np.array([0, 10, 49]), SPEC)
    assert plan.shape == (3, 6, 2) and not plan.any()


def test_registry() -> None:
    assert {"constant-velocity": constant_velocity, "constant-acceleration": constant_acceleration,
                         "linear-fit": linear_fit, "stationary": stationary} == BASELINES
    assert list(FITTED_BASELINES) == ["mean-trajectory"]
    fitted = FITTED_BASELINES["mean-trajectory"]
    assert fitted.fit is fit_mean_trajectory and fitted.build is mean_trajectory
    assert fitted.parameters_name == "mean_xy_m"
    assert BASELINE_NAMES == ("constant-acceleration", "constant-velocity", "linear-fit", "mean-trajectory",
                              "stationary")
    assert get_baseline("stationary") is stationary
    with pytest.raises(ConfigError, match="baseline: unknown name 'mlp'; known: constant-acceleration, "
                                          "constant-velocity, linear-fit, mean-trajectory, stationary"):
        get_baseline("mlp")
    with pytest.raises(ConfigError, match="'mean-trajectory' is fitted on the training split"):
        get_baseline("mean-trajectory")


# --- constant acceleration -----------------------------------------------------------------------

def along_track_ego(s_m: np.ndarray, heading_rad: float) -> EgoTrack:
    """Motion along a straight line at `heading_rad` from (1000, -500); s_m (num_frames,) is the distance."""
    s = np.asarray(s_m, dtype=np.float64)
    return ego_track(1000.0 + s * np.cos(heading_rad), -500.0 + s * np.sin(heading_rad),
                     np.full(s.size, heading_rad), **WRONG_VELOCITY)


@pytest.mark.parametrize(
    "heading_rad", [0.0, np.pi / 2, 3 * np.pi / 4, -2.0, np.pi], ids=["east", "north", "nw", "ssw", "west"]
)
def test_constant_acceleration_is_exact_on_uniform_acceleration(heading_rad: float) -> None:
    t_s = DT_S * np.arange(121)
    ego = along_track_ego(3.0 * t_s + 0.5 * 1.5 * t_s**2, heading_rad)  # 3 m/s at frame 0, +1.5 m/s²
    anchors = sample_anchor_frames(len(ego))
    plan = constant_acceleration(ego, anchors, SPEC)
    assert plan.shape == (anchors.size, 6, 2) and plan.dtype == np.float64
    # At frame 30 (1.5 s): v = 3 + 1.5·1.5 = 5.25 m/s, so x = 5.25 τ + 0.75 τ².
    tau_s = 0.5 * np.arange(1, 7)
    np.testing.assert_allclose(plan[0, :, 0], 5.25 * tau_s + 0.75 * tau_s**2, atol=1e-9)
    np.testing.assert_allclose(plan[..., 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(plan, future_poses_in_ego_frame_batch(ego, anchors, SPEC)[..., :2], atol=1e-9)


def braking_ego(anchor: int, num_frames: int = 121, heading_rad: float = 2.5) -> EgoTrack:
    """6 m/s at `anchor`, braking at 4 m/s² until it stops 1.5 s later, 36 / 8 = 4.5 m on, and stays."""
    tau_s = DT_S * (np.arange(num_frames) - anchor)
    return along_track_ego(np.where(tau_s < 1.5, 6.0 * tau_s - 2.0 * tau_s**2, 4.5), heading_rad)


def test_constant_acceleration_stops_instead_of_reversing() -> None:
    ego = braking_ego(40)
    plan = constant_acceleration(ego, np.array([40]), SPEC)[0]
    # The parabola 6 τ - 2 τ² would come back to 4, 2.5 and 0 m at 2, 2.5 and 3 s.
    np.testing.assert_allclose(plan[:, 0], [2.5, 4.0, 4.5, 4.5, 4.5, 4.5], atol=1e-9)
    np.testing.assert_allclose(plan[:, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(plan, future_poses_in_ego_frame_batch(ego, np.array([40]), SPEC)[0, :, :2],
                               atol=1e-9)


def test_constant_acceleration_never_goes_backwards() -> None:
    ego = braking_ego(40)
    anchors = np.arange(20, 121)  # before, across and after the stop at frame 70
    plan = constant_acceleration(ego, anchors, SPEC)
    assert (plan[..., 0] >= -1e-9).all() and (np.diff(plan[..., 0], axis=1) >= -1e-9).all()
    np.testing.assert_allclose(plan[..., 1], 0.0, atol=1e-9)
    # 0.5 s after the stop (anchor frame 90 of a track stopping at frame 80): the parabola through
    # 4.0, 4.5, 4.5 m backs up at 0.5 m/s (v = (p2 - 4 p1) / 2h with p1 = 0, p2 = -0.5 m); the plan stays.
    stopped = braking_ego(50)
    np.testing.assert_array_equal(constant_acceleration(stopped, np.array([90]), SPEC), 0.0)


def test_constant_acceleration_from_rest_at_the_anchor_stays() -> None:
    # Came to a stop exactly at t (s = -2 τ² before it): v = 0, a = -4 m/s²; the parabola would back up.
    tau_s = DT_S * (np.arange(61) - 40)
    ego = along_track_ego(np.where(tau_s < 0, -2.0 * tau_s**2, 0.0), 0.3)
    np.testing.assert_allclose(constant_acceleration(ego, np.array([40]), SPEC), 0.0, atol=1e-9)


def test_constant_acceleration_uses_only_frames_t_t_minus_half_and_one_second() -> None:
    ego = _random_ego(2)
    t = 50
    plan = constant_acceleration(ego, np.array([t]), SPEC)[0]
    h = ego.heading_world_rad[t]

    def ego_xy(frame: int) -> np.ndarray:
        dx, dy = ego.x_world_m[frame] - ego.x_world_m[t], ego.y_world_m[frame] - ego.y_world_m[t]
        return np.array([np.cos(h) * dx + np.sin(h) * dy, -np.sin(h) * dx + np.cos(h) * dy])

    # Hand computation: backward differences of the poses at t-1 s, t-0.5 s, t. This history brakes
    # (v_x > 0 > a_x) to a stop within 1 s, so the plan holds from the second point on.
    p1, p2 = ego_xy(t - 10), ego_xy(t - 20)
    v, a = (p2 - 4 * p1) / 1.0, (p2 - 2 * p1) / 0.25
    stop_s = v[0] / -a[0]
    assert v[0] > 0 > a[0] and 0.5 < stop_s < 1.0
    tau_s = np.minimum(np.arange(1, 7) * 0.5, stop_s)
    np.testing.assert_allclose(plan, v * tau_s[:, None] + 0.5 * a * tau_s[:, None] ** 2, atol=1e-9)
    np.testing.assert_array_equal(plan[2:], np.broadcast_to(plan[1], (4, 2)))

    touched = dataclasses.replace(ego, x_world_m=ego.x_world_m.copy(), y_world_m=ego.y_world_m.copy(),
                                  heading_world_rad=ego.heading_world_rad.copy())
    for frames in (slice(t + 1, None), slice(t - 9, t), slice(t - 19, t - 10), slice(0, t - 20)):
        touched.x_world_m[frames] += 100.0
        touched.heading_world_rad[frames] = 1.0
    np.testing.assert_array_equal(constant_acceleration(touched, np.array([t]), SPEC)[0], plan)
    touched.y_world_m[t - 20] += 1.0
    assert not np.allclose(constant_acceleration(touched, np.array([t]), SPEC)[0], plan)


def test_constant_acceleration_needs_one_second_of_history() -> None:
    ego = straight_ego(50, 10.0, 0.0, **AWAY)
    with pytest.raises(ScenarioError, match=r"anchors: frame 19 is outside \[20, 50\)"):
        constant_acceleration(ego, np.array([19]), SPEC)


# --- linear fit ----------------------------------------------------------------------------------

@pytest.mark.parametrize("course_rad", [0.0, np.pi / 4, -2.0], ids=["ahead", "crabbing-left", "crabbing-back"])
def test_linear_fit_equals_constant_velocity_on_uniform_motion(course_rad: float) -> None:
    ego = straight_ego(121, 8.0, 0.4, course_rad=0.4 + course_rad, **AWAY)
    anchors = sample_anchor_frames(len(ego))
    np.testing.assert_allclose(linear_fit(ego, anchors, SPEC), constant_velocity(ego, anchors, SPEC), atol=1e-9)
    np.testing.assert_allclose(linear_fit(ego, anchors, SPEC), future_poses_in_ego_frame_batch(ego, anchors)[..., :2],
                               atol=1e-9)


def test_linear_fit_by_hand_on_a_noisy_history() -> None:
    # History in the ego frame at t (frame 30): (-6.1, 0.1) at -1.5 s, (-4.0, 0.1) at -1 s, (-1.7, 0.2)
    # at -0.5 s, (0, 0) at t. Through the origin: v = Σ τ p / Σ τ², Σ τ² = 2.25 + 1 + 0.25 = 3.5,
    # v_x = (9.15 + 4.0 + 0.85) / 3.5 = 4.0 m/s, v_y = -(0.15 + 0.1 + 0.1) / 3.5 = -0.1 m/s.
    history_xy = np.array([[-6.1, 0.1], [-4.0, 0.1], [-1.7, 0.2], [0.0, 0.0]])
    heading_t, origin = 0.7, np.array([300.0, 200.0])
    rng = np.random.default_rng(11)
    x, y, heading = rng.uniform(-50, 50, 61), rng.uniform(-50, 50, 61), rng.uniform(-3, 3, 61)  # other frames: noise
    rotation = np.array([[np.cos(heading_t), -np.sin(heading_t)], [np.sin(heading_t), np.cos(heading_t)]])
    world_xy = origin + history_xy @ rotation.T
    x[[0, 10, 20, 30]], y[[0, 10, 20, 30]] = world_xy[:, 0], world_xy[:, 1]
    heading[30] = heading_t
    ego = ego_track(x, y, heading, **WRONG_VELOCITY)
    expected = np.arange(1, 7)[:, None] * 0.5 * np.array([4.0, -0.1])  # (2, -0.05) ... (12, -0.3)
    np.testing.assert_allclose(linear_fit(ego, np.array([30]), SPEC)[0], expected, atol=1e-9)
    # Not the constant-velocity plan (last step 1.7 m in 0.5 s), nor a fit with an intercept.
    assert not np.allclose(constant_velocity(ego, np.array([30]), SPEC)[0], expected)
    tau_s = np.array([-1.5, -1.0, -0.5, 0.0])
    slope, intercept = np.polyfit(tau_s, history_xy[:, 0], 1)
    assert not np.allclose(intercept + slope * 0.5 * np.arange(1, 7), expected[:, 0])


def test_linear_fit_spec_and_history() -> None:
    ego = straight_ego(100, 10.0, 0.0, **AWAY)
    spec = SampleSpec(history_frames=3, future_steps=8, step_s=0.25)
    np.testing.assert_allclose(linear_fit(ego, np.array([10]), spec)[0, :, 0], 2.5 * np.arange(1, 9), atol=1e-9)
    np.testing.assert_allclose(constant_acceleration(ego, np.array([10]), spec)[0, :, 0], 2.5 * np.arange(1, 9),
                               atol=1e-9)
    with pytest.raises(ScenarioError, match=r"anchors: frame 29 is outside \[30, 100\)"):
        linear_fit(ego, np.array([29]), SPEC)
    with pytest.raises(ConfigError, match="history_frames >= 2"):
        linear_fit(ego, np.array([29]), SampleSpec(history_frames=1))


# --- mean trajectory -----------------------------------------------------------------------------

def test_fit_mean_trajectory_by_hand() -> None:
    targets = np.zeros((3, 6, 2), dtype=np.float32)
    targets[:, :, 0] = np.array([[1.0], [2.0], [6.0]]) * np.arange(1, 7)  # 1, 2 and 6 m per step ahead
    targets[2, :, 1] = 3.0
    mean = fit_mean_trajectory(targets)
    assert mean.shape == (6, 2) and mean.dtype == np.float64
    np.testing.assert_allclose(mean, np.stack([3.0 * np.arange(1, 7), np.full(6, 1.0)], axis=1), atol=1e-12)
    for bad in (np.zeros((0, 6, 2)), np.zeros((4, 6, 3)), np.zeros((6, 2)), np.full((1, 6, 2), np.nan)):
        with pytest.raises(ConfigError, match="mean trajectory: targets"):
            fit_mean_trajectory(bad)


def test_mean_trajectory_plans_the_mean_for_every_anchor() -> None:
    mean = MEAN_XY_M.copy()
    baseline = mean_trajectory(mean)
    mean[:] = 0.0  # the baseline keeps its own copy
    for ego in (straight_ego(50, 10.0, 1.0, **AWAY), straight_ego(80, 0.0, -2.0, **AWAY)):
        plan = baseline(ego, np.array([0, 12, 49]), SPEC)
        assert plan.shape == (3, 6, 2) and plan.dtype == np.float64
        np.testing.assert_array_equal(plan, np.broadcast_to(MEAN_XY_M, (3, 6, 2)))
    plan[0, 0, 0] = 99.0  # a plan is the caller's to change
    np.testing.assert_array_equal(baseline(ego, np.array([0]), SPEC)[0], MEAN_XY_M)
    with pytest.raises(ConfigError, match="fitted for 6 future steps, asked for 8"):
        baseline(ego, np.array([0]), SampleSpec(future_steps=8))
    for bad in (np.zeros((6, 3)), np.zeros(12), np.zeros((0, 2)), np.full((6, 2), np.inf)):
        with pytest.raises(ConfigError, match="mean trajectory: mean_xy_m must be finite"):
            mean_trajectory(bad)


# --- every baseline ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(ALL_BASELINES))
@pytest.mark.parametrize("angle_rad", [0.3, np.pi / 2, -2.5, np.pi])
def test_plans_do_not_depend_on_the_world_frame(name: str, angle_rad: float) -> None:
    baseline = ALL_BASELINES[name]
    rng = np.random.default_rng(13)
    n = 150
    heading = np.cumsum(rng.normal(0, 0.02, n)) + 0.5
    speed = np.clip(8.0 + np.cumsum(rng.normal(0, 0.2, n)), 0, None)  # accelerating and braking
    x, y = np.cumsum(speed * DT_S * np.cos(heading)), np.cumsum(speed * DT_S * np.sin(heading))
    ego = ego_track(x, y, heading, **WRONG_VELOCITY)
    # The same drive with the world rotated by angle_rad about (-300, 700) and shifted by (40, -25).
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    moved = ego_track(-300.0 + c * (x + 300.0) - s * (y - 700.0) + 40.0,
                      700.0 + s * (x + 300.0) + c * (y - 700.0) - 25.0, heading + angle_rad, **WRONG_VELOCITY)
    anchors = np.arange(30, n, 7)
    plan = baseline(ego, anchors, SPEC)
    if name != "stationary":
        assert np.abs(plan).max() > 1.0
    np.testing.assert_allclose(baseline(moved, anchors, SPEC), plan, atol=1e-8)

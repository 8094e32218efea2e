"""Sample anchors and ego-frame future poses, with closed-form cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from factories import circle_ego, ego_track, straight_ego

from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.samples import (
    SampleSpec,
    future_frame_indices,
    future_poses_in_ego_frame,
    future_poses_in_ego_frame_batch,
    history_frame_indices,
    sample_anchor_frames,
)

# ---------------------------------------------------------------------------------------------
# SampleSpec


def test_default_spec_derives_frame_counts() -> None:
    spec = SampleSpec()
    assert (spec.step_frames, spec.stride_frames) == (10, 10)
    assert (spec.history_span_frames, spec.future_span_frames) == (30, 60)
    assert spec.future_horizon_s == pytest.approx(3.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"step_s": 0.51},
        {"stride_s": 0.0},
        {"step_s": -0.5},
        {"step_s": float("nan")},
        {"history_frames": 0},
        {"future_steps": -1},
        {"history_frames": True},
        {"frame_interval_us": 0},
        {"stride_s": 0.025},
    ],
    ids=["step-not-multiple", "stride-zero", "step-negative", "step-nan", "no-history", "negative-future",
         "bool-history", "zero-interval", "stride-half-frame"],
)
def test_invalid_spec_raises_config_error(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        SampleSpec(**kwargs)


def test_spec_is_frozen() -> None:
    with pytest.raises(AttributeError):
        SampleSpec().step_s = 1.0  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------
# Anchors


def test_twelve_second_scenario_has_sixteen_samples() -> None:
    anchors = sample_anchor_frames(241)
    assert anchors.dtype == np.int64
    np.testing.assert_array_equal(anchors, np.arange(30, 181, 10))
    assert len(anchors) == 16


@pytest.mark.parametrize(
    ("num_frames", "expected"),
    [(91, [30]), (90, []), (100, [30]), (101, [30, 40]), (0, []), (1, [])],
    ids=["exactly-one", "one-frame-short", "one-plus-nine", "two", "empty", "single-frame"],
)
def test_anchor_edges(num_frames: int, expected: list[int]) -> None:
    np.testing.assert_array_equal(sample_anchor_frames(num_frames), expected)


def test_anchors_follow_the_stride_grid_from_the_first_full_history() -> None:
    spec = SampleSpec(stride_s=1.0)
    np.testing.assert_array_equal(sample_anchor_frames(241, spec), np.arange(30, 181, 20))


def test_every_anchor_window_is_inside_the_scenario() -> None:
    spec = SampleSpec(history_frames=3, future_steps=4, step_s=0.25, stride_s=0.15)
    for num_frames in range(0, 120):
        for anchor in sample_anchor_frames(num_frames, spec):
            assert history_frame_indices(anchor, spec)[0] >= 0
            assert future_frame_indices(anchor, spec)[-1] <= num_frames - 1


def test_negative_frame_count_is_rejected() -> None:
    with pytest.raises(ScenarioError):
        sample_anchor_frames(-1)


def test_history_and_future_frame_indices() -> None:
    np.testing.assert_array_equal(history_frame_indices(30), [0, 10, 20, 30])
    np.testing.assert_array_equal(future_frame_indices(30), [40, 50, 60, 70, 80, 90])


# ---------------------------------------------------------------------------------------------
# Future poses in the ego frame


def test_wrap_angle_maps_to_half_open_interval() -> None:
    np.testing.assert_allclose(
        wrap_angle_rad(np.array([0.0, math.pi, -math.pi, 3 * math.pi, -0.5, 2 * math.pi + 0.5])),
        [0.0, math.pi, math.pi, math.pi, -0.5, 0.5],
    )


@pytest.mark.parametrize("heading_rad", [0.0, math.pi / 2, -2.5, math.pi], ids=["east", "north", "sw", "west"])
def test_straight_line_is_straight_ahead_in_every_world_heading(heading_rad: float) -> None:
    ego = straight_ego(241, 10.0, heading_rad, x0_m=1000.0, y0_m=-500.0)
    poses = future_poses_in_ego_frame(ego, 100)
    assert poses.shape == (6, 3)
    np.testing.assert_allclose(poses[:, 0], [5, 10, 15, 20, 25, 30], atol=1e-9)
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-9)


def test_motion_along_world_x_while_facing_north_is_to_the_right() -> None:
    n = 241
    x = 0.5 * np.arange(n)  # 10 m/s along world +x
    ego = ego_track(x, np.zeros(n), math.pi / 2)
    poses = future_poses_in_ego_frame(ego, 30)
    np.testing.assert_allclose(poses[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(poses[:, 1], [-5, -10, -15, -20, -25, -30], atol=1e-9)
    np.testing.assert_allclose(poses[:, 2], 0.0, atol=1e-12)


def test_rotation_by_90_degrees_of_the_world_changes_nothing() -> None:
    n = 241
    ego = circle_ego(n, 20.0, 0.4)
    rotated = ego_track(-ego.y_world_m, ego.x_world_m, ego.heading_world_rad + math.pi / 2)
    np.testing.assert_allclose(future_poses_in_ego_frame(ego, 50), future_poses_in_ego_frame(rotated, 50), atol=1e-9)


@pytest.mark.parametrize("yaw_rate_radps", [0.5, -0.5, 1.5], ids=["left", "right", "left-wraps"])
def test_circle_has_closed_form_future(yaw_rate_radps: float) -> None:
    radius_m = 8.0
    ego = circle_ego(241, radius_m, yaw_rate_radps)
    poses = future_poses_in_ego_frame(ego, 70)
    # On a circle, the pose s seconds ahead is the same in the ego frame wherever you start.
    # For yaw_rate < 0 the track is the mirror image (y -> -y), and radius_m * (1 - cos) flips sign.
    s = 0.5 * np.arange(1, 7)
    angle = yaw_rate_radps * s
    np.testing.assert_allclose(poses[:, 0], radius_m * np.sin(np.abs(angle)), atol=1e-9)
    np.testing.assert_allclose(poses[:, 1], np.sign(yaw_rate_radps) * radius_m * (1 - np.cos(angle)), atol=1e-9)
    np.testing.assert_allclose(poses[:, 2], wrap_angle_rad(angle), atol=1e-9)
    assert np.all((poses[:, 2] > -math.pi) & (poses[:, 2] <= math.pi))


def test_batch_equals_single_anchor_calls() -> None:
    ego = circle_ego(241, 15.0, 0.3)
    anchors = sample_anchor_frames(241)
    batch = future_poses_in_ego_frame_batch(ego, anchors)
    assert batch.shape == (16, 6, 3)
    for k, anchor in enumerate(anchors):
        np.testing.assert_array_equal(batch[k], future_poses_in_ego_frame(ego, int(anchor)))


@pytest.mark.parametrize("anchor", [181, 240, -1], ids=["future-leaves", "last-frame", "negative"])
def test_anchor_whose_future_leaves_the_track_is_rejected(anchor: int) -> None:
    with pytest.raises(ScenarioError, match="anchor frame"):
        future_poses_in_ego_frame(straight_ego(241, 5.0, 0.0), anchor)


def test_last_valid_anchor_is_accepted() -> None:
    poses = future_poses_in_ego_frame(straight_ego(241, 5.0, 0.0), 180)
    assert poses[-1, 0] == pytest.approx(15.0)

"""stats.kinematics: the rear axle's motion against the logged heading, on tracks with known slip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from factories import circle_ego, ego_track, straight_ego

from tiwm_data.stats.kinematics import SLIP_LIMIT_RAD, WALKING_PACE_MPS, is_slipping, rear_axle_slip


@pytest.mark.parametrize(("radius_m", "yaw_rate_radps"), [(15.0, 0.5), (15.0, -0.5), (150.0, 0.05)],
                         ids=["left", "right", "gentle"])
def test_a_rear_axle_on_a_circle_does_not_slip(radius_m: float, yaw_rate_radps: float) -> None:
    # a chord of an arc of constant curvature lies along the heading at its middle
    slip = rear_axle_slip(circle_ego(121, radius_m=radius_m, yaw_rate_radps=yaw_rate_radps))
    assert slip.slip_rad.size == 121 - slip.span_frames
    np.testing.assert_allclose(slip.slip_rad, 0.0, atol=1e-9)
    np.testing.assert_allclose(slip.implied_vy_mps, slip.logged_vy_mps, atol=1e-8)
    assert not is_slipping(slip)


def test_a_point_ahead_of_the_axle_slips_by_the_angle_it_sees_the_centre_at() -> None:
    # the box centre, 1.461 m ahead of a rear axle on a 15 m circle, moves at atan(1.461 / 15) to the
    # heading, towards the inside of the turn (left for a left turn)
    ego = circle_ego(121, radius_m=15.0, yaw_rate_radps=0.5)
    centre = ego_track(ego.x_world_m + 1.461 * np.cos(ego.heading_world_rad),
                       ego.y_world_m + 1.461 * np.sin(ego.heading_world_rad), ego.heading_world_rad,
                       vx_mps=ego.vx_body_mps)
    slip = rear_axle_slip(centre)
    np.testing.assert_allclose(slip.slip_rad, math.atan2(1.461, 15.0), atol=1e-9)
    np.testing.assert_allclose(slip.implied_vy_mps - slip.logged_vy_mps, slip.speed_mps * math.sin(slip.slip_rad[0]))
    assert math.atan2(1.461, 15.0) > SLIP_LIMIT_RAD and is_slipping(slip)


def test_reversing_compares_with_the_rear_of_the_car() -> None:
    backwards = straight_ego(61, speed_mps=3.0, heading_rad=0.4, course_rad=0.4 + math.pi, vx_mps=-3.0)
    np.testing.assert_allclose(rear_axle_slip(backwards).slip_rad, 0.0, atol=1e-9)


def test_spans_below_walking_pace_and_short_tracks_are_left_out() -> None:
    assert rear_axle_slip(straight_ego(61, speed_mps=0.9 * WALKING_PACE_MPS, heading_rad=1.0,
                                       course_rad=0.0)).slip_rad.size == 0
    short = rear_axle_slip(straight_ego(10, speed_mps=10.0))
    assert short.slip_rad.size == 0 and short.span_frames == 10 and not is_slipping(short)


def test_a_track_slips_only_when_more_than_a_share_of_its_spans_do() -> None:
    ego = straight_ego(311, speed_mps=10.0)  # 300 spans
    heading = ego.heading_world_rad.copy()
    heading[150:153] = 0.2  # three frames turned: the spans centred on them, 3 of 300 = 1 %
    noisy = ego_track(ego.x_world_m, ego.y_world_m, heading, vx_mps=10.0)
    slip = rear_axle_slip(noisy)
    assert np.count_nonzero(np.abs(slip.slip_rad) > SLIP_LIMIT_RAD) == 3
    assert not is_slipping(slip) and is_slipping(slip, share=0.005)

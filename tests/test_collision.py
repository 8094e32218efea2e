"""Collision rates: closed-form box cases, headings, MAX vs AVG on a hand-made table, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tiwm_bench.metrics.collision import (
    AgentBoxes,
    CollisionRates,
    collision_rates,
    ego_box_collisions,
    planned_headings_rad,
)
from tiwm_bench.metrics.open_loop import MetricInputError
from tiwm_data.core.constants import PACIFICA

T = 6
SPEED_MPS = 10.0  # 5 m between waypoints: a 1 m box at one step's ego centre is clear of the others.
CENTER_M = PACIFICA.rear_axle_to_center_m  # 1.461 m


def straight_plan(n: int = 1) -> np.ndarray:
    """(n, T, 2) along +x at SPEED_MPS, waypoints every 0.5 s."""
    plan = np.zeros((n, T, 2))
    plan[..., 0] = SPEED_MPS * 0.5 * np.arange(1, T + 1)
    return plan


def one_agent(x_m: float, y_m: float, heading_rad: float = 0.0, length_m: float = 1.0, width_m: float = 1.0,
              valid: bool = True, n: int = 1) -> tuple[np.ndarray, ...]:
    """The same agent box at every step: six (n, T, 1) arrays."""
    shape = (n, T, 1)
    return tuple(np.full(shape, v) for v in (x_m, y_m, heading_rad, length_m, width_m, valid))


def collisions(plan: np.ndarray, agent: tuple[np.ndarray, ...], heading: np.ndarray | None = None) -> np.ndarray:
    return ego_box_collisions(plan, np.zeros(plan.shape[:2]) if heading is None else heading, AgentBoxes(*agent))


def single_pose(x_m: float = 0.0, y_m: float = 0.0) -> np.ndarray:
    """(1, T, 2): the rear axle at (x_m, y_m) at every step."""
    return np.tile([x_m, y_m], (1, T, 1)).astype(float)


@pytest.mark.parametrize("k", range(T))
def test_agent_crossing_the_path_at_step_k_collides_only_at_k(k: int) -> None:
    plan = straight_plan()
    # A crossing car (length across the path, 1 m thick along it) on the ego centre of step k.
    agent = one_agent(plan[0, k, 0] + CENTER_M, 0.0, heading_rad=math.pi / 2, length_m=4.0, width_m=1.0)
    expected = np.zeros((1, T), dtype=bool)
    expected[0, k] = True
    np.testing.assert_array_equal(collisions(plan, agent), expected)


@pytest.mark.parametrize("gap_m, collides", [(0.01, False), (-0.01, True)], ids=["1cm-gap", "1cm-overlap"])
def test_lateral_neighbour(gap_m: float, collides: bool) -> None:
    # Ego half width 1.1485 m plus the neighbour's 1 m half width (2 m wide car beside the ego).
    y_m = PACIFICA.width_m / 2 + 1.0 + gap_m
    for side in (1.0, -1.0):
        agent = one_agent(CENTER_M, side * y_m, length_m=4.0, width_m=2.0)
        assert np.all(collisions(single_pose(), agent) == collides)


@pytest.mark.parametrize(
    "agent_x_m, collides",
    [
        (PACIFICA.rear_axle_to_front_m + 0.5 - 0.01, True),  # 1 cm into the front bumper.
        (PACIFICA.rear_axle_to_front_m + 0.5 + 0.01, False),  # 1 cm ahead of it.
        (-PACIFICA.rear_axle_to_rear_m - 0.5 + 0.01, True),  # 1 cm into the rear bumper.
        # Would touch a box centred on the rear axle (front at 2.588 m), misses the real one.
        (-PACIFICA.length_m / 2 - 0.5 + 0.01, False),
    ],
    ids=["front-overlap", "front-gap", "rear-overlap", "rear-of-centred-box"],
)
def test_rear_axle_to_centre_offset(agent_x_m: float, collides: bool) -> None:
    pose = single_pose(7.0, -3.0)  # Away from the origin, so the offset is not confused with the pose.
    agent = one_agent(7.0 + agent_x_m, -3.0)
    assert np.all(collisions(pose, agent) == collides)


def test_rotated_plan_turns_the_box() -> None:
    # At heading 90 deg the box spans y in [-1.127, 4.049]; at heading 0 only |y| <= 1.1485.
    agent = one_agent(0.0, 3.5)
    assert np.all(collisions(single_pose(), agent, heading=np.full((1, T), math.pi / 2)))
    assert not np.any(collisions(single_pose(), agent))


def test_padding_never_collides_and_may_hold_nan() -> None:
    plan = straight_plan(2)
    x, y, h, length, width, _ = one_agent(float(plan[0, 0, 0]) + CENTER_M, 0.0, n=2)
    x = x.copy()
    x[1] = np.nan  # Padding rows hold garbage.
    valid = np.zeros((2, T, 1))  # 0/1 numbers are accepted as a mask.
    valid[0, 0] = 1
    out = ego_box_collisions(plan, np.zeros((2, T)), AgentBoxes(x, y, h, length, width, valid))
    expected = np.zeros((2, T), dtype=bool)
    expected[0, 0] = True
    np.testing.assert_array_equal(out, expected)


def test_no_agents_gives_all_false() -> None:
    empty = np.zeros((3, T, 0))
    out = ego_box_collisions(straight_plan(3), np.zeros((3, T)),
                             AgentBoxes(empty, empty, empty, empty, empty, empty.astype(bool)))
    assert out.shape == (3, T) and out.dtype == bool and not out.any()


def test_headings_straight_along_y_and_stopped() -> None:
    along_y = straight_plan()[..., ::-1].copy()
    np.testing.assert_allclose(planned_headings_rad(along_y), math.pi / 2)
    np.testing.assert_array_equal(planned_headings_rad(np.zeros((2, T, 2))), 0.0)


def test_headings_keep_the_last_real_direction() -> None:
    # A 5 cm creep (below min_step_m) keeps 0, then two steps to +y, then stopped: keeps pi/2.
    plan = np.array([[[0.05, 0.0], [0.05, 0.0], [0.05, 1.0], [0.05, 2.0], [0.05, 2.0], [0.05, 2.05]]])
    np.testing.assert_allclose(planned_headings_rad(plan), [[0, 0, math.pi / 2, math.pi / 2, math.pi / 2,
                                                             math.pi / 2]])


def test_rates_on_a_hand_made_table() -> None:
    collides = np.array([
        [0, 1, 0, 1, 0, 1],
        [0, 0, 0, 0, 1, 1],
        [1, 1, 0, 0, 0, 0],
        [0, 0, 0, 1, 1, 1],
    ], dtype=bool)
    excluded = np.zeros((4, T), dtype=bool)
    excluded[2, 1] = True  # Sample 2's logged box collides at 1 s: its planned hit there is not counted.
    excluded[3, 5] = True
    # Per step: 1/4, 1/3, 0, 2/4, 2/4, 2/3 over 4, 3, 4, 4, 4, 3 counted samples.
    rates = collision_rates(collides, excluded)
    assert rates == CollisionRates(
        num_samples=4,
        max_1s=pytest.approx(1 / 3), max_2s=0.5, max_3s=pytest.approx(2 / 3),
        avg_1s=pytest.approx(7 / 24), avg_2s=pytest.approx(13 / 48), avg_3s=pytest.approx(3 / 8),
        counted_1s=3, counted_2s=4, counted_3s=3,
    )
    assert rates.to_dict()["counted_3s"] == 3
    # Without exclusions step 1 is 2/4 and step 5 is 3/4.
    plain = collision_rates(collides.astype(int))
    assert (plain.max_1s, plain.max_3s, plain.counted_3s) == (0.5, 0.75, 4)


def test_a_step_with_nothing_counted_has_rate_zero() -> None:
    rates = collision_rates(np.ones((1, T)), np.ones((1, T)))
    assert (rates.max_3s, rates.avg_3s, rates.counted_3s) == (0.0, 0.0, 0)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: planned_headings_rad(np.zeros((2, T))), "plan_xy_m"),
        (lambda: planned_headings_rad(np.full((1, T, 2), np.nan)), "plan_xy_m"),
        (lambda: ego_box_collisions(straight_plan(), np.zeros((1, T - 1)), AgentBoxes(*one_agent(0.0, 0.0))),
         "plan_heading_rad"),
        (lambda: ego_box_collisions(straight_plan(), np.zeros((1, T)), AgentBoxes(*one_agent(0.0, 0.0)[:5],
                                    np.ones((1, T, 2), dtype=bool))), "agent_x_m"),
        (lambda: ego_box_collisions(straight_plan(), np.zeros((1, T)), AgentBoxes(*one_agent(np.nan, 0.0))),
         "agent_x_m"),
        (lambda: ego_box_collisions(straight_plan(), np.zeros((1, T)), AgentBoxes(*one_agent(0.0, 0.0)[:5],
                                    np.full((1, T, 1), 2))), "agent_valid"),
        (lambda: collision_rates(np.zeros((0, T), dtype=bool)), "collides"),
        (lambda: collision_rates(np.zeros((2, T), dtype=bool), np.zeros((2, T - 1), dtype=bool)), "excluded"),
        (lambda: collision_rates(np.zeros((2, 4), dtype=bool)), "horizons_s"),
    ],
    ids=["plan-shape", "plan-nan", "heading-shape", "agent-shape", "agent-nan", "mask-values", "no-samples",
         "excluded-shape", "too-few-steps"],
)
def test_errors_name_the_argument(call, name: str) -> None:
    with pytest.raises(MetricInputError, match=name):
        call()

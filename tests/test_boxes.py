"""Closed-form tests of the oriented-box helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from tiwm_data.core.boxes import Boxes, box_circumradius_m, box_corners, boxes_overlap


def overlap(a: tuple[float, ...], b: tuple[float, ...], **kwargs: float) -> bool:
    """Boxes as (x, y, heading, length, width) tuples."""
    return bool(boxes_overlap(Boxes(*a), Boxes(*b), **kwargs))


def test_corners_of_axis_aligned_box_are_counter_clockwise_from_front_left() -> None:
    corners = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(corners, [[2, 1], [-2, 1], [-2, -1], [2, -1]])
    # Positive signed area = counter-clockwise ring.
    x, y = corners[:, 0], corners[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(8.0)


def test_corners_of_box_heading_north_are_rotated_and_translated() -> None:
    corners = box_corners(10.0, 20.0, math.pi / 2, 4.0, 2.0)
    # Front is +y now; the box's left is -x.
    np.testing.assert_allclose(corners, [[9, 22], [9, 18], [11, 18], [11, 22]], atol=1e-12)


@pytest.mark.parametrize("shape", [(1,), (3, 5), (2, 3, 4)], ids=["1", "3x5", "2x3x4"])
def test_corners_broadcast_over_leading_shape(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    x, y, h = rng.normal(size=shape), rng.normal(size=shape), rng.uniform(-3, 3, size=shape)
    corners = box_corners(x, y, h, 4.0, 2.0)
    assert corners.shape == (*shape, 4, 2)
    # Every corner lies on the circumcircle.
    np.testing.assert_allclose(
        np.hypot(corners[..., 0] - x[..., None], corners[..., 1] - y[..., None]), box_circumradius_m(4.0, 2.0)
    )


def test_identical_boxes_overlap() -> None:
    assert overlap((0, 0, 0, 4, 2), (0, 0, 0, 4, 2))


def test_boxes_touching_edge_to_edge_do_not_overlap() -> None:
    assert not overlap((0, 0, 0, 4, 2), (4, 0, 0, 4, 2))
    assert not overlap((0, 0, 0, 4, 2), (0, 2, 0, 4, 2))


def test_boxes_pushed_one_centimetre_together_overlap() -> None:
    assert overlap((0, 0, 0, 4, 2), (3.99, 0, 0, 4, 2))
    assert overlap((0, 0, 0, 4, 2), (0, 1.99, math.pi, 4, 2))


def test_boxes_far_apart_do_not_overlap() -> None:
    assert not overlap((0, 0, 0, 4, 2), (100, -50, 1.0, 4, 2))


def test_square_rotated_45_degrees_beside_axis_aligned_square() -> None:
    half_diagonal = math.sqrt(2.0) / 2.0
    # A unit diamond's left corner reaches half_diagonal from its centre; the square's edge is at 0.5.
    assert not overlap((0, 0, 0, 1, 1), (0.5 + half_diagonal + 0.01, 0, math.pi / 4, 1, 1))
    assert overlap((0, 0, 0, 1, 1), (0.5 + half_diagonal - 0.01, 0, math.pi / 4, 1, 1))


def test_bounding_boxes_overlap_but_rotated_boxes_do_not() -> None:
    # The diamond's axis-aligned bounding box covers the square's corner (1, 1), but its near edge
    # is the line x + y = 4.4 - sqrt(2) ~ 2.99 > 2: only the diamond's own axis separates them.
    square, diamond = (0, 0, 0, 2, 2), (2.2, 2.2, math.pi / 4, 2, 2)
    assert not overlap(square, diamond)
    assert not overlap(diamond, square)


def test_min_penetration_sets_how_deep_a_contact_must_be() -> None:
    a, b = (0, 0, 0, 4, 2), (3.95, 0, 0, 4, 2)  # 5 cm deep
    assert overlap(a, b, min_penetration_m=0.0)
    assert overlap(a, b, min_penetration_m=0.04)
    assert not overlap(a, b, min_penetration_m=0.06)


def test_overlap_broadcasts_one_box_against_many() -> None:
    x_b = np.array([0.0, 3.0, 5.0, 10.0])
    result = boxes_overlap(Boxes(0.0, 0.0, 0.0, 4.0, 2.0), Boxes(x_b, 0.0, 0.0, 4.0, 2.0))
    assert result.shape == (4,)
    np.testing.assert_array_equal(result, [True, True, False, False])


def test_overlap_agrees_with_shapely_on_random_pairs() -> None:
    rng = np.random.default_rng(7)
    n = 400
    a = [rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
         rng.uniform(0.5, 6, n), rng.uniform(0.5, 3, n)]
    b = [rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
         rng.uniform(0.5, 6, n), rng.uniform(0.5, 3, n)]
    ours = boxes_overlap(Boxes(*a), Boxes(*b), min_penetration_m=0.0)
    poly_a = shapely.polygons(box_corners(*a))
    poly_b = shapely.polygons(box_corners(*b))
    area = shapely.area(shapely.intersection(poly_a, poly_b))
    decided = (area > 1e-9) | ~shapely.intersects(poly_a, poly_b)
    np.testing.assert_array_equal(ours[decided], area[decided] > 1e-9)
    assert 0 < ours.sum() < n  # both outcomes are exercised
    np.testing.assert_array_equal(ours, boxes_overlap(Boxes(*b), Boxes(*a), min_penetration_m=0.0))

"""Oriented 2-D boxes: corners and pairwise overlap, vectorised over any leading shape."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

ArrayLike = npt.ArrayLike

#: Corner order of `box_corners`, in box coordinates (x along the length, y to the left).
#: The ring is counter-clockwise: front-left, rear-left, rear-right, front-right.
CORNER_SIGNS: np.ndarray = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])

#: Boxes that merely touch (up to float rounding) are not an overlap; see `boxes_overlap`.
DEFAULT_MIN_PENETRATION_M: float = 1e-6


@dataclass(frozen=True)
class Boxes:
    """Oriented boxes as struct-of-arrays; the fields broadcast together with numpy rules, so one
    `Boxes` holds a single box, a frame of boxes or a whole scenario of candidate pairs.

    Attributes:
        x_m, y_m: box centre in some frame, shape (...).
        heading_rad: direction of the length axis, counter-clockwise from +x, shape (...).
        length_m, width_m: full box size, shape (...).
    """

    x_m: ArrayLike
    y_m: ArrayLike
    heading_rad: ArrayLike
    length_m: ArrayLike
    width_m: ArrayLike


def box_corners(
    x_m: ArrayLike, y_m: ArrayLike, heading_rad: ArrayLike, length_m: ArrayLike, width_m: ArrayLike
) -> np.ndarray:
    """Corners of oriented boxes.

    Args:
        x_m, y_m: box centre, shape (...) (broadcast together with the other arguments).
        heading_rad: direction of the length axis, shape (...).
        length_m, width_m: full box size, shape (...).

    Returns:
        float64 array (..., 4, 2) of corner (x, y) in the frame of the centre, in the order of
        `CORNER_SIGNS` (front-left, rear-left, rear-right, front-right; counter-clockwise).
    """
    x, y, heading, length, width = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x_m, y_m, heading_rad, length_m, width_m))
    )
    cos_h = np.cos(heading)[..., None]
    sin_h = np.sin(heading)[..., None]
    # Corner offsets in the box frame, (..., 4).
    along = CORNER_SIGNS[:, 0] * (length[..., None] / 2.0)
    across = CORNER_SIGNS[:, 1] * (width[..., None] / 2.0)
    corners_x = x[..., None] + cos_h * along - sin_h * across
    corners_y = y[..., None] + sin_h * along + cos_h * across
    corners: np.ndarray = np.stack([corners_x, corners_y], axis=-1)
    return corners


def box_circumradius_m(length_m: ArrayLike, width_m: ArrayLike) -> np.ndarray:
    """Half the diagonal: no point of the box is farther than this from its centre. Shape (...)."""
    return 0.5 * np.hypot(np.asarray(length_m, dtype=np.float64), np.asarray(width_m, dtype=np.float64))


def boxes_overlap(a: Boxes, b: Boxes, min_penetration_m: float = DEFAULT_MIN_PENETRATION_M) -> np.ndarray:
    """Whether box A and box B overlap, pair by pair (separating-axis test).

    Two convex polygons are disjoint exactly when some edge normal of one of them separates their
    projections; a rectangle has only two distinct normals, so four axes decide. On an axis `u` the
    projection of a box is an interval of half-length `l/2 |cos(u, length axis)| + w/2 |cos(u, width
    axis)|` around its projected centre.

    Args:
        a, b: the boxes, fields of shape (...); the fields of both broadcast together.
        min_penetration_m: the boxes must interpenetrate by more than this on every axis. The
            default (1 µm) makes boxes that only touch, up to float rounding, not overlap; 0 makes
            any positive-depth contact count.

    Returns:
        bool array (...), True where the boxes overlap.
    """
    args = np.broadcast_arrays(
        *(
            np.asarray(v, dtype=np.float64)
            for v in (
                a.x_m, a.y_m, a.heading_rad, a.length_m, a.width_m,
                b.x_m, b.y_m, b.heading_rad, b.length_m, b.width_m,
            )
        )
    )
    xa, ya, ha, la, wa, xb, yb, hb, lb, wb = args
    dx = xb - xa
    dy = yb - ya
    # Unit axes of both boxes: (..., 4, 2) = [A length, A width, B length, B width].
    cos_a, sin_a, cos_b, sin_b = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    axes = np.stack(
        [
            np.stack([cos_a, sin_a], -1),
            np.stack([-sin_a, cos_a], -1),
            np.stack([cos_b, sin_b], -1),
            np.stack([-sin_b, cos_b], -1),
        ],
        axis=-2,
    )
    ax_x, ax_y = axes[..., 0], axes[..., 1]

    def half_extent(cos_h: np.ndarray, sin_h: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
        along = np.abs(ax_x * cos_h[..., None] + ax_y * sin_h[..., None])
        across = np.abs(-ax_x * sin_h[..., None] + ax_y * cos_h[..., None])
        extent: np.ndarray = 0.5 * length[..., None] * along + 0.5 * width[..., None] * across
        return extent

    centre_gap = np.abs(ax_x * dx[..., None] + ax_y * dy[..., None])
    depth = half_extent(cos_a, sin_a, la, wa) + half_extent(cos_b, sin_b, lb, wb) - centre_gap
    overlap: np.ndarray = np.all(depth > min_penetration_m, axis=-1)
    return overlap

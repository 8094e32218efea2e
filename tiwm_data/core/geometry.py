"""Poses and frames: the one family of SE(2) transforms and the angle convention of the project.

Frames (all metric, right-handed): `world`, a scenario's map frame; `ego`, origin at the rear axle of a
pose (a frame being drawn, or a sample's anchor t), x forward, y left. Headings are wrapped to (-pi, pi].
"""

from __future__ import annotations

import numpy as np


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi], the convention of every heading in this project. Shape kept."""
    angle = np.asarray(angle_rad, dtype=np.float64)
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def world_from_body(x_m: float, y_m: float, heading_rad: float) -> np.ndarray:
    """SE(2) matrix (3, 3) float64 mapping homogeneous body coordinates to the parent frame.

    This is nuPlan's `StateSE2.as_matrix()`: [[cos, -sin, x], [sin, cos, y], [0, 0, 1]].
    """
    cos_h, sin_h = np.cos(heading_rad), np.sin(heading_rad)
    return np.array([[cos_h, -sin_h, x_m], [sin_h, cos_h, y_m], [0.0, 0.0, 1.0]])


def ego_from_world(x_world_m: float, y_world_m: float, heading_world_rad: float) -> np.ndarray:
    """SE(2) matrix (3, 3) float64 mapping world points to the ego frame whose origin is the rear
    axle at (x_world_m, y_world_m) with heading heading_world_rad (the closed-form inverse of
    `world_from_body`).

    A matrix, for chaining with the raster's pixel transform. `to_ego_frame` is the same transform
    for many poses at once and rounds differently; the two are kept apart on purpose, since either
    in place of the other changes stored bytes (raster cache, sample targets) in the last bit.
    """
    cos_h, sin_h = np.cos(heading_world_rad), np.sin(heading_world_rad)
    return np.array(
        [
            [cos_h, sin_h, -(cos_h * x_world_m + sin_h * y_world_m)],
            [-sin_h, cos_h, sin_h * x_world_m - cos_h * y_world_m],
            [0.0, 0.0, 1.0],
        ]
    )


def to_ego_frame(x_world_m: np.ndarray, y_world_m: np.ndarray, heading_world_rad: np.ndarray,
                 ego_x_world_m: np.ndarray, ego_y_world_m: np.ndarray,
                 ego_heading_world_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World poses expressed in the ego frame of other poses (x forward, y left); all arguments broadcast.

    Translates, then rotates, elementwise (the sample targets); see `ego_from_world` for why the
    matrix form is a separate function.

    Returns:
        (x_m, y_m, heading_rad) in the ego frame, heading wrapped to (-pi, pi].
    """
    dx = x_world_m - ego_x_world_m
    dy = y_world_m - ego_y_world_m
    cos_h, sin_h = np.cos(ego_heading_world_rad), np.sin(ego_heading_world_rad)
    # the inverse rotation of the ego pose, applied after the translation
    return (cos_h * dx + sin_h * dy, -sin_h * dx + cos_h * dy,
            wrap_angle_rad(heading_world_rad - ego_heading_world_rad))

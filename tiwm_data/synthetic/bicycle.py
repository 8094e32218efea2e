"""Vehicle bodies as kinematic bicycles: the rear axle moves along the heading (it does not slip sideways)
while a point ahead of it on the body follows the vehicle's path, as a driver steers the car along a lane."""

from __future__ import annotations

from typing import Final

import numpy as np

from tiwm_data.core.geometry import wrap_angle_rad

#: The tracked point lies this fraction of the wheelbase ahead of the rear axle. Drivers aim the front of
#: the car: at three quarters the front overhang swings out of the lane less than at half (where a turning
#: car's nose touched its neighbour on the next connector in the default build), and the rear axle cuts
#: inside by about (0.75 wheelbase)² / (2 R): 0.18 m for the ego on a 15 m radius.
TRACKED_POINT_FRACTION: Final = 0.75
#: Fixed-point iterations of the no-slip condition per step: each shrinks the error by about
#: step / (4 · offset) (at most 1/6 at 20 m/s and 20 Hz), so four leave it below float precision.
_NO_SLIP_ITERATIONS: Final = 4


def tracked_offset_m(wheelbase_m: np.ndarray) -> np.ndarray:
    """Distance (m) from the rear axle to the point that follows the path, (n,)."""
    return TRACKED_POINT_FRACTION * np.asarray(wheelbase_m, dtype=np.float64)


def advance_heading(heading_rad: np.ndarray, dx_m: np.ndarray, dy_m: np.ndarray,
                    offset_m: np.ndarray) -> np.ndarray:
    """The body heading after the tracked point moved by (dx_m, dy_m), all (n,).

    The rear axle, `offset_m` behind the tracked point along the heading, does not slip sideways: its
    displacement is parallel to the mean of the old and new headings. For a heading change Δ and a
    tracked-point step of length d at direction θ that condition is d · sin(θ − h − Δ/2) = 2 c · sin(Δ/2),
    solved here by fixed-point iteration (the first iterate is the continuous tractrix step d · sin(θ − h) / c).
    """
    h = np.asarray(heading_rad, dtype=np.float64)
    dist = np.hypot(dx_m, dy_m)
    theta = np.arctan2(dy_m, dx_m)
    c = np.asarray(offset_m, dtype=np.float64)
    delta = dist * np.sin(theta - h) / c
    for _ in range(_NO_SLIP_ITERATIONS):
        delta = 2.0 * np.arcsin(np.clip(dist * np.sin(theta - h - delta / 2.0) / (2.0 * c), -1.0, 1.0))
    return np.asarray(wrap_angle_rad(h + np.where(dist > 0.0, delta, 0.0)))


def rear_axle_motion(heading_rad: np.ndarray, path_heading_rad: np.ndarray, speed_mps: np.ndarray,
                     offset_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rear-axle speed m/s, yaw rate rad/s) of bodies whose tracked point moves at `speed_mps` along
    `path_heading_rad`: the tracked point's velocity is the rear axle's plus the rotation about it, so
    v_rear = v cos(θ − h) and ω = v sin(θ − h) / c."""
    slip = np.asarray(path_heading_rad) - np.asarray(heading_rad)
    return speed_mps * np.cos(slip), speed_mps * np.sin(slip) / offset_m

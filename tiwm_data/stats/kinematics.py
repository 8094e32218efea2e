"""Whether the ego moves like a car: its rear axle's displacement against the logged heading and body velocity."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.scenario import EgoTrack

#: Below this speed a displacement's direction is pose noise more than motion.
WALKING_PACE_MPS: Final = 1.5
#: Displacements are taken over this span: a 1 cm pose error turns a 1 m chord (0.5 s at 2 m/s) by 0.6°.
SLIP_SPAN_S: Final = 0.5
#: A rear axle does not slip sideways: more than this between its motion and its heading is a
#: reference point off the axle, a heading from elsewhere, or a broken pose.
SLIP_LIMIT_RAD: Final = math.radians(3.0)
#: A track slips when more than this share of its spans exceed the limit (a few noisy spans do not count).
SLIPPING_SHARE: Final = 0.01


@dataclass(frozen=True)
class RearAxleSlip:
    """The rear axle's motion over spans of `SLIP_SPAN_S`, for the spans faster than walking pace.

    Attributes:
        first_frame: int64 (n,), the span's first frame (it ends `span_frames` later).
        slip_rad: float64 (n,), the displacement's direction minus the logged heading at the span's middle
            (plus π when reversing), wrapped; positive: the axle moves to the left of where the car points.
        speed_mps: float64 (n,), the displacement's length over the span's duration.
        implied_vy_mps: float64 (n,), the lateral body velocity that slip implies, speed · sin(slip).
        logged_vy_mps: float64 (n,), the logged `vy_body_mps` averaged over the span.
        span_frames: the span in frames.
    """

    first_frame: np.ndarray
    slip_rad: np.ndarray
    speed_mps: np.ndarray
    implied_vy_mps: np.ndarray
    logged_vy_mps: np.ndarray
    span_frames: int


def rear_axle_slip(ego: EgoTrack, span_s: float = SLIP_SPAN_S,
                   min_speed_mps: float = WALKING_PACE_MPS) -> RearAxleSlip:
    """The slip of the ego's rear axle over every span of `span_s` whose mean speed exceeds
    `min_speed_mps` (an arc of constant curvature has its chord along the heading at its middle, so a
    car without slip gives 0 in turns too). A track shorter than a span gives empty arrays."""
    return rear_axle_slip_of(ego.timestamp_us, ego.x_world_m, ego.y_world_m, ego.heading_world_rad,
                             ego.vx_body_mps, ego.vy_body_mps, span_s, min_speed_mps)


def rear_axle_slip_of(timestamp_us: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray,
                      vx_body_mps: np.ndarray, vy_body_mps: np.ndarray, span_s: float = SLIP_SPAN_S,
                      min_speed_mps: float = WALKING_PACE_MPS) -> RearAxleSlip:
    """`rear_axle_slip` of one track given as (num_frames,) columns, for readers without an `EgoTrack`."""
    n = len(timestamp_us)
    interval_s = float(np.median(np.diff(timestamp_us))) * 1e-6 if n > 1 else 0.0
    half = max(1, round(span_s / interval_s / 2)) if interval_s > 0 else 1
    span = 2 * half
    if n <= span:
        empty_int, empty = np.zeros(0, dtype=np.int64), np.zeros(0)
        return RearAxleSlip(empty_int, empty, empty, empty, empty, span)
    dx, dy = x_m[span:] - x_m[:-span], y_m[span:] - y_m[:-span]
    duration_s = (timestamp_us[span:] - timestamp_us[:-span]) * 1e-6
    speed = np.hypot(dx, dy) / duration_s
    middle = np.arange(n - span) + half
    reversing = vx_body_mps[middle] < 0.0
    pointing = heading_rad[middle] + np.where(reversing, np.pi, 0.0)
    slip = np.asarray(wrap_angle_rad(np.arctan2(dy, dx) - pointing))
    cumulative = np.concatenate([[0.0], np.cumsum(vy_body_mps)])
    logged_vy = (cumulative[span + 1:] - cumulative[:-span - 1]) / (span + 1)
    keep = speed > min_speed_mps
    return RearAxleSlip(np.flatnonzero(keep).astype(np.int64), slip[keep], speed[keep],
                        (speed * np.sin(slip))[keep], logged_vy[keep], span)


def is_slipping(slip: RearAxleSlip, limit_rad: float = SLIP_LIMIT_RAD, share: float = SLIPPING_SHARE) -> bool:
    """Whether more than `share` of a track's spans slip by more than `limit_rad`."""
    return bool(np.count_nonzero(np.abs(slip.slip_rad) > limit_rad) > share * slip.slip_rad.size)

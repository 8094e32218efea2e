"""Ego speed and what the future of each sample does: turns, stops and starts, from the ego track alone."""

from __future__ import annotations

import math

import numpy as np

from tiwm_data.dataset.samples import SampleSpec, future_poses_in_ego_frame_batch
from tiwm_data.dataset.scenario import EgoTrack

#: Below this speed the ego counts as stopped (nuPlan's `low_magnitude_speed` lower edge).
STOPPED_SPEED_MPS: float = 0.3
#: A sample "stops" / "starts" when its speed crosses between these two thresholds.
MOVING_SPEED_MPS: float = 1.0
#: A sample "turns" when the heading of its last future pose differs from t by more than this.
TURN_THRESHOLD_RAD: float = math.radians(30.0)


def ego_speed_mps(ego: EgoTrack) -> np.ndarray:
    """Rear-axle speed, float64 (num_frames,) m/s (norm of the body-frame velocity)."""
    speed: np.ndarray = np.hypot(ego.vx_body_mps, ego.vy_body_mps)
    return speed


def sample_motion_events(
    ego: EgoTrack,
    anchors: np.ndarray,
    spec: SampleSpec = SampleSpec(),
    turn_threshold_rad: float = TURN_THRESHOLD_RAD,
    stopped_speed_mps: float = STOPPED_SPEED_MPS,
    moving_speed_mps: float = MOVING_SPEED_MPS,
) -> dict[str, np.ndarray]:
    """What the future of each sample does, from the ego track alone.

    - turning: |heading of the last future pose in the ego frame at t| > turn_threshold_rad;
      turning_left / turning_right split it by sign (left = counter-clockwise = positive).
    - stopping: speed at t > moving_speed_mps and some frame in (t, t + horizon] is slower than
      stopped_speed_mps.
    - starting: speed at t < stopped_speed_mps and some frame in (t, t + horizon] is faster than
      moving_speed_mps.
    Speeds are checked at every logged frame of the future, not only at the 0.5 s poses.

    Args:
        ego: the track; anchors: int (num_samples,) anchors whose future is inside the track.

    Returns:
        {"turning", "turning_left", "turning_right", "stopping", "starting"}: bool (num_samples,).
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    poses = future_poses_in_ego_frame_batch(ego, anchors, spec)
    final_heading = poses[:, -1, 2] if anchors.size else np.zeros(0)
    speed = ego_speed_mps(ego)
    horizon = spec.future_span_frames
    if anchors.size:
        # (num_samples, horizon) speeds of the frames after each anchor.
        future_speed = speed[anchors[:, None] + np.arange(1, horizon + 1)]
        slowest, fastest = future_speed.min(axis=1), future_speed.max(axis=1)
    else:
        slowest = fastest = np.zeros(0)
    speed_t = speed[anchors]
    return {
        "turning": np.abs(final_heading) > turn_threshold_rad,
        "turning_left": final_heading > turn_threshold_rad,
        "turning_right": final_heading < -turn_threshold_rad,
        "stopping": (speed_t > moving_speed_mps) & (slowest < stopped_speed_mps),
        "starting": (speed_t < stopped_speed_mps) & (fastest > moving_speed_mps),
    }

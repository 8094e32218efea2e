"""Reference planners that need no training, so every benchmark table has a floor (SPEC §7).

A baseline maps (ego track, anchor frames, sample spec) to float64 (num_anchors, future_steps, 2):
the planned rear-axle x_m, y_m at t+step_s ... t+future_steps*step_s in the ego frame at each
anchor t (x forward, y left), the same frame and instants as `future_poses_in_ego_frame_batch`.
A baseline reads only frames <= t of the track.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np

from tiwm_data.errors import ConfigError, ScenarioError
from tiwm_data.samples import SampleSpec, poses_in_anchor_frame
from tiwm_data.scenario import EgoTrack

Baseline = Callable[[EgoTrack, np.ndarray, SampleSpec], np.ndarray]


def _checked_anchors(ego: EgoTrack, anchors: np.ndarray, first_frame: int) -> np.ndarray:
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    bad = np.flatnonzero((anchors < first_frame) | (anchors >= len(ego)))
    if bad.size:
        raise ScenarioError(
            f"anchors: frame {int(anchors[bad[0]])} is outside [{first_frame}, {len(ego)}) for a track of "
            f"{len(ego)} frames (the plan reads frames anchor-{first_frame} ... anchor)"
        )
    return anchors


def constant_velocity(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Straight-line extrapolation of the ego's last `step_s` of motion.

    The velocity is the finite difference of the rear-axle pose at t and the pose `step_s` earlier
    (frames t - step_frames and t only), rotated into the ego frame at t: d = ego_from_world(t) ·
    (p_t - p_{t-step}), v = d / step_s. The plan is then p_k = k * d for k = 1 ... future_steps.
    This uses the same poses as the targets (not the logged vx_body_mps, which may be smoothed over
    future frames) and ignores yaw rate and acceleration, so it is exact only for uniform straight motion.

    Args:
        ego: the scenario's ego track (world frame).
        anchors: int (num_anchors,) anchor frames; each needs the frame step_frames before it.
        spec: sampling spec (step_s, future_steps, frame_interval_us).

    Returns:
        float64 (num_anchors, future_steps, 2): planned x_m, y_m in the ego frame at each anchor.

    Raises:
        ScenarioError: an anchor has no frame step_s before it, or lies outside the track.
    """
    anchors = _checked_anchors(ego, anchors, spec.step_frames)
    previous = (anchors - spec.step_frames)[:, None]
    # the pose 0.5 s ago in the ego frame at t is -d
    step_ego = -poses_in_anchor_frame(ego.x_world_m, ego.y_world_m, ego.heading_world_rad, anchors, previous)[:, 0, :2]
    k = np.arange(1, spec.future_steps + 1, dtype=np.float64)
    return k[None, :, None] * step_ego[:, None, :]


def stationary(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """The ego stays where it is: zeros (num_anchors, future_steps, 2).

    Raises:
        ScenarioError: an anchor lies outside the track.
    """
    anchors = _checked_anchors(ego, anchors, 0)
    return np.zeros((anchors.size, spec.future_steps, 2), dtype=np.float64)


BASELINES: Final[dict[str, Baseline]] = {
    "constant-velocity": constant_velocity,
    "stationary": stationary,
}


def get_baseline(name: str) -> Baseline:
    """The baseline called `name`; ConfigError listing the known names otherwise."""
    try:
        return BASELINES[name]
    except KeyError:
        raise ConfigError(f"baseline: unknown name {name!r}; known: {', '.join(sorted(BASELINES))}") from None

"""Samples: which frames of a scenario are anchors, and the ego-frame planning target of each.

A sample is (scenario, anchor frame t): `history_frames` input frames ending at t and the ego
rear-axle poses at the `future_steps` instants after t in the ego frame at t (`SampleSpec`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiwm_data.core.checks import is_int, is_number, require_int
from tiwm_data.core.constants import FRAME_INTERVAL_US, US_PER_S
from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.core.geometry import to_ego_frame
from tiwm_data.dataset.scenario import EgoTrack


def _seconds_to_frames(value_s: float, frame_interval_us: int, name: str) -> int:
    """Whole number of frames in `value_s`; refuses durations that are not a multiple of a frame."""
    frames = value_s * US_PER_S / frame_interval_us
    rounded = int(round(frames))
    # 1e-6 frames absorbs the float error of e.g. 0.1 s while still catching 0.51 s at 20 Hz.
    if rounded < 1 or abs(frames - rounded) > 1e-6:
        raise ConfigError(
            f"SampleSpec.{name}: {value_s!r} s is not a positive whole number of frames of "
            f"{frame_interval_us} µs"
        )
    return rounded


@dataclass(frozen=True)
class SampleSpec:
    """How samples are cut from a scenario.

    A sample's inputs are `history_frames` frames `step_s` apart ending at the anchor t (t-1.5 s ... t
    by default); its target is the ego rear-axle pose at t+step_s ... t+future_steps*step_s (t+0.5 ...
    t+3.0 s) in the ego frame at t. Anchors lie on a `stride_s` grid that starts at the first frame
    with a full history; an anchor whose future leaves the scenario is not a sample.

    Attributes:
        history_frames: input frames per sample, the last one at the anchor t (4: t-1.5 ... t s).
        future_steps: target poses per sample (6: t+0.5 ... t+3.0 s).
        step_s: time between consecutive history frames and between future poses.
        stride_s: time between consecutive anchors of one scenario.
        frame_interval_us: time between logged frames (50 000 µs at nuPlan's 20 Hz).

    Derived (properties): `step_frames` (10), `stride_frames` (10), `history_span_frames` (30,
    frames from the oldest history frame to t) and `future_span_frames` (60, frames from t to the
    last target pose).
    """

    history_frames: int = 4
    future_steps: int = 6
    step_s: float = 0.5
    stride_s: float = 0.5
    frame_interval_us: int = FRAME_INTERVAL_US

    def __post_init__(self) -> None:
        for name in ("history_frames", "future_steps", "frame_interval_us"):
            value = getattr(self, name)
            # bool is an int subclass; True frames is a typo, not a count.
            require_int(f"SampleSpec.{name}", value, 1, numpy=True)
        for name in ("step_s", "stride_s"):
            value = getattr(self, name)
            if not is_number(value) or not np.isfinite(value):
                raise ConfigError(f"SampleSpec.{name}: must be a finite number of seconds, got {value!r}")
            _seconds_to_frames(float(value), self.frame_interval_us, name)

    @property
    def step_frames(self) -> int:
        return _seconds_to_frames(float(self.step_s), self.frame_interval_us, "step_s")

    @property
    def stride_frames(self) -> int:
        return _seconds_to_frames(float(self.stride_s), self.frame_interval_us, "stride_s")

    @property
    def history_span_frames(self) -> int:
        return (self.history_frames - 1) * self.step_frames

    @property
    def future_span_frames(self) -> int:
        return self.future_steps * self.step_frames

    @property
    def future_horizon_s(self) -> float:
        return self.future_steps * float(self.step_s)


def sample_anchor_frames(num_frames: int, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Anchor frames t of every sample of a scenario with `num_frames` frames.

    The first anchor is the first frame with a full history (`history_span_frames`, 30 by
    default); anchors then follow every `stride_frames`; the last one keeps its whole future
    (`future_span_frames`) inside the scenario. A 12 s scenario (241 frames) has 16 anchors,
    30, 40, ..., 180.

    Returns:
        int64 array (num_samples,), increasing; empty when the scenario is too short.
    """
    if not is_int(num_frames, numpy=True) or num_frames < 0:
        raise ScenarioError(f"num_frames: must be an integer >= 0, got {num_frames!r}")
    first = spec.history_span_frames
    last = int(num_frames) - 1 - spec.future_span_frames
    if last < first:
        return np.zeros(0, dtype=np.int64)
    return np.arange(first, last + 1, spec.stride_frames, dtype=np.int64)


def history_frame_indices(anchor: int | np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """History frames of the sample at `anchor`, oldest first (t-1.5, t-1.0, t-0.5, t).

    int64 (history_frames,) for one anchor, (num_anchors, history_frames) for an array of anchors.
    """
    offsets = np.arange(-(spec.history_frames - 1), 1, dtype=np.int64) * spec.step_frames
    return np.asarray(anchor, dtype=np.int64)[..., None] + offsets


def input_frame_indices(anchor: int | np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Frames whose rasters a sample reads: its history and the frame at t + step (the target of
    the intent loss). int64 (..., history_frames + 1), shaped like `history_frame_indices`."""
    history = history_frame_indices(anchor, spec)
    return np.concatenate([history, history[..., -1:] + spec.step_frames], axis=-1)


def future_frame_indices(anchor: int | np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Frames of the target poses of the sample at `anchor` (t+0.5 ... t+3.0 s).

    int64 (future_steps,) for one anchor, (num_anchors, future_steps) for an array of anchors.
    """
    offsets = np.arange(1, spec.future_steps + 1, dtype=np.int64) * spec.step_frames
    return np.asarray(anchor, dtype=np.int64)[..., None] + offsets


def future_poses_in_ego_frame_batch(
    ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()
) -> np.ndarray:
    """Target poses of many samples of one scenario at once.

    Args:
        ego: the scenario's ego track (rear axle, world frame).
        anchors: int array (num_samples,) of anchor frames.
        spec: sampling spec.

    Returns:
        float64 array (num_samples, future_steps, 3): x_m, y_m, heading_rad of the future rear-axle
        poses in the ego frame at each anchor (x forward, y left, heading relative to the anchor
        heading, wrapped to (-pi, pi]).

    Raises:
        ScenarioError: an anchor is negative or its last future frame is outside the track.
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    num_frames = len(ego)
    if anchors.size:
        bad = np.flatnonzero((anchors < 0) | (anchors + spec.future_span_frames > num_frames - 1))
        if bad.size:
            anchor = int(anchors[bad[0]])
            raise ScenarioError(
                f"ego: anchor frame {anchor} needs frames {anchor}..{anchor + spec.future_span_frames}"
                f" but the track has {num_frames} frames"
            )
    future = future_frame_indices(anchors, spec)
    return poses_in_anchor_frame(ego.x_world_m, ego.y_world_m, ego.heading_world_rad, anchors, future)


def history_poses_in_ego_frame_batch(
    ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()
) -> np.ndarray:
    """Past rear-axle poses (t-1.5 ... t s) of many samples in the ego frame at each anchor.

    Returns:
        float64 (num_samples, history_frames, 3): x_m, y_m, heading_rad; the last pose is (0, 0, 0).
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    if anchors.size and (anchors.min() < spec.history_span_frames or anchors.max() >= len(ego)):
        raise ScenarioError(f"ego: anchors need {spec.history_span_frames} frames of history inside the track")
    past = history_frame_indices(anchors, spec)
    return poses_in_anchor_frame(ego.x_world_m, ego.y_world_m, ego.heading_world_rad, anchors, past)


def poses_in_anchor_frame(x_world_m: np.ndarray, y_world_m: np.ndarray, heading_world_rad: np.ndarray,
                          anchors: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Poses of `frames` (num_samples, K) in the ego frame at each sample's anchor frame.

    Args:
        x_world_m, y_world_m, heading_world_rad: (num_frames,) rear-axle track, world frame.
        anchors: int (num_samples,); frames: int (num_samples, K).

    Returns:
        float64 (num_samples, K, 3): x_m forward, y_m left, heading_rad relative, wrapped.
    """
    x_ego, y_ego, heading_ego = to_ego_frame(
        x_world_m[frames], y_world_m[frames], heading_world_rad[frames],
        x_world_m[anchors][:, None], y_world_m[anchors][:, None], heading_world_rad[anchors][:, None])
    return np.stack([x_ego, y_ego, heading_ego], axis=-1)


def future_poses_in_ego_frame(ego: EgoTrack, anchor: int, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Target of the sample at `anchor`: float64 (future_steps, 3) of x_m, y_m, heading_rad in the
    ego frame at the anchor (x forward, y left; heading wrapped to (-pi, pi]).

    Raises:
        ScenarioError: the anchor is negative or its future leaves the track.
    """
    poses: np.ndarray = future_poses_in_ego_frame_batch(ego, np.array([anchor], dtype=np.int64), spec)[0]
    return poses

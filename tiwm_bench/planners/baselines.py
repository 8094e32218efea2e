"""Reference planners that need no training, so every benchmark table has a floor: the training-free
ones (`BASELINES`: constant velocity, constant acceleration, linear fit, stationary) and those fitted on
the training split's target poses (`FITTED_BASELINES`: the mean training trajectory)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np

from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.dataset.samples import SampleSpec, history_frame_indices, poses_in_anchor_frame
from tiwm_data.dataset.scenario import EgoTrack

#: A baseline: (ego track, anchor frames (num_anchors,), sample spec) -> float64 (num_anchors,
#: future_steps, 2), the planned rear-axle x_m, y_m at t+step_s ... t+future_steps*step_s in the ego
#: frame at each anchor t (x forward, y left), the same frame and instants as
#: `future_poses_in_ego_frame_batch`. A baseline reads only frames <= t of the track.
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


def _past_xy_in_ego_frame(ego: EgoTrack, anchors: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """x_m, y_m float64 (num_anchors, K, 2) of `frames` (num_anchors, K) in the ego frame at each anchor."""
    return poses_in_anchor_frame(ego.x_world_m, ego.y_world_m, ego.heading_world_rad, anchors, frames)[..., :2]


def _future_times_s(spec: SampleSpec) -> np.ndarray:
    """float64 (future_steps,): tau = step_s, 2 step_s, ..., future_steps step_s after the anchor."""
    return np.arange(1, spec.future_steps + 1, dtype=np.float64) * float(spec.step_s)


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
    plan_xy_m: np.ndarray = k[None, :, None] * step_ego[:, None, :]
    return plan_xy_m


def constant_acceleration(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Extrapolation of the ego's last 2 `step_s` (1 s) of motion at constant acceleration.

    With h = step_s and p1, p2 the rear-axle positions at t-h and t-2h in the ego frame at t (the
    position at t is the origin), the velocity and acceleration at t are the backward finite
    differences of those three poses, v = (p2 - 4 p1) / (2h) and a = (p2 - 2 p1) / h² (the
    derivatives at t of the parabola through them), and the plan is p(τ) = v τ + ½ a τ² at
    τ = h ... future_steps h. Exact for uniform acceleration along a straight line; frames between
    t-2h, t-h and t, and the logged velocities, are not read.

    Braking stops, never reverses (the usual convention): the along-track (forward, x) speed
    v_x + a_x τ may not drop below zero. When braking (a_x < 0 < v_x) it reaches zero at
    τ_stop = v_x / -a_x and the plan stays at p(τ_stop) from then on (its sideways part frozen with
    it); an ego not moving forward at t (v_x <= 0, e.g. just stopped, where the parabola through the
    three poses would back up) stays where it is. Other plans are not clipped.

    Args:
        ego: the scenario's ego track (world frame).
        anchors: int (num_anchors,) anchor frames; each needs the frame 2 step_frames before it.
        spec: sampling spec (step_s, future_steps, frame_interval_us).

    Returns:
        float64 (num_anchors, future_steps, 2): planned x_m, y_m in the ego frame at each anchor.

    Raises:
        ScenarioError: an anchor has no frame 2 step_s before it, or lies outside the track.
    """
    anchors = _checked_anchors(ego, anchors, 2 * spec.step_frames)
    past = anchors[:, None] - np.array([1, 2], dtype=np.int64) * spec.step_frames
    xy = _past_xy_in_ego_frame(ego, anchors, past)  # (num_anchors, 2, 2): t-h, t-2h
    h_s = float(spec.step_s)
    p1_m, p2_m = xy[:, 0], xy[:, 1]
    velocity_mps = (p2_m - 4.0 * p1_m) / (2.0 * h_s)
    acceleration_mps2 = (p2_m - 2.0 * p1_m) / h_s**2
    forward_mps, forward_mps2 = velocity_mps[:, 0], acceleration_mps2[:, 0]
    stop_s = np.full(anchors.size, np.inf)
    np.divide(forward_mps, -forward_mps2, out=stop_s, where=forward_mps2 < 0.0)
    stop_s[forward_mps <= 0.0] = 0.0
    tau_s = np.minimum(_future_times_s(spec)[None, :], stop_s[:, None])[..., None]  # (num_anchors, T, 1)
    plan_xy_m: np.ndarray = velocity_mps[:, None, :] * tau_s + 0.5 * acceleration_mps2[:, None, :] * tau_s**2
    return plan_xy_m


def linear_fit(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Least-squares straight line through the history poses (t-1.5 ... t s), extrapolated.

    The history_frames rear-axle positions p_i at τ_i = -(history_frames-1) h ... 0 (h = step_s),
    in the ego frame at t, are fitted by p(τ) = v τ, x and y separately: v = Σ τ_i p_i / Σ τ_i².
    The line is anchored at the current pose (no intercept) because every plan starts at the ego's
    rear axle, the origin of the frame plans and targets are expressed in; an intercept would
    offset the whole plan from where the ego is. The plan is p_k = v k h, k = 1 ... future_steps.
    Equal to `constant_velocity` on uniform straight motion; on a noisy history it averages the
    velocity over the whole history (weighted towards the older poses, τ_i²). Only the history
    frames are read.

    Args:
        ego: the scenario's ego track (world frame).
        anchors: int (num_anchors,) anchor frames; each needs history_span_frames before it.
        spec: sampling spec (history_frames, step_s, future_steps, frame_interval_us).

    Returns:
        float64 (num_anchors, future_steps, 2): planned x_m, y_m in the ego frame at each anchor.

    Raises:
        ConfigError: spec.history_frames is 1 (no past pose to fit).
        ScenarioError: an anchor has no full history, or lies outside the track.
    """
    if spec.history_frames < 2:
        raise ConfigError("linear_fit: needs SampleSpec.history_frames >= 2 (a past pose to fit), got 1")
    anchors = _checked_anchors(ego, anchors, spec.history_span_frames)
    xy = _past_xy_in_ego_frame(ego, anchors, history_frame_indices(anchors, spec))
    tau_s = np.arange(-(spec.history_frames - 1), 1, dtype=np.float64) * float(spec.step_s)
    velocity_mps = np.einsum("k,akc->ac", tau_s, xy) / np.sum(tau_s**2)
    plan_xy_m: np.ndarray = _future_times_s(spec)[None, :, None] * velocity_mps[:, None, :]
    return plan_xy_m


def stationary(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """The ego stays where it is: zeros (num_anchors, future_steps, 2).

    Raises:
        ScenarioError: an anchor lies outside the track.
    """
    anchors = _checked_anchors(ego, anchors, 0)
    return np.zeros((anchors.size, spec.future_steps, 2), dtype=np.float64)


def fit_mean_trajectory(target_xy_m: np.ndarray) -> np.ndarray:
    """The mean target of the training split: float64 (future_steps, 2) x_m, y_m in the ego frame.

    Args:
        target_xy_m: (num_samples, future_steps, 2) target x_m, y_m of every training sample
            (`load_sample_poses(data, "train").target_poses[..., :2]`); averaged in float64.

    Raises:
        ConfigError: not (num_samples >= 1, future_steps, 2), or not finite.
    """
    targets = np.asarray(target_xy_m, dtype=np.float64)
    if targets.ndim != 3 or targets.shape[0] < 1 or targets.shape[2] != 2:
        raise ConfigError(f"mean trajectory: targets must be (num_samples >= 1, future_steps, 2), got {targets.shape}")
    if not np.isfinite(targets).all():
        raise ConfigError("mean trajectory: targets are not all finite")
    mean_xy_m: np.ndarray = targets.mean(axis=0)
    return mean_xy_m


def mean_trajectory(mean_xy_m: np.ndarray) -> Baseline:
    """The "no information" floor: the baseline that plans `mean_xy_m` for every anchor.

    Args:
        mean_xy_m: float (future_steps, 2) x_m, y_m in the ego frame, usually the mean target of the
            training split (`fit_mean_trajectory`); copied, so later changes to it do not matter.

    Returns:
        A Baseline whose plan is float64 (num_anchors, future_steps, 2), mean_xy_m for every anchor.
        It reads no frame of the track; it raises ConfigError when spec.future_steps differs from
        the fitted mean's and ScenarioError for an anchor outside the track.

    Raises:
        ConfigError: mean_xy_m is not (future_steps >= 1, 2) or not finite.
    """
    mean = np.array(mean_xy_m, dtype=np.float64)
    if mean.ndim != 2 or mean.shape[0] < 1 or mean.shape[1] != 2 or not np.isfinite(mean).all():
        raise ConfigError(f"mean trajectory: mean_xy_m must be finite (future_steps, 2), got shape {mean.shape}")
    mean.setflags(write=False)

    def plan_mean_trajectory(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
        if spec.future_steps != mean.shape[0]:
            raise ConfigError(f"mean trajectory: fitted for {mean.shape[0]} future steps, asked for "
                              f"{spec.future_steps}")
        anchors = _checked_anchors(ego, anchors, 0)
        return np.repeat(mean[None], anchors.size, axis=0)

    return plan_mean_trajectory


@dataclass(frozen=True)
class FittedBaseline:
    """A reference planner whose parameters are fitted on the training split's target poses: `fit`
    them, then `build` the baseline.

    Attributes:
        fit: training targets x_m, y_m float64 (num_samples, future_steps, 2) -> parameters (float64 array).
        build: parameters -> the Baseline.
        parameters_name: the key, with units, under which eval.json's config records the parameters.
    """

    fit: Callable[[np.ndarray], np.ndarray]
    build: Callable[[np.ndarray], Baseline]
    parameters_name: str


BASELINES: Final[dict[str, Baseline]] = {
    "constant-velocity": constant_velocity,
    "constant-acceleration": constant_acceleration,
    "linear-fit": linear_fit,
    "stationary": stationary,
}

FITTED_BASELINES: Final[dict[str, FittedBaseline]] = {
    "mean-trajectory": FittedBaseline(fit=fit_mean_trajectory, build=mean_trajectory, parameters_name="mean_xy_m"),
}

#: Every reference planner's name, training-free and fitted, sorted (the CLI's choices).
BASELINE_NAMES: Final[tuple[str, ...]] = tuple(sorted({*BASELINES, *FITTED_BASELINES}))


def get_baseline(name: str) -> Baseline:
    """The training-free baseline called `name`.

    Raises:
        ConfigError: `name` is fitted on the training split (see `FITTED_BASELINES`), or unknown
            (the message lists the known names).
    """
    if name in FITTED_BASELINES:
        raise ConfigError(f"baseline: {name!r} is fitted on the training split; build it with "
                          f"FITTED_BASELINES[{name!r}] (tiwm_bench.evaluation.run.evaluate_reference does)")
    try:
        return BASELINES[name]
    except KeyError:
        raise ConfigError(f"baseline: unknown name {name!r}; known: {', '.join(BASELINE_NAMES)}") from None

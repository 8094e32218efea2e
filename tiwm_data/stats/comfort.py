"""nuPlan's ego comfort figures: the six smoothed quantities of its state extractors and its bounds.

Accelerations in m/s², jerks in m/s³, yaw rate in rad/s, yaw acceleration in rad/s²; the filters are
nuPlan's own Savitzky–Golay settings, evaluated on the logged ego track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from tiwm_data.core.checks import require_int
from tiwm_data.core.constants import PACIFICA, VehicleParameters
from tiwm_data.core.errors import ConfigError, ScenarioError
from tiwm_data.dataset.scenario import EgoTrack

#: The quantities of nuPlan's comfort metric, in the order they are reported.
COMFORT_QUANTITIES: tuple[str, ...] = (
    "lon_accel_mps2",
    "lat_accel_mps2",
    "yaw_rate_radps",
    "yaw_accel_radps2",
    "lon_jerk_mps3",
    "jerk_mps3",
)


@dataclass(frozen=True)
class ComfortBounds:
    """nuPlan's ego comfort bounds (`ego_is_comfortable`), "determined empirically from expert data".

    Attributes:
        min_lon_accel_mps2, max_lon_accel_mps2: longitudinal acceleration range.
        max_abs_lat_accel_mps2: |lateral acceleration| bound.
        max_abs_yaw_rate_radps: |yaw rate| bound.
        max_abs_yaw_accel_radps2: |yaw acceleration| bound.
        max_abs_lon_jerk_mps3: |longitudinal jerk| bound.
        max_abs_jerk_mps3: |jerk| bound (jerk of the acceleration magnitude, as nuPlan).
    """

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_yaw_rate_radps: float = 0.95
    max_abs_yaw_accel_radps2: float = 1.93
    max_abs_lon_jerk_mps3: float = 4.13
    max_abs_jerk_mps3: float = 8.37

    def interval(self, quantity: str) -> tuple[float, float]:
        """The closed interval [low, high] allowed for one of COMFORT_QUANTITIES."""
        table = {
            "lon_accel_mps2": (self.min_lon_accel_mps2, self.max_lon_accel_mps2),
            "lat_accel_mps2": (-self.max_abs_lat_accel_mps2, self.max_abs_lat_accel_mps2),
            "yaw_rate_radps": (-self.max_abs_yaw_rate_radps, self.max_abs_yaw_rate_radps),
            "yaw_accel_radps2": (-self.max_abs_yaw_accel_radps2, self.max_abs_yaw_accel_radps2),
            "lon_jerk_mps3": (-self.max_abs_lon_jerk_mps3, self.max_abs_lon_jerk_mps3),
            "jerk_mps3": (-self.max_abs_jerk_mps3, self.max_abs_jerk_mps3),
        }
        if quantity not in table:
            raise KeyError(f"unknown comfort quantity {quantity!r}; known: {COMFORT_QUANTITIES}")
        return table[quantity]


NUPLAN_COMFORT_BOUNDS = ComfortBounds()


@dataclass(frozen=True)
class ComfortFilterSpec:
    """Savitzky–Golay settings of nuPlan's `state_extractors`, applied at the log rate.

    Attributes:
        accel_window, accel_polyorder: smoothing of the accelerations (nuPlan: 8, 2).
        deriv_window, deriv_polyorder: first derivatives, i.e. jerks from the smoothed
            accelerations and yaw rate from the unwrapped heading (nuPlan: 15, 2).
        yaw_accel_polyorder: yaw acceleration is the second derivative of the unwrapped heading
            over `deriv_window` with this polynomial order (nuPlan's yaw-acceleration metric asks
            for deriv 2, polyorder 3).
        frame_step: evaluate on every `frame_step`-th logged frame. 1 (default) filters the 20 Hz
            log itself, so the windows span 0.4 s and 0.75 s; 2 reproduces nuPlan's 10 Hz
            simulation rate, at which its metrics run and its windows span 0.8 s and 1.5 s.

    Notes:
        The even window 8 is kept on purpose: it is what nuPlan passes, and scipy has accepted even
        windows in `savgol_filter` since 1.8 (scipy PR 14342; 1.17 here). An even window has no
        centre sample, so in the interior the fitted polynomial is evaluated half a sample after
        the output sample (25 ms at 20 Hz); the first and last four outputs (mode "interp") are
        evaluated at the samples themselves. Window 9 would remove that shift but would no longer
        reproduce nuPlan's numbers. A scipy proposal (PR 25070, open) would reject even windows;
        tests/test_stats.py pins the behaviour so such a change fails loudly instead of silently.
        Windows longer than the track are cut to its length, as nuPlan does.

        nuPlan's `extract_ego_yaw_rate` does not forward its `window_length` argument, so nuPlan
        effectively differentiates the heading with a 5-sample window at its 10 Hz simulation
        rate. The 15-sample default here (0.75 s at 20 Hz) follows the reference notes and is a
        setting, not a hidden constant.
    """

    accel_window: int = 8
    accel_polyorder: int = 2
    deriv_window: int = 15
    deriv_polyorder: int = 2
    yaw_accel_polyorder: int = 3
    frame_step: int = 1

    def __post_init__(self) -> None:
        require_int("ComfortFilterSpec.frame_step", self.frame_step, 1)
        for window, order, name in (
            (self.accel_window, self.accel_polyorder, "accel"),
            (self.deriv_window, self.deriv_polyorder, "deriv"),
            (self.deriv_window, self.yaw_accel_polyorder, "yaw_accel"),
        ):
            if order < 0 or window <= order:
                raise ConfigError(
                    f"ComfortFilterSpec: {name} window {window} must exceed its polyorder {order}"
                )
        if self.yaw_accel_polyorder < 2:
            raise ConfigError("ComfortFilterSpec.yaw_accel_polyorder: must be >= 2 for a 2nd derivative")

    @property
    def min_frames(self) -> int:
        """Shortest track the filters accept (each window is cut to the track length)."""
        evaluated = max(self.accel_polyorder, self.deriv_polyorder, self.yaw_accel_polyorder) + 1
        return (evaluated - 1) * self.frame_step + 1


def _savgol(values: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta_s: float = 1.0) -> np.ndarray:
    filtered: np.ndarray = savgol_filter(
        values, window_length=min(window, len(values)), polyorder=polyorder, deriv=deriv, delta=delta_s
    )
    return filtered


def nuplan_comfort_quantities(
    ego: EgoTrack,
    frame_interval_s: float = 0.05,
    vehicle: VehicleParameters = PACIFICA,
    filters: ComfortFilterSpec = ComfortFilterSpec(),
) -> dict[str, np.ndarray]:
    """The six quantities of nuPlan's comfort metric, per frame, as nuPlan's state extractors do.

    - lon/lat acceleration: the body-frame acceleration moved from the rear axle to the box centre
      (nuPlan uses `center_acceleration_2d`), then smoothed (window 8, polyorder 2). The shift is
      rigid-body kinematics, a_c = a_r + alpha x r + omega x (omega x r) with r = (d, 0):
      ax_c = ax - omega^2 d, ay_c = ay + alpha d; omega is the logged yaw rate and alpha its
      central difference (logs carry no angular acceleration).
    - lon jerk: first derivative of the smoothed lon acceleration (window 15, polyorder 2).
    - jerk: first derivative of the smoothed magnitude of the rear-axle acceleration (nuPlan's
      "magnitude" coordinate), so it is d|a|/dt, not |da/dt|.
    - yaw rate / yaw acceleration: first / second derivative of the unwrapped heading.

    Args:
        ego: track of num_frames >= `filters.min_frames` frames, equally spaced.
        frame_interval_s: time between logged frames.
        vehicle: gives d = rear axle to box centre.
        filters: Savitzky–Golay settings.

    Returns:
        {name: float64 (num_evaluated,)} for every name in COMFORT_QUANTITIES, at frames
        0, frame_step, 2 frame_step, ... (num_evaluated = ceil(num_frames / frame_step)).

    Raises:
        ScenarioError: the track is shorter than the filters allow.
    """
    num_frames = len(ego)
    if num_frames < filters.min_frames:
        raise ScenarioError(
            f"ego: comfort filters need >= {filters.min_frames} frames, the track has {num_frames}"
        )
    step = filters.frame_step
    dt = float(frame_interval_s) * step
    d = vehicle.rear_axle_to_center_m
    omega = ego.yaw_rate_radps[::step]
    alpha = np.gradient(omega, dt)
    ax, ay = ego.ax_body_mps2[::step], ego.ay_body_mps2[::step]
    ax_centre = ax - omega**2 * d
    ay_centre = ay + alpha * d
    accel_magnitude = np.hypot(ax, ay)

    lon = _savgol(ax_centre, filters.accel_window, filters.accel_polyorder)
    lat = _savgol(ay_centre, filters.accel_window, filters.accel_polyorder)
    magnitude = _savgol(accel_magnitude, filters.accel_window, filters.accel_polyorder)
    heading = np.unwrap(ego.heading_world_rad[::step])
    return {
        "lon_accel_mps2": lon,
        "lat_accel_mps2": lat,
        "yaw_rate_radps": _savgol(heading, filters.deriv_window, filters.deriv_polyorder, 1, dt),
        "yaw_accel_radps2": _savgol(heading, filters.deriv_window, filters.yaw_accel_polyorder, 2, dt),
        "lon_jerk_mps3": _savgol(lon, filters.deriv_window, filters.deriv_polyorder, 1, dt),
        "jerk_mps3": _savgol(magnitude, filters.deriv_window, filters.deriv_polyorder, 1, dt),
    }


def comfort_within_bounds(
    quantities: dict[str, np.ndarray], bounds: ComfortBounds = NUPLAN_COMFORT_BOUNDS
) -> dict[str, np.ndarray]:
    """Per-frame bound checks: {name: bool (num_frames,)} for each quantity, plus "all"."""
    within: dict[str, np.ndarray] = {}
    for name in COMFORT_QUANTITIES:
        low, high = bounds.interval(name)
        values = quantities[name]
        within[name] = (values >= low) & (values <= high)
    within["all"] = np.logical_and.reduce([within[name] for name in COMFORT_QUANTITIES])
    return within

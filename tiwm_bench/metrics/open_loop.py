"""Open-loop planning metrics as pure numpy functions over (x, y) waypoints in metres: displacement
errors under the MAX and AVG protocols (defined at `PlanningMetrics`) and best-of-K. Horizon indices
are derived from `step_s`, never hard-coded."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Final

import numpy as np

from tiwm_data.core.checks import is_number
from tiwm_data.core.errors import TiwmError

PROTOCOL_HORIZONS_S: Final[tuple[float, float, float]] = (1.0, 2.0, 3.0)
"""The horizons every report names (l2_1s_m, l2_2s_m, l2_3s_m)."""

DEFAULT_STEP_S: Final[float] = 0.5


class MetricInputError(TiwmError, ValueError):
    """Predictions or ground truth have the wrong shape, are not finite, or do not fit the horizons."""


def as_float_array(values: Any, name: str) -> np.ndarray:
    """`values` as a float64 array, or a MetricInputError naming `name`."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MetricInputError(f"{name}: not a numeric array ({exc})") from None
    return array


def check_finite(array: np.ndarray, name: str, where: np.ndarray | None = None) -> None:
    """Raise unless every entry (every entry where `where` is True) is finite."""
    bad_mask = ~np.isfinite(array) if where is None else ~np.isfinite(array) & where
    if np.any(bad_mask):
        bad = np.argwhere(bad_mask)[0]
        raise MetricInputError(f"{name}: not finite (NaN or inf) at index {tuple(int(i) for i in bad)}")


def _check_pair(pred: Any, gt: Any, pred_name: str, pred_ndim: int) -> tuple[np.ndarray, np.ndarray]:
    pred_arr = as_float_array(pred, pred_name)
    gt_arr = as_float_array(gt, "gt_xy_m")
    if gt_arr.ndim != 3 or gt_arr.shape[-1] != 2 or gt_arr.shape[1] < 1:
        raise MetricInputError(f"gt_xy_m: expected shape (N, T, 2) with T >= 1, got {gt_arr.shape}")
    n, t, _ = gt_arr.shape
    expected = (n, t, 2) if pred_ndim == 3 else (n, "K", t, 2)
    ok = pred_arr.ndim == pred_ndim and pred_arr.shape[-1] == 2 and pred_arr.shape[0] == n
    ok = ok and pred_arr.shape[-2] == t and (pred_ndim == 3 or pred_arr.shape[1] >= 1)
    if not ok:
        shown = "(" + ", ".join(str(d) for d in expected) + ")"
        raise MetricInputError(f"{pred_name}: expected shape {shown} to match gt_xy_m {gt_arr.shape}, "
                               f"got {pred_arr.shape}")
    check_finite(pred_arr, pred_name)
    check_finite(gt_arr, "gt_xy_m")
    return pred_arr, gt_arr


def _check_l2(per_step_l2_m: Any) -> np.ndarray:
    errors = as_float_array(per_step_l2_m, "per_step_l2_m")
    if errors.ndim != 2 or errors.shape[1] < 1:
        raise MetricInputError(f"per_step_l2_m: expected shape (N, T) with T >= 1, got {errors.shape}")
    check_finite(errors, "per_step_l2_m")
    if np.any(errors < 0):
        raise MetricInputError("per_step_l2_m: errors must be >= 0")
    return errors


def per_step_l2_m(pred_xy_m: Any, gt_xy_m: Any) -> np.ndarray:
    """Euclidean error of every waypoint.

    Args:
        pred_xy_m: (N, T, 2) predicted x, y in metres.
        gt_xy_m: (N, T, 2) ground-truth x, y in metres, same frame.

    Returns:
        float64 (N, T): e[n, k] = ||pred[n, k] - gt[n, k]||.

    Raises:
        MetricInputError: shapes differ or are not (N, T, 2), or a value is NaN / inf.
    """
    pred, gt = _check_pair(pred_xy_m, gt_xy_m, "pred_xy_m", 3)
    diff = pred - gt
    l2_m: np.ndarray = np.hypot(diff[..., 0], diff[..., 1])
    return l2_m


def horizon_step_indices(horizons_s: tuple[float, ...], step_s: float, num_steps: int) -> np.ndarray:
    """0-based waypoint index at each horizon: waypoint k (1-based) lies at k * step_s.

    With step_s = 0.5 the horizons 1, 2, 3 s are indices 1, 3, 5. int64 (len(horizons_s),).

    Raises:
        MetricInputError: step_s is not a positive finite number, a horizon is not a whole number of
            steps, or it lies beyond the last of `num_steps` waypoints.
    """
    if not is_number(step_s) or not np.isfinite(step_s) or step_s <= 0:
        raise MetricInputError(f"step_s: must be a positive number of seconds, got {step_s!r}")
    indices = []
    for horizon_s in horizons_s:
        steps = horizon_s / step_s
        k = int(round(steps))
        if k < 1 or abs(steps - k) > 1e-6:
            raise MetricInputError(f"horizons_s: {horizon_s!r} s is not a positive whole number of {step_s} s steps")
        if k > num_steps:
            raise MetricInputError(
                f"horizons_s: {horizon_s!r} s needs {k} waypoints of {step_s} s, the trajectories have {num_steps}"
            )
        indices.append(k - 1)
    return np.array(indices, dtype=np.int64)


def l2_at_horizons_m(
    per_step_l2_m: Any, horizons_s: tuple[float, ...] = PROTOCOL_HORIZONS_S, step_s: float = DEFAULT_STEP_S
) -> np.ndarray:
    """MAX protocol: the error at the waypoint of each horizon. (N, T) -> float64 (N, H)."""
    errors = _check_l2(per_step_l2_m)
    return errors[:, horizon_step_indices(horizons_s, step_s, errors.shape[1])]


def l2_avg_to_horizons_m(
    per_step_l2_m: Any, horizons_s: tuple[float, ...] = PROTOCOL_HORIZONS_S, step_s: float = DEFAULT_STEP_S
) -> np.ndarray:
    """AVG protocol: the mean error over every waypoint up to each horizon. (N, T) -> float64 (N, H)."""
    errors = _check_l2(per_step_l2_m)
    index = horizon_step_indices(horizons_s, step_s, errors.shape[1])
    avg_m: np.ndarray = np.cumsum(errors, axis=1)[:, index] / (index + 1)
    return avg_m


def ade_all_steps_m(per_step_l2_m: Any) -> np.ndarray:
    """Mean error over all T waypoints. (N, T) -> float64 (N,)."""
    ade_m: np.ndarray = _check_l2(per_step_l2_m).mean(axis=1)
    return ade_m


def per_mode_l2_m(pred_modes_xy_m: Any, gt_xy_m: Any) -> np.ndarray:
    """Euclidean error of every waypoint of every mode. (N, K, T, 2) and (N, T, 2) -> float64 (N, K, T)."""
    pred, gt = _check_pair(pred_modes_xy_m, gt_xy_m, "pred_modes_xy_m", 4)
    diff = pred - gt[:, None]
    l2_m: np.ndarray = np.hypot(diff[..., 0], diff[..., 1])
    return l2_m


def min_ade_m(pred_modes_xy_m: Any, gt_xy_m: Any) -> np.ndarray:
    """minADE_K (best-of-K oracle): the smallest all-step ADE among the K modes, per sample. -> float64 (N,)."""
    best_m: np.ndarray = per_mode_l2_m(pred_modes_xy_m, gt_xy_m).mean(axis=2).min(axis=1)
    return best_m


def min_fde_m(pred_modes_xy_m: Any, gt_xy_m: Any) -> np.ndarray:
    """minFDE_K (best-of-K oracle): the smallest last-waypoint error among the K modes, per sample (taken on
    its own, not at the minADE_K mode). -> float64 (N,)."""
    best_m: np.ndarray = per_mode_l2_m(pred_modes_xy_m, gt_xy_m)[:, :, -1].min(axis=1)
    return best_m


@dataclass(frozen=True)
class MeanStd:
    """Mean and population standard deviation (ddof=0) of a per-sample value, in its own unit."""

    mean: float
    std: float

    def __str__(self) -> str:
        return f"{self.mean:.3f} ± {self.std:.3f}"


def mean_std(values: Any, name: str = "values") -> MeanStd:
    """Mean and population std of a (N,) array of per-sample values; N >= 1."""
    array = as_float_array(values, name).reshape(-1)
    if array.size == 0:
        raise MetricInputError(f"{name}: no samples to aggregate")
    check_finite(array, name)
    return MeanStd(float(array.mean()), float(array.std()))


@dataclass(frozen=True)
class PlanningMetrics:
    """Single-trajectory metrics over N samples, each as mean ± std over samples (metres).

    Waypoint k = 1 ... T lies k * step_s after the anchor (T = 6, step_s = 0.5 s: 0.5 ... 3.0 s);
    e_k is a sample's Euclidean (L2) error at waypoint k. MAX protocol (UniAD / SSR): L2@h = e at
    the waypoint at h (1 s, 2 s, 3 s); ADE = the mean of those three; FDE = L2@3 s. Despite the name
    nothing is maximised: it is the value *at* h. AVG protocol (ST-P3 / VAD): L2@h = the mean of
    e_1 ... e_k(h). ADE over all steps: the mean of e_1 ... e_T (for the paper's 6 x 0.5 s equal to
    AVG L2@3 s). Every aggregate is a mean and a population std (ddof=0, so one sample has std 0).

    Attributes:
        num_samples: N.
        step_s: time between waypoints.
        l2_1s_m, l2_2s_m, l2_3s_m: MAX protocol, error at the waypoint at 1 / 2 / 3 s.
        ade_m: MAX protocol ADE, per sample the mean of the three values above.
        fde_m: MAX protocol FDE, the error at 3 s (same numbers as l2_3s_m).
        l2_avg_1s_m, l2_avg_2s_m, l2_avg_3s_m: AVG protocol, mean error over waypoints up to 1 / 2 / 3 s.
        ade_all_steps_m: mean error over all T waypoints.
    """

    num_samples: int
    step_s: float
    l2_1s_m: MeanStd
    l2_2s_m: MeanStd
    l2_3s_m: MeanStd
    ade_m: MeanStd
    fde_m: MeanStd
    l2_avg_1s_m: MeanStd
    l2_avg_2s_m: MeanStd
    l2_avg_3s_m: MeanStd
    ade_all_steps_m: MeanStd

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: scalars as they are, each MeanStd as {"mean": ..., "std": ...}."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = {"mean": value.mean, "std": value.std} if isinstance(value, MeanStd) else value
        return out


def summarize_l2(per_step_l2_m: Any, step_s: float = DEFAULT_STEP_S) -> PlanningMetrics:
    """Every protocol's aggregate from per-waypoint errors (N, T), N >= 1, horizons 1 / 2 / 3 s.

    Raises:
        MetricInputError: bad shape or values, no samples, or waypoints that do not reach 3 s.
    """
    errors = _check_l2(per_step_l2_m)
    if errors.shape[0] == 0:
        raise MetricInputError("per_step_l2_m: no samples to aggregate")
    at = l2_at_horizons_m(errors, PROTOCOL_HORIZONS_S, step_s)
    avg = l2_avg_to_horizons_m(errors, PROTOCOL_HORIZONS_S, step_s)
    return PlanningMetrics(
        num_samples=int(errors.shape[0]),
        step_s=float(step_s),
        l2_1s_m=mean_std(at[:, 0]),
        l2_2s_m=mean_std(at[:, 1]),
        l2_3s_m=mean_std(at[:, 2]),
        ade_m=mean_std(at.mean(axis=1)),
        fde_m=mean_std(at[:, 2]),
        l2_avg_1s_m=mean_std(avg[:, 0]),
        l2_avg_2s_m=mean_std(avg[:, 1]),
        l2_avg_3s_m=mean_std(avg[:, 2]),
        ade_all_steps_m=mean_std(errors.mean(axis=1)),
    )


def evaluate_planning(pred_xy_m: Any, gt_xy_m: Any, step_s: float = DEFAULT_STEP_S) -> PlanningMetrics:
    """`summarize_l2(per_step_l2_m(pred_xy_m, gt_xy_m), step_s)`: (N, T, 2) and (N, T, 2) -> metrics."""
    return summarize_l2(per_step_l2_m(pred_xy_m, gt_xy_m), step_s)

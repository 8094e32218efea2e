"""Collision rates of planned ego trajectories against logged agent boxes, under the MAX and AVG
protocols: pure numpy functions (`ego_box_collisions` per step, `collision_rates` over samples)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tiwm_bench.metrics.open_loop import (
    DEFAULT_STEP_S,
    PROTOCOL_HORIZONS_S,
    MetricInputError,
    as_float_array,
    check_finite,
    horizon_step_indices,
)
from tiwm_data.core.boxes import Boxes, boxes_overlap
from tiwm_data.core.checks import is_number
from tiwm_data.core.constants import PACIFICA, VehicleParameters


def _as_mask(values: Any, name: str) -> np.ndarray:
    """A bool array from bools or from numbers that are all 0 or 1."""
    array = np.asarray(values)
    if array.dtype == np.bool_:
        return array
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise MetricInputError(f"{name}: expected a bool (or 0/1) array, got dtype {array.dtype}")
    if not np.all((array == 0) | (array == 1)):
        raise MetricInputError(f"{name}: expected a bool (or 0/1) array, found values other than 0 and 1")
    return array.astype(bool)


def _check_shape(array: np.ndarray, expected: tuple[int, ...], name: str, shown: str) -> None:
    if array.shape != expected:
        raise MetricInputError(f"{name}: expected shape {shown} = {expected}, got {array.shape}")


def _check_plan_xy(plan_xy_m: Any) -> np.ndarray:
    plan = as_float_array(plan_xy_m, "plan_xy_m")
    if plan.ndim != 3 or plan.shape[-1] != 2 or plan.shape[1] < 1:
        raise MetricInputError(f"plan_xy_m: expected shape (N, T, 2) with T >= 1, got {plan.shape}")
    check_finite(plan, "plan_xy_m")
    return plan


def planned_headings_rad(plan_xy_m: Any, min_step_m: float = 0.1) -> np.ndarray:
    """Heading of each waypoint from the direction of travel.

    Waypoint k's heading is the direction of its displacement from waypoint k - 1; the first is taken
    from the origin, where the ego stands at heading 0 at the anchor time. A step shorter than
    `min_step_m` keeps the previous heading (0 before the first real step), because the direction of
    a near-zero displacement is noise: a stopped plan keeps heading 0.

    Args:
        plan_xy_m: (N, T, 2) rear-axle x, y in metres, ego frame at the anchor.
        min_step_m: shortest displacement whose direction is trusted, >= 0.

    Returns:
        float64 (N, T) headings in radians, counter-clockwise from +x, in (-pi, pi].

    Raises:
        MetricInputError: bad shape, a NaN / inf waypoint, or a bad `min_step_m`.
    """
    plan = _check_plan_xy(plan_xy_m)
    if not is_number(min_step_m) or not np.isfinite(min_step_m) \
            or min_step_m < 0:
        raise MetricInputError(f"min_step_m: must be a finite number of metres >= 0, got {min_step_m!r}")
    previous = np.concatenate([np.zeros_like(plan[:, :1]), plan[:, :-1]], axis=1)
    step = plan - previous
    raw = np.arctan2(step[..., 1], step[..., 0])
    length_m = np.hypot(step[..., 0], step[..., 1])
    # `> 0` as well, so min_step_m = 0 does not turn a zero step into atan2(0, 0) = 0.
    trusted = (length_m >= min_step_m) & (length_m > 0)
    # Forward fill: each step takes the heading of the last trusted step at or before it (-1: none yet).
    last_trusted = np.maximum.accumulate(np.where(trusted, np.arange(plan.shape[1]), -1), axis=1)
    filled = np.take_along_axis(raw, np.maximum(last_trusted, 0), axis=1)
    return np.where(last_trusted >= 0, filled, 0.0)


@dataclass(frozen=True)
class AgentBoxes:
    """Agent boxes at each sample's waypoint instants, padded to A per step: struct-of-arrays.

    Every field has shape (N, T, A) (A may be 0), in the ego frame at each sample's anchor; the
    arrays are validated by `ego_box_collisions`, which names them agent_x_m, agent_valid, …

    Attributes:
        x_m, y_m: box centres.
        heading_rad: direction of each box's length axis.
        length_m, width_m: full box size, >= 0.
        valid: bool (or 0/1); False marks padding, which never collides and may hold any value,
            NaN included.
    """

    x_m: Any
    y_m: Any
    heading_rad: Any
    length_m: Any
    width_m: Any
    valid: Any


def ego_box_collisions(plan_xy_m: Any, plan_heading_rad: Any, agents: AgentBoxes,
                       ego: VehicleParameters = PACIFICA) -> np.ndarray:
    """Whether the ego box at each waypoint overlaps any valid agent box of the same step.

    Everything is in the ego frame at the anchor time (x forward, y left, metres). Waypoint
    k = 1 ... T is the ego REAR-AXLE position k * step_s after the anchor (T = 6, step_s = 0.5 s).
    The ego box is the vehicle's box whose centre lies `rear_axle_to_center_m` ahead of the rear
    axle along the waypoint heading.

    Args:
        plan_xy_m: (N, T, 2) ego rear-axle x, y in metres, ego frame at the anchor.
        plan_heading_rad: (N, T) ego heading at each waypoint (e.g. from `planned_headings_rad`).
        agents: (N, T, A) agent boxes of the same steps, same frame.
        ego: the ego vehicle's geometry.

    Returns:
        bool (N, T): c[n, k] = the ego box at step k overlaps some valid agent box at step k. Boxes
        that only touch do not overlap (`tiwm_data.core.boxes.boxes_overlap`).

    Raises:
        MetricInputError: shapes do not match, a waypoint, heading or valid agent entry is NaN / inf,
            or a valid agent size is negative.
    """
    plan = _check_plan_xy(plan_xy_m)
    n, t, _ = plan.shape
    heading = as_float_array(plan_heading_rad, "plan_heading_rad")
    _check_shape(heading, (n, t), "plan_heading_rad", "(N, T)")
    check_finite(heading, "plan_heading_rad")

    valid = _as_mask(agents.valid, "agent_valid")
    if valid.ndim != 3 or valid.shape[:2] != (n, t):
        raise MetricInputError(f"agent_valid: expected shape (N, T, A) with (N, T) = {(n, t)}, got {valid.shape}")
    named = (("agent_x_m", agents.x_m), ("agent_y_m", agents.y_m), ("agent_heading_rad", agents.heading_rad),
             ("agent_length_m", agents.length_m), ("agent_width_m", agents.width_m))
    boxes = []
    for name, values in named:
        array = as_float_array(values, name)
        _check_shape(array, valid.shape, name, "(N, T, A) of agent_valid")
        check_finite(array, name, where=valid)
        # Padding may hold NaN; zero it so the overlap test stays quiet (the mask drops it anyway).
        boxes.append(np.where(valid, array, 0.0))
    ax, ay, ah, al, aw = boxes
    for name, size in (("agent_length_m", al), ("agent_width_m", aw)):
        if np.any(size < 0):
            bad = np.argwhere(size < 0)[0]
            raise MetricInputError(f"{name}: negative box size at index {tuple(int(i) for i in bad)}")

    # The pose is the rear axle; the box centre lies rear_axle_to_center_m ahead along the heading.
    offset_m = ego.rear_axle_to_center_m
    ego_x = (plan[..., 0] + offset_m * np.cos(heading))[..., None]
    ego_y = (plan[..., 1] + offset_m * np.sin(heading))[..., None]
    overlap = boxes_overlap(
        Boxes(ego_x, ego_y, heading[..., None], ego.length_m, ego.width_m),
        Boxes(ax, ay, ah, al, aw),
    )
    collides: np.ndarray = np.any(overlap & valid, axis=-1)
    return collides


@dataclass(frozen=True)
class CollisionRates:
    """Collision rates over N samples, as fractions in [0, 1] (not percent).

    c_k is a sample's collision flag at waypoint k (`ego_box_collisions`). MAX protocol (UniAD /
    SSR): CR@h = the rate of c at the waypoint of h, over the samples whose logged (ground-truth)
    ego box does not collide at that step; nothing is maximised. AVG protocol (ST-P3 / VAD): CR@h =
    the mean of those per-step rates over waypoints 1 ... k(h).

    Attributes:
        num_samples: N.
        max_1s, max_2s, max_3s: MAX protocol (UniAD / SSR), the rate at the waypoint of 1 / 2 / 3 s,
            over the samples not excluded there.
        avg_1s, avg_2s, avg_3s: AVG protocol (ST-P3 / VAD), the mean of the per-step MAX rates over
            waypoints up to 1 / 2 / 3 s.
        counted_1s, counted_2s, counted_3s: samples counted in max_1s / max_2s / max_3s (N minus
            those whose ground-truth ego box collides at that step).
    """

    num_samples: int
    max_1s: float
    max_2s: float
    max_3s: float
    avg_1s: float
    avg_2s: float
    avg_3s: float
    counted_1s: int
    counted_2s: int
    counted_3s: int

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict, one key per field."""
        return asdict(self)


def collision_rates(
    collides: Any,
    excluded: Any = None,
    horizons_s: tuple[float, ...] = PROTOCOL_HORIZONS_S,
    step_s: float = DEFAULT_STEP_S,
) -> CollisionRates:
    """MAX and AVG collision rates at three horizons from per-step flags.

    Per step k: rate_k = (samples colliding at k and not excluded at k) / (samples not excluded at k);
    a step where every sample is excluded has rate 0.0 (nothing counted, nothing collided).

    Args:
        collides: (N, T) bool (or 0/1), N >= 1: the planned ego box collides at step k
            (`ego_box_collisions`).
        excluded: (N, T) bool (or 0/1) or None (nothing excluded): the logged ego box collides at step
            k, so the sample is not counted at k (UniAD: the log itself is not a planner's fault).
        horizons_s: the three horizons reported as the 1s / 2s / 3s fields, in that order.
        step_s: time between waypoints.

    Returns:
        `CollisionRates`: max_* = rate_k(h); avg_* = mean of rate_0 ... rate_k(h) (0-based k).

    Raises:
        MetricInputError: bad shape or values, no samples, not three horizons, or horizons beyond T.
    """
    hits = _as_mask(collides, "collides")
    if hits.ndim != 2 or hits.shape[1] < 1:
        raise MetricInputError(f"collides: expected shape (N, T) with T >= 1, got {hits.shape}")
    if hits.shape[0] == 0:
        raise MetricInputError("collides: no samples to aggregate")
    if excluded is None:
        skip = np.zeros_like(hits)
    else:
        skip = _as_mask(excluded, "excluded")
        _check_shape(skip, hits.shape, "excluded", "(N, T) of collides")
    if len(horizons_s) != 3:
        raise MetricInputError(f"horizons_s: expected three horizons (the 1s / 2s / 3s fields), got {horizons_s!r}")
    index = horizon_step_indices(tuple(horizons_s), step_s, hits.shape[1])

    counted = np.sum(~skip, axis=0)
    collided = np.sum(hits & ~skip, axis=0)
    per_step = np.where(counted > 0, collided / np.maximum(counted, 1), 0.0)
    at = per_step[index]
    avg = np.cumsum(per_step)[index] / (index + 1)
    return CollisionRates(
        num_samples=int(hits.shape[0]),
        max_1s=float(at[0]),
        max_2s=float(at[1]),
        max_3s=float(at[2]),
        avg_1s=float(avg[0]),
        avg_2s=float(avg[1]),
        avg_3s=float(avg[2]),
        counted_1s=int(counted[index[0]]),
        counted_2s=int(counted[index[1]]),
        counted_3s=int(counted[index[2]]),
    )

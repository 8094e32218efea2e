"""What the tokens have learned, as pure functions of arrays, logged per epoch by the trainer: a
collapsed representation (every sample the same token) has effective rank 1 and mean cosine 1, a
tokenizer that does not see the ego's speed a speed-probe R² near 0; and how well two frames' map
agrees for each travel distance (`map_registration_costs`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final

import cv2
import numpy as np

from tiwm_data.core.geometry import ego_from_world

#: Travel distances (m) between two frames 0.5 s apart that `map_registration_costs` tries: 0 … 24 m/s.
TRAVEL_GRID_M: Final[np.ndarray] = np.arange(0.0, 12.0 + 1e-9, 0.25)


def _matrix(features: np.ndarray) -> np.ndarray:
    x = np.asarray(features, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"features: expected (S >= 2, D), got {x.shape}")
    return x


def effective_rank(features: np.ndarray) -> float:
    """Roy & Vetterli's effective rank of the centred (S, D) matrix: exp(H(σ / Σσ)).

    d orthogonal directions of equal spread give d; a rank-1 matrix gives 1; all rows equal
    (nothing left after centring) gives 0.
    """
    x = _matrix(features)
    singular = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    total = singular.sum()
    if total <= 1e-12 * max(1.0, np.abs(x).max()):
        return 0.0
    p = singular[singular > 0] / total
    return float(np.exp(-(p * np.log(p)).sum()))


def mean_pairwise_cosine(features: np.ndarray) -> float:
    """Mean cosine similarity over all pairs of different rows of (S, D) (rows of norm 0 count as 0)."""
    x = _matrix(features)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    unit = np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)
    s = len(unit)
    total = unit.sum(axis=0)
    # Σ_{i≠j} u_i·u_j = ‖Σ u‖² − Σ ‖u_i‖²
    off_diagonal = total @ total - (unit * unit).sum()
    return float(off_diagonal / (s * (s - 1)))


def ridge_fit(features: np.ndarray, target: np.ndarray, alpha: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """A ridge regression from z-scored (S, D) features to (S,) `target` (the intercept is not penalized).

    Returns:
        predict: (S', D) features -> (S',) predictions, z-scored with the fitting features' statistics.
    """
    x, y = _matrix(features), np.asarray(target, dtype=np.float64).reshape(-1)
    mean, std = x.mean(axis=0), x.std(axis=0)
    std[std < 1e-12] = 1.0
    z = (x - mean) / std
    y_mean = y.mean()
    weights = np.linalg.solve(z.T @ z + alpha * np.eye(z.shape[1]), z.T @ (y - y_mean))
    return lambda rows: y_mean + ((np.asarray(rows, dtype=np.float64) - mean) / std) @ weights


def ridge_probe_r2(features: np.ndarray, target: np.ndarray, groups: np.ndarray, alpha: float = 1.0) -> float:
    """Held-out R² of a ridge regression from z-scored features to `target`.

    The samples are split by group (e.g. scenario): groups in an even position of their sorted
    order fit the probe, the others score it, so correlated samples of one scenario never sit on
    both sides. R² = 1 − SS_res / SS_tot on the held-out half (can be negative).

    Args:
        features: (S, D).
        target: (S,).
        groups: (S,) group label of each sample (two groups at least).
        alpha: ridge penalty on the z-scored features (the intercept is not penalized).
    """
    x = _matrix(features)
    y = np.asarray(target, dtype=np.float64).reshape(-1)
    labels = np.asarray(groups)
    if y.shape[0] != x.shape[0] or labels.shape[0] != x.shape[0]:
        raise ValueError(f"features {x.shape}, target {y.shape} and groups {labels.shape}: need one row each")
    unique, inverse = np.unique(labels, return_inverse=True)
    if unique.size < 2:
        raise ValueError("groups: need at least two groups to hold one half out")
    fit = inverse % 2 == 0
    residual = y[~fit] - ridge_fit(x[fit], y[fit], alpha)(x[~fit])
    total = ((y[~fit] - y[~fit].mean()) ** 2).sum()
    if total <= 0:
        return float("nan")
    return float(1.0 - (residual ** 2).sum() / total)


def ego_speed_mps(history_poses: np.ndarray, step_s: float) -> np.ndarray:
    """(S, H, 3) rear-axle poses in the ego frame at t (the last row is the origin) -> (S,) the
    speed over the last history step, ‖p_{t−step}‖ / step_s."""
    poses = np.asarray(history_poses, dtype=np.float64)
    speed_mps: np.ndarray = np.linalg.norm(poses[:, -2, :2], axis=1) / float(step_s)
    return speed_mps


def map_registration_costs(previous: np.ndarray, current: np.ndarray, pose_prev_in_cur: np.ndarray,
                           pixel_from_ego_m: np.ndarray, crop_px: int,
                           travel_grid_m: np.ndarray = TRAVEL_GRID_M) -> np.ndarray:
    """Sum of absolute map-pixel differences in the central crop for each travel distance.

    The map of the earlier frame is warped (bilinearly) into the later one as if the ego had travelled
    d metres: the heading change and the direction of travel are the logged pose's, its distance is
    replaced by each value of `travel_grid_m`. Frames are ego-centred, so the best d is the ego's travel
    wherever the map has something that does not look the same when shifted along the road.

    Args:
        previous, current: (C, S, S) map channels of the two frames (0/1 values).
        pose_prev_in_cur: (3,) the ego pose of the earlier frame in the ego frame of the later one
            (x_m, y_m, heading_rad).
        pixel_from_ego_m: (3, 3) the raster's ego → pixel transform (`tiwm_data.raster.pixel_from_ego`).
        crop_px: side of the central window scored.
        travel_grid_m: (G,) distances tried.

    Returns:
        float64 (G,).
    """
    x, y, heading = (float(v) for v in pose_prev_in_cur)
    distance = math.hypot(x, y)
    direction = np.array([x, y]) / distance if distance > 1e-6 else np.array([-1.0, 0.0])
    ego_from_pixel = np.linalg.inv(pixel_from_ego_m)
    size = current.shape[-1]
    lo, hi = (size - crop_px) // 2, (size + crop_px) // 2
    target = current[:, lo:hi, lo:hi].astype(np.float32)
    source = np.ascontiguousarray(np.moveaxis(previous, 0, -1), dtype=np.float32)  # (S, S, C) for OpenCV
    costs = np.empty(len(travel_grid_m))
    for i, d in enumerate(travel_grid_m):
        # the earlier frame is the ego frame of the later one's pose d · direction, heading h
        travel_x_m, travel_y_m = direction * d
        src_from_dst = pixel_from_ego_m @ ego_from_world(travel_x_m, travel_y_m, heading) @ ego_from_pixel
        warped = cv2.warpAffine(source, src_from_dst[:2], (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(size, size, -1)
        costs[i] = float(np.abs(np.moveaxis(warped, -1, 0)[:, lo:hi, lo:hi] - target).sum())
    return costs

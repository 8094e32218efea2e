"""Polyline helpers for the city generator: Bézier curves, resampling, offsets, headings."""

from __future__ import annotations

import numpy as np


def unit(heading_rad: float) -> np.ndarray:
    """The unit vector (2,) of a heading."""
    return np.array([np.cos(heading_rad), np.sin(heading_rad)])


def cubic_bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray,
                 num: int = 400) -> np.ndarray:
    """Dense samples of a cubic Bézier curve, (num, 2)."""
    t = np.linspace(0.0, 1.0, num)[:, None]
    u = 1.0 - t
    curve: np.ndarray = u**3 * p0 + 3 * u**2 * t * p1 + 3 * u * t**2 * p2 + t**3 * p3
    return curve


def hermite(p0: np.ndarray, heading0_rad: float, p1: np.ndarray, heading1_rad: float,
            handle_m: float, num: int = 400) -> np.ndarray:
    """G1 curve from p0 (leaving at heading0) to p1 (arriving at heading1), (num, 2)."""
    return cubic_bezier(p0, p0 + handle_m * unit(heading0_rad), p1 - handle_m * unit(heading1_rad), p1, num)


def arc_lengths(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length of a polyline, (n,) starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def resample(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a polyline at (almost) uniform arc-length spacing, keeping both ends."""
    s = arc_lengths(xy)
    count = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    targets = np.linspace(0.0, s[-1], count)
    return np.column_stack([np.interp(targets, s, xy[:, 0]), np.interp(targets, s, xy[:, 1])])


def tangent_headings(xy: np.ndarray) -> np.ndarray:
    """Heading of the tangent at each vertex (central differences), (n,)."""
    d = np.gradient(xy, axis=0)
    headings: np.ndarray = np.arctan2(d[:, 1], d[:, 0])
    return headings


def offset(xy: np.ndarray, distance_m: float) -> np.ndarray:
    """Parallel polyline `distance_m` to the left (negative: right) of the driving direction."""
    h = tangent_headings(xy)
    shifted: np.ndarray = xy + distance_m * np.column_stack([-np.sin(h), np.cos(h)])
    return shifted


def curvature(xy: np.ndarray) -> np.ndarray:
    """Signed curvature (1/m, left positive) at each vertex, (n,)."""
    h = np.unwrap(tangent_headings(xy))
    s = arc_lengths(xy)
    kappa: np.ndarray = np.gradient(h, s)
    return kappa


def slice_by_arc(xy: np.ndarray, start_m: float, end_m: float) -> np.ndarray:
    """The part of a polyline between two arc lengths, with interpolated end points."""
    s = arc_lengths(xy)
    start_m, end_m = max(0.0, start_m), min(s[-1], end_m)
    inner = (s > start_m) & (s < end_m)
    ends = [np.array([[np.interp(v, s, xy[:, 0]), np.interp(v, s, xy[:, 1])]]) for v in (start_m, end_m)]
    return np.concatenate([ends[0], xy[inner], ends[1]])


def point_at(xy: np.ndarray, s_m: float) -> tuple[np.ndarray, float]:
    """Point and tangent heading at arc length `s_m`."""
    s = arc_lengths(xy)
    i = int(np.clip(np.searchsorted(s, s_m) - 1, 0, len(s) - 2))
    d = xy[i + 1] - xy[i]
    frac = (s_m - s[i]) / max(s[i + 1] - s[i], 1e-9)
    return xy[i] + frac * d, float(np.arctan2(d[1], d[0]))

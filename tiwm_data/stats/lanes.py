"""Lane changes in the samples' futures: a point-in-lane lookup over the map's LANE polygons."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from tiwm_data.dataset.samples import SampleSpec
from tiwm_data.dataset.scenario import EgoTrack, MapFeature
from tiwm_data.stats.polygons import polygons_of


@dataclass(frozen=True)
class LaneLookup:
    """LANE polygons of one map with their roadblock and lane index, for point-in-lane queries.

    Attributes:
        polygons: object (num_lanes,) shapely polygons.
        roadblock_code: int64 (num_lanes,), dense code of `roadblock_id`.
        lane_index: int64 (num_lanes,), 0 = leftmost lane of the roadblock.
        tree: STRtree over `polygons`.
    """

    polygons: np.ndarray
    roadblock_code: np.ndarray
    lane_index: np.ndarray
    tree: shapely.STRtree


def build_lane_lookup(map_features: Sequence[MapFeature]) -> LaneLookup | None:
    """Index the LANE features that carry both `roadblock_id` and `lane_index`; None if there are none."""
    lanes = [
        f for f in map_features
        if f.layer == "LANE" and f.roadblock_id is not None and f.lane_index is not None
    ]
    if not lanes:
        return None
    polygons = polygons_of(lanes)
    _, roadblock_code = np.unique(np.array([f.roadblock_id for f in lanes], dtype=object).astype(str),
                                  return_inverse=True)
    lane_index = np.array([int(f.lane_index) for f in lanes], dtype=np.int64)  # type: ignore[arg-type]
    return LaneLookup(polygons, roadblock_code.astype(np.int64), lane_index, shapely.STRtree(polygons))


def lanes_containing_xy(lookup: LaneLookup, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (point, lane) pairs where the lane polygon contains the point.

    Args:
        x_m, y_m: float (num_points,) world coordinates.

    Returns:
        (point_index, lane_index_in_lookup), two int64 arrays of equal length; a point on no lane
        is absent, a point on two overlapping lanes appears twice.
    """
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    # Bounding-box candidates from the tree, then the exact test on those pairs only.
    point_index, lane = lookup.tree.query(shapely.points(x, y))
    inside = shapely.contains_xy(lookup.polygons[lane], x[point_index], y[point_index])
    return point_index[inside].astype(np.int64), lane[inside].astype(np.int64)


def lane_change_flags(
    ego: EgoTrack, anchors: np.ndarray, lookup: LaneLookup | None, spec: SampleSpec = SampleSpec()
) -> np.ndarray:
    """Whether each sample changes lane within its future.

    A sample changes lane when a roadblock holds the rear axle both at t and at t + horizon (3 s)
    but no lane of that roadblock holds it at both instants, i.e. the lane index differs.
    Points on no LANE (inside an intersection, off the map) never count: turning through a
    junction is a turn, not a lane change.

    Returns:
        bool (num_samples,).
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    num_samples = anchors.size
    flags = np.zeros(num_samples, dtype=bool)
    if lookup is None or num_samples == 0:
        return flags
    frames = np.concatenate([anchors, anchors + spec.future_span_frames])
    point, lane = lanes_containing_xy(lookup, ego.x_world_m[frames], ego.y_world_m[frames])
    sample = point % num_samples
    at_end = point >= num_samples
    num_roadblocks = int(lookup.roadblock_code.max()) + 1
    num_lane_indices = int(lookup.lane_index.max()) + 1
    # Integer keys (sample, roadblock) and (sample, roadblock, lane index) turn the set logic into
    # sorted-array intersections.
    key_roadblock = sample * num_roadblocks + lookup.roadblock_code[lane]
    key_lane = key_roadblock * num_lane_indices + lookup.lane_index[lane]
    shared_roadblocks = np.intersect1d(key_roadblock[~at_end], key_roadblock[at_end])
    same_lane_roadblocks = np.intersect1d(key_lane[~at_end], key_lane[at_end]) // num_lane_indices
    changed = np.setdiff1d(shared_roadblocks, same_lane_roadblocks)
    flags[changed // num_roadblocks] = True
    return flags

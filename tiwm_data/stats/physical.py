"""Physical sanity of a scenario: overlapping vehicle boxes and moving vehicles off the drivable area."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from tiwm_data.core.boxes import DEFAULT_MIN_PENETRATION_M, Boxes, box_circumradius_m, boxes_overlap
from tiwm_data.core.constants import PACIFICA, VehicleParameters
from tiwm_data.dataset.scenario import EgoTrack, MapFeature, Scenario
from tiwm_data.stats.motion import ego_speed_mps
from tiwm_data.stats.polygons import polygons_of

#: A vehicle faster than this is "moving" for the drivable-area check.
MOVING_VEHICLE_SPEED_MPS: float = 0.5
#: nuPlan's drivable-area compliance tolerance (docs/metrics_description.md).
DRIVABLE_AREA_TOLERANCE_M: float = 0.3
#: Layers whose union is the drivable area here (nuPlan's DRIVABLE_AREA also has car parks and
#: generic drivable areas, which this data model does not carry).
DRIVABLE_LAYERS: tuple[str, ...] = ("LANE", "LANE_CONNECTOR", "INTERSECTION")


def ego_box_centre_world_m(ego: EgoTrack, vehicle: VehicleParameters = PACIFICA) -> np.ndarray:
    """Centre of the ego box, `rear_axle_to_center_m` ahead of the rear axle. float64 (num_frames, 2)."""
    d = vehicle.rear_axle_to_center_m
    return np.stack(
        [ego.x_world_m + d * np.cos(ego.heading_world_rad), ego.y_world_m + d * np.sin(ego.heading_world_rad)],
        axis=-1,
    )


@dataclass(frozen=True)
class OverlapCounts:
    """Overlapping vehicle-box pairs per frame.

    Attributes:
        pairs_per_frame: int64 (num_frames,), overlapping pairs among ego + vehicle agents.
        ego_pairs_per_frame: int64 (num_frames,), those of them that involve the ego.
    """

    pairs_per_frame: np.ndarray
    ego_pairs_per_frame: np.ndarray


#: Bound on num_frames_in_chunk * pairs_per_frame for the padded distance pre-filter (memory).
_PAIR_CHUNK_ELEMENTS = 1 << 21


def vehicle_overlaps(
    scenario: Scenario,
    vehicle: VehicleParameters = PACIFICA,
    min_penetration_m: float = DEFAULT_MIN_PENETRATION_M,
) -> OverlapCounts:
    """Count, per frame, pairs of vehicle boxes that overlap (ego included, Pacifica footprint).

    Only agents of category "vehicle" take part. Pairs whose centres are farther apart than the
    sum of their circumradii cannot touch and are dropped before the separating-axis test.
    """
    ego, agents = scenario.ego, scenario.agents
    num_frames = len(ego)
    centre = ego_box_centre_world_m(ego, vehicle)
    is_vehicle = agents.category == "vehicle" if len(agents) else np.zeros(0, dtype=bool)
    # Ego rows first, so the stable sort puts the ego at rank 0 of every frame.
    frame = np.concatenate([np.arange(num_frames, dtype=np.int64), agents.frame_index[is_vehicle].astype(np.int64)])
    columns = {
        "x": np.concatenate([centre[:, 0], agents.x_world_m[is_vehicle]]),
        "y": np.concatenate([centre[:, 1], agents.y_world_m[is_vehicle]]),
        "h": np.concatenate([ego.heading_world_rad, agents.heading_world_rad[is_vehicle]]),
        "l": np.concatenate([np.full(num_frames, vehicle.length_m), agents.length_m[is_vehicle]]),
        "w": np.concatenate([np.full(num_frames, vehicle.width_m), agents.width_m[is_vehicle]]),
    }
    pairs = np.zeros(num_frames, dtype=np.int64)
    ego_pairs = np.zeros(num_frames, dtype=np.int64)
    if num_frames == 0:
        return OverlapCounts(pairs, ego_pairs)
    order = np.argsort(frame, kind="stable")
    frame = frame[order]
    columns = {k: v[order] for k, v in columns.items()}
    per_frame = np.bincount(frame, minlength=num_frames)
    first_row = np.cumsum(per_frame) - per_frame
    rank = np.arange(len(frame)) - first_row[frame]
    width = int(per_frame.max())
    if width < 2:
        return OverlapCounts(pairs, ego_pairs)
    # Padded (num_frames, width) tables; empty slots are NaN so every comparison with them fails.
    padded = {}
    for name, values in columns.items():
        table = np.full((num_frames, width), np.nan)
        table[frame, rank] = values
        padded[name] = table
    radius = box_circumradius_m(padded["l"], padded["w"])
    # Every unordered pair of slots once: (num_pairs,) slot indices with first < second.
    first, second = np.triu_indices(width, k=1)
    chunk = max(1, _PAIR_CHUNK_ELEMENTS // first.size)
    for start in range(0, num_frames, chunk):
        stop = min(num_frames, start + chunk)
        cx, cy, r = padded["x"][start:stop], padded["y"][start:stop], radius[start:stop]
        dx = cx[:, first] - cx[:, second]
        dy = cy[:, first] - cy[:, second]
        reach = r[:, first] + r[:, second]
        # Squared distances avoid a square root per pair; NaN slots compare False.
        f, pair = np.nonzero(dx * dx + dy * dy <= reach * reach)
        if f.size == 0:
            continue
        i, j = first[pair], second[pair]
        f = f + start
        hit = boxes_overlap(
            Boxes(padded["x"][f, i], padded["y"][f, i], padded["h"][f, i], padded["l"][f, i], padded["w"][f, i]),
            Boxes(padded["x"][f, j], padded["y"][f, j], padded["h"][f, j], padded["l"][f, j], padded["w"][f, j]),
            min_penetration_m=min_penetration_m,
        )
        pairs += np.bincount(f[hit], minlength=num_frames)
        ego_pairs += np.bincount(f[hit & (i == 0)], minlength=num_frames)
    return OverlapCounts(pairs, ego_pairs)


def build_drivable_area(
    map_features: Sequence[MapFeature], tolerance_m: float = DRIVABLE_AREA_TOLERANCE_M
) -> shapely.Geometry | None:
    """Union of the LANE, LANE_CONNECTOR and INTERSECTION polygons grown by `tolerance_m` (nuPlan's
    0.3 m drivable-area tolerance), prepared for fast point queries; None if the map has none."""
    polygons = polygons_of([f for f in map_features if f.layer in DRIVABLE_LAYERS])
    if not len(polygons):
        return None
    area = shapely.union_all(polygons).buffer(tolerance_m)
    shapely.prepare(area)
    return area


def outside_drivable_area(x_m: np.ndarray, y_m: np.ndarray, drivable_area: shapely.Geometry | None) -> np.ndarray:
    """Whether each point lies outside the (tolerance-grown) drivable area.

    Args:
        x_m, y_m: float (num_points,) world coordinates.
        drivable_area: from `build_drivable_area`; None means no drivable area, so every point
            is outside.

    Returns:
        bool (num_points,).
    """
    x = np.asarray(x_m, dtype=np.float64).reshape(-1)
    y = np.asarray(y_m, dtype=np.float64).reshape(-1)
    if drivable_area is None or x.size == 0:
        return np.ones(x.size, dtype=bool)
    outside: np.ndarray = ~shapely.contains_xy(drivable_area, x, y)
    return outside


def moving_vehicles_off_drivable(
    scenario: Scenario,
    drivable_area: shapely.Geometry | None,
    vehicle: VehicleParameters = PACIFICA,
    moving_speed_mps: float = MOVING_VEHICLE_SPEED_MPS,
) -> dict[str, int]:
    """Moving vehicle observations (ego frames and vehicle-agent rows faster than moving_speed_mps)
    and how many of them have their box centre outside the drivable area.

    Returns:
        {"ego_moving", "ego_off", "agents_moving", "agents_off"} counts.
    """
    ego, agents = scenario.ego, scenario.agents
    ego_moving = ego_speed_mps(ego) > moving_speed_mps
    centre = ego_box_centre_world_m(ego, vehicle)[ego_moving]
    ego_off = outside_drivable_area(centre[:, 0], centre[:, 1], drivable_area)
    if len(agents):
        moving = (agents.category == "vehicle") & (
            np.hypot(agents.vx_world_mps, agents.vy_world_mps) > moving_speed_mps
        )
        agents_off = outside_drivable_area(agents.x_world_m[moving], agents.y_world_m[moving], drivable_area)
    else:
        agents_off = np.zeros(0, dtype=bool)
    return {
        "ego_moving": int(ego_moving.sum()),
        "ego_off": int(ego_off.sum()),
        "agents_moving": int(agents_off.size),
        "agents_off": int(agents_off.sum()),
    }

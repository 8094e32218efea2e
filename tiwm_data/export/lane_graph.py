"""What nuPlan's map and log files derive from lanes and connectors, for the exporter: lane boundaries,
roadblock and roadblock-connector polygons, and an ego path's route (docs/nuplan.md: notes (h), (k), (l)
of "The map.gpkg layout", and "Exports the unmodified devkit loads")."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from tiwm_data.dataset.scenario import MapFeature


def roadblock_polygons(features: Sequence[MapFeature]) -> dict[int, BaseGeometry]:
    """{roadblock fid: polygon} of `features` (lanes, or connectors) grouped by roadblock_id, by fid: the union
    of the group's polygons; if they do not touch, the union closed by 1 cm, and if still in pieces its convex
    hull (nuPlan's layers hold one polygon per roadblock)."""
    groups: dict[int, list[shapely.Polygon]] = {}
    for feature in features:
        if feature.roadblock_id is not None:
            groups.setdefault(int(feature.roadblock_id), []).append(shapely.Polygon(feature.coords_world_m))
    out: dict[int, BaseGeometry] = {}
    for fid in sorted(groups):
        union = shapely.union_all(shapely.make_valid(np.array(groups[fid], dtype=object)))
        if union.geom_type != "Polygon":
            union = union.buffer(0.01, join_style="mitre").buffer(-0.01, join_style="mitre")
        if union.geom_type != "Polygon":
            union = union.convex_hull
        out[fid] = union
    return out


@dataclass(frozen=True)
class RoadblockConnector:
    """One `lane_group_connectors` row: the roadblocks it leaves and enters (None where the map lacks the lane)."""

    polygon: BaseGeometry
    from_roadblock: int | None
    to_roadblock: int | None
    intersection: int | None


def roadblock_connectors(lanes: Sequence[MapFeature],
                         connectors: Sequence[MapFeature]) -> dict[int, RoadblockConnector]:
    """{roadblock connector fid: RoadblockConnector} of `connectors` grouped by roadblock_id. Each end (and the
    intersection) comes from the first connector of the group (by the order given) that has it in the map: all of a
    group join the same two roadblocks."""
    roadblock_of = {lane.feature_id: lane.roadblock_id for lane in lanes}
    ends: dict[int, list[int | None]] = {}
    for conn in connectors:
        if conn.roadblock_id is None:
            continue
        found = (roadblock_of.get(conn.exit_lane_id or ""), roadblock_of.get(conn.entry_lane_id or ""),
                 conn.intersection_id)
        known = ends.setdefault(int(conn.roadblock_id), [None, None, None])
        for k, value in enumerate(found):
            if known[k] is None and value is not None:
                known[k] = int(value)
    return {fid: RoadblockConnector(polygon, *ends[fid]) for fid, polygon in roadblock_polygons(connectors).items()}


def _nearest_edge(ring: np.ndarray, point: np.ndarray) -> int:
    """Index i of the ring edge (ring[i], ring[i + 1 mod n]) nearest to `point`."""
    a, b = ring, np.roll(ring, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
    return int(np.argmin(np.hypot(*(a + t[:, None] * ab - point).T)))


def lane_boundaries(polygon_xy: np.ndarray, baseline_xy: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) boundary polylines, (n, 2) each, of a lane or connector polygon (its ring without the closing
    vertex) whose centreline is `baseline_xy`, both in the driving direction.

    The ring is cut at the two edges nearest to the centreline's first and last vertex (the lane's start and end
    caps); the chain on the left of the centreline's first segment is the left boundary. Where that fails (both
    ends nearest to one edge, or a side of a single vertex) the sides are the centreline offset by half the mean
    width (area / length); without a centreline, the ring's two halves.
    """
    ring = np.asarray(polygon_xy, np.float64)
    n = len(ring)
    if baseline_xy is None or len(baseline_xy) < 2:
        half = n // 2  # n >= 3: both halves hold at least 2 vertices
        return ring[:half + 1], ring[half:][::-1]
    start, end = baseline_xy[0], baseline_xy[-1]
    i_start, i_end = _nearest_edge(ring, start), _nearest_edge(ring, end)
    forward = ring[np.arange(i_start + 1, i_start + 1 + (i_end - i_start) % n) % n]  # start cap -> end cap
    backward = ring[np.arange(i_end + 1, i_end + 1 + (i_start - i_end) % n) % n][::-1]
    if i_start == i_end or len(forward) < 2 or len(backward) < 2:
        line = shapely.LineString(baseline_xy)
        half_width = shapely.Polygon(ring).area / max(line.length, 1e-9) / 2.0
        left = np.asarray(line.offset_curve(half_width).coords)
        right = np.asarray(line.offset_curve(-half_width).coords)
        return left, right
    direction = baseline_xy[1] - baseline_xy[0]
    offset = forward[0] - start
    if direction[0] * offset[1] - direction[1] * offset[0] > 0:
        return forward, backward
    return backward, forward


def route_roadblock_ids(features: Sequence[MapFeature], x_world_m: np.ndarray, y_world_m: np.ndarray) -> list[str]:
    """The roadblock and roadblock-connector ids an ego path (rear axle, world frame) drives through, as the devkit's
    `get_roadblock_ids_from_trajectory` finds them: a point inside the last one found is skipped; otherwise the
    candidates (the last one's outgoing edges, else every roadblock containing the point, else every roadblock
    connector) are narrowed to those containing the point, and a single survivor joins the route."""
    lanes = [f for f in features if f.layer == "LANE"]
    conns = [f for f in features if f.layer == "LANE_CONNECTOR"]
    polygons: dict[tuple[str, int], BaseGeometry] = {("rb", k): g for k, g in roadblock_polygons(lanes).items()}
    outgoing: dict[tuple[str, int], list[tuple[str, int]]] = {key: [] for key in polygons}
    for fid, rbc in roadblock_connectors(lanes, conns).items():
        polygons[("rbc", fid)] = rbc.polygon
        outgoing[("rbc", fid)] = [] if rbc.to_roadblock is None else [("rb", rbc.to_roadblock)]
        if rbc.from_roadblock is not None:
            outgoing.setdefault(("rb", rbc.from_roadblock), []).append(("rbc", fid))
    for geometry in polygons.values():
        shapely.prepare(geometry)

    def contains(key: tuple[str, int], x: float, y: float) -> bool:
        return key in polygons and bool(shapely.contains_xy(polygons[key], x, y))

    route: list[str] = []
    last: tuple[str, int] | None = None
    candidates: list[tuple[str, int]] = []
    xs, ys = np.asarray(x_world_m, np.float64).tolist(), np.asarray(y_world_m, np.float64).tolist()
    for x, y in zip(xs, ys, strict=True):
        if last is not None and contains(last, x, y):
            continue
        if last is not None and not candidates:
            candidates = list(outgoing.get(last, []))
        candidates = [key for key in candidates if contains(key, x, y)]
        if not candidates:
            candidates = ([key for key in polygons if key[0] == "rb" and contains(key, x, y)]
                          or [key for key in polygons if key[0] == "rbc" and contains(key, x, y)])
            if len(candidates) != 1:
                continue
        if len(candidates) == 1:
            last = candidates.pop()
            route.append(str(last[1]))
    return route

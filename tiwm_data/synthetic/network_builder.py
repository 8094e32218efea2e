"""Draws a synthetic city's road network: a perturbed grid of junctions joined by straight and
curved roads.

Layout, following nuPlan's map semantics (docs/synthetic.md, Road network):
- every road is two-way with 1–3 lanes per direction; the lanes of one direction form a roadblock;
  LANE polygons stop at the junction box, where LANE_CONNECTORs (G1 cubic curves) join them;
- the INTERSECTION polygon covers all connectors of a junction;
- controlled approaches get STOP_LINE polygons (lane width × 2 m) ending 1.2 m before a 3 m
  CROSSWALK, or 1 m before the box when the arm has no crosswalk;
- long roads may get a mid-block crosswalk with PED_CROSSING stop lines;
- roads on the grid's outer nodes continue as arms to the map edge, where traffic enters and leaves.
Right-hand traffic; lane index 0 is the leftmost lane of a roadblock.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from tiwm_data.core.boxes import box_corners
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.synthetic.geometry import (
    arc_lengths,
    cubic_bezier,
    hermite,
    offset,
    point_at,
    resample,
    slice_by_arc,
    unit,
)
from tiwm_data.synthetic.network import Crosswalk, Junction, Network, ParkedCar, Roadblock, Segment, StopLine

LANE_SPACING_M = 1.0
CONNECTOR_SPACING_M = 0.5
CROSSWALK_WIDTH_M = 3.0
STOP_LINE_DEPTH_M = 2.0
STOP_BAR_TO_CROSSWALK_M = 1.2  # MUTCD: at least 4 ft before the crosswalk
MIN_CONNECTOR_RADIUS_M = 4.0
CONFLICT_HALF_WIDTH_M = 1.5


class NetworkRejectedError(Exception):
    """A random draw produced invalid geometry; the generator draws again."""


@dataclass
class _Road:
    a: int  # node index
    b: int  # node index, or -1 for an arm ending at the map edge
    ref: np.ndarray  # dense reference polyline from a to b
    lanes_per_direction: int
    lane_width_m: float
    speed_limit_mps: float

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_direction * self.lane_width_m


class _Ids:
    """Numeric feature ids, unique per layer, issued in creation order (nuPlan fids are integers)."""

    def __init__(self) -> None:
        self._next = {"LANE": 1000, "LANE_CONNECTOR": 5000, "ROADBLOCK": 200, "ROADBLOCK_CONNECTOR": 600,
                      "INTERSECTION": 100, "STOP_LINE": 30000, "CROSSWALK": 40000}

    def __call__(self, layer: str) -> str:
        value = self._next[layer]
        self._next[layer] += 1
        return str(value)


def build_network(rng: np.random.Generator, max_attempts: int = 50) -> Network:
    """Draw cities until one passes the geometry checks."""
    for _ in range(max_attempts):
        try:
            return _build_once(rng)
        except NetworkRejectedError:
            continue
    raise RuntimeError("synthetic network: no valid city in 50 draws; the generator parameters are inconsistent")


def _grid(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[int, int]], list[tuple[int, float]]]:
    """Junction nodes, internal edges and boundary arms (node, outward heading)."""
    nx, ny = rng.choice([2, 3], p=[0.6, 0.4]), rng.choice([2, 3], p=[0.6, 0.4])
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(180.0, 320.0, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(180.0, 320.0, ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-10.0, 10.0, (nx * ny, 2))

    def node(i: int, j: int) -> int:
        return j * nx + i

    edges = [(node(i, j), node(i + 1, j)) for j in range(ny) for i in range(nx - 1)]
    edges += [(node(i, j), node(i, j + 1)) for j in range(ny - 1) for i in range(nx)]
    arms: list[tuple[int, float]] = []
    for j in range(ny):
        for i in range(nx):
            sides = [h for cond, h in ((i == 0, np.pi), (i == nx - 1, 0.0), (j == 0, -np.pi / 2),
                                       (j == ny - 1, np.pi / 2)) if cond]
            for h in sides:
                if rng.random() < 0.75:
                    arms.append((node(i, j), h + rng.uniform(-0.14, 0.14)))
    degree = np.zeros(len(nodes), int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    internal = degree.copy()
    for n, _ in arms:
        degree[n] += 1
    # Remove some internal edges (T-junctions) while every node keeps >= 3 arms and >= 2 internal.
    for k in rng.permutation(len(edges)):
        a, b = edges[k]
        if rng.random() < 0.2 and min(degree[a], degree[b]) >= 4 and min(internal[a], internal[b]) >= 3:
            edges[k] = (-1, -1)
            degree[[a, b]] -= 1
            internal[[a, b]] -= 1
    edges = [e for e in edges if e[0] >= 0]
    # Nodes with only two arms would be bends, not junctions: give them an arm to the map edge.
    for j in range(ny):
        for i in range(nx):
            n = node(i, j)
            sides = [h for cond, h in ((i == 0, np.pi), (i == nx - 1, 0.0), (j == 0, -np.pi / 2),
                                       (j == ny - 1, np.pi / 2)) if cond]
            used = {round(h) for m, h in arms if m == n}
            for h in sides:
                if degree[n] >= 3:
                    break
                if round(h) not in used:
                    arms.append((n, h))
                    degree[n] += 1
            if degree[n] < 3:
                raise NetworkRejectedError("node with fewer than 3 arms")
    return nodes, edges, arms


def _roads(rng: np.random.Generator, nodes: np.ndarray, edges: list[tuple[int, int]],
           arms: list[tuple[int, float]]) -> list[_Road]:
    roads = []

    def template() -> tuple[int, float, float]:
        return (int(rng.choice([1, 2, 3], p=[0.35, 0.5, 0.15])), float(rng.uniform(3.1, 3.6)),
                float(rng.choice([11.2, 13.4, 15.6, 17.9, 20.1], p=[0.15, 0.25, 0.3, 0.2, 0.1])))

    for a, b in edges:
        chord = nodes[b] - nodes[a]
        c = float(np.hypot(*chord))
        h = float(np.arctan2(chord[1], chord[0]))
        theta = float(rng.uniform(0.26, 0.6) * rng.choice([-1, 1])) if rng.random() < 0.35 else 0.0
        if theta == 0.0:
            handle = c / 3.0
        else:
            radius = c / (2.0 * np.sin(abs(theta)))
            handle = 4.0 / 3.0 * np.tan(abs(theta) / 2.0) * radius
        ref = cubic_bezier(nodes[a], nodes[a] + handle * unit(h + theta), nodes[b] - handle * unit(h - theta),
                           nodes[b], 600)
        roads.append(_Road(a, b, resample(ref, 0.5), *template()))
    for n, h in arms:
        length = float(rng.uniform(70.0, 100.0))
        end = nodes[n] + length * unit(h)
        roads.append(_Road(n, -1, resample(np.vstack([nodes[n], end]), 0.5), *template()))
    return roads


def _arm_heading(road: _Road, node: int) -> float:
    """Outward heading of a road at one of its end nodes."""
    d = road.ref[3] - road.ref[0] if road.a == node else road.ref[-4] - road.ref[-1]
    return float(np.arctan2(d[1], d[0]))


def _setbacks(rng: np.random.Generator, roads: list[_Road], num_nodes: int) -> dict[tuple[int, int], float]:
    """Distance from each junction centre to where each incident road's lanes end."""
    setback: dict[tuple[int, int], float] = {}
    for n in range(num_nodes):
        incident = [k for k, r in enumerate(roads) if r.a == n or r.b == n]
        heads = {k: _arm_heading(roads[k], n) for k in incident}
        order = sorted(incident, key=lambda k: heads[k])
        corner = float(rng.uniform(3.5, 5.5))
        for idx, k in enumerate(order):
            best = 8.0
            for nb in (order[idx - 1], order[(idx + 1) % len(order)]):
                alpha = abs(float(wrap_angle_rad(heads[nb] - heads[k])))
                if alpha < np.deg2rad(50):
                    raise NetworkRejectedError("arms too close together")
                if alpha > np.deg2rad(140):
                    continue
                wk, wn = roads[k].half_width_m, roads[nb].half_width_m
                best = max(best, (wn + wk * np.cos(alpha)) / np.sin(alpha) + corner)
            setback[(n, k)] = best
    return setback


def _build_once(rng: np.random.Generator) -> Network:
    ids = _Ids()
    nodes, edges, arms = _grid(rng)
    roads = _roads(rng, nodes, edges, arms)
    setback = _setbacks(rng, roads, len(nodes))

    segments: list[Segment] = []
    roadblocks: list[Roadblock] = []
    # per junction node: roadblocks arriving (rb, road) and leaving
    arriving: dict[int, list[tuple[int, int]]] = {n: [] for n in range(len(nodes))}
    leaving: dict[int, list[tuple[int, int]]] = {n: [] for n in range(len(nodes))}
    trimmed_refs: list[np.ndarray] = []
    for k, road in enumerate(roads):
        total = arc_lengths(road.ref)[-1]
        start = setback[(road.a, k)]
        end = total - (setback[(road.b, k)] if road.b >= 0 else 0.0)
        if end - start < 30.0:
            raise NetworkRejectedError("road too short between junctions")
        ref = resample(slice_by_arc(road.ref, start, end), LANE_SPACING_M)
        trimmed_refs.append(ref)
        for _direction, (src, dst, line) in enumerate(((road.a, road.b, ref), (road.b, road.a, ref[::-1]))):
            rb = Roadblock(len(roadblocks), ids("ROADBLOCK"), [], from_junction=src, to_junction=dst)
            roadblocks.append(rb)
            for lane_index in range(road.lanes_per_direction):
                w = road.lane_width_m
                left_b = offset(line, -lane_index * w)
                right_b = offset(line, -(lane_index + 1) * w)
                centre = offset(line, -(lane_index + 0.5) * w)
                poly = Polygon(np.vstack([left_b, right_b[::-1]]))
                if not poly.is_valid:
                    raise NetworkRejectedError("self-intersecting lane")
                seg = Segment(len(segments), ids("LANE"), "lane", centre, w, road.speed_limit_mps, poly,
                              roadblock=rb.index, lane_index=lane_index, junction=dst,
                              is_entry=src < 0, left_boundary=left_b, right_boundary=right_b)
                segments.append(seg)
                rb.lanes.append(seg.index)
            for left, right in pairwise(rb.lanes):
                segments[left].right, segments[right].left = right, left
            if dst >= 0:
                arriving[dst].append((rb.index, k))
            if src >= 0:
                leaving[src].append((rb.index, k))

    junctions: list[Junction] = []
    crosswalks: list[Crosswalk] = []
    stop_lines: list[StopLine] = []
    connector_groups: dict[tuple[int, int, int], str] = {}
    for n in range(len(nodes)):
        junction = _junction(rng, ids, n, nodes, roads, roadblocks, segments, arriving[n], leaving[n],
                             connector_groups)
        junctions.append(junction)
    # node index == junction index, so lane.junction (a node) is already a junction index.
    for n, junction in enumerate(junctions):
        _crosswalks_and_stop_lines(rng, ids, junction, roads, trimmed_refs, roadblocks, segments,
                                   arriving[n], crosswalks, stop_lines)
    _midblock_crosswalks(rng, ids, roads, trimmed_refs, roadblocks, segments, crosswalks, stop_lines)
    _assign_crossings(segments, crosswalks)
    network = Network(segments, roadblocks, junctions, crosswalks, stop_lines, [], connector_groups)
    _check_lanes_disjoint(network)
    network.parked_cars = _parked_cars(rng, roads, trimmed_refs, network)
    return network


def _classify_turns(in_heading: float, exits: list[tuple[int, float]]) -> dict[int, str]:
    """Turn type of each exit roadblock, from the heading change (left positive)."""
    deltas = {rb: float(wrap_angle_rad(h - in_heading)) for rb, h in exits}
    ordered = sorted(deltas, key=lambda rb: deltas[rb])
    turns = {}
    for rb in ordered:
        d = deltas[rb]
        turns[rb] = "STRAIGHT" if abs(d) < np.deg2rad(35) else ("LEFT" if d > 0 else "RIGHT")
    if len(ordered) == 3:  # four-way: right, straight, left by order, whatever the jitter
        turns = dict(zip(ordered, ("RIGHT", "STRAIGHT", "LEFT"), strict=True))
    return turns


def _junction(rng: np.random.Generator, ids: _Ids, n: int, nodes: np.ndarray, roads: list[_Road],
              roadblocks: list[Roadblock], segments: list[Segment], arriving: list[tuple[int, int]],
              leaving: list[tuple[int, int]], connector_groups: dict[tuple[int, int, int], str]) -> Junction:
    r = rng.random()
    # all-way stops only where every road is narrow: their capacity is one vehicle every few seconds
    narrow = all(len(roadblocks[rb].lanes) == 1 for rb, _ in arriving)
    if r < 0.45 or (not narrow and r < 0.6):
        control = "signal"
    elif narrow and r < 0.7:
        control = "all_way_stop"
    else:
        control = "two_way_stop"
    junction = Junction(n, ids("INTERSECTION"), nodes[n], control)
    for in_rb, in_road in arriving:
        in_lanes = roadblocks[in_rb].lanes
        in_heading = float(segments[in_lanes[0]].heading_rad[-1])
        exits = [(rb, float(segments[roadblocks[rb].lanes[0]].heading_rad[0]))
                 for rb, k in leaving if k != in_road]
        turns = _classify_turns(in_heading, exits)
        for out_rb, turn in turns.items():
            out_lanes = roadblocks[out_rb].lanes
            ni, no = len(in_lanes), len(out_lanes)
            if turn == "LEFT":
                pairs = [(0, 0)]
            elif turn == "RIGHT":
                pairs = [(ni - 1, no - 1)]
            else:
                pairs = [(i, min(i, no - 1)) for i in range(ni)]
            group = ids("ROADBLOCK_CONNECTOR")
            for i, o in pairs:
                a, b = segments[in_lanes[i]], segments[out_lanes[o]]
                seg = _connector(ids, len(segments), a, b, turn)
                seg.junction = n
                seg.roadblock = -1
                segments.append(seg)
                a.successors.append(seg.index)
                junction.connectors.append(seg.index)
            connector_groups[(n, in_rb, out_rb)] = group
    conns = [segments[c] for c in junction.connectors]
    # Swept corridor of the widest vehicle (2.6 m, plus its body cutting inside tight curves); it is
    # narrower than any lane pitch, so parallel neighbouring connectors do not conflict.
    shrunk = [LineString(c.xy).buffer(CONFLICT_HALF_WIDTH_M, cap_style="flat") for c in conns]
    for i, ci in enumerate(conns):
        for j in range(i + 1, len(conns)):
            cj = conns[j]
            if ci.from_lane != cj.from_lane and shrunk[i].intersects(shrunk[j]):
                ci.conflicts.add(cj.index)
                cj.conflicts.add(ci.index)
    ends = [Point(segments[lane].boundaries()[0][-1]) for rb, _ in arriving for lane in roadblocks[rb].lanes]
    ends += [Point(segments[lane].boundaries()[1][-1]) for rb, _ in arriving for lane in roadblocks[rb].lanes]
    ends += [Point(segments[lane].boundaries()[0][0]) for rb, _ in leaving for lane in roadblocks[rb].lanes]
    ends += [Point(segments[lane].boundaries()[1][0]) for rb, _ in leaving for lane in roadblocks[rb].lanes]
    junction.polygon = shapely.union_all([c.polygon for c in conns] + ends).convex_hull
    for rb, _ in arriving:
        for lane in roadblocks[rb].lanes:
            segments[lane].control = {"signal": "signal", "all_way_stop": "all_way_stop"}.get(control, "priority")
    if control == "two_way_stop":
        _mark_minor_approaches(arriving, roadblocks, segments)
    return junction


def _mark_minor_approaches(arriving: list[tuple[int, int]], roadblocks: list[Roadblock],
                           segments: list[Segment]) -> None:
    """The pair of approaches closest to straight-through is the major road; the others stop."""
    heads = {rb: float(segments[roadblocks[rb].lanes[0]].heading_rad[-1]) for rb, _ in arriving}
    best, best_pair = np.inf, None
    for i, (a, _) in enumerate(arriving):
        for b, _ in arriving[i + 1:]:
            misalign = abs(abs(float(wrap_angle_rad(heads[a] - heads[b]))) - np.pi)
            if misalign < best:
                best, best_pair = misalign, (a, b)
    for rb, _ in arriving:
        if best_pair is None or rb not in best_pair:
            for lane in roadblocks[rb].lanes:
                segments[lane].control = "stop"


def _connector(ids: _Ids, index: int, a: Segment, b: Segment, turn: str) -> Segment:
    p0, p1 = a.xy[-1], b.xy[0]
    h0, h1 = float(a.heading_rad[-1]), float(b.heading_rad[0])
    delta = abs(float(wrap_angle_rad(h1 - h0)))
    chord = float(np.hypot(*(p1 - p0)))
    if delta < 0.2:
        handle = chord / 3.0
    else:
        radius = chord / (2.0 * np.sin(delta / 2.0))
        handle = 4.0 / 3.0 * np.tan(delta / 4.0) * radius
    xy = resample(hermite(p0, h0, p1, h1, handle), CONNECTOR_SPACING_M)
    width = min(a.width_m, b.width_m)
    seg = Segment(index, ids("LANE_CONNECTOR"), "connector", xy, width,
                  min(a.speed_limit_mps, b.speed_limit_mps),
                  LineString(xy).buffer(width / 2.0, cap_style="flat"), turn_type=turn,
                  from_lane=a.index, to_lane=b.index, successors=[b.index])
    if np.max(np.abs(seg.curvature_1pm)) > 1.0 / MIN_CONNECTOR_RADIUS_M or not seg.polygon.is_valid:
        raise NetworkRejectedError("connector too tight")
    return seg


def _road_cross_section(ref: np.ndarray, s_m: float, half_width_m: float) -> tuple[np.ndarray, np.ndarray]:
    p, h = point_at(ref, s_m)
    n = np.array([-np.sin(h), np.cos(h)])
    return p + half_width_m * n, p - half_width_m * n


def _crosswalk_polygon(ref: np.ndarray, s0: float, s1: float,
                       half_width_m: float) -> tuple[Polygon, np.ndarray, np.ndarray]:
    l0, r0 = _road_cross_section(ref, s0, half_width_m + 0.5)
    l1, r1 = _road_cross_section(ref, s1, half_width_m + 0.5)
    return Polygon([l0, l1, r1, r0]), (l0 + l1) / 2.0, (r0 + r1) / 2.0


def _stop_line(lane: Segment, end_offset_m: float) -> Polygon:
    """Stop polygon across a lane, ending `end_offset_m` before the lane's end."""
    length = lane.length_m
    left_boundary, right_boundary = lane.boundaries()
    left = slice_by_arc(left_boundary, length - end_offset_m - STOP_LINE_DEPTH_M, length - end_offset_m)
    right = slice_by_arc(right_boundary, length - end_offset_m - STOP_LINE_DEPTH_M, length - end_offset_m)
    return Polygon(np.vstack([left, right[::-1]]))


def _crosswalks_and_stop_lines(rng: np.random.Generator, ids: _Ids, junction: Junction, roads: list[_Road],
                               refs: list[np.ndarray], roadblocks: list[Roadblock], segments: list[Segment],
                               arriving: list[tuple[int, int]], crosswalks: list[Crosswalk],
                               stop_lines: list[StopLine]) -> None:
    p_crosswalk = 0.8 if junction.control == "signal" else 0.5
    for rb, k in arriving:
        road, ref = roads[k], refs[k]
        has_crosswalk = rng.random() < p_crosswalk
        if has_crosswalk:
            total = arc_lengths(ref)[-1]
            at_end = road.b == junction.index  # ref runs from node a to node b
            s0, s1 = (total - 1.0 - CROSSWALK_WIDTH_M, total - 1.0) if at_end else (1.0, 1.0 + CROSSWALK_WIDTH_M)
            poly, end_a, end_b = _crosswalk_polygon(ref, s0, s1, road.half_width_m)
            crosswalks.append(Crosswalk(len(crosswalks), ids("CROSSWALK"), poly, end_a, end_b, junction.index, rb))
            junction.has_crosswalks = True
        end_offset = 1.0 + (CROSSWALK_WIDTH_M + STOP_BAR_TO_CROSSWALK_M if has_crosswalk else 0.0)
        for lane_index in roadblocks[rb].lanes:
            lane = segments[lane_index]
            if lane.control in ("signal", "all_way_stop", "stop"):
                stop_type = "TRAFFIC_LIGHT" if lane.control == "signal" else "STOP_SIGN"
                lane.stop_line = len(stop_lines)
                stop_lines.append(StopLine(ids("STOP_LINE"), _stop_line(lane, end_offset), lane.index, stop_type))
                lane.stop_s_m = lane.length_m - end_offset - STOP_LINE_DEPTH_M - 0.3
            else:
                lane.stop_s_m = lane.length_m - end_offset + 0.5


def _midblock_crosswalks(rng: np.random.Generator, ids: _Ids, roads: list[_Road], refs: list[np.ndarray],
                         roadblocks: list[Roadblock], segments: list[Segment], crosswalks: list[Crosswalk],
                         stop_lines: list[StopLine]) -> None:
    for _k, (road, ref) in enumerate(zip(roads, refs, strict=True)):
        total = arc_lengths(ref)[-1]
        if road.b < 0 or total < 80.0 or rng.random() > 0.3:
            continue
        mid = total / 2.0
        poly, end_a, end_b = _crosswalk_polygon(ref, mid - CROSSWALK_WIDTH_M / 2, mid + CROSSWALK_WIDTH_M / 2,
                                                road.half_width_m)
        crosswalks.append(Crosswalk(len(crosswalks), ids("CROSSWALK"), poly, end_a, end_b, -1))
        for lane in segments:
            if lane.kind != "lane" or not lane.polygon.intersects(poly):
                continue
            front = lane.length_m / 2.0 + CROSSWALK_WIDTH_M / 2 + STOP_BAR_TO_CROSSWALK_M
            stop_lines.append(StopLine(ids("STOP_LINE"), _stop_line(lane, front), lane.index, "PED_CROSSING"))


def _assign_crossings(segments: list[Segment], crosswalks: list[Crosswalk]) -> None:
    """Arc-length range of every crosswalk along every segment that crosses it."""
    lines = [LineString(s.xy) for s in segments]
    tree = shapely.STRtree(lines)
    for cw in crosswalks:
        for idx in tree.query(cw.polygon, predicate="intersects"):
            inter = lines[idx].intersection(cw.polygon)
            if inter.is_empty:
                continue
            pts = shapely.get_coordinates(inter)
            s_values = [lines[idx].project(Point(p)) for p in pts]
            segments[idx].crossings.append((cw.index, float(min(s_values)), float(max(s_values))))
    for s in segments:
        s.crossings.sort(key=lambda c: c[1])


def _check_lanes_disjoint(network: Network) -> None:
    lanes = network.lanes
    polys = [lane.polygon.buffer(-0.05) for lane in lanes]
    tree = shapely.STRtree(polys)
    for i, j in zip(*tree.query(polys, predicate="intersects"), strict=True):
        if i < j:
            a, b = lanes[i], lanes[j]
            if network.roadblocks[a.roadblock].index != network.roadblocks[b.roadblock].index:
                raise NetworkRejectedError("lanes of different roadblocks overlap")
    junction_polys = [j.polygon for j in network.junctions]
    for i, p in enumerate(junction_polys):
        assert p is not None  # set by _junction
        for q in junction_polys[i + 1:]:
            if p.intersects(q):
                raise NetworkRejectedError("junction boxes overlap")


def _parked_cars(rng: np.random.Generator, roads: list[_Road], refs: list[np.ndarray],
                 network: Network) -> list[ParkedCar]:
    """Cars parked along the curb of some internal roads, outside every drivable polygon."""
    drivable = shapely.union_all([s.polygon for s in network.segments] + [j.polygon for j in network.junctions])
    walkways = shapely.union_all([c.polygon.buffer(4.0) for c in network.crosswalks]) if network.crosswalks else None
    cars: list[ParkedCar] = []
    for road, ref in zip(roads, refs, strict=True):
        if road.b < 0:
            continue
        total = arc_lengths(ref)[-1]
        for side in (-1.0, 1.0):
            if rng.random() > 0.35:
                continue
            s = 6.0
            while s < total - 12.0:
                length, width = float(rng.uniform(4.3, 5.3)), float(rng.uniform(1.8, 2.0))
                p, h = point_at(ref, s + length / 2)
                centre = p + side * (road.half_width_m + width / 2 + 0.3) * np.array([-np.sin(h), np.cos(h)])
                heading = h if side < 0 else float(wrap_angle_rad(h + np.pi))
                if rng.random() < 0.65:
                    box = _box_polygon(centre, heading, length, width)
                    if not box.intersects(drivable) and (walkways is None or not box.intersects(walkways)):
                        cars.append(ParkedCar(float(centre[0]), float(centre[1]), float(wrap_angle_rad(heading)),
                                              length, width))
                s += length + float(rng.uniform(1.0, 4.0))
    return cars


def _box_polygon(centre: np.ndarray, heading: float, length: float, width: float) -> Polygon:
    return Polygon(box_corners(centre[0], centre[1], heading, length, width))

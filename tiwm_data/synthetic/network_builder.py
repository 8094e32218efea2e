"""Draws a synthetic city's road network: a perturbed grid of junctions joined by straight and
curved roads, with lanes, connectors, junction boxes, stop lines, crosswalks and parked cars.

The layout and its nuPlan map semantics are in docs/synthetic.md (Road network).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise
from typing import Final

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
from tiwm_data.synthetic.network import (
    Crosswalk,
    Junction,
    JunctionControlKind,
    LaneControl,
    Network,
    ParkedCar,
    Roadblock,
    Segment,
    StopLine,
    StopType,
    Turn,
)

# ---------------------------------------------------------------------------------------- geometry
#: Vertex spacing of lane centrelines and of connectors (connectors curve more tightly).
LANE_SPACING_M: Final = 1.0
CONNECTOR_SPACING_M: Final = 0.5
#: A crosswalk's width along the road, and a stop line's depth along its lane.
CROSSWALK_WIDTH_M: Final = 3.0
STOP_LINE_DEPTH_M: Final = 2.0
#: MUTCD: a stop bar at least 4 ft before the crosswalk.
STOP_BAR_TO_CROSSWALK_M: Final = 1.2
#: A draw with a connector tighter than this is rejected: no car turns that tightly.
MIN_CONNECTOR_RADIUS_M: Final = 4.0
#: Half the swept corridor of the widest vehicle (2.6 m, plus its body cutting inside tight
#: curves); narrower than any lane pitch, so parallel neighbouring connectors do not conflict.
CONFLICT_HALF_WIDTH_M: Final = 1.5

# ---------------------------------------------------------------------------------------- grid
#: Junctions along each side of the grid, and how often each count is drawn.
GRID_SIZES: Final = (2, 3)
GRID_SIZE_PROBABILITIES: Final = (0.6, 0.4)
#: Distance between neighbouring grid columns (and rows): a city block plus both junction boxes.
NODE_SPACING_M: Final = (180.0, 320.0)
#: Each junction moves up to this far along x and y, so no two blocks are alike.
NODE_JITTER_M: Final = 10.0
#: Share of the grid's outer sides whose node gets a road to the map edge.
ARM_PROBABILITY: Final = 0.75
#: Arms leave their node up to this far off the grid axis (±8°).
ARM_HEADING_JITTER_RAD: Final = 0.14
#: Share of internal roads removed (where the degrees allow) to make T-junctions.
EDGE_REMOVAL_PROBABILITY: Final = 0.2
#: A node with fewer arms would be a bend, not a junction.
MIN_ARMS: Final = 3
#: Arms a node keeps to other junctions when internal roads are removed.
MIN_INTERNAL_ARMS: Final = 2

# ---------------------------------------------------------------------------------------- roads
#: Lanes per direction and their shares (urban arterials are mostly two lanes).
LANES_PER_DIRECTION: Final = (1, 2, 3)
LANES_PER_DIRECTION_PROBABILITIES: Final = (0.35, 0.5, 0.15)
#: AASHTO urban lane widths.
LANE_WIDTH_M: Final = (3.1, 3.6)
#: 25, 30, 35, 40 and 45 mph, and their shares.
SPEED_LIMITS_MPS: Final = (11.2, 13.4, 15.6, 17.9, 20.1)
SPEED_LIMIT_PROBABILITIES: Final = (0.15, 0.25, 0.3, 0.2, 0.1)
#: Share of internal roads that are curved.
CURVED_ROAD_PROBABILITY: Final = 0.35
#: How far a curved road's ends turn from its chord (15–34°).
ROAD_BEND_RAD: Final = (0.26, 0.6)
#: Samples of a road's Bézier reference before it is resampled at REFERENCE_SPACING_M.
REFERENCE_SAMPLES: Final = 600
REFERENCE_SPACING_M: Final = 0.5
#: Length of a road from an outer junction to the map edge: room to enter and to queue.
ARM_LENGTH_M: Final = (70.0, 100.0)
#: Lanes shorter than this between two junction boxes leave no room to queue or change lanes.
MIN_LANE_LENGTH_M: Final = 30.0

# ---------------------------------------------------------------------------------------- junctions
#: Corner radius of the kerb between neighbouring arms.
CORNER_RADIUS_M: Final = (3.5, 5.5)
#: Lanes stop at least this far from the junction centre.
MIN_SETBACK_M: Final = 8.0
#: Arms closer than this would need connectors tighter than MIN_CONNECTOR_RADIUS_M.
MIN_ARM_SEPARATION_RAD: Final = np.deg2rad(50)
#: Neighbouring arms further apart than this are nearly opposite: they do not push the lanes back.
WIDE_ARM_SEPARATION_RAD: Final = np.deg2rad(140)
#: Signalised share of junctions, and of those where some road has two or more lanes.
SIGNAL_PROBABILITY: Final = 0.45
SIGNAL_PROBABILITY_MULTILANE: Final = 0.6
#: Signalised or all-way-stop share of the junctions where every road is narrow: all-way stops
#: pass one vehicle every few seconds, too few for wide roads.
SIGNAL_OR_ALL_WAY_STOP_PROBABILITY: Final = 0.7
#: What a lane arriving at a junction of each control obeys (two-way stops: see `_mark_minor_approaches`).
APPROACH_CONTROL: Final[dict[JunctionControlKind, LaneControl]] = {
    "signal": "signal", "all_way_stop": "all_way_stop", "two_way_stop": "priority"}
#: A movement turning less than this is straight ahead.
STRAIGHT_TURN_MAX_RAD: Final = np.deg2rad(35)
#: A connector turning less than this has its handles at a third of the chord, not on a circle.
STRAIGHT_CONNECTOR_MAX_RAD: Final = 0.2

# ---------------------------------------------------------------------------------------- crosswalks, stop lines
#: Share of approaches with a crosswalk at signals and at stop-controlled junctions.
CROSSWALK_PROBABILITY_SIGNAL: Final = 0.8
CROSSWALK_PROBABILITY_STOP: Final = 0.5
#: Crosswalks, and stop lines on arms without one, end this far before the junction box.
BOX_CLEARANCE_M: Final = 1.0
#: Crosswalks reach this far past the road edge, onto the sidewalk.
CROSSWALK_OVERHANG_M: Final = 0.5
#: A vehicle stopping at a stop line waits with its front bumper this far behind it.
STOP_BEHIND_LINE_M: Final = 0.3
#: A priority approach has no line: a vehicle waiting for the box pulls up this far past where
#: a line would end.
PRIORITY_STOP_PAST_LINE_M: Final = 0.5
#: Roads shorter than this get no mid-block crosswalk.
MIDBLOCK_MIN_ROAD_M: Final = 80.0
#: Share of long internal roads with a mid-block crosswalk.
MIDBLOCK_CROSSWALK_PROBABILITY: Final = 0.3
#: Lanes of different roadblocks share their boundary lines: shrink them by this before testing overlap.
LANE_OVERLAP_TOLERANCE_M: Final = 0.05

# ---------------------------------------------------------------------------------------- parked cars
#: Share of internal road sides with cars parked along the curb.
PARKING_SIDE_PROBABILITY: Final = 0.35
#: Share of the curb spaces along such a side that hold a car.
PARKING_OCCUPANCY: Final = 0.65
#: The first space starts this far along the road; the last ends this far before its end.
PARKING_START_M: Final = 6.0
PARKING_END_MARGIN_M: Final = 12.0
#: Parked sedans and SUVs.
PARKED_LENGTH_M: Final = (4.3, 5.3)
PARKED_WIDTH_M: Final = (1.8, 2.0)
#: Gap between a parked car and the road edge, and between consecutive spaces.
CURB_GAP_M: Final = 0.3
PARKING_GAP_M: Final = (1.0, 4.0)
#: No car parks this close to a crosswalk, so pedestrians stay visible.
WALKWAY_CLEARANCE_M: Final = 4.0

#: The first feature id of each layer; nuPlan fids are integers, unique per layer.
FIRST_FEATURE_IDS: Final = {"LANE": 1000, "LANE_CONNECTOR": 5000, "ROADBLOCK": 200, "ROADBLOCK_CONNECTOR": 600,
                            "INTERSECTION": 100, "STOP_LINE": 30000, "CROSSWALK": 40000}


class NetworkRejectedError(Exception):
    """A random draw produced invalid geometry; the generator draws again."""


@dataclass
class _Road:
    a: int  # node index
    b: int  # node index, or -1 for an arm ending at the map edge
    ref: np.ndarray  # (n, 2) dense reference polyline from a to b
    lanes_per_direction: int
    lane_width_m: float
    speed_limit_mps: float

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_direction * self.lane_width_m


class _Ids:
    """Numeric feature ids, unique per layer, issued in creation order."""

    def __init__(self) -> None:
        self._next = dict(FIRST_FEATURE_IDS)

    def __call__(self, layer: str) -> str:
        value = self._next[layer]
        self._next[layer] += 1
        return str(value)


@dataclass
class _Draft:
    """What the build stages of one city share: the generator (drawn from in stage order), the
    feature ids and the features drawn so far, each list indexed by its features' `index`.

    `refs[k]` is road k's reference line between its junction boxes, (n, 2); `arriving[n]` and
    `leaving[n]` are the (roadblock, road) pairs that end and start at junction node n.
    """

    rng: np.random.Generator
    nodes: np.ndarray  # (N, 2) junction centres
    roads: list[_Road]
    ids: _Ids = field(default_factory=_Ids)
    refs: list[np.ndarray] = field(default_factory=list)
    segments: list[Segment] = field(default_factory=list)
    roadblocks: list[Roadblock] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    stop_lines: list[StopLine] = field(default_factory=list)
    connector_groups: dict[tuple[int, int, int], str] = field(default_factory=dict)
    arriving: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    leaving: dict[int, list[tuple[int, int]]] = field(default_factory=dict)


def build_network(rng: np.random.Generator, max_attempts: int = 50) -> Network:
    """Draw cities until one passes the geometry checks.

    Raises:
        RuntimeError: none of `max_attempts` draws passed.
    """
    for _ in range(max_attempts):
        try:
            return _build_once(rng)
        except NetworkRejectedError:
            continue
    draws = "draw" if max_attempts == 1 else "draws"
    raise RuntimeError(f"synthetic network: no valid city in {max_attempts} {draws}; "
                       "the generator parameters are inconsistent")


def _outer_sides(i: int, j: int, nx: int, ny: int) -> list[float]:
    """Outward headings of the grid's outer sides that node (i, j) lies on."""
    return [h for cond, h in ((i == 0, np.pi), (i == nx - 1, 0.0), (j == 0, -np.pi / 2),
                              (j == ny - 1, np.pi / 2)) if cond]


def _grid(rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[int, int]], list[tuple[int, float]]]:
    """Junction nodes (N, 2), internal edges and boundary arms (node, outward heading)."""
    nx = int(rng.choice(GRID_SIZES, p=GRID_SIZE_PROBABILITIES))
    ny = int(rng.choice(GRID_SIZES, p=GRID_SIZE_PROBABILITIES))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*NODE_SPACING_M, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*NODE_SPACING_M, ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-NODE_JITTER_M, NODE_JITTER_M, (nx * ny, 2))
    # node (i, j) has index j * nx + i
    edges = [(j * nx + i, j * nx + i + 1) for j in range(ny) for i in range(nx - 1)]
    edges += [(j * nx + i, (j + 1) * nx + i) for j in range(ny - 1) for i in range(nx)]
    arms: list[tuple[int, float]] = []
    for j in range(ny):
        for i in range(nx):
            for h in _outer_sides(i, j, nx, ny):
                if rng.random() < ARM_PROBABILITY:
                    arms.append((j * nx + i, h + rng.uniform(-ARM_HEADING_JITTER_RAD, ARM_HEADING_JITTER_RAD)))
    degree = np.zeros(len(nodes), int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    internal = degree.copy()
    for n, _ in arms:
        degree[n] += 1
    edges = _remove_edges(rng, edges, degree, internal)
    _complete_arms(arms, degree, nx, ny)
    return nodes, edges, arms


def _remove_edges(rng: np.random.Generator, edges: list[tuple[int, int]], degree: np.ndarray,
                  internal: np.ndarray) -> list[tuple[int, int]]:
    """The edges left after removing some (T-junctions) while every node keeps MIN_ARMS arms and
    MIN_INTERNAL_ARMS internal ones; updates `degree` and `internal` (per node) in place."""
    kept = list(edges)
    for k in rng.permutation(len(kept)):
        a, b = kept[k]
        # the draw comes first: every edge draws, whether or not the degrees allow its removal
        if (rng.random() < EDGE_REMOVAL_PROBABILITY and min(degree[a], degree[b]) >= MIN_ARMS + 1
                and min(internal[a], internal[b]) >= MIN_INTERNAL_ARMS + 1):
            kept[k] = (-1, -1)
            degree[[a, b]] -= 1
            internal[[a, b]] -= 1
    return [e for e in kept if e[0] >= 0]


def _complete_arms(arms: list[tuple[int, float]], degree: np.ndarray, nx: int, ny: int) -> None:
    """Give every node with fewer than MIN_ARMS arms more arms to the map edge, on outer sides it
    has no arm on yet (appended to `arms`, counted in `degree`)."""
    for j in range(ny):
        for i in range(nx):
            n = j * nx + i
            used = {round(h) for m, h in arms if m == n}
            for h in _outer_sides(i, j, nx, ny):
                if degree[n] >= MIN_ARMS:
                    break
                if round(h) not in used:
                    arms.append((n, h))
                    degree[n] += 1
            if degree[n] < MIN_ARMS:
                raise NetworkRejectedError(f"node with fewer than {MIN_ARMS} arms")


def _roads(rng: np.random.Generator, nodes: np.ndarray, edges: list[tuple[int, int]],
           arms: list[tuple[int, float]]) -> list[_Road]:
    roads = []

    def template() -> tuple[int, float, float]:
        return (int(rng.choice(LANES_PER_DIRECTION, p=LANES_PER_DIRECTION_PROBABILITIES)),
                float(rng.uniform(*LANE_WIDTH_M)),
                float(rng.choice(SPEED_LIMITS_MPS, p=SPEED_LIMIT_PROBABILITIES)))

    for a, b in edges:
        chord = nodes[b] - nodes[a]
        c = float(np.hypot(*chord))
        h = float(np.arctan2(chord[1], chord[0]))
        # the bend is drawn only for a curved road: the condition's draw comes first
        theta = (float(rng.uniform(*ROAD_BEND_RAD) * rng.choice([-1, 1])) if rng.random() < CURVED_ROAD_PROBABILITY
                 else 0.0)
        if theta == 0.0:
            handle = c / 3.0
        else:
            # handles of the cubic Bézier closest to a circular arc through both nodes
            radius = c / (2.0 * np.sin(abs(theta)))
            handle = 4.0 / 3.0 * np.tan(abs(theta) / 2.0) * radius
        ref = cubic_bezier(nodes[a], nodes[a] + handle * unit(h + theta), nodes[b] - handle * unit(h - theta),
                           nodes[b], REFERENCE_SAMPLES)
        roads.append(_Road(a, b, resample(ref, REFERENCE_SPACING_M), *template()))
    for n, h in arms:
        length = float(rng.uniform(*ARM_LENGTH_M))
        end = nodes[n] + length * unit(h)
        roads.append(_Road(n, -1, resample(np.vstack([nodes[n], end]), REFERENCE_SPACING_M), *template()))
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
        corner = float(rng.uniform(*CORNER_RADIUS_M))
        for idx, k in enumerate(order):
            best = MIN_SETBACK_M
            for nb in (order[idx - 1], order[(idx + 1) % len(order)]):
                alpha = abs(float(wrap_angle_rad(heads[nb] - heads[k])))
                if alpha < MIN_ARM_SEPARATION_RAD:
                    raise NetworkRejectedError("arms too close together")
                if alpha > WIDE_ARM_SEPARATION_RAD:
                    continue
                wk, wn = roads[k].half_width_m, roads[nb].half_width_m
                # where the kerb of the neighbour's road meets this road's kerb, plus the corner
                best = max(best, (wn + wk * np.cos(alpha)) / np.sin(alpha) + corner)
            setback[(n, k)] = best
    return setback


def _build_once(rng: np.random.Generator) -> Network:
    nodes, edges, arms = _grid(rng)
    roads = _roads(rng, nodes, edges, arms)
    setback = _setbacks(rng, roads, len(nodes))
    draft = _Draft(rng, nodes, roads, arriving={n: [] for n in range(len(nodes))},
                   leaving={n: [] for n in range(len(nodes))})
    _lanes(draft, setback)
    junctions = [_junction(draft, n) for n in range(len(nodes))]
    # node index == junction index, so lane.junction (a node) is already a junction index.
    for junction in junctions:
        _crosswalks_and_stop_lines(draft, junction)
    _midblock_crosswalks(draft)
    _assign_crossings(draft.segments, draft.crosswalks)
    network = Network(draft.segments, draft.roadblocks, junctions, draft.crosswalks, draft.stop_lines, [],
                      draft.connector_groups)
    _check_lanes_disjoint(network)
    network.parked_cars = _parked_cars(draft, network)
    return network


def _lanes(draft: _Draft, setback: dict[tuple[int, int], float]) -> None:
    """The lanes and roadblocks of every road (both directions), trimmed at the junction boxes;
    fills `refs`, `segments`, `roadblocks`, `arriving` and `leaving`."""
    segments, roadblocks = draft.segments, draft.roadblocks
    for k, road in enumerate(draft.roads):
        total = arc_lengths(road.ref)[-1]
        start = setback[(road.a, k)]
        end = total - (setback[(road.b, k)] if road.b >= 0 else 0.0)
        if end - start < MIN_LANE_LENGTH_M:
            raise NetworkRejectedError("road too short between junctions")
        ref = resample(slice_by_arc(road.ref, start, end), LANE_SPACING_M)
        draft.refs.append(ref)
        for src, dst, line in ((road.a, road.b, ref), (road.b, road.a, ref[::-1])):
            rb = Roadblock(len(roadblocks), draft.ids("ROADBLOCK"), [], from_junction=src, to_junction=dst)
            roadblocks.append(rb)
            for lane_index in range(road.lanes_per_direction):
                w = road.lane_width_m
                left_b = offset(line, -lane_index * w)
                right_b = offset(line, -(lane_index + 1) * w)
                centre = offset(line, -(lane_index + 0.5) * w)
                poly = Polygon(np.vstack([left_b, right_b[::-1]]))
                if not poly.is_valid:
                    raise NetworkRejectedError("self-intersecting lane")
                seg = Segment(len(segments), draft.ids("LANE"), "lane", centre, w, road.speed_limit_mps, poly,
                              roadblock=rb.index, lane_index=lane_index, junction=dst,
                              is_entry=src < 0, left_boundary=left_b, right_boundary=right_b)
                segments.append(seg)
                rb.lanes.append(seg.index)
            for left, right in pairwise(rb.lanes):
                segments[left].right, segments[right].left = right, left
            if dst >= 0:
                draft.arriving[dst].append((rb.index, k))
            if src >= 0:
                draft.leaving[src].append((rb.index, k))


def _classify_turns(in_heading: float, exits: list[tuple[int, float]]) -> dict[int, Turn]:
    """Turn type of each exit roadblock, from the heading change (left positive)."""
    deltas = {rb: float(wrap_angle_rad(h - in_heading)) for rb, h in exits}
    ordered = sorted(deltas, key=lambda rb: deltas[rb])
    turns: dict[int, Turn] = {}
    for rb in ordered:
        d = deltas[rb]
        turns[rb] = "STRAIGHT" if abs(d) < STRAIGHT_TURN_MAX_RAD else ("LEFT" if d > 0 else "RIGHT")
    if len(ordered) == 3:  # four-way: right, straight, left by order, whatever the jitter
        four_way: tuple[Turn, ...] = ("RIGHT", "STRAIGHT", "LEFT")
        turns = dict(zip(ordered, four_way, strict=True))
    return turns


def _draw_control(rng: np.random.Generator, narrow: bool) -> JunctionControlKind:
    """A junction's control; `narrow`: every road arriving there has one lane per direction."""
    r = rng.random()
    if r < SIGNAL_PROBABILITY or (not narrow and r < SIGNAL_PROBABILITY_MULTILANE):
        return "signal"
    if narrow and r < SIGNAL_OR_ALL_WAY_STOP_PROBABILITY:
        return "all_way_stop"
    return "two_way_stop"


def _junction(draft: _Draft, n: int) -> Junction:
    """Junction node n: its control, its connectors (with their conflicts), its box."""
    arriving, leaving = draft.arriving[n], draft.leaving[n]
    segments, roadblocks = draft.segments, draft.roadblocks
    control = _draw_control(draft.rng, all(len(roadblocks[rb].lanes) == 1 for rb, _ in arriving))
    junction = Junction(n, draft.ids("INTERSECTION"), draft.nodes[n], control)
    _connectors(draft, junction)
    conns = [segments[c] for c in junction.connectors]
    _mark_conflicts(conns)
    lane_ends = [Point(segments[lane].boundaries()[0][-1]) for rb, _ in arriving for lane in roadblocks[rb].lanes]
    lane_ends += [Point(segments[lane].boundaries()[1][-1]) for rb, _ in arriving for lane in roadblocks[rb].lanes]
    lane_ends += [Point(segments[lane].boundaries()[0][0]) for rb, _ in leaving for lane in roadblocks[rb].lanes]
    lane_ends += [Point(segments[lane].boundaries()[1][0]) for rb, _ in leaving for lane in roadblocks[rb].lanes]
    junction.polygon = shapely.union_all([c.polygon for c in conns] + lane_ends).convex_hull
    for rb, _ in arriving:
        for lane in roadblocks[rb].lanes:
            segments[lane].control = APPROACH_CONTROL[control]
    if control == "two_way_stop":
        _mark_minor_approaches(arriving, roadblocks, segments)
    return junction


def _connectors(draft: _Draft, junction: Junction) -> None:
    """The lane connectors of every movement through `junction`: the leftmost lane turns left, the
    rightmost turns right, every lane goes straight (into the nearest exit lane)."""
    n, segments, roadblocks = junction.index, draft.segments, draft.roadblocks
    for in_rb, in_road in draft.arriving[n]:
        in_lanes = roadblocks[in_rb].lanes
        in_heading = float(segments[in_lanes[0]].heading_rad[-1])
        exits = [(rb, float(segments[roadblocks[rb].lanes[0]].heading_rad[0]))
                 for rb, k in draft.leaving[n] if k != in_road]
        for out_rb, turn in _classify_turns(in_heading, exits).items():
            out_lanes = roadblocks[out_rb].lanes
            ni, no = len(in_lanes), len(out_lanes)
            if turn == "LEFT":
                pairs = [(0, 0)]
            elif turn == "RIGHT":
                pairs = [(ni - 1, no - 1)]
            else:
                pairs = [(i, min(i, no - 1)) for i in range(ni)]
            group = draft.ids("ROADBLOCK_CONNECTOR")
            for i, o in pairs:
                a, b = segments[in_lanes[i]], segments[out_lanes[o]]
                seg = _connector(draft.ids, len(segments), a, b, turn)
                seg.junction = n
                seg.roadblock = -1
                segments.append(seg)
                a.successors.append(seg.index)
                junction.connectors.append(seg.index)
            draft.connector_groups[(n, in_rb, out_rb)] = group


def _mark_conflicts(conns: list[Segment]) -> None:
    """Connectors from different lanes whose swept corridors (CONFLICT_HALF_WIDTH_M) meet cross or
    merge: record each in the other's `conflicts`."""
    shrunk = [LineString(c.xy).buffer(CONFLICT_HALF_WIDTH_M, cap_style="flat") for c in conns]
    for i, ci in enumerate(conns):
        for j in range(i + 1, len(conns)):
            cj = conns[j]
            if ci.from_lane != cj.from_lane and shrunk[i].intersects(shrunk[j]):
                ci.conflicts.add(cj.index)
                cj.conflicts.add(ci.index)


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


def _connector(ids: _Ids, index: int, a: Segment, b: Segment, turn: Turn) -> Segment:
    """The G1 connector from the end of lane `a` to the start of lane `b`."""
    p0, p1 = a.xy[-1], b.xy[0]
    h0, h1 = float(a.heading_rad[-1]), float(b.heading_rad[0])
    delta = abs(float(wrap_angle_rad(h1 - h0)))
    chord = float(np.hypot(*(p1 - p0)))
    if delta < STRAIGHT_CONNECTOR_MAX_RAD:
        handle = chord / 3.0
    else:
        # handles of the cubic Bézier closest to a circular arc turning by delta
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
    """A crosswalk across the road of reference `ref` between arc lengths s0 and s1, and the curb
    end points of its walking axis."""
    l0, r0 = _road_cross_section(ref, s0, half_width_m + CROSSWALK_OVERHANG_M)
    l1, r1 = _road_cross_section(ref, s1, half_width_m + CROSSWALK_OVERHANG_M)
    return Polygon([l0, l1, r1, r0]), (l0 + l1) / 2.0, (r0 + r1) / 2.0


def _stop_line(lane: Segment, end_offset_m: float) -> Polygon:
    """Stop polygon across a lane, ending `end_offset_m` before the lane's end."""
    length = lane.length_m
    left_boundary, right_boundary = lane.boundaries()
    left = slice_by_arc(left_boundary, length - end_offset_m - STOP_LINE_DEPTH_M, length - end_offset_m)
    right = slice_by_arc(right_boundary, length - end_offset_m - STOP_LINE_DEPTH_M, length - end_offset_m)
    return Polygon(np.vstack([left, right[::-1]]))


def _crosswalks_and_stop_lines(draft: _Draft, junction: Junction) -> None:
    """The crosswalks of the approaches to `junction`, the stop lines of its controlled lanes and
    where every approaching lane's vehicles wait (`stop_s_m`)."""
    crosswalks, stop_lines = draft.crosswalks, draft.stop_lines
    p_crosswalk = CROSSWALK_PROBABILITY_SIGNAL if junction.control == "signal" else CROSSWALK_PROBABILITY_STOP
    for rb, k in draft.arriving[junction.index]:
        road, ref = draft.roads[k], draft.refs[k]
        has_crosswalk = draft.rng.random() < p_crosswalk
        if has_crosswalk:
            total = arc_lengths(ref)[-1]
            at_end = road.b == junction.index  # ref runs from node a to node b
            s0, s1 = ((total - BOX_CLEARANCE_M - CROSSWALK_WIDTH_M, total - BOX_CLEARANCE_M) if at_end
                      else (BOX_CLEARANCE_M, BOX_CLEARANCE_M + CROSSWALK_WIDTH_M))
            poly, end_a, end_b = _crosswalk_polygon(ref, s0, s1, road.half_width_m)
            crosswalks.append(Crosswalk(len(crosswalks), draft.ids("CROSSWALK"), poly, end_a, end_b,
                                        junction.index, rb))
            junction.has_crosswalks = True
        end_offset = BOX_CLEARANCE_M + (CROSSWALK_WIDTH_M + STOP_BAR_TO_CROSSWALK_M if has_crosswalk else 0.0)
        for lane_index in draft.roadblocks[rb].lanes:
            lane = draft.segments[lane_index]
            if lane.control in ("signal", "all_way_stop", "stop"):
                stop_type: StopType = "TRAFFIC_LIGHT" if lane.control == "signal" else "STOP_SIGN"
                lane.stop_line = len(stop_lines)
                stop_lines.append(StopLine(draft.ids("STOP_LINE"), _stop_line(lane, end_offset), lane.index,
                                           stop_type))
                lane.stop_s_m = lane.length_m - end_offset - STOP_LINE_DEPTH_M - STOP_BEHIND_LINE_M
            else:
                lane.stop_s_m = lane.length_m - end_offset + PRIORITY_STOP_PAST_LINE_M


def _midblock_crosswalks(draft: _Draft) -> None:
    """Crosswalks halfway along some long internal roads, with PED_CROSSING stop lines before them."""
    for road, ref in zip(draft.roads, draft.refs, strict=True):
        total = arc_lengths(ref)[-1]
        # the draw happens only for a long internal road: the generator's order depends on it
        if road.b < 0 or total < MIDBLOCK_MIN_ROAD_M or draft.rng.random() > MIDBLOCK_CROSSWALK_PROBABILITY:
            continue
        mid = total / 2.0
        poly, end_a, end_b = _crosswalk_polygon(ref, mid - CROSSWALK_WIDTH_M / 2, mid + CROSSWALK_WIDTH_M / 2,
                                                road.half_width_m)
        draft.crosswalks.append(Crosswalk(len(draft.crosswalks), draft.ids("CROSSWALK"), poly, end_a, end_b, -1))
        for lane in draft.segments:
            if lane.kind != "lane" or not lane.polygon.intersects(poly):
                continue
            front = lane.length_m / 2.0 + CROSSWALK_WIDTH_M / 2 + STOP_BAR_TO_CROSSWALK_M
            draft.stop_lines.append(StopLine(draft.ids("STOP_LINE"), _stop_line(lane, front), lane.index,
                                             "PED_CROSSING"))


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
    polys = [lane.polygon.buffer(-LANE_OVERLAP_TOLERANCE_M) for lane in lanes]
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


def _parked_cars(draft: _Draft, network: Network) -> list[ParkedCar]:
    """Cars parked along the curb of some internal roads, outside every drivable polygon."""
    rng = draft.rng
    drivable = shapely.union_all([s.polygon for s in network.segments] + [j.polygon for j in network.junctions])
    walkways = (shapely.union_all([c.polygon.buffer(WALKWAY_CLEARANCE_M) for c in network.crosswalks])
                if network.crosswalks else None)
    cars: list[ParkedCar] = []
    for road, ref in zip(draft.roads, draft.refs, strict=True):
        if road.b < 0:
            continue
        total = arc_lengths(ref)[-1]
        for side in (-1.0, 1.0):
            if rng.random() > PARKING_SIDE_PROBABILITY:
                continue
            s = PARKING_START_M
            while s < total - PARKING_END_MARGIN_M:
                length, width = float(rng.uniform(*PARKED_LENGTH_M)), float(rng.uniform(*PARKED_WIDTH_M))
                p, h = point_at(ref, s + length / 2)
                centre = p + side * (road.half_width_m + width / 2 + CURB_GAP_M) * np.array([-np.sin(h), np.cos(h)])
                heading = h if side < 0 else float(wrap_angle_rad(h + np.pi))
                if rng.random() < PARKING_OCCUPANCY:
                    box = _box_polygon(centre, heading, length, width)
                    if not box.intersects(drivable) and (walkways is None or not box.intersects(walkways)):
                        cars.append(ParkedCar(float(centre[0]), float(centre[1]), float(wrap_angle_rad(heading)),
                                              length, width))
                s += length + float(rng.uniform(*PARKING_GAP_M))
    return cars


def _box_polygon(centre: np.ndarray, heading: float, length: float, width: float) -> Polygon:
    return Polygon(box_corners(centre[0], centre[1], heading, length, width))

"""Car-following decisions, taken at 10 Hz: who occupies each segment, the path ahead of a vehicle,
its leader on that path, and the deceleration that curves ahead ask for."""

from __future__ import annotations

from typing import Final

import numpy as np

from tiwm_data.synthetic.road_tables import RoadTables
from tiwm_data.synthetic.vehicles import Vehicles

#: How far ahead a vehicle looks for leaders, stop obstacles and crosswalks.
LOOKAHEAD_M: Final = 90.0
#: Segments on the path ahead, of which the first CURVE_LOOKAHEAD_SEGMENTS are checked for curves.
PATH_SEGMENTS: Final = 4
CURVE_LOOKAHEAD_SEGMENTS: Final = 3
#: Segments curving less than this (1/m, a 10 km radius) are straight.
STRAIGHT_CURVATURE_1PM: Final = 1e-4
#: On a curve already too fast for, slow down over this long.
CURVE_SLOWDOWN_S: Final = 1.0
#: Plan to reach a curve's speed at least this far before it, and never brake harder for curves.
MIN_CURVE_DISTANCE_M: Final = 2.0
MAX_CURVE_DECEL_MPS2: Final = 3.5

#: segment -> (rear-axle arc length on it, slot) of the vehicles on it, by arc length
Occupancy = dict[int, list[tuple[float, int]]]


def occupancy(vehicles: Vehicles, roads: RoadTables) -> Occupancy:
    """Every live vehicle on its segment, on its lane-change target, and on the sibling connectors
    of its fork until it has cleared it."""
    veh, segments = vehicles, roads.net.segments
    occ: Occupancy = {}
    for k in np.flatnonzero(veh.alive):
        occ.setdefault(int(veh.seg[k]), []).append((float(veh.s[k]), int(k)))
        if veh.lc[k]:
            tgt = int(veh.lc_target[k])
            occ.setdefault(tgt, []).append((roads.mapped_s(veh, int(k), tgt), int(k)))
        seg = segments[veh.seg[k]]
        if seg.kind == "connector":
            # until its rear clears the fork, a vehicle is ahead of followers on sibling connectors
            for sib in segments[seg.from_lane].successors:
                if sib != seg.index and veh.s[k] - veh.rear[k] < roads.fork_s[(seg.index, sib)]:
                    occ.setdefault(sib, []).append((float(veh.s[k]), int(k)))
    for lst in occ.values():
        lst.sort()
    return occ


def path_ahead(vehicles: Vehicles, roads: RoadTables, k: int, seg: int, s: float) -> list[tuple[int, float]]:
    """Segments ahead with the distance from the vehicle's rear axle to each segment's start."""
    segments = roads.net.segments
    path = [(seg, -s)]
    dist = roads.seg_len[seg] - s
    cur = seg
    nxt = vehicles.next_conn.get(k, -1) if segments[seg].kind == "lane" else segments[seg].to_lane
    while nxt >= 0 and dist < LOOKAHEAD_M and len(path) < PATH_SEGMENTS:
        path.append((nxt, dist))
        dist += roads.seg_len[nxt]
        cur = nxt
        nseg = segments[cur]
        nxt = nseg.to_lane if nseg.kind == "connector" else -1
    return path


def leader(vehicles: Vehicles, roads: RoadTables, k: int, path: list[tuple[int, float]],
           occ: Occupancy) -> tuple[int, float]:
    """The first vehicle ahead of k on `path` and the bumper gap to it ((-1, inf): none)."""
    veh = vehicles
    s_self = veh.s[k] if not veh.lc[k] or path[0][0] == veh.seg[k] else roads.mapped_s(veh, k, path[0][0])
    front = veh.L[k] - veh.rear[k]
    for seg, start in path:
        for s_other, j in occ.get(seg, ()):
            if j == k:
                continue
            pos = start + s_other if start > 0 else s_other - s_self
            if pos <= 0.0:
                continue
            return j, pos - veh.rear[j] - front
    return -1, np.inf


def curve_limit(vehicles: Vehicles, roads: RoadTables, k: int, path: list[tuple[int, float]], v: float) -> float:
    """Acceleration cap that brings vehicle k down to the comfortable speed of the curves ahead."""
    limit = np.inf
    for seg, start in path[:CURVE_LOOKAHEAD_SEGMENTS]:
        kappa = roads.seg_kappa[seg]
        if kappa < STRAIGHT_CURVATURE_1PM:
            continue
        cap = np.sqrt(vehicles.alat[k] / kappa)
        if v <= cap:
            continue
        if start <= 0:
            limit = min(limit, -(v - cap) / CURVE_SLOWDOWN_S)
        else:
            limit = min(limit, (cap * cap - v * v) / (2.0 * max(start, MIN_CURVE_DISTANCE_M)))
    return max(limit, -MAX_CURVE_DECEL_MPS2)

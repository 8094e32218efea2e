"""The road network as the traffic simulation reads it: per-segment tables (length, speed limit,
curvature), the routes between lanes, and the centreline lookup that places vehicles on their paths."""

from __future__ import annotations

from typing import Final

import numpy as np
from scipy.interpolate import CubicSpline

from tiwm_data.synthetic.bicycle import tracked_offset_m
from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.vehicles import LONG_VEHICLE_M, Vehicles

#: Connectors of one fork stop interacting once they are this far apart (wider than any vehicle),
#: measured at this arc-length step.
FORK_CLEARANCE_M: Final = 3.2
FORK_STEP_M: Final = 0.25
#: Gap between consecutive segments in the concatenated centreline table, so no lookup on one
#: segment lands on the next.
CENTRELINE_GAP_M: Final = 10.0
#: Sampling of the smoothed centrelines vehicles follow: a vertex every 5 cm turns a path by 0.3° on a
#: 10 m radius, which a wheelbase-long body smooths to well below a degree per second of yaw rate.
SMOOTH_SPACING_M: Final = 0.05


def _smooth_centreline(s_m: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(s, x, y, heading) every SMOOTH_SPACING_M along the cubic spline through a polyline's vertices,
    parametrised by the polyline's arc length `s_m` (its ends and length stay the polyline's)."""
    count = max(2, int(np.ceil(s_m[-1] / SMOOTH_SPACING_M)) + 1)
    s = np.linspace(0.0, float(s_m[-1]), count)
    if len(s_m) < 3:  # a straight piece: the spline is the line
        x, y = np.interp(s, s_m, xy[:, 0]), np.interp(s, s_m, xy[:, 1])
        heading = np.full(count, float(np.arctan2(xy[-1, 1] - xy[0, 1], xy[-1, 0] - xy[0, 0])))
        return s, x, y, heading
    spline = CubicSpline(s_m, xy, axis=0)
    points, tangent = spline(s), spline(s, 1)
    return s, points[:, 0], points[:, 1], np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))


class RoadTables:
    """Lookups on one network, computed once."""

    def __init__(self, network: Network) -> None:
        self.net = network
        segs = network.segments
        self.seg_len = np.array([s.length_m for s in segs])
        self.seg_speed = np.array([s.speed_limit_mps for s in segs])
        self.seg_kappa = np.array([float(np.max(np.abs(s.curvature_1pm))) for s in segs])
        self.is_exit_lane = np.array([s.kind == "lane" and s.junction < 0 for s in segs])
        self.straight_corridors = self._straight_corridors()
        self.fork_s = self._fork_lengths()
        # Concatenated centrelines for vectorised pose lookup: global arc = seg offset + s. Each is the
        # cubic spline through its polyline's vertices, sampled finely, so that a vehicle following it
        # turns smoothly instead of at every vertex.
        fine = [_smooth_centreline(s.s_m, s.xy) for s in segs]
        self._seg_offset = np.concatenate([[0.0], np.cumsum(self.seg_len + CENTRELINE_GAP_M)])[:-1]
        self._pts_start = np.concatenate([[0], np.cumsum([len(f[0]) for f in fine])])[:-1]
        self._pts_count = np.array([len(f[0]) for f in fine])
        self._gs = np.concatenate([f[0] + off for f, off in zip(fine, self._seg_offset, strict=True)])
        self._px = np.concatenate([f[1] for f in fine])
        self._py = np.concatenate([f[2] for f in fine])
        self._ph = np.concatenate([f[3] for f in fine])

    def _fork_lengths(self, clearance_m: float = FORK_CLEARANCE_M) -> dict[tuple[int, int], float]:
        """For connectors leaving the same lane: the arc length after which they are more than
        `clearance_m` apart (wider than any vehicle), so vehicles on them do not interact beyond it."""
        out: dict[tuple[int, int], float] = {}
        for lane in self.net.lanes:
            for a in lane.successors:
                for b in lane.successors:
                    if a == b:
                        continue
                    sa, sb = self.net.segments[a], self.net.segments[b]
                    s = np.arange(0.0, min(sa.length_m, sb.length_m), FORK_STEP_M)
                    pa = np.column_stack([np.interp(s, sa.s_m, sa.xy[:, 0]), np.interp(s, sa.s_m, sa.xy[:, 1])])
                    pb = np.column_stack([np.interp(s, sb.s_m, sb.xy[:, 0]), np.interp(s, sb.s_m, sb.xy[:, 1])])
                    apart = np.flatnonzero(np.hypot(*(pa - pb).T) > clearance_m)
                    out[(a, b)] = float(s[apart[0]]) if apart.size else float(s[-1])
        return out

    def _straight_corridors(self) -> frozenset[int]:
        """Lanes from which going straight at every junction leads off the map. Buses and trucks
        spawn only there and never turn or change lanes, so their long bodies never sweep."""
        segs = self.net.segments
        ok: dict[int, bool] = {}

        def reaches_exit(lane: int, seen: frozenset[int]) -> bool:
            if lane not in ok:
                seg = segs[lane]
                straight = [c for c in seg.successors if segs[c].turn_type == "STRAIGHT"]
                if seg.junction < 0:
                    ok[lane] = True
                elif lane in seen or not straight:
                    ok[lane] = False
                else:
                    ok[lane] = reaches_exit(segs[straight[0]].to_lane, seen | {lane})
            return ok[lane]

        return frozenset(s.index for s in segs if s.kind == "lane" and reaches_exit(s.index, frozenset()))

    # ----------------------------------------------------------------------------- routes
    def exit_choices(self, lane: Segment, is_ego: bool, length_m: float) -> list[tuple[int, str]]:
        """(exit roadblock, turn type) reachable from the lane's roadblock at its junction, for a
        vehicle of `length_m` (an ego or not)."""
        rb = self.net.roadblocks[lane.roadblock]
        seen: dict[int, str] = {}
        for li in rb.lanes:
            for c in self.net.segments[li].successors:
                conn = self.net.segments[c]
                seen.setdefault(self.net.segments[conn.to_lane].roadblock, conn.turn_type)
        choices = sorted(seen.items())
        if is_ego:  # egos stay in the city while they can
            inside = [c for c in choices if self.net.roadblocks[c[0]].to_junction >= 0]
            choices = inside or choices
        if length_m > LONG_VEHICLE_M:  # long vehicles only live on straight corridors (see _straight_corridors)
            choices = [c for c in choices if c[1] == "STRAIGHT"]
        return choices

    def connector_to(self, lane_index: int, exit_rb: int) -> int:
        """The connector from lane `lane_index` into roadblock `exit_rb` (-1: none)."""
        for c in self.net.segments[lane_index].successors:
            if self.net.segments[self.net.segments[c].to_lane].roadblock == exit_rb:
                return c
        return -1

    def allowed_lanes(self, lane: Segment, exit_rb: int) -> list[int]:
        """The lanes of `lane`'s roadblock that have a connector into `exit_rb`."""
        return [li for li in self.net.roadblocks[lane.roadblock].lanes if self.connector_to(li, exit_rb) >= 0]

    def mapped_s(self, vehicles: Vehicles, k: int, target: int) -> float:
        """Vehicle k's arc length carried over to the neighbouring lane `target` (lanes of one
        roadblock run side by side, so arc lengths scale with the lanes' lengths)."""
        return float(vehicles.s[k] * self.seg_len[target] / self.seg_len[vehicles.seg[k]])

    # ----------------------------------------------------------------------------- poses
    def _locate(self, seg: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vertex index, fraction to the next vertex) of arc length s on segments seg, clipped to the segment."""
        s = np.clip(s, 0.0, self.seg_len[seg])
        gs = self._seg_offset[seg] + s
        i = np.searchsorted(self._gs, gs, side="right") - 1
        i = np.clip(i, self._pts_start[seg], self._pts_start[seg] + self._pts_count[seg] - 2)
        frac: np.ndarray = (gs - self._gs[i]) / np.maximum(self._gs[i + 1] - self._gs[i], 1e-9)
        return i, frac

    def _centreline(self, seg: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline x, y and direction at arc length s on segments seg, clipped to the segment, (n,) each."""
        i, frac = self._locate(seg, s)
        return (self._px[i] + frac * (self._px[i + 1] - self._px[i]),
                self._py[i] + frac * (self._py[i + 1] - self._py[i]),
                self._ph[i] + frac * (self._ph[i + 1] - self._ph[i]))

    def tracked_points(self, vehicles: Vehicles, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y and path direction (local frame) of the point of each vehicle in slots `idx` that follows
        its path: `bicycle.tracked_offset_m` ahead of the rear axle's arc length, beyond the segment's end
        on the next one, offset sideways by the lane-change offset `d`, (n,) each."""
        seg, s = vehicles.seg[idx], vehicles.s[idx]
        s_point = s + tracked_offset_m(vehicles.wb[idx])
        nxt = vehicles.next_seg[idx]
        over = (s_point > self.seg_len[seg]) & (nxt >= 0)
        seg_p = np.where(over, nxt, seg)
        s_p = np.where(over, s_point - self.seg_len[seg], s_point)
        x, y, tangent = self._centreline(seg_p, s_p)  # at a path's end: its last point and direction
        beyond = np.maximum(s_p - self.seg_len[seg_p], 0.0)  # past the end: along its last direction
        x, y = x + beyond * np.cos(tangent), y + beyond * np.sin(tangent)
        d = vehicles.d[idx]
        return x - d * np.sin(tangent), y + d * np.cos(tangent), tangent + np.arctan(vehicles.dd[idx])

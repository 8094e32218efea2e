"""The road network as the traffic simulation reads it: per-segment tables (length, speed limit,
curvature), the routes between lanes, and the centreline lookup that places vehicles on their paths."""

from __future__ import annotations

from typing import Final

import numpy as np

from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.vehicles import LONG_VEHICLE_M, Vehicles

#: Connectors of one fork stop interacting once they are this far apart (wider than any vehicle),
#: measured at this arc-length step.
FORK_CLEARANCE_M: Final = 3.2
FORK_STEP_M: Final = 0.25
#: Gap between consecutive segments in the concatenated centreline table, so no lookup on one
#: segment lands on the next.
CENTRELINE_GAP_M: Final = 10.0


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
        # Concatenated centrelines for vectorised pose lookup: global arc = seg offset + s.
        self._seg_offset = np.concatenate([[0.0], np.cumsum(self.seg_len + CENTRELINE_GAP_M)])[:-1]
        self._pts_start = np.concatenate([[0], np.cumsum([len(s.xy) for s in segs])])[:-1]
        self._pts_count = np.array([len(s.xy) for s in segs])
        self._gs = np.concatenate([s.s_m + off for s, off in zip(segs, self._seg_offset, strict=True)])
        self._px = np.concatenate([s.xy[:, 0] for s in segs])
        self._py = np.concatenate([s.xy[:, 1] for s in segs])
        self._ph = np.concatenate([s.heading_rad for s in segs])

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
    def _centreline(self, seg: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points at arc length s on segments seg, clipped to the segment, (n,) each."""
        s = np.clip(s, 0.0, self.seg_len[seg])
        gs = self._seg_offset[seg] + s
        i = np.searchsorted(self._gs, gs, side="right") - 1
        i = np.clip(i, self._pts_start[seg], self._pts_start[seg] + self._pts_count[seg] - 2)
        frac = (gs - self._gs[i]) / np.maximum(self._gs[i + 1] - self._gs[i], 1e-9)
        return (self._px[i] + frac * (self._px[i + 1] - self._px[i]),
                self._py[i] + frac * (self._py[i + 1] - self._py[i]))

    def poses(self, vehicles: Vehicles, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rear-axle x, y, heading of the vehicles in slots `idx` (local frame).

        Both axles ride on the path (the rear axle at s, the front axle one wheelbase further
        along), as a kinematic bicycle tracking its path does, so long vehicles do not swing their
        body across neighbouring lanes in tight turns.
        """
        seg, s = vehicles.seg[idx], vehicles.s[idx]
        xr, yr = self._centreline(seg, s)
        s_front = s + vehicles.wb[idx]
        nxt = vehicles.next_seg[idx]
        over = (s_front > self.seg_len[seg]) & (nxt >= 0)
        seg_f = np.where(over, nxt, seg)
        s_f = np.where(over, s_front - self.seg_len[seg], s_front)
        xf, yf = self._centreline(seg_f, s_f)
        beyond = np.maximum(s_f - self.seg_len[seg_f], 0.0)  # path ends: extend along its last tangent
        end_h = self._ph[self._pts_start[seg_f] + self._pts_count[seg_f] - 1]
        xf, yf = xf + beyond * np.cos(end_h), yf + beyond * np.sin(end_h)
        h = np.arctan2(yf - yr, xf - xr)
        d, dd = vehicles.d[idx], vehicles.dd[idx]
        return xr - d * np.sin(h), yr + d * np.cos(h), h + np.arctan(dd)

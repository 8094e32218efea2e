"""Traffic simulation of one city at 20 Hz: IDM car following, MOBIL lane changes, junction control,
pedestrians on crosswalks, parked cars.

Each vehicle's rear axle moves along a path of segments (lanes and lane connectors) at arc length
`s`; a lane change adds a lateral offset that follows a quintic over a distance, so the heading
offset stays bounded at any speed. Decisions (leaders, stop obstacles, junction permission, lane
changes, routes) run at 10 Hz in Python; the longitudinal dynamics and the poses are vectorised
and run at 20 Hz. Between decisions the bumper gap to the leader is integrated exactly from both
vehicles' progress, since they move along the same path.

Junction safety: a vehicle may enter a connector only after claiming it; a claim is refused while
any other vehicle holds a claim on a connector that crosses or merges with it, or while the exit
lane has no room. Signals (signals.py) never give conflicting movements green together, so claims
only matter for stop-controlled junctions and for vehicles still clearing the box. Vehicles never
pass a stop obstacle or their leader (a hard clamp on the step), so no two boxes on one path
overlap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tiwm_data.constants import PACIFICA
from tiwm_data.synthetic.config import BehaviourParams
from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.signals import GREEN, RED, YELLOW, SignalProgram, build_program

DT_S = 0.05
DECISION_EVERY = 2  # decisions at 10 Hz
LOOKAHEAD_M = 90.0
JERK_MPS3 = 4.0
EMERGENCY_JERK_MPS3 = 20.0
MAX_DECEL_MPS2 = 8.0
B_SAFE_MPS2 = 2.5

# obstacle kinds recorded for the ego (used by the scenario taggers)
OBS_NONE, OBS_VEHICLE, OBS_SIGNAL, OBS_STOP_SIGN, OBS_CROSSWALK, OBS_YIELD = range(6)

DENSITIES = {  # extra spacing between initial vehicles (m), entry-lane arrival rate (1/s)
    "free": ((40.0, 100.0), 0.02),
    "moderate": ((20.0, 60.0), 0.04),
    "dense": ((5.0, 25.0), 0.07),
}


@dataclass
class Pedestrian:
    pid: int
    crosswalk: int
    start: np.ndarray
    end: np.ndarray
    speed_mps: float
    size_m: float
    lateral_m: float
    progress: float = 0.0  # 0 at start, 1 at end
    crossing: bool = False

    def pose(self) -> tuple[float, float, float, float]:
        d = self.end - self.start
        length = float(np.hypot(*d))
        u = d / max(length, 1e-9)
        p = self.start + self.progress * d + self.lateral_m * np.array([-u[1], u[0]])
        v = self.speed_mps if self.crossing else 0.0
        return float(p[0]), float(p[1]), float(np.arctan2(u[1], u[0])), v


@dataclass
class Frame:
    """Everything recorded at one step, in the city's local frame.

    Vehicles: (V,) arrays; rear-axle pose, speed, acceleration, size, instance id, ego flag.
    """

    vid: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    rear_m: np.ndarray
    seg: np.ndarray
    is_ego: np.ndarray
    peds: np.ndarray  # (P, 6): pid, x, y, heading, speed, size


@dataclass
class EgoInfo:
    """Per step, per ego vehicle id: what the taggers need beyond the poses."""

    seg: int
    lead_vid: int
    lead_gap_m: float
    obstacle: int
    lc_started: bool


@dataclass
class Recording:
    frames: list[Frame] = field(default_factory=list)
    ego: list[dict[int, EgoInfo]] = field(default_factory=list)
    signal_status: dict[int, np.ndarray] = field(default_factory=dict)  # connector -> (steps,) status
    ego_vids: list[int] = field(default_factory=list)


def _quintic(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth step 0 -> 1 and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4


class Simulation:
    """One city's traffic. `run(steps, record_from)` returns a Recording of every step from then on."""

    def __init__(self, network: Network, behaviour: BehaviourParams, rng: np.random.Generator,
                 num_egos: int) -> None:
        self.net = network
        self.behaviour = behaviour
        self.rng = rng
        self.num_egos = num_egos
        self.step_index = 0
        self.density = str(rng.choice(list(DENSITIES), p=[0.25, 0.5, 0.25]))
        self.programs: dict[int, SignalProgram] = {
            j.index: build_program(j, network, rng) for j in network.junctions if j.control == "signal"
        }
        self._connector_program = {int(c): (j, k) for j, p in self.programs.items() for k, c in enumerate(p.connectors)}
        self._permissive = frozenset().union(*(p.permissive for p in self.programs.values()))
        segs = network.segments
        self.seg_len = np.array([s.length_m for s in segs])
        self.seg_speed = np.array([s.speed_limit_mps for s in segs])
        self.seg_kappa = np.array([float(np.max(np.abs(s.curvature_1pm))) for s in segs])
        self.is_exit_lane = np.array([s.kind == "lane" and s.junction < 0 for s in segs])
        self.straight_corridors = self._straight_corridors()
        self._fork_s = self._fork_lengths()
        # Concatenated centrelines for vectorised pose lookup: global arc = seg offset + s.
        self._seg_offset = np.concatenate([[0.0], np.cumsum(self.seg_len + 10.0)])[:-1]
        self._pts_start = np.concatenate([[0], np.cumsum([len(s.xy) for s in segs])])[:-1]
        self._pts_count = np.array([len(s.xy) for s in segs])
        self._gs = np.concatenate([s.s_m + off for s, off in zip(segs, self._seg_offset)])
        self._px = np.concatenate([s.xy[:, 0] for s in segs])
        self._py = np.concatenate([s.xy[:, 1] for s in segs])
        self._ph = np.concatenate([s.heading_rad for s in segs])
        self.cap = 0
        self._alloc(256)
        self.next_vid = 1
        self.routes: dict[int, int] = {}  # slot -> desired exit roadblock at the current lane's junction
        self.next_conn: dict[int, int] = {}  # slot -> connector chosen from the current lane
        self.claims: dict[int, set[int]] = {}  # connector -> slots holding a claim
        self.stop_arrival: dict[int, float] = {}  # slot -> time it completed its stop
        self.peds: list[Pedestrian] = []
        self.next_pid = 1
        self.crosswalk_busy = np.zeros(len(network.crosswalks), bool)
        self.crosswalk_unsafe = np.zeros(len(network.crosswalks), bool)
        self.entry_lanes = [s.index for s in segs if s.kind == "lane" and s.is_entry]
        self.next_spawn = {lane: float(rng.exponential(1.0 / DENSITIES[self.density][1])) for lane in self.entry_lanes}
        self.ped_next = {(c.index, end): float(rng.exponential(1.0 / behaviour.pedestrian_rate_per_s))
                         for c in network.crosswalks for end in (0, 1)}
        self.ego_info: dict[int, EgoInfo] = {}
        self.egos_to_spawn = 0
        self._populate()

    # ----------------------------------------------------------------------------- state arrays
    def _alloc(self, capacity: int) -> None:
        names_f = ("s", "v", "a", "L", "W", "rear", "wb", "v0f", "T", "s0", "amax", "bcomf", "alat", "gap",
                   "a_cap", "lc_dist", "lc_prog", "lc_width", "lc_hold", "brake_until", "brake_target",
                   "stop_time", "d", "dd")
        names_i = ("seg", "next_seg", "lead", "lc_target", "vid", "obstacle", "yellow")
        names_b = ("alive", "ego", "lc", "stopped_ok")
        old = self.cap
        for n in names_f:
            arr = np.zeros(capacity)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        for n in names_i:
            arr = np.full(capacity, -1, np.int64)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        for n in names_b:
            arr = np.zeros(capacity, bool)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        self.cap = capacity

    def _free_slot(self) -> int:
        free = np.flatnonzero(~self.alive)
        if free.size == 0:
            self._alloc(self.cap * 2)
            free = np.flatnonzero(~self.alive)
        return int(free[0])

    def _spawn(self, seg: int, s: float, v: float, ego: bool) -> int:
        rng = self.rng
        k = self._free_slot()
        self.alive[k], self.ego[k], self.seg[k], self.s[k], self.v[k], self.a[k] = True, ego, seg, s, v, 0.0
        if ego:
            self.L[k], self.W[k], self.rear[k] = PACIFICA.length_m, PACIFICA.width_m, PACIFICA.rear_axle_to_rear_m
            self.wb[k] = PACIFICA.wheelbase_m
            self.v0f[k], self.T[k], self.s0[k] = rng.uniform(0.85, 1.1), rng.uniform(1.2, 1.8), rng.uniform(1.5, 2.5)
            self.amax[k], self.bcomf[k], self.alat[k] = (rng.uniform(1.2, 1.8), rng.uniform(1.5, 2.2),
                                                         rng.uniform(1.8, 2.6))
        else:
            kind = rng.choice(3, p=[0.55, 0.37, 0.08])
            if kind == 2 and seg not in self.straight_corridors:
                kind = 1  # a long vehicle's body would sweep over its neighbours in a tight turn
            length, width = [(rng.uniform(4.4, 4.9), rng.uniform(1.75, 1.9)),
                             (rng.uniform(4.9, 5.6), rng.uniform(1.9, 2.1)),
                             (rng.uniform(8.5, 12.0), rng.uniform(2.5, 2.6))][kind]
            self.L[k], self.W[k], self.rear[k], self.wb[k] = length, width, 0.22 * length, 0.6 * length
            self.v0f[k], self.T[k], self.s0[k] = rng.uniform(0.8, 1.15), rng.uniform(1.0, 2.0), rng.uniform(1.5, 3.0)
            self.amax[k], self.bcomf[k], self.alat[k] = (rng.uniform(1.2, 2.2), rng.uniform(1.5, 3.0),
                                                         rng.uniform(2.0, 3.0))
        self.gap[k], self.lead[k], self.a_cap[k] = np.inf, -1, np.inf
        self.lc[k], self.lc_hold[k], self.d[k], self.dd[k] = False, 0.0, 0.0, 0.0
        self.brake_until[k], self.stop_time[k], self.stopped_ok[k], self.yellow[k] = -1.0, 0.0, False, -1
        self.obstacle[k] = OBS_NONE
        self.vid[k] = self.next_vid
        self.next_vid += 1
        self._enter_lane(k, seg)
        return k

    def _populate(self) -> None:
        extra = DENSITIES[self.density][0]
        lanes = [s for s in self.net.segments if s.kind == "lane"]
        internal = [s.index for s in lanes if not s.is_entry and s.junction >= 0]
        ego_lanes = set(self.rng.choice(internal, size=min(self.num_egos, len(internal)), replace=False).tolist())
        for lane in lanes:
            end = (lane.stop_s_m if lane.junction >= 0 else lane.length_m) - 8.0
            s = float(self.rng.uniform(2.0, 15.0))
            make_ego = lane.index in ego_lanes
            while s < end:
                v = float(self.rng.uniform(0.5, 0.9) * lane.speed_limit_mps)
                k = self._spawn(lane.index, s, v, make_ego)
                make_ego = False
                s += self.L[k] + self.s0[k] + v * self.T[k] + float(self.rng.uniform(*extra))

    def _fork_lengths(self, clearance_m: float = 3.2) -> dict[tuple[int, int], float]:
        """For connectors leaving the same lane: the arc length after which they are more than
        `clearance_m` apart (wider than any vehicle), so vehicles on them no longer interact."""
        out: dict[tuple[int, int], float] = {}
        for lane in self.net.lanes:
            for a in lane.successors:
                for b in lane.successors:
                    if a == b:
                        continue
                    sa, sb = self.net.segments[a], self.net.segments[b]
                    s = np.arange(0.0, min(sa.length_m, sb.length_m), 0.25)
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
    def _exit_choices(self, lane: Segment, k: int) -> list[tuple[int, str]]:
        """(exit roadblock, turn type) reachable from the lane's roadblock at its junction."""
        rb = self.net.roadblocks[lane.roadblock]
        seen: dict[int, str] = {}
        for li in rb.lanes:
            for c in self.net.segments[li].successors:
                conn = self.net.segments[c]
                seen.setdefault(self.net.segments[conn.to_lane].roadblock, conn.turn_type)
        choices = sorted(seen.items())
        if self.ego[k]:  # egos stay in the city while they can
            inside = [c for c in choices if self.net.roadblocks[c[0]].to_junction >= 0]
            choices = inside or choices
        if self.L[k] > 8.0:  # long vehicles only live on straight corridors (see _straight_corridors)
            choices = [c for c in choices if c[1] == "STRAIGHT"]
        return choices

    def _enter_lane(self, k: int, lane_index: int) -> None:
        lane = self.net.segments[lane_index]
        self.stopped_ok[k], self.stop_time[k], self.yellow[k] = False, 0.0, -1
        self.stop_arrival.pop(k, None)
        if lane.junction < 0:
            self.routes[k], self.next_conn[k], self.next_seg[k] = -1, -1, -1
            return
        choices = self._exit_choices(lane, k)
        p_turn = self.behaviour.turn_probability
        weights = np.array([{"LEFT": p_turn, "RIGHT": p_turn}.get(t, 1.0 - 2 * p_turn) for _, t in choices])
        exit_rb = choices[int(self.rng.choice(len(choices), p=weights / weights.sum()))][0]
        self.routes[k] = exit_rb
        self.next_conn[k] = self.next_seg[k] = self._connector_to(lane_index, exit_rb)

    def _connector_to(self, lane_index: int, exit_rb: int) -> int:
        for c in self.net.segments[lane_index].successors:
            if self.net.segments[self.net.segments[c].to_lane].roadblock == exit_rb:
                return c
        return -1

    def _allowed_lanes(self, lane: Segment, exit_rb: int) -> list[int]:
        return [li for li in self.net.roadblocks[lane.roadblock].lanes if self._connector_to(li, exit_rb) >= 0]

    # ----------------------------------------------------------------------------- decisions
    def _occupancy(self) -> dict[int, list[tuple[float, int]]]:
        occ: dict[int, list[tuple[float, int]]] = {}
        for k in np.flatnonzero(self.alive):
            occ.setdefault(int(self.seg[k]), []).append((float(self.s[k]), int(k)))
            if self.lc[k]:
                tgt = int(self.lc_target[k])
                occ.setdefault(tgt, []).append((self._mapped_s(k, tgt), int(k)))
            seg = self.net.segments[self.seg[k]]
            if seg.kind == "connector":
                # until its rear clears the fork, a vehicle is ahead of followers on sibling connectors
                for sib in self.net.segments[seg.from_lane].successors:
                    if sib != seg.index and self.s[k] - self.rear[k] < self._fork_s[(seg.index, sib)]:
                        occ.setdefault(sib, []).append((float(self.s[k]), int(k)))
        for lst in occ.values():
            lst.sort()
        self._rear_min = {seg: min(s - self.rear[j] for s, j in lst) for seg, lst in occ.items()}
        self._approaching: dict[int, list[int]] = {}
        for k in np.flatnonzero(self.alive):
            if self.net.segments[self.seg[k]].kind == "lane":
                c = self.next_conn.get(int(k), -1)
                if c >= 0:
                    self._approaching.setdefault(c, []).append(int(k))
        return occ

    def _mapped_s(self, k: int, target: int) -> float:
        return float(self.s[k] * self.seg_len[target] / self.seg_len[self.seg[k]])

    def _path(self, k: int, seg: int, s: float) -> list[tuple[int, float]]:
        """Segments ahead with the distance from the vehicle's rear axle to each segment's start."""
        path = [(seg, -s)]
        dist = self.seg_len[seg] - s
        cur = seg
        nxt = self.next_conn.get(k, -1) if self.net.segments[seg].kind == "lane" else self.net.segments[seg].to_lane
        while nxt >= 0 and dist < LOOKAHEAD_M and len(path) < 4:
            path.append((nxt, dist))
            dist += self.seg_len[nxt]
            cur = nxt
            nseg = self.net.segments[cur]
            nxt = nseg.to_lane if nseg.kind == "connector" else -1
        return path

    def _leader(self, k: int, path: list[tuple[int, float]],
                occ: dict[int, list[tuple[float, int]]]) -> tuple[int, float]:
        s_self = self.s[k] if not self.lc[k] or path[0][0] == self.seg[k] else self._mapped_s(k, path[0][0])
        front = self.L[k] - self.rear[k]
        for seg, start in path:
            for s_other, j in occ.get(seg, ()):
                if j == k:
                    continue
                pos = start + s_other if start > 0 else s_other - s_self
                if pos <= 0.0:
                    continue
                return j, pos - self.rear[j] - front
        return -1, np.inf

    def _signal_status(self, connector: int, time_s: float) -> int:
        entry = self._connector_program.get(connector)
        if entry is None:
            return GREEN
        j, col = entry
        prog = self.programs[j]
        return int(prog.states[prog.interval_at(time_s), col])

    def _box_clear(self, k: int, conn: int) -> bool:
        seg = self.net.segments[conn]
        for other in seg.conflicts:
            if any(j != k for j in self.claims.get(other, ())):
                return False
        # do not enter unless the exit lane has room for the whole vehicle
        rear_most = self._rear_min.get(seg.to_lane)
        if rear_most is not None:
            if rear_most < self.L[k] + 2.0:
                queued = sum(1 for j in self.claims.get(conn, ()) if j != k)
                if queued or rear_most < self.L[k] + 1.0:
                    return False
        return True

    def _may_enter(self, k: int, lane: Segment, conn: int, dist_to_stop: float, time_s: float) -> tuple[bool, int]:
        """Whether vehicle k may enter connector `conn`, and the obstacle kind when it may not."""
        v = self.v[k]
        if k in self.claims.get(conn, ()):
            # a claim made on approach binds only once the vehicle can no longer stop comfortably
            if v * v / (2 * 3.0) > dist_to_stop or dist_to_stop <= 0.0:
                return True, OBS_NONE
            self.claims[conn].discard(k)
        control = lane.control
        if control == "signal":
            status = self._signal_status(conn, time_s)
            if status == YELLOW:
                if self.yellow[k] < 0:
                    self.yellow[k] = 1 if v * v / (2 * self.bcomf[k]) > dist_to_stop else 0
                if self.yellow[k] == 0:
                    return False, OBS_SIGNAL
            elif status == RED:
                return False, OBS_SIGNAL
            else:
                self.yellow[k] = -1
            if conn in self._permissive and not self._gap_ok(k, conn, lambda lane, c: c not in self._permissive):
                return False, OBS_YIELD
        elif control in ("all_way_stop", "stop"):
            if not self.stopped_ok[k]:
                return False, OBS_STOP_SIGN
            if control == "all_way_stop":
                mine = self.stop_arrival.get(k, time_s)
                for j, t in self.stop_arrival.items():
                    if j != k and t < mine and self.alive[j]:
                        cj = self.next_conn.get(j, -1)
                        if cj >= 0 and (cj in self.net.segments[conn].conflicts):
                            return False, OBS_YIELD
            elif not self._gap_ok(k, conn, lambda lane, c: lane.control == "priority"):
                return False, OBS_YIELD
        if not self._box_clear(k, conn):
            return False, OBS_YIELD
        return True, OBS_NONE

    def _gap_ok(self, k: int, conn: int, has_priority, gap_s: float = 5.0) -> bool:
        """No approaching vehicle with priority over `conn` reaches a conflicting connector within gap_s.

        `has_priority(lane, connector)` tells whether a vehicle on `lane` heading for `connector`
        has the right of way over us. Stopped vehicles without a claim are not coming.
        """
        for cj in self.net.segments[conn].conflicts:
            for j in self._approaching.get(cj, ()):
                if j == k or not self.alive[j]:
                    continue
                lane = self.net.segments[self.seg[j]]
                if lane.kind != "lane" or not has_priority(lane, cj):
                    continue
                if self.v[j] < 0.5 and j not in self.claims.get(cj, ()):
                    continue
                if (lane.length_m - self.s[j]) / max(self.v[j], 1.0) < gap_s:
                    return False
        return True

    def _decide(self, time_s: float) -> None:
        occ = self._occupancy()
        unsafe = np.zeros(len(self.net.crosswalks), bool)
        tick = self.step_index // DECISION_EVERY
        for k in np.flatnonzero(self.alive):
            k = int(k)
            seg_i = int(self.seg[k])
            seg = self.net.segments[seg_i]
            path = self._path(k, seg_i, float(self.s[k]))
            lead, gap = self._leader(k, path, occ)
            if self.lc[k]:
                tpath = self._path(k, int(self.lc_target[k]), self._mapped_s(k, int(self.lc_target[k])))
                lead2, gap2 = self._leader(k, tpath, occ)
                if gap2 < gap:
                    lead, gap = lead2, gap2
            obstacle = OBS_VEHICLE if lead >= 0 else OBS_NONE
            front = self.L[k] - self.rear[k]
            v = float(self.v[k])
            # junction entry
            if seg.kind == "lane" and seg.junction >= 0:
                conn = self.next_conn.get(k, -1)
                dist_to_stop = seg.stop_s_m - (self.s[k] + front)
                if conn < 0 and dist_to_stop < 20.0:
                    conn = self._fallback_connector(k, seg)
                commit = v * v / (2 * 2.0) + 6.0
                if seg.control in ("all_way_stop", "stop") and not self.stopped_ok[k]:
                    if dist_to_stop < 3.0 and v < 0.2:
                        self.stop_time[k] += DT_S * DECISION_EVERY
                        if self.stop_time[k] >= 1.0 + (self.vid[k] % 7) * 0.25:
                            self.stopped_ok[k] = True
                            self.stop_arrival[k] = time_s
                if conn >= 0 and dist_to_stop < commit:
                    ok, kind = self._may_enter(k, seg, conn, dist_to_stop, time_s)
                    if ok:
                        self.claims.setdefault(conn, set()).add(k)
                    else:
                        # IDM stands still s0 behind an obstacle: shift it so the bumper stops at the line
                        obs_gap = max(dist_to_stop + self.s0[k] - 0.5, 0.0)
                        if obs_gap < gap:
                            lead, gap, obstacle = -1, obs_gap, kind
            # crosswalks on the path; `start` is the distance from the rear axle to the segment start
            for seg_j, start in path:
                for cw, s0, s1 in self.net.segments[seg_j].crossings:
                    d_front = start + s0 - front
                    if start + s1 + self.rear[k] < 0 or d_front > LOOKAHEAD_M:
                        continue
                    if d_front < v * v / (2 * 3.0) + 4.0:
                        unsafe[cw] = True
                    if self.crosswalk_busy[cw] and d_front > v * v / (2 * 4.5) - 0.5:
                        obs_gap = max(d_front + self.s0[k] - 1.5, 0.0)
                        if obs_gap < gap:
                            lead, gap, obstacle = -1, obs_gap, OBS_CROSSWALK
            self.lead[k], self.gap[k], self.obstacle[k] = lead, gap, obstacle
            self.a_cap[k] = self._curve_limit(k, path, v)
            # brake events: sudden hesitation of background vehicles on lanes
            if not self.ego[k] and seg.kind == "lane" and v > 3.0 and self.brake_until[k] < time_s:
                if self.rng.random() < self.behaviour.brake_event_rate_per_s * DT_S * DECISION_EVERY:
                    self.brake_until[k] = time_s + float(self.rng.uniform(2.0, 5.0))
                    self.brake_target[k] = float(self.rng.uniform(0.0, 0.4)) * v
            if self.brake_until[k] >= time_s:
                self.a_cap[k] = min(self.a_cap[k], -2.5 if v > self.brake_target[k] else 0.0)
            started = (k + tick) % 10 == 0 and self._consider_lane_change(k, seg, occ)
            if self.ego[k]:
                self.ego_info[int(self.vid[k])] = EgoInfo(seg_i, int(self.vid[lead]) if lead >= 0 else -1,
                                                          float(gap), int(obstacle), started)
        self.crosswalk_unsafe = unsafe
        self._update_pedestrians(time_s)

    def _fallback_connector(self, k: int, seg: Segment) -> int:
        """A vehicle that could not reach its lane takes any movement from the lane it is in."""
        choices = seg.successors
        if not choices:
            return -1
        straight = [c for c in choices if self.net.segments[c].turn_type == "STRAIGHT"]
        conn = (straight or choices)[0]
        self.next_conn[k] = self.next_seg[k] = conn
        self.routes[k] = self.net.segments[self.net.segments[conn].to_lane].roadblock
        return conn

    def _curve_limit(self, k: int, path: list[tuple[int, float]], v: float) -> float:
        limit = np.inf
        for seg, start in path[:3]:
            kappa = self.seg_kappa[seg]
            if kappa < 1e-4:
                continue
            cap = np.sqrt(self.alat[k] / kappa)
            if v <= cap:
                continue
            if start <= 0:
                limit = min(limit, -(v - cap) / 1.0)
            else:
                limit = min(limit, (cap * cap - v * v) / (2.0 * max(start, 2.0)))
        return max(limit, -3.5)

    def _idm(self, k: int, gap: float, v_lead: float) -> float:
        v = self.v[k]
        v0 = max(self.v0f[k] * self.seg_speed[self.seg[k]], 1.0)
        free = self.amax[k] * (1.0 - (v / v0) ** 4)
        if not np.isfinite(gap):
            return free
        s_star = self.s0[k] + max(0.0, v * self.T[k] + v * (v - v_lead) / (2 * np.sqrt(self.amax[k] * self.bcomf[k])))
        return free - self.amax[k] * (s_star / max(gap, 0.2)) ** 2

    def _neighbour_state(self, k: int, target: int,
                         occ: dict[int, list[tuple[float, int]]]) -> tuple[int, float, int, float]:
        """Leader and follower of vehicle k if it were on lane `target`: (lead, gap, follower, gap)."""
        s_here = self._mapped_s(k, target)
        front, rear = self.L[k] - self.rear[k], self.rear[k]
        lead, lead_gap, fol, fol_gap = -1, np.inf, -1, np.inf
        for s_other, j in occ.get(target, ()):
            if j == k:
                continue
            if s_other >= s_here:
                g = s_other - self.rear[j] - (s_here + front)
                if g < lead_gap:
                    lead, lead_gap = j, g
            else:
                g = (s_here - rear) - (s_other + self.L[j] - self.rear[j])
                if g < fol_gap:
                    fol, fol_gap = j, g
        return lead, lead_gap, fol, fol_gap

    def _consider_lane_change(self, k: int, seg: Segment, occ: dict[int, list[tuple[float, int]]]) -> bool:
        """Start a mandatory or MOBIL lane change when one is safe; returns whether one started."""
        if seg.kind != "lane" or self.lc[k] or self.lc_hold[k] < 3.0 or self.v[k] < 4.0 or self.L[k] > 8.0:
            return False
        remaining = (seg.stop_s_m if seg.junction >= 0 else seg.length_m) - self.s[k]
        lc_dist = float(np.clip(self.v[k] * self.rng.uniform(3.5, 6.0), 25.0, 60.0))
        exit_rb = self.routes.get(k, -1)
        allowed = self._allowed_lanes(seg, exit_rb) if exit_rb >= 0 else list(self.net.roadblocks[seg.roadblock].lanes)
        mandatory = seg.index not in allowed
        if remaining < lc_dist + (5.0 if mandatory else 30.0):
            return False
        candidates = []
        for side, target in ((1.0, seg.left), (-1.0, seg.right)):
            if target < 0:
                continue
            if mandatory:
                order = self.net.roadblocks[seg.roadblock].lanes
                toward = min(allowed, key=lambda li: abs(order.index(li) - order.index(seg.index)))
                if (order.index(target) - order.index(seg.index)) * (order.index(toward) - order.index(seg.index)) <= 0:
                    continue
            elif target not in allowed:
                continue
            lead, lead_gap, fol, fol_gap = self._neighbour_state(k, target, occ)
            if lead_gap < 2.0 + 0.3 * self.v[k] or fol_gap < 2.0 + (0.6 * self.v[fol] if fol >= 0 else 0.0):
                continue
            fol_new = self._idm(fol, fol_gap, self.v[k]) if fol >= 0 else 0.0
            if fol_new < -B_SAFE_MPS2:
                continue
            if mandatory:
                candidates.append((np.inf, side, target))
                continue
            self_new = self._idm(k, lead_gap, self.v[lead] if lead >= 0 else 0.0)
            self_old = self._idm(k, self.gap[k], self.v[self.lead[k]] if self.lead[k] >= 0 else 0.0)
            fol_old = (self._idm(fol, self.gap[fol], self.v[self.lead[fol]] if self.lead[fol] >= 0 else 0.0)
                       if fol >= 0 else 0.0)
            politeness = 0.25
            gain = self_new - self_old + politeness * (fol_new - fol_old)
            if gain > self.behaviour.lane_change_threshold_mps2:
                candidates.append((gain, side, target))
        if not candidates:
            return False
        _, side, target = max(candidates)
        self.lc[k], self.lc_target[k], self.lc_dist[k], self.lc_prog[k] = True, target, lc_dist, 0.0
        self.lc_width[k] = side * 0.5 * (seg.width_m + self.net.segments[target].width_m)
        return True

    # ----------------------------------------------------------------------------- pedestrians
    def _update_pedestrians(self, time_s: float) -> None:
        net = self.net
        for (cw, end), t in list(self.ped_next.items()):
            if time_s >= t:
                c = net.crosswalks[cw]
                a, b = (c.end_a, c.end_b) if end == 0 else (c.end_b, c.end_a)
                waiting = sum(1 for p in self.peds if p.crosswalk == cw and not p.crossing)
                if waiting < 4:
                    self.peds.append(Pedestrian(self.next_pid, cw, a.copy(), b.copy(),
                                                float(self.rng.uniform(1.1, 1.6)), float(self.rng.uniform(0.5, 0.8)),
                                                float(self.rng.uniform(-1.0, 1.0))))
                    self.next_pid += 1
                self.ped_next[(cw, end)] = t + float(self.rng.exponential(1.0 / self.behaviour.pedestrian_rate_per_s))
        busy = np.zeros(len(net.crosswalks), bool)
        for p in self.peds:
            if not p.crossing:
                c = net.crosswalks[p.crosswalk]
                if c.junction >= 0 and c.junction in self.programs:
                    allowed = self._walk_allowed(c.junction, c.approach, time_s)
                else:
                    allowed = True
                if allowed and not self.crosswalk_unsafe[p.crosswalk]:
                    p.crossing = True
            if p.crossing:
                busy[p.crosswalk] = True
        self.crosswalk_busy = busy

    def _walk_allowed(self, junction: int, approach: int, time_s: float) -> bool:
        """Walk signal: the exclusive pedestrian phase if the program has one, else whenever the
        traffic arriving across this crosswalk has red (turning traffic then yields to walkers)."""
        prog = self.programs[junction]
        interval = prog.interval_at(time_s)
        if prog.walk.any():
            return bool(prog.walk[interval])
        lanes = self.net.roadblocks[approach].lanes
        cols = [k for k, c in enumerate(prog.connectors) if self.net.segments[int(c)].from_lane in lanes]
        return bool(np.all(prog.states[interval, cols] == RED))

    def _move_pedestrians(self) -> None:
        for p in self.peds:
            if p.crossing:
                p.progress += p.speed_mps * DT_S / max(float(np.hypot(*(p.end - p.start))), 1e-6)
        self.peds = [p for p in self.peds if p.progress < 1.0]

    # ----------------------------------------------------------------------------- dynamics
    def _physics(self) -> None:
        idx = np.flatnonzero(self.alive)
        v = self.v[idx]
        lead = self.lead[idx]
        has_lead = lead >= 0
        v_lead = np.where(has_lead, self.v[np.maximum(lead, 0)], 0.0)
        gap = self.gap[idx]
        v0 = np.maximum(self.v0f[idx] * self.seg_speed[self.seg[idx]], 1.0)
        amax, bcomf = self.amax[idx], self.bcomf[idx]
        free = np.maximum(amax * (1.0 - (v / v0) ** 4), -bcomf)
        s_star = self.s0[idx] + np.maximum(0.0, v * self.T[idx] + v * (v - v_lead) / (2 * np.sqrt(amax * bcomf)))
        finite = np.isfinite(gap)
        interaction = np.where(finite, -amax * (s_star / np.maximum(np.where(finite, gap, 1.0), 0.2)) ** 2, 0.0)
        a_cmd = np.minimum(free + interaction, self.a_cap[idx])
        a_cmd = np.clip(a_cmd, -MAX_DECEL_MPS2, amax)
        a_old = self.a[idx]
        jerk = np.where(a_cmd < -3.5, EMERGENCY_JERK_MPS3, JERK_MPS3)
        a = a_old + np.clip(a_cmd - a_old, -jerk * DT_S, jerk * DT_S)
        v_new = np.maximum(v + a * DT_S, 0.0)
        ds = 0.5 * (v + v_new) * DT_S
        # never pass the leader or a stop obstacle
        v_lead_next = np.maximum(v_lead + self.a[np.maximum(lead, 0)] * DT_S, 0.0)
        ds_lead = np.where(has_lead, 0.5 * (v_lead + v_lead_next) * DT_S, 0.0)
        room = np.where(finite, np.maximum(gap + ds_lead - 0.3 * has_lead, 0.0), np.inf)
        clamp = ds > room
        ds = np.where(clamp, room, ds)
        v_new = np.where(clamp, np.maximum(np.minimum(v_new, 2 * ds / DT_S - v), 0.0), v_new)
        self.a[idx] = (v_new - v) / DT_S
        self.v[idx] = v_new
        self.s[idx] += ds
        self.gap[idx] = np.where(finite, gap + ds_lead - ds, np.inf)
        self.lc_hold[idx] += DT_S
        self.stop_time[idx] = np.where(v_new > 0.2, 0.0, self.stop_time[idx])
        # lane-change lateral profile
        lc = idx[self.lc[idx]]
        if lc.size:
            self.lc_prog[lc] += ds[self.lc[idx]]
            u = self.lc_prog[lc] / self.lc_dist[lc]
            shape, dshape = _quintic(u)
            self.d[lc] = self.lc_width[lc] * shape
            self.dd[lc] = self.lc_width[lc] * dshape / self.lc_dist[lc]
            for k in lc[u >= 1.0]:
                self._finish_lane_change(int(k))
        for k in idx[self.s[idx] > self.seg_len[self.seg[idx]]]:
            self._advance_segment(int(k))
        # leave the map once the front bumper reaches the map edge, before the box overhangs it
        seg = self.seg[idx]
        leaving = (self.next_seg[idx] < 0) & self.is_exit_lane[seg] & (
            self.s[idx] + self.L[idx] - self.rear[idx] >= self.seg_len[seg])
        for k in idx[leaving & self.alive[idx]]:
            self._despawn(int(k))

    def _finish_lane_change(self, k: int) -> None:
        target = int(self.lc_target[k])
        self.s[k] = self._mapped_s(k, target)
        self.seg[k] = target
        self.lc[k], self.d[k], self.dd[k], self.lc_hold[k] = False, 0.0, 0.0, 0.0
        exit_rb = self.routes.get(k, -1)
        conn = self._connector_to(target, exit_rb) if exit_rb >= 0 else -1
        self.next_conn[k] = self.next_seg[k] = conn
        # followers of this vehicle must look again at the next decision; keep their gaps as they are

    def _advance_segment(self, k: int) -> None:
        while self.alive[k] and self.s[k] > self.seg_len[self.seg[k]]:
            seg = self.net.segments[self.seg[k]]
            overshoot = self.s[k] - seg.length_m
            if seg.kind == "lane":
                if self.lc[k]:
                    self._finish_lane_change(k)
                    continue
                conn = self.next_conn.get(k, -1)
                if conn < 0:
                    conn = self._fallback_connector(k, seg)
                if conn < 0:
                    self._despawn(k)
                    return
                self.claims.setdefault(conn, set()).add(k)
                self.seg[k], self.s[k], self.next_seg[k] = conn, overshoot, self.net.segments[conn].to_lane
            else:
                for holders in self.claims.values():
                    holders.discard(k)
                self.seg[k], self.s[k] = seg.to_lane, overshoot
                self._enter_lane(k, seg.to_lane)

    def _despawn(self, k: int) -> None:
        self.alive[k] = False
        for holders in self.claims.values():
            holders.discard(k)
        self.stop_arrival.pop(k, None)
        followers = np.flatnonzero(self.alive & (self.lead == k))
        self.lead[followers], self.gap[followers] = -1, np.inf
        if self.ego[k]:
            self.egos_to_spawn += 1

    def _spawn_arrivals(self, time_s: float) -> None:
        rate = DENSITIES[self.density][1]
        for lane in self.entry_lanes:
            if time_s < self.next_spawn[lane]:
                continue
            on_lane = np.flatnonzero(self.alive & (self.seg == lane))
            first_rear = np.min(self.s[on_lane] - self.rear[on_lane]) if on_lane.size else np.inf
            first_v = float(self.v[on_lane[np.argmin(self.s[on_lane])]]) if on_lane.size else np.inf
            v = min(first_v, 0.8 * self.seg_speed[lane])
            if first_rear > 12.0 + v * 1.8 + 6.0:
                ego = self.egos_to_spawn > 0
                self._spawn(lane, 1.0, v, ego)
                self.egos_to_spawn -= int(ego)
                self.next_spawn[lane] = time_s + float(self.rng.exponential(1.0 / rate))
            else:
                self.next_spawn[lane] = time_s + 1.0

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

    def poses(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rear-axle x, y, heading of the vehicles in slots `idx` (local frame).

        Both axles ride on the path (the rear axle at s, the front axle one wheelbase further
        along), as a kinematic bicycle tracking its path does, so long vehicles do not swing their
        body across neighbouring lanes in tight turns.
        """
        seg, s = self.seg[idx], self.s[idx]
        xr, yr = self._centreline(seg, s)
        s_front = s + self.wb[idx]
        nxt = self.next_seg[idx]
        over = (s_front > self.seg_len[seg]) & (nxt >= 0)
        seg_f = np.where(over, nxt, seg)
        s_f = np.where(over, s_front - self.seg_len[seg], s_front)
        xf, yf = self._centreline(seg_f, s_f)
        beyond = np.maximum(s_f - self.seg_len[seg_f], 0.0)  # path ends: extend along its last tangent
        end_h = self._ph[self._pts_start[seg_f] + self._pts_count[seg_f] - 1]
        xf, yf = xf + beyond * np.cos(end_h), yf + beyond * np.sin(end_h)
        h = np.arctan2(yf - yr, xf - xr)
        d, dd = self.d[idx], self.dd[idx]
        return xr - d * np.sin(h), yr + d * np.cos(h), h + np.arctan(dd)

    def _record(self, rec: Recording) -> None:
        idx = np.flatnonzero(self.alive)
        x, y, h = self.poses(idx)
        peds = np.array([[p.pid, *p.pose(), p.size_m] for p in self.peds]).reshape(-1, 6)
        rec.frames.append(Frame(self.vid[idx].copy(), x, y, h, self.v[idx].copy(), self.a[idx].copy(),
                                self.L[idx].copy(), self.W[idx].copy(), self.rear[idx].copy(), self.seg[idx].copy(),
                                self.ego[idx].copy(), peds))
        rec.ego.append({vid: EgoInfo(i.seg, i.lead_vid, i.lead_gap_m, i.obstacle, i.lc_started)
                        for vid, i in self.ego_info.items()})
        for info in self.ego_info.values():
            info.lc_started = False

    def run(self, num_steps: int, record_from: int) -> Recording:
        rec = Recording()
        for step in range(num_steps):
            self.step_index = step
            time_s = step * DT_S
            if step % DECISION_EVERY == 0:
                self.ego_info = {vid: info for vid, info in self.ego_info.items()
                                 if np.any(self.alive & (self.vid == vid))}
                self._spawn_arrivals(time_s)
                self._decide(time_s)
            self._physics()
            self._move_pedestrians()
            if step >= record_from:
                self._record(rec)
        first = record_from * DT_S
        times = first + DT_S * np.arange(num_steps - record_from)
        for j, prog in self.programs.items():
            tau = (times + prog.offset_s) % prog.cycle_s
            rows = np.searchsorted(prog.starts_s, tau, side="right") - 1
            for col, c in enumerate(prog.connectors):
                rec.signal_status[int(c)] = prog.states[rows, col]
        rec.ego_vids = sorted({int(v) for f in rec.frames for v in f.vid[f.is_ego]})
        return rec

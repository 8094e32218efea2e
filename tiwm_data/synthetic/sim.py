"""Traffic simulation of one city at 20 Hz: IDM car following, MOBIL lane changes, junction control,
pedestrians on crosswalks, parked cars."""

from __future__ import annotations

from typing import Final, Literal, TypeAlias, get_args

import numpy as np

from tiwm_data.synthetic.bicycle import advance_heading, rear_axle_motion, tracked_offset_m
from tiwm_data.synthetic.config import BehaviourParams
from tiwm_data.synthetic.following import curve_limit, leader, occupancy, path_ahead
from tiwm_data.synthetic.junctions import JunctionControl
from tiwm_data.synthetic.lane_changes import advance_lateral, consider_lane_change, finish_lane_change
from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.pedestrians import Pedestrians
from tiwm_data.synthetic.recording import OBS_CROSSWALK, OBS_NONE, OBS_VEHICLE, EgoInfo, Frame, Recording
from tiwm_data.synthetic.road_tables import RoadTables
from tiwm_data.synthetic.vehicles import DECISION_EVERY, DT_S, Vehicles, longitudinal_step

#: How much traffic a city has; one is drawn per city.
Density: TypeAlias = Literal["free", "moderate", "dense"]
DENSITY_NAMES: Final[tuple[Density, ...]] = get_args(Density)
DENSITY_PROBABILITIES: Final = (0.25, 0.5, 0.25)
#: Per density: the range of extra spacing between initial vehicles (m) and the arrival rate on
#: each entry lane (1/s).
DENSITIES: Final[dict[Density, tuple[tuple[float, float], float]]] = {
    "free": ((40.0, 100.0), 0.02),
    "moderate": ((20.0, 60.0), 0.04),
    "dense": ((5.0, 25.0), 0.07),
}
#: Vehicle slots allocated up front (the table grows by doubling).
INITIAL_CAPACITY: Final = 256
#: Initial vehicles: the first one on a lane stands this far along it, none within
#: POPULATE_END_MARGIN_M of its stop position, each at a fraction of the speed limit.
FIRST_VEHICLE_S_M: Final = (2.0, 15.0)
POPULATE_END_MARGIN_M: Final = 8.0
INITIAL_SPEED_FRACTION: Final = (0.5, 0.9)
#: Arrivals enter this far along their entry lane, at most at this fraction of its speed limit.
ARRIVAL_S_M: Final = 1.0
ARRIVAL_SPEED_FRACTION: Final = 0.8
#: An arrival waits until the entry lane is free for the longest vehicle, its 1.8 s headway and a
#: margin; it looks again ARRIVAL_RETRY_S later.
LONGEST_VEHICLE_M: Final = 12.0
ARRIVAL_HEADWAY_S: Final = 1.8
ARRIVAL_MARGIN_M: Final = 6.0
ARRIVAL_RETRY_S: Final = 1.0
#: A vehicle that has no connector this close to its stop position takes any its lane allows.
FALLBACK_CONNECTOR_M: Final = 20.0
#: Brake events: only above this speed; they last 2-5 s and brake down to 0-40 % of the speed at
#: their start, at BRAKE_EVENT_DECEL_MPS2.
BRAKE_EVENT_MIN_SPEED_MPS: Final = 3.0
BRAKE_EVENT_DURATION_S: Final = (2.0, 5.0)
BRAKE_EVENT_TARGET_FRACTION: Final = (0.0, 0.4)
BRAKE_EVENT_DECEL_MPS2: Final = 2.5
#: A vehicle considers a lane change every this many decisions (1 s), staggered by slot.
LANE_CHANGE_EVERY: Final = 10


class Simulation:
    """One city's traffic. `run(steps, record_from)` returns a Recording of every step from then on.

    The simulation steps the world and owns the traffic demand (initial vehicles, arrivals at the
    map edge) and the routes. Decisions (leaders, stop obstacles, junction permission, lane
    changes, routes) run at 10 Hz in Python; the longitudinal dynamics and the poses are vectorised
    and run at 20 Hz. All draws come from the one generator the simulation is given, in the order
    of the steps.
    """

    def __init__(self, network: Network, behaviour: BehaviourParams, rng: np.random.Generator,
                 num_egos: int) -> None:
        self.net = network
        self.behaviour = behaviour
        self.rng = rng
        self.num_egos = num_egos
        self.step_index = 0
        # the draws, in this order: density, signal programs, arrival clocks, pedestrian clocks, vehicles
        self.density = DENSITY_NAMES[int(rng.choice(len(DENSITY_NAMES), p=DENSITY_PROBABILITIES))]
        self.junctions = JunctionControl(network, rng)
        self.roads = RoadTables(network)
        self.vehicles = Vehicles(INITIAL_CAPACITY)
        self.entry_lanes = [s.index for s in network.segments if s.kind == "lane" and s.is_entry]
        self.next_spawn = {lane: float(rng.exponential(1.0 / DENSITIES[self.density][1])) for lane in self.entry_lanes}
        self.pedestrians = Pedestrians(network, rng, behaviour.pedestrian_rate_per_s)
        self.ego_info: dict[int, EgoInfo] = {}
        self.egos_to_spawn = 0
        self._populate()

    # ----------------------------------------------------------------------------- demand
    def _spawn(self, seg: int, s: float, v: float, ego: bool) -> int:
        k = self.vehicles.add(self.rng, seg, s, v, ego, self.roads.straight_corridors)
        self._enter_lane(k, seg)
        return k

    def _populate(self) -> None:
        extra = DENSITIES[self.density][0]
        veh = self.vehicles
        lanes = [s for s in self.net.segments if s.kind == "lane"]
        internal = [s.index for s in lanes if not s.is_entry and s.junction >= 0]
        ego_lanes = set(self.rng.choice(internal, size=min(self.num_egos, len(internal)), replace=False).tolist())
        for lane in lanes:
            end = (lane.stop_s_m if lane.junction >= 0 else lane.length_m) - POPULATE_END_MARGIN_M
            s = float(self.rng.uniform(*FIRST_VEHICLE_S_M))
            make_ego = lane.index in ego_lanes
            while s < end:
                v = float(self.rng.uniform(*INITIAL_SPEED_FRACTION) * lane.speed_limit_mps)
                k = self._spawn(lane.index, s, v, make_ego)
                make_ego = False
                s += veh.L[k] + veh.s0[k] + v * veh.T[k] + float(self.rng.uniform(*extra))

    def _spawn_arrivals(self, time_s: float) -> None:
        rate = DENSITIES[self.density][1]
        veh = self.vehicles
        for lane in self.entry_lanes:
            if time_s < self.next_spawn[lane]:
                continue
            on_lane = np.flatnonzero(veh.alive & (veh.seg == lane))
            first_rear = np.min(veh.s[on_lane] - veh.rear[on_lane]) if on_lane.size else np.inf
            first_v = float(veh.v[on_lane[np.argmin(veh.s[on_lane])]]) if on_lane.size else np.inf
            v = min(first_v, ARRIVAL_SPEED_FRACTION * self.roads.seg_speed[lane])
            if first_rear > LONGEST_VEHICLE_M + v * ARRIVAL_HEADWAY_S + ARRIVAL_MARGIN_M:
                ego = self.egos_to_spawn > 0
                self._spawn(lane, ARRIVAL_S_M, v, ego)
                self.egos_to_spawn -= int(ego)
                self.next_spawn[lane] = time_s + float(self.rng.exponential(1.0 / rate))
            else:
                self.next_spawn[lane] = time_s + ARRIVAL_RETRY_S

    def _despawn(self, k: int) -> None:
        veh = self.vehicles
        veh.alive[k] = False
        self.junctions.release(k)
        self.junctions.forget_stop(k)
        followers = np.flatnonzero(veh.alive & (veh.lead == k))
        veh.lead[followers], veh.gap[followers] = -1, np.inf
        if veh.ego[k]:
            self.egos_to_spawn += 1

    # ----------------------------------------------------------------------------- routes
    def _enter_lane(self, k: int, lane_index: int) -> None:
        veh = self.vehicles
        lane = self.net.segments[lane_index]
        veh.stopped_ok[k], veh.stop_time[k], veh.yellow[k] = False, 0.0, -1
        self.junctions.forget_stop(k)
        if lane.junction < 0:
            veh.routes[k], veh.next_conn[k], veh.next_seg[k] = -1, -1, -1
            return
        choices = self.roads.exit_choices(lane, bool(veh.ego[k]), float(veh.L[k]))
        p_turn = self.behaviour.turn_probability
        weights = np.array([{"LEFT": p_turn, "RIGHT": p_turn}.get(t, 1.0 - 2 * p_turn) for _, t in choices])
        exit_rb = choices[int(self.rng.choice(len(choices), p=weights / weights.sum()))][0]
        veh.routes[k] = exit_rb
        veh.next_conn[k] = veh.next_seg[k] = self.roads.connector_to(lane_index, exit_rb)

    def _fallback_connector(self, k: int, seg: Segment) -> int:
        """A vehicle that could not reach its lane takes any movement from the lane it is in."""
        choices = seg.successors
        if not choices:
            return -1
        straight = [c for c in choices if self.net.segments[c].turn_type == "STRAIGHT"]
        conn = (straight or choices)[0]
        veh = self.vehicles
        veh.next_conn[k] = veh.next_seg[k] = conn
        veh.routes[k] = self.net.segments[self.net.segments[conn].to_lane].roadblock
        return conn

    # ----------------------------------------------------------------------------- decisions
    def _decide(self, time_s: float) -> None:
        veh, roads = self.vehicles, self.roads
        occ = occupancy(veh, roads)
        self.junctions.observe(veh, occ)
        unsafe = np.zeros(len(self.net.crosswalks), bool)
        tick = self.step_index // DECISION_EVERY
        for slot in np.flatnonzero(veh.alive):
            k = int(slot)
            seg_i = int(veh.seg[k])
            seg = self.net.segments[seg_i]
            path = path_ahead(veh, roads, k, seg_i, float(veh.s[k]))
            lead, gap = leader(veh, roads, k, path, occ)
            if veh.lc[k]:
                target = int(veh.lc_target[k])
                tpath = path_ahead(veh, roads, k, target, roads.mapped_s(veh, k, target))
                lead2, gap2 = leader(veh, roads, k, tpath, occ)
                if gap2 < gap:
                    lead, gap = lead2, gap2
            obstacle = OBS_VEHICLE if lead >= 0 else OBS_NONE
            front = veh.L[k] - veh.rear[k]
            v = float(veh.v[k])
            # junction entry
            if seg.kind == "lane" and seg.junction >= 0:
                conn = veh.next_conn.get(k, -1)
                dist_to_stop = seg.stop_s_m - (veh.s[k] + front)
                if conn < 0 and dist_to_stop < FALLBACK_CONNECTOR_M:
                    conn = self._fallback_connector(k, seg)
                stop = self.junctions.approach(veh, k, seg, conn, dist_to_stop, v, time_s)
                if stop is not None and stop[0] < gap:
                    lead, gap, obstacle = -1, stop[0], stop[1]
            # crosswalks on the path
            crosswalk_gap = self.pedestrians.stop_gap(path, front, veh.rear[k], v, veh.s0[k], gap, unsafe)
            if crosswalk_gap is not None:
                lead, gap, obstacle = -1, crosswalk_gap, OBS_CROSSWALK
            veh.lead[k], veh.gap[k], veh.obstacle[k] = lead, gap, obstacle
            veh.a_cap[k] = curve_limit(veh, roads, k, path, v)
            # brake events: sudden hesitation of background vehicles on lanes
            may_brake = (not veh.ego[k] and seg.kind == "lane" and v > BRAKE_EVENT_MIN_SPEED_MPS
                         and veh.brake_until[k] < time_s)
            # the draw happens only for a vehicle that may brake: the generator's order depends on it
            if may_brake and self.rng.random() < self.behaviour.brake_event_rate_per_s * DT_S * DECISION_EVERY:
                veh.brake_until[k] = time_s + float(self.rng.uniform(*BRAKE_EVENT_DURATION_S))
                veh.brake_target[k] = float(self.rng.uniform(*BRAKE_EVENT_TARGET_FRACTION)) * v
            if veh.brake_until[k] >= time_s:
                veh.a_cap[k] = min(veh.a_cap[k], -BRAKE_EVENT_DECEL_MPS2 if v > veh.brake_target[k] else 0.0)
            started = (k + tick) % LANE_CHANGE_EVERY == 0 and consider_lane_change(
                veh, roads, self.rng, self.behaviour.lane_change_threshold_mps2, k, seg, occ)
            if veh.ego[k]:
                self.ego_info[int(veh.vid[k])] = EgoInfo(seg_i, int(veh.vid[lead]) if lead >= 0 else -1,
                                                         float(gap), int(obstacle), started)
        self.pedestrians.update(time_s, unsafe, self.junctions)

    # ----------------------------------------------------------------------------- dynamics
    def _physics(self) -> None:
        veh, roads = self.vehicles, self.roads
        idx, ds = longitudinal_step(veh, roads.seg_speed)
        advance_lateral(veh, roads, idx, ds)
        for k in idx[veh.s[idx] > roads.seg_len[veh.seg[idx]]]:
            self._advance_segment(int(k))
        # leave the map once the front bumper reaches the map edge, before the box overhangs it
        seg = veh.seg[idx]
        leaving = (veh.next_seg[idx] < 0) & roads.is_exit_lane[seg] & (
            veh.s[idx] + veh.L[idx] - veh.rear[idx] >= roads.seg_len[seg])
        for k in idx[leaving & veh.alive[idx]]:
            self._despawn(int(k))
        self._move_bodies()

    def _move_bodies(self) -> None:
        """Every live body follows its tracked point as a kinematic bicycle (`bicycle`); a body placed for
        the first time is aligned with its path."""
        veh = self.vehicles
        idx = np.flatnonzero(veh.alive)
        px, py, tangent = self.roads.tracked_points(veh, idx)
        c = tracked_offset_m(veh.wb[idx])
        placed = ~np.isnan(veh.h[idx])
        dx, dy = np.where(placed, px - veh.px[idx], 0.0), np.where(placed, py - veh.py[idx], 0.0)
        h = advance_heading(np.where(placed, veh.h[idx], tangent), dx, dy, c)
        veh.vr[idx], veh.yaw[idx] = rear_axle_motion(h, tangent, veh.v[idx], c)
        veh.h[idx], veh.px[idx], veh.py[idx] = h, px, py

    def _advance_segment(self, k: int) -> None:
        veh, roads = self.vehicles, self.roads
        while veh.alive[k] and veh.s[k] > roads.seg_len[veh.seg[k]]:
            seg = self.net.segments[veh.seg[k]]
            overshoot = veh.s[k] - seg.length_m
            if seg.kind == "lane":
                if veh.lc[k]:
                    finish_lane_change(veh, roads, k)
                    continue
                conn = veh.next_conn.get(k, -1)
                if conn < 0:
                    conn = self._fallback_connector(k, seg)
                if conn < 0:
                    self._despawn(k)
                    return
                self.junctions.claim(conn, k)
                veh.seg[k], veh.s[k], veh.next_seg[k] = conn, overshoot, self.net.segments[conn].to_lane
            else:
                self.junctions.release(k)
                veh.seg[k], veh.s[k] = seg.to_lane, overshoot
                self._enter_lane(k, seg.to_lane)

    # ----------------------------------------------------------------------------- recording
    def poses(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rear-axle x, y, heading of the vehicles in slots `idx` (local frame)."""
        veh = self.vehicles
        c, h = tracked_offset_m(veh.wb[idx]), veh.h[idx]
        return veh.px[idx] - c * np.cos(h), veh.py[idx] - c * np.sin(h), h.copy()

    def _record(self, rec: Recording) -> None:
        veh = self.vehicles
        idx = np.flatnonzero(veh.alive)
        x, y, h = self.poses(idx)
        peds = self.pedestrians.table()
        rec.frames.append(Frame(veh.vid[idx].copy(), x, y, h, veh.vr[idx].copy(), veh.yaw[idx].copy(),
                                veh.a[idx].copy(),
                                veh.L[idx].copy(), veh.W[idx].copy(), veh.rear[idx].copy(), veh.seg[idx].copy(),
                                veh.ego[idx].copy(), peds))
        rec.ego.append({vid: EgoInfo(i.seg, i.lead_vid, i.lead_gap_m, i.obstacle, i.lc_started)
                        for vid, i in self.ego_info.items()})
        for info in self.ego_info.values():
            info.lc_started = False

    def run(self, num_steps: int, record_from: int) -> Recording:
        rec = Recording()
        veh = self.vehicles
        for step in range(num_steps):
            self.step_index = step
            time_s = step * DT_S
            if step % DECISION_EVERY == 0:
                self.ego_info = {vid: info for vid, info in self.ego_info.items()
                                 if np.any(veh.alive & (veh.vid == vid))}
                self._spawn_arrivals(time_s)
                self._decide(time_s)
            self._physics()
            self.pedestrians.move()
            if step >= record_from:
                self._record(rec)
        first = record_from * DT_S
        times = first + DT_S * np.arange(num_steps - record_from)
        rec.signal_status.update(self.junctions.signal_states(times))
        rec.ego_vids = sorted({int(v) for f in rec.frames for v in f.vid[f.is_ego]})
        return rec

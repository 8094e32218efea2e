"""Right of way at the junctions: signal states, connector claims, stop signs and yielding."""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np

from tiwm_data.synthetic.following import Occupancy
from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.recording import OBS_NONE, OBS_SIGNAL, OBS_STOP_SIGN, OBS_YIELD
from tiwm_data.synthetic.signals import GREEN, RED, YELLOW, SignalProgram, build_program
from tiwm_data.synthetic.vehicles import DECISION_EVERY, DT_S, Vehicles

#: whether a vehicle on a lane (its segment) heading for a connector has the right of way over us
HasPriority = Callable[[Segment, int], bool]

#: A vehicle asks to enter once it is closer to its stop position than its braking distance at
#: COMMIT_DECEL_MPS2 plus COMMIT_MARGIN_M.
COMMIT_DECEL_MPS2: Final = 2.0
COMMIT_MARGIN_M: Final = 6.0
#: A vehicle counts as standing at its stop sign within this distance of the line, below this speed.
STOP_SIGN_REACH_M: Final = 3.0
STOP_SIGN_STILL_MPS: Final = 0.2
#: A full stop lasts STOP_SIGN_WAIT_S plus 0-6 steps of STOP_SIGN_WAIT_STEP_S, by vehicle id, so
#: drivers do not all pull away at once.
STOP_SIGN_WAIT_S: Final = 1.0
STOP_SIGN_WAIT_STEP_S: Final = 0.25
STOP_SIGN_WAIT_STEPS: Final = 7
#: A claim binds once the vehicle's braking distance at this deceleration exceeds its distance to the line.
CLAIM_BINDING_DECEL_MPS2: Final = 3.0
#: IDM keeps its standstill gap s0 to an obstacle: the stop obstacle sits this much less than s0
#: past the stop position, so the bumper stops just before the line.
STOP_OBSTACLE_SHIFT_M: Final = 0.5
#: A vehicle enters only when its exit lane has room for its length plus this (plus the other,
#: smaller margin where no other vehicle is queued for the same connector).
EXIT_ROOM_MARGIN_M: Final = 2.0
EXIT_ROOM_MARGIN_ALONE_M: Final = 1.0
#: Gap in the traffic with priority that a yielding vehicle needs.
YIELD_GAP_S: Final = 5.0
#: An approaching vehicle slower than this, with no claim, is waiting: it is not coming.
WAITING_MPS: Final = 0.5
#: Floor of the speed used to time an approaching vehicle's arrival.
MIN_ARRIVAL_SPEED_MPS: Final = 1.0


class JunctionControl:
    """The signal programs of one city and the state of its junctions (claims, stop-sign queue).

    A vehicle may enter a connector only after claiming it; a claim is refused while any other
    vehicle holds a claim on a connector that crosses or merges with it, or while the exit lane has
    no room. Signals (signals.py) never give conflicting movements green together, so claims only
    matter for stop-controlled junctions and for vehicles still clearing the box.
    """

    def __init__(self, network: Network, rng: np.random.Generator) -> None:
        self.net = network
        self.programs: dict[int, SignalProgram] = {
            j.index: build_program(j, network, rng) for j in network.junctions if j.control == "signal"
        }
        self._connector_program = {int(c): (j, k) for j, p in self.programs.items() for k, c in enumerate(p.connectors)}
        self._permissive: frozenset[int] = frozenset().union(*(p.permissive for p in self.programs.values()))
        self.claims: dict[int, set[int]] = {}  # connector -> slots holding a claim
        self.stop_arrival: dict[int, float] = {}  # slot -> time it completed its stop
        self._rear_min: dict[int, float] = {}  # segment -> rear-most rear bumper on it (this decision)
        self._approaching: dict[int, list[int]] = {}  # connector -> slots on lanes heading for it

    # ----------------------------------------------------------------------------- bookkeeping
    def observe(self, vehicles: Vehicles, occ: Occupancy) -> None:
        """Take in where the vehicles are at the start of a decision."""
        veh = vehicles
        self._rear_min = {seg: min(s - veh.rear[j] for s, j in lst) for seg, lst in occ.items()}
        self._approaching = {}
        for k in np.flatnonzero(veh.alive):
            if self.net.segments[veh.seg[k]].kind == "lane":
                c = veh.next_conn.get(int(k), -1)
                if c >= 0:
                    self._approaching.setdefault(c, []).append(int(k))

    def claim(self, conn: int, k: int) -> None:
        self.claims.setdefault(conn, set()).add(k)

    def release(self, k: int) -> None:
        """Vehicle k holds no claim any more (it left its connector or the map)."""
        for holders in self.claims.values():
            holders.discard(k)

    def forget_stop(self, k: int) -> None:
        """Forget vehicle k's stop at a stop sign (it entered a new lane or left the map)."""
        self.stop_arrival.pop(k, None)

    # ----------------------------------------------------------------------------- signals
    def signal_status(self, connector: int, time_s: float) -> int:
        entry = self._connector_program.get(connector)
        if entry is None:
            return GREEN
        j, col = entry
        prog = self.programs[j]
        return int(prog.states[prog.interval_at(time_s), col])

    def signal_states(self, times_s: np.ndarray) -> dict[int, np.ndarray]:
        """Status of every signalised connector at each of `times_s`, connector -> (T,)."""
        out: dict[int, np.ndarray] = {}
        for _j, prog in self.programs.items():
            tau = (times_s + prog.offset_s) % prog.cycle_s
            rows = np.searchsorted(prog.starts_s, tau, side="right") - 1
            for col, c in enumerate(prog.connectors):
                out[int(c)] = prog.states[rows, col]
        return out

    def walk_allowed(self, junction: int, approach: int, time_s: float) -> bool:
        """Walk signal: the exclusive pedestrian phase if the program has one, else whenever the
        traffic arriving across this crosswalk has red (turning traffic then yields to walkers)."""
        prog = self.programs[junction]
        interval = prog.interval_at(time_s)
        if prog.walk.any():
            return bool(prog.walk[interval])
        lanes = self.net.roadblocks[approach].lanes
        cols = [k for k, c in enumerate(prog.connectors) if self.net.segments[int(c)].from_lane in lanes]
        return bool(np.all(prog.states[interval, cols] == RED))

    # ----------------------------------------------------------------------------- entering
    def approach(self, vehicles: Vehicles, k: int, lane: Segment, conn: int, dist_to_stop: float, v: float,
                 time_s: float) -> tuple[float, int] | None:
        """Vehicle k on `lane`, its front bumper `dist_to_stop` before the stop position, heading for
        connector `conn` (-1: none): counts its stop at a stop sign, and claims the connector once it
        is close and may enter. Where it may not: the gap IDM should stop in and the obstacle kind."""
        veh = vehicles
        commit = v * v / (2 * COMMIT_DECEL_MPS2) + COMMIT_MARGIN_M
        stopped_at_sign = lane.control in ("all_way_stop", "stop") and not veh.stopped_ok[k] \
            and dist_to_stop < STOP_SIGN_REACH_M and v < STOP_SIGN_STILL_MPS
        if stopped_at_sign:
            veh.stop_time[k] += DT_S * DECISION_EVERY
            if veh.stop_time[k] >= STOP_SIGN_WAIT_S + (veh.vid[k] % STOP_SIGN_WAIT_STEPS) * STOP_SIGN_WAIT_STEP_S:
                veh.stopped_ok[k] = True
                self.stop_arrival[k] = time_s
        if conn >= 0 and dist_to_stop < commit:
            ok, kind = self._may_enter(veh, k, lane, conn, dist_to_stop, time_s)
            if ok:
                self.claim(conn, k)
            else:
                # IDM stands still s0 behind an obstacle: shift it so the bumper stops at the line
                return max(dist_to_stop + veh.s0[k] - STOP_OBSTACLE_SHIFT_M, 0.0), kind
        return None

    def _box_clear(self, vehicles: Vehicles, k: int, conn: int) -> bool:
        seg = self.net.segments[conn]
        for other in seg.conflicts:
            if any(j != k for j in self.claims.get(other, ())):
                return False
        # do not enter unless the exit lane has room for the whole vehicle
        rear_most = self._rear_min.get(seg.to_lane)
        if rear_most is not None and rear_most < vehicles.L[k] + EXIT_ROOM_MARGIN_M:
            queued = sum(1 for j in self.claims.get(conn, ()) if j != k)
            if queued or rear_most < vehicles.L[k] + EXIT_ROOM_MARGIN_ALONE_M:
                return False
        return True

    def _may_enter(self, vehicles: Vehicles, k: int, lane: Segment, conn: int, dist_to_stop: float,
                   time_s: float) -> tuple[bool, int]:
        """Whether vehicle k may enter connector `conn`, and the obstacle kind when it may not."""
        veh = vehicles
        v = veh.v[k]
        if k in self.claims.get(conn, ()):
            # a claim made on approach binds only once the vehicle cannot stop comfortably
            if v * v / (2 * CLAIM_BINDING_DECEL_MPS2) > dist_to_stop or dist_to_stop <= 0.0:
                return True, OBS_NONE
            self.claims[conn].discard(k)
        control = lane.control
        if control == "signal":
            obstacle = self._signal_obstacle(veh, k, conn, dist_to_stop, time_s)
        elif control in ("all_way_stop", "stop"):
            obstacle = self._stop_sign_obstacle(veh, k, lane, conn, time_s)
        else:
            obstacle = OBS_NONE
        if obstacle != OBS_NONE:
            return False, obstacle
        if not self._box_clear(veh, k, conn):
            return False, OBS_YIELD
        return True, OBS_NONE

    def _signal_obstacle(self, vehicles: Vehicles, k: int, conn: int, dist_to_stop: float, time_s: float) -> int:
        """What stops vehicle k at the signal of `conn`: the signal, a gap it must yield for, or
        nothing (OBS_NONE). At yellow it decides once whether it can still stop comfortably."""
        veh = vehicles
        v = veh.v[k]
        status = self.signal_status(conn, time_s)
        if status == YELLOW:
            if veh.yellow[k] < 0:
                veh.yellow[k] = 1 if v * v / (2 * veh.bcomf[k]) > dist_to_stop else 0
            if veh.yellow[k] == 0:
                return OBS_SIGNAL
        elif status == RED:
            return OBS_SIGNAL
        else:
            veh.yellow[k] = -1
        if conn in self._permissive and not self._gap_ok(veh, k, conn, lambda lane, c: c not in self._permissive):
            return OBS_YIELD
        return OBS_NONE

    def _stop_sign_obstacle(self, vehicles: Vehicles, k: int, lane: Segment, conn: int, time_s: float) -> int:
        """What stops vehicle k at the stop sign of `lane`: its own stop still to make, a vehicle
        that stopped first (all-way) or a gap in the major road (two-way), or nothing (OBS_NONE)."""
        veh = vehicles
        if not veh.stopped_ok[k]:
            return OBS_STOP_SIGN
        if lane.control == "all_way_stop":
            mine = self.stop_arrival.get(k, time_s)
            for j, t in self.stop_arrival.items():
                if j != k and t < mine and veh.alive[j]:
                    cj = veh.next_conn.get(j, -1)
                    if cj >= 0 and (cj in self.net.segments[conn].conflicts):
                        return OBS_YIELD
        elif not self._gap_ok(veh, k, conn, lambda lane, c: lane.control == "priority"):
            return OBS_YIELD
        return OBS_NONE

    def _gap_ok(self, vehicles: Vehicles, k: int, conn: int, has_priority: HasPriority,
                gap_s: float = YIELD_GAP_S) -> bool:
        """No approaching vehicle with priority over `conn` reaches a conflicting connector within gap_s.

        `has_priority(lane, connector)` tells whether a vehicle on `lane` heading for `connector`
        has the right of way over us. Stopped vehicles without a claim are not coming.
        """
        veh = vehicles
        for cj in self.net.segments[conn].conflicts:
            for j in self._approaching.get(cj, ()):
                if j == k or not veh.alive[j]:
                    continue
                lane = self.net.segments[veh.seg[j]]
                if lane.kind != "lane" or not has_priority(lane, cj):
                    continue
                if veh.v[j] < WAITING_MPS and j not in self.claims.get(cj, ()):
                    continue
                if (lane.length_m - veh.s[j]) / max(veh.v[j], MIN_ARRIVAL_SPEED_MPS) < gap_s:
                    return False
        return True

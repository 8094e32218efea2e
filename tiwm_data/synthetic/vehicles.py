"""The simulated vehicles: one slot per vehicle in struct-of-arrays state, their drawn parameters,
and the longitudinal model (IDM with a jerk limit) that moves them at 20 Hz."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from tiwm_data.core.constants import PACIFICA
from tiwm_data.synthetic.recording import OBS_NONE

#: The simulation step (20 Hz, nuPlan's frame rate); decisions run every DECISION_EVERY steps (10 Hz).
DT_S: Final = 0.05
DECISION_EVERY: Final = 2
#: Jerk limits: comfortable, and when the commanded deceleration exceeds EMERGENCY_DECEL_MPS2.
JERK_MPS3: Final = 4.0
EMERGENCY_JERK_MPS3: Final = 20.0
EMERGENCY_DECEL_MPS2: Final = 3.5
#: Hardest braking of any vehicle.
MAX_DECEL_MPS2: Final = 8.0
#: IDM's desired speed never falls below this (a stopped queue must be able to start).
MIN_DESIRED_SPEED_MPS: Final = 1.0
#: IDM's gap is floored here, so its interaction term stays finite at contact.
MIN_IDM_GAP_M: Final = 0.2
#: The step never brings a bumper closer than this to its leader's.
MIN_BUMPER_GAP_M: Final = 0.3
#: Below this speed a vehicle stands still (its stop-sign stop time runs).
STILL_MPS: Final = 0.2

#: Background vehicle kinds: sedans, SUVs / vans, buses / trucks; their shares and the uniform
#: ranges of their length and width.
KIND_PROBABILITIES: Final = (0.55, 0.37, 0.08)
KIND_SIZES_M: Final = (((4.4, 4.9), (1.75, 1.9)), ((4.9, 5.6), (1.9, 2.1)), ((8.5, 12.0), (2.5, 2.6)))
LONG_KIND: Final = 2
#: Vehicles longer than this (buses, trucks) live only on straight corridors: they never turn or
#: change lanes, so their long bodies never sweep over a neighbour.
LONG_VEHICLE_M: Final = 8.0
#: Rear bumper to rear axle, and wheelbase, of a background vehicle, as fractions of its length.
REAR_OVERHANG_FRACTION: Final = 0.22
WHEELBASE_FRACTION: Final = 0.6


@dataclass(frozen=True)
class DriverRanges:
    """Uniform ranges (low, high) of a driver's IDM parameters and curve comfort (nuPlan / Treiber).

    Attributes:
        desired_speed_fraction: IDM v0 as a fraction of the speed limit.
        headway_s: IDM time headway T.
        standstill_gap_m: IDM s0.
        max_accel_mps2: IDM a.
        comfort_decel_mps2: IDM b.
        lateral_accel_mps2: lateral acceleration accepted in curves.
    """

    desired_speed_fraction: tuple[float, float]
    headway_s: tuple[float, float]
    standstill_gap_m: tuple[float, float]
    max_accel_mps2: tuple[float, float]
    comfort_decel_mps2: tuple[float, float]
    lateral_accel_mps2: tuple[float, float]


#: Ego drivers keep to a calmer range than the background traffic.
EGO_DRIVER: Final = DriverRanges((0.85, 1.1), (1.2, 1.8), (1.5, 2.5), (1.2, 1.8), (1.5, 2.2), (1.8, 2.6))
BACKGROUND_DRIVER: Final = DriverRanges((0.8, 1.15), (1.0, 2.0), (1.5, 3.0), (1.2, 2.2), (1.5, 3.0), (2.0, 3.0))

_FLOAT_COLUMNS = ("s", "v", "a", "L", "W", "rear", "wb", "v0f", "T", "s0", "amax", "bcomf", "alat", "gap",
                  "a_cap", "lc_dist", "lc_prog", "lc_width", "lc_hold", "brake_until", "brake_target",
                  "stop_time", "d", "dd", "h", "px", "py", "vr", "yaw")
_INT_COLUMNS = ("seg", "next_seg", "lead", "lc_target", "vid", "obstacle", "yellow")
_BOOL_COLUMNS = ("alive", "ego", "lc", "stopped_ok")


class Vehicles:
    """Every vehicle's state, one slot per vehicle (a free slot has `alive` False); grows by doubling.

    Lengths in m, speeds in m/s, accelerations in m/s², times in s (simulation time). Each vehicle
    progresses along a path of segments (lanes and lane connectors) at arc length `s` (its rear axle's,
    where the longitudinal model counts gaps), and its body follows as a kinematic bicycle (`bicycle`,
    `Simulation._move_bodies`). Between decisions the bumper gap to the leader is integrated exactly from
    both vehicles' progress, since they move along the same path; a vehicle never passes its leader or a
    stop obstacle (a hard clamp on the step), so no two boxes on one path overlap.
    """

    # float columns
    s: np.ndarray  # rear-axle arc length along the current segment
    v: np.ndarray  # speed
    a: np.ndarray  # acceleration
    L: np.ndarray  # length
    W: np.ndarray  # width
    rear: np.ndarray  # rear bumper to rear axle
    wb: np.ndarray  # wheelbase
    v0f: np.ndarray  # desired speed as a fraction of the speed limit
    T: np.ndarray  # IDM time headway
    s0: np.ndarray  # IDM standstill gap
    amax: np.ndarray  # IDM maximum acceleration
    bcomf: np.ndarray  # IDM comfortable deceleration
    alat: np.ndarray  # lateral acceleration accepted in curves
    gap: np.ndarray  # bumper gap to the leader or stop obstacle (inf: none)
    a_cap: np.ndarray  # acceleration cap from curves and brake events (inf: none)
    lc_dist: np.ndarray  # lane change: its length along the path
    lc_prog: np.ndarray  # lane change: distance done
    lc_width: np.ndarray  # lane change: signed lateral offset at its end (left positive)
    lc_hold: np.ndarray  # time since the last lane change ended (or since spawning)
    brake_until: np.ndarray  # brake event: its end time (-1: none)
    brake_target: np.ndarray  # brake event: the speed to brake down to
    stop_time: np.ndarray  # time stood still, counted at a stop sign
    d: np.ndarray  # lateral offset from the path (left positive)
    dd: np.ndarray  # its derivative in arc length
    h: np.ndarray  # body heading (NaN until the first step places the body)
    px: np.ndarray  # x of the point that follows the path (bicycle.tracked_offset_m ahead of the rear axle)
    py: np.ndarray  # its y
    vr: np.ndarray  # rear-axle speed
    yaw: np.ndarray  # yaw rate (rad/s)
    # int columns (-1: none)
    seg: np.ndarray  # segment the rear axle is on
    next_seg: np.ndarray  # the segment after it
    lead: np.ndarray  # slot of the leader
    lc_target: np.ndarray  # lane change: target lane
    vid: np.ndarray  # instance id (never reused)
    obstacle: np.ndarray  # what the vehicle stops for (recording.OBS_*)
    yellow: np.ndarray  # at a yellow: 1 go on, 0 stop, -1 not decided
    # bool columns
    alive: np.ndarray
    ego: np.ndarray
    lc: np.ndarray  # changing lanes
    stopped_ok: np.ndarray  # has completed its stop at a stop sign

    def __init__(self, capacity: int) -> None:
        self.capacity = 0
        self._grow(capacity)
        self.next_vid = 1
        self.routes: dict[int, int] = {}  # slot -> desired exit roadblock at the current lane's junction
        self.next_conn: dict[int, int] = {}  # slot -> connector chosen from the current lane

    def _grow(self, capacity: int) -> None:
        old = self.capacity
        for n in _FLOAT_COLUMNS:
            arr = np.zeros(capacity)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        for n in _INT_COLUMNS:
            arr = np.full(capacity, -1, np.int64)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        for n in _BOOL_COLUMNS:
            arr = np.zeros(capacity, bool)
            if old:
                arr[:old] = getattr(self, n)
            setattr(self, n, arr)
        self.capacity = capacity

    def _free_slot(self) -> int:
        free = np.flatnonzero(~self.alive)
        if free.size == 0:
            self._grow(self.capacity * 2)
            free = np.flatnonzero(~self.alive)
        return int(free[0])

    def add(self, rng: np.random.Generator, seg: int, s: float, v: float, ego: bool,
            straight_corridors: frozenset[int]) -> int:
        """A new vehicle at arc length `s` on segment `seg` with drawn size and driver; its slot.

        The caller chooses its route. Buses and trucks are drawn only on `straight_corridors`.
        """
        k = self._free_slot()
        self.alive[k], self.ego[k], self.seg[k], self.s[k], self.v[k], self.a[k] = True, ego, seg, s, v, 0.0
        if ego:
            self.L[k], self.W[k], self.rear[k] = PACIFICA.length_m, PACIFICA.width_m, PACIFICA.rear_axle_to_rear_m
            self.wb[k] = PACIFICA.wheelbase_m
            self._draw_driver(rng, k, EGO_DRIVER)
        else:
            kind = rng.choice(len(KIND_PROBABILITIES), p=KIND_PROBABILITIES)
            if kind == LONG_KIND and seg not in straight_corridors:
                kind = 1  # a long vehicle's body would sweep over its neighbours in a tight turn
            # every kind's size is drawn, whichever kind it is: the generator's order depends on it
            sizes = [(rng.uniform(*length_m), rng.uniform(*width_m)) for length_m, width_m in KIND_SIZES_M]
            length, width = sizes[kind]
            self.L[k], self.W[k] = length, width
            self.rear[k], self.wb[k] = REAR_OVERHANG_FRACTION * length, WHEELBASE_FRACTION * length
            self._draw_driver(rng, k, BACKGROUND_DRIVER)
        self.gap[k], self.lead[k], self.a_cap[k] = np.inf, -1, np.inf
        self.lc[k], self.lc_hold[k], self.d[k], self.dd[k] = False, 0.0, 0.0, 0.0
        self.h[k], self.vr[k], self.yaw[k] = np.nan, v, 0.0
        self.brake_until[k], self.stop_time[k], self.stopped_ok[k], self.yellow[k] = -1.0, 0.0, False, -1
        self.obstacle[k] = OBS_NONE
        self.vid[k] = self.next_vid
        self.next_vid += 1
        return k

    def _draw_driver(self, rng: np.random.Generator, k: int, ranges: DriverRanges) -> None:
        """Draw slot k's driver parameters, in field order."""
        self.v0f[k], self.T[k], self.s0[k] = (rng.uniform(*ranges.desired_speed_fraction),
                                              rng.uniform(*ranges.headway_s), rng.uniform(*ranges.standstill_gap_m))
        self.amax[k], self.bcomf[k], self.alat[k] = (rng.uniform(*ranges.max_accel_mps2),
                                                     rng.uniform(*ranges.comfort_decel_mps2),
                                                     rng.uniform(*ranges.lateral_accel_mps2))


def idm_accel_mps2(vehicles: Vehicles, k: int, gap: float, v_lead: float, speed_limit_mps: np.ndarray) -> float:
    """IDM acceleration of vehicle k behind a leader at bumper gap `gap` (inf: free road) moving at
    `v_lead`; `speed_limit_mps` per segment. The per-vehicle form of `longitudinal_step`'s model."""
    v = vehicles.v[k]
    v0 = max(vehicles.v0f[k] * speed_limit_mps[vehicles.seg[k]], MIN_DESIRED_SPEED_MPS)
    free: float = vehicles.amax[k] * (1.0 - (v / v0) ** 4)
    if not np.isfinite(gap):
        return free
    s_star = vehicles.s0[k] + max(0.0, v * vehicles.T[k] + v * (v - v_lead) / (
        2 * np.sqrt(vehicles.amax[k] * vehicles.bcomf[k])))
    accel: float = free - vehicles.amax[k] * (s_star / max(gap, MIN_IDM_GAP_M)) ** 2
    return accel


def longitudinal_step(vehicles: Vehicles, speed_limit_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Advance every live vehicle's speed and arc length by DT_S; (slots, distance moved)."""
    veh = vehicles
    idx = np.flatnonzero(veh.alive)
    v = veh.v[idx]
    lead = veh.lead[idx]
    has_lead = lead >= 0
    v_lead = np.where(has_lead, veh.v[np.maximum(lead, 0)], 0.0)
    gap = veh.gap[idx]
    v0 = np.maximum(veh.v0f[idx] * speed_limit_mps[veh.seg[idx]], MIN_DESIRED_SPEED_MPS)
    amax, bcomf = veh.amax[idx], veh.bcomf[idx]
    free = np.maximum(amax * (1.0 - (v / v0) ** 4), -bcomf)
    s_star = veh.s0[idx] + np.maximum(0.0, v * veh.T[idx] + v * (v - v_lead) / (2 * np.sqrt(amax * bcomf)))
    finite = np.isfinite(gap)
    interaction = np.where(finite, -amax * (s_star / np.maximum(np.where(finite, gap, 1.0), MIN_IDM_GAP_M)) ** 2, 0.0)
    a_cmd = np.minimum(free + interaction, veh.a_cap[idx])
    a_cmd = np.clip(a_cmd, -MAX_DECEL_MPS2, amax)
    a_old = veh.a[idx]
    jerk = np.where(a_cmd < -EMERGENCY_DECEL_MPS2, EMERGENCY_JERK_MPS3, JERK_MPS3)
    a = a_old + np.clip(a_cmd - a_old, -jerk * DT_S, jerk * DT_S)
    v_new = np.maximum(v + a * DT_S, 0.0)
    ds = 0.5 * (v + v_new) * DT_S
    # never pass the leader or a stop obstacle
    v_lead_next = np.maximum(v_lead + veh.a[np.maximum(lead, 0)] * DT_S, 0.0)
    ds_lead = np.where(has_lead, 0.5 * (v_lead + v_lead_next) * DT_S, 0.0)
    room = np.where(finite, np.maximum(gap + ds_lead - MIN_BUMPER_GAP_M * has_lead, 0.0), np.inf)
    clamp = ds > room
    ds = np.where(clamp, room, ds)
    v_new = np.where(clamp, np.maximum(np.minimum(v_new, 2 * ds / DT_S - v), 0.0), v_new)
    veh.a[idx] = (v_new - v) / DT_S
    veh.v[idx] = v_new
    veh.s[idx] += ds
    veh.gap[idx] = np.where(finite, gap + ds_lead - ds, np.inf)
    veh.lc_hold[idx] += DT_S
    veh.stop_time[idx] = np.where(v_new > STILL_MPS, 0.0, veh.stop_time[idx])
    return idx, ds

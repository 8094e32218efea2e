"""Pedestrians on the crosswalks: arrivals at both curb ends, the walk signal, crossing, and the
vehicles that yield to them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from tiwm_data.synthetic.following import LOOKAHEAD_M
from tiwm_data.synthetic.junctions import JunctionControl
from tiwm_data.synthetic.network import Network
from tiwm_data.synthetic.vehicles import DT_S

#: A pedestrian's walking speed, body size and offset from the crosswalk's axis (left positive).
WALK_SPEED_MPS: Final = (1.1, 1.6)
PEDESTRIAN_SIZE_M: Final = (0.5, 0.8)
CROSSWALK_OFFSET_M: Final = (-1.0, 1.0)
#: At most this many pedestrians wait at one crosswalk end; an arrival beyond them does not appear.
MAX_WAITING: Final = 4
#: Nobody starts crossing while a vehicle is closer than its braking distance at this deceleration
#: plus UNSAFE_MARGIN_M.
UNSAFE_DECEL_MPS2: Final = 3.0
UNSAFE_MARGIN_M: Final = 4.0
#: A vehicle stops for a busy crosswalk unless braking at this deceleration would end past it
#: (less a small allowance); it then keeps going rather than stopping on it.
CROSSWALK_STOP_DECEL_MPS2: Final = 4.5
CROSSWALK_STOP_ALLOWANCE_M: Final = 0.5
#: The stop obstacle sits this much less than IDM's standstill gap past the crosswalk's near edge,
#: so the bumper stops about 1.5 m before it.
CROSSWALK_STOP_SHIFT_M: Final = 1.5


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


class Pedestrians:
    """The pedestrians of one city; `rate_per_s` is the arrival rate at each crosswalk end.

    `busy[c]`: someone is on crosswalk c (vehicles stop before it); `unsafe[c]`: a vehicle is too
    close to stop before crosswalk c (nobody starts crossing it). Both are updated per decision.
    """

    def __init__(self, network: Network, rng: np.random.Generator, rate_per_s: float) -> None:
        self.net = network
        self.rng = rng
        self.rate_per_s = rate_per_s
        self.peds: list[Pedestrian] = []
        self.next_pid = 1
        self.busy = np.zeros(len(network.crosswalks), bool)
        self.unsafe = np.zeros(len(network.crosswalks), bool)
        self.next_arrival_s = {(c.index, end): float(rng.exponential(1.0 / rate_per_s))
                               for c in network.crosswalks for end in (0, 1)}

    def stop_gap(self, path: list[tuple[int, float]], front_m: float, rear_m: float, v: float, s0_m: float,
                 gap: float, unsafe: np.ndarray) -> float | None:
        """For a vehicle on `path` (segments ahead, each with the distance from the rear axle to its
        start) with bumper offsets `front_m` / `rear_m` from the rear axle, speed `v` and IDM
        standstill gap `s0_m`: marks in `unsafe` the crosswalks it could not stop before, and returns
        the gap IDM should stop in before a busy crosswalk where that is below `gap` (else None)."""
        stop = None
        for seg_j, start in path:
            for cw, s0, s1 in self.net.segments[seg_j].crossings:
                d_front = start + s0 - front_m
                if start + s1 + rear_m < 0 or d_front > LOOKAHEAD_M:
                    continue
                if d_front < v * v / (2 * UNSAFE_DECEL_MPS2) + UNSAFE_MARGIN_M:
                    unsafe[cw] = True
                if self.busy[cw] and d_front > v * v / (2 * CROSSWALK_STOP_DECEL_MPS2) - CROSSWALK_STOP_ALLOWANCE_M:
                    obs_gap = max(d_front + s0_m - CROSSWALK_STOP_SHIFT_M, 0.0)
                    if obs_gap < gap:
                        gap = stop = obs_gap
        return stop

    def update(self, time_s: float, unsafe: np.ndarray, junctions: JunctionControl) -> None:
        """Arrivals up to `time_s`, and who starts crossing, given `unsafe`."""
        self.unsafe = unsafe
        net = self.net
        for (cw, end), t in list(self.next_arrival_s.items()):
            if time_s >= t:
                c = net.crosswalks[cw]
                a, b = (c.end_a, c.end_b) if end == 0 else (c.end_b, c.end_a)
                waiting = sum(1 for p in self.peds if p.crosswalk == cw and not p.crossing)
                if waiting < MAX_WAITING:
                    self.peds.append(Pedestrian(self.next_pid, cw, a.copy(), b.copy(),
                                                float(self.rng.uniform(*WALK_SPEED_MPS)),
                                                float(self.rng.uniform(*PEDESTRIAN_SIZE_M)),
                                                float(self.rng.uniform(*CROSSWALK_OFFSET_M))))
                    self.next_pid += 1
                self.next_arrival_s[(cw, end)] = t + float(self.rng.exponential(1.0 / self.rate_per_s))
        busy = np.zeros(len(net.crosswalks), bool)
        for p in self.peds:
            if not p.crossing:
                c = net.crosswalks[p.crosswalk]
                if c.junction >= 0 and c.junction in junctions.programs:
                    allowed = junctions.walk_allowed(c.junction, c.approach, time_s)
                else:
                    allowed = True
                if allowed and not self.unsafe[p.crosswalk]:
                    p.crossing = True
            if p.crossing:
                busy[p.crosswalk] = True
        self.busy = busy

    def move(self) -> None:
        """One DT_S step of the crossing pedestrians; those who reached the far curb leave."""
        for p in self.peds:
            if p.crossing:
                p.progress += p.speed_mps * DT_S / max(float(np.hypot(*(p.end - p.start))), 1e-6)
        self.peds = [p for p in self.peds if p.progress < 1.0]

    def table(self) -> np.ndarray:
        """(P, 6): pid, x, y, heading, speed, size of every pedestrian, local frame."""
        return np.array([[p.pid, *p.pose(), p.size_m] for p in self.peds]).reshape(-1, 6)

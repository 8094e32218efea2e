"""Pedestrians on the crosswalks: arrivals at both curb ends, the walk signal, crossing, and the
vehicles that yield to them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiwm_data.synthetic.following import LOOKAHEAD_M
from tiwm_data.synthetic.junctions import JunctionControl
from tiwm_data.synthetic.network import Network
from tiwm_data.synthetic.vehicles import DT_S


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
                if d_front < v * v / (2 * 3.0) + 4.0:
                    unsafe[cw] = True
                if self.busy[cw] and d_front > v * v / (2 * 4.5) - 0.5:
                    obs_gap = max(d_front + s0_m - 1.5, 0.0)
                    if obs_gap < gap:
                        gap = stop = obs_gap
        return stop

    def update(self, time_s: float, unsafe: np.ndarray, junctions: JunctionControl) -> None:
        """Arrivals up to `time_s`, and who starts crossing, now that `unsafe` is known."""
        self.unsafe = unsafe
        net = self.net
        for (cw, end), t in list(self.next_arrival_s.items()):
            if time_s >= t:
                c = net.crosswalks[cw]
                a, b = (c.end_a, c.end_b) if end == 0 else (c.end_b, c.end_a)
                waiting = sum(1 for p in self.peds if p.crosswalk == cw and not p.crossing)
                if waiting < 4:
                    self.peds.append(Pedestrian(self.next_pid, cw, a.copy(), b.copy(),
                                                float(self.rng.uniform(1.1, 1.6)), float(self.rng.uniform(0.5, 0.8)),
                                                float(self.rng.uniform(-1.0, 1.0))))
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

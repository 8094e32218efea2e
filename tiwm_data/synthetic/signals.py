"""Fixed-time signal programs (CommonRoad-style cycles with a random offset per junction)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, get_args

import numpy as np

from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.synthetic.network import Junction, Network

#: A connector's signal status, as stored in the programs' state tables; STATUS_NAMES[status] is its name.
GREEN, YELLOW, RED = 0, 1, 2
StatusName: TypeAlias = Literal["green", "yellow", "red"]
STATUS_NAMES: Final[tuple[StatusName, ...]] = get_args(StatusName)
#: Share of signalised junctions with two phases and permissive lefts (the others are protected).
PERMISSIVE_PROBABILITY: Final = 0.65
#: Green times: a protected left phase, the main phase (the widest road) and the others.
LEFT_GREEN_S: Final = (5.0, 8.0)
MAIN_GREEN_S: Final = (20.0, 34.0)
MINOR_GREEN_S: Final = (8.0, 16.0)
#: ITE yellow Y = t + v / (2a) with t = 1 s and a = 3.05 m/s², at least 3 s.
YELLOW_REACTION_S: Final = 1.0
YELLOW_DECEL_MPS2: Final = 3.05
MIN_YELLOW_S: Final = 3.0
#: All-red clearance after each phase.
ALL_RED_S: Final = 1.0
#: The exclusive pedestrian phase: walk, then clearance, all vehicles red; drawn for this share
#: of the signalised junctions with crosswalks.
WALK_S: Final = 5.0
PED_CLEARANCE_S: Final = 10.0
PED_PHASE_PROBABILITY: Final = 0.3


@dataclass(frozen=True)
class SignalProgram:
    """One junction's cycle. Interval k starts at `starts_s[k]` (cycle time) and shows `states[k]`.

    Most junctions run two phases, one per pair of opposing approaches, with permissive left
    turns: a left-turner must find a gap in the opposing traffic (the simulator enforces it). The
    others run protected phases: four-way junctions a four-phase program (lefts of one opposing
    pair, then their straights and rights, then the same for the other pair), three-way junctions
    split phasing (one approach at a time); there no two movements that are green together cross
    or merge. Some junctions with crosswalks end the cycle with an exclusive pedestrian phase.

    Attributes:
        connectors: connector segment indices this program controls, (C,).
        starts_s: interval start times within the cycle, (K,), starting at 0.
        states: status of each connector in each interval, (K, C) in {GREEN, YELLOW, RED}.
        walk: whether pedestrians may start crossing in each interval, (K,).
        permissive: connectors whose green means "go after yielding to opposing traffic".
        cycle_s: cycle length.
        offset_s: cycle time at simulation time 0.
    """

    connectors: np.ndarray
    starts_s: np.ndarray
    states: np.ndarray
    walk: np.ndarray
    cycle_s: float
    offset_s: float
    permissive: frozenset[int]

    def interval_at(self, time_s: float) -> int:
        tau = (time_s + self.offset_s) % self.cycle_s
        return int(np.searchsorted(self.starts_s, tau, side="right") - 1)


def _opposite_pair(approaches: list[int], heads: dict[int, float]) -> list[int]:
    """The two approaches closest to facing each other."""
    best = min(((a, b) for i, a in enumerate(approaches) for b in approaches[i + 1:]),
               key=lambda p: abs(abs(float(wrap_angle_rad(heads[p[0]] - heads[p[1]]))) - np.pi))
    return list(best)


def _phases(junction: Junction, network: Network, permissive: bool) -> list[list[int]]:
    by_approach: dict[int, list[int]] = {}
    for c in junction.connectors:
        rb = network.segments[network.segments[c].from_lane].roadblock
        by_approach.setdefault(rb, []).append(c)
    approaches = sorted(by_approach)
    heads = {rb: float(network.segments[network.roadblocks[rb].lanes[0]].heading_rad[-1]) for rb in approaches}
    pair_a = _opposite_pair(approaches, heads)
    pair_b = [rb for rb in approaches if rb not in pair_a]
    if permissive:
        return [[c for rb in pair for c in by_approach[rb]] for pair in (pair_a, pair_b)]
    if len(approaches) != 4:
        return [by_approach[rb] for rb in approaches]
    phases = []
    for pair in (pair_a, pair_b):
        conns = [c for rb in pair for c in by_approach[rb]]
        phases.append([c for c in conns if network.segments[c].turn_type == "LEFT"])
        phases.append([c for c in conns if network.segments[c].turn_type != "LEFT"])
    return [p for p in phases if p]


def build_program(junction: Junction, network: Network, rng: np.random.Generator) -> SignalProgram:
    """Draw the signal program of a signalised junction."""
    permissive = bool(rng.random() < PERMISSIVE_PROBABILITY)
    phases = _phases(junction, network, permissive)
    conns = np.array(sorted(junction.connectors), dtype=np.int64)
    column = {int(c): k for k, c in enumerate(conns)}
    starts: list[float] = []
    rows: list[np.ndarray] = []
    walk: list[bool] = []
    t = 0.0
    main = max(range(len(phases)), key=lambda i: len(phases[i]))  # the widest road gets most green
    for i, phase in enumerate(phases):
        is_left = all(network.segments[c].turn_type == "LEFT" for c in phase)
        if is_left:
            green = float(rng.uniform(*LEFT_GREEN_S))
        else:
            green = float(rng.uniform(*MAIN_GREEN_S) if i == main else rng.uniform(*MINOR_GREEN_S))
        speed = max(network.segments[c].speed_limit_mps for c in phase)
        yellow = max(MIN_YELLOW_S, YELLOW_REACTION_S + speed / (2 * YELLOW_DECEL_MPS2))
        for state, duration in ((GREEN, green), (YELLOW, yellow), (RED, ALL_RED_S)):
            row = np.full(len(conns), RED, np.int8)
            row[[column[c] for c in phase]] = state
            starts.append(t)
            rows.append(row)
            walk.append(False)
            t += duration
    if junction.has_crosswalks and rng.random() < PED_PHASE_PROBABILITY:
        for duration, can_walk in ((WALK_S, True), (PED_CLEARANCE_S, False)):
            starts.append(t)
            rows.append(np.full(len(conns), RED, np.int8))
            walk.append(can_walk)
            t += duration
    lefts = (frozenset(int(c) for c in conns if network.segments[int(c)].turn_type == "LEFT") if permissive
             else frozenset())
    return SignalProgram(conns, np.array(starts), np.stack(rows), np.array(walk), t, float(rng.uniform(0.0, t)), lefts)

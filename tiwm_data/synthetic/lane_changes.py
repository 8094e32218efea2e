"""Lane changes: MOBIL's choice (mandatory ones to reach the lanes of the route, discretionary ones
for an acceleration gain), and the lateral offset that follows a quintic over a distance, so the
heading offset stays bounded at any speed."""

from __future__ import annotations

from typing import Final

import numpy as np

from tiwm_data.synthetic.following import Occupancy
from tiwm_data.synthetic.network import Network, Segment
from tiwm_data.synthetic.road_tables import RoadTables
from tiwm_data.synthetic.vehicles import LONG_VEHICLE_M, Vehicles, idm_accel_mps2

#: MOBIL: the new follower must not have to brake harder than this.
B_SAFE_MPS2: Final = 2.5
#: MOBIL: the weight of the new and old followers' acceleration change against our own gain.
POLITENESS: Final = 0.25
#: A vehicle changes lanes at most once per this time.
LANE_CHANGE_HOLD_S: Final = 3.0
#: Slower vehicles stay in their lane (a change at walking pace would be a swerve).
MIN_LANE_CHANGE_SPEED_MPS: Final = 4.0
#: A change lasts this long at the current speed, within LANE_CHANGE_LENGTH_M.
LANE_CHANGE_DURATION_S: Final = (3.5, 6.0)
LANE_CHANGE_LENGTH_M: Final = (25.0, 60.0)
#: A change must end this far before the lane's stop position: close for a mandatory one (to
#: reach the lane of the route), well before for a discretionary one.
MANDATORY_END_MARGIN_M: Final = 5.0
DISCRETIONARY_END_MARGIN_M: Final = 30.0
#: Bumper gaps a change needs: MIN_GAP_M plus the headway to the new leader at our speed and to
#: the new follower at its speed.
MIN_GAP_M: Final = 2.0
LEADER_HEADWAY_S: Final = 0.3
FOLLOWER_HEADWAY_S: Final = 0.6


def _quintic(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth step 0 -> 1 and its derivative in u."""
    u = np.clip(u, 0.0, 1.0)
    return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4


def _neighbour_state(vehicles: Vehicles, roads: RoadTables, k: int, target: int,
                     occ: Occupancy) -> tuple[int, float, int, float]:
    """Leader and follower of vehicle k if it were on lane `target`: (lead, gap, follower, gap)."""
    veh = vehicles
    s_here = roads.mapped_s(veh, k, target)
    front, rear = veh.L[k] - veh.rear[k], veh.rear[k]
    lead, lead_gap, fol, fol_gap = -1, np.inf, -1, np.inf
    for s_other, j in occ.get(target, ()):
        if j == k:
            continue
        if s_other >= s_here:
            g = s_other - veh.rear[j] - (s_here + front)
            if g < lead_gap:
                lead, lead_gap = j, g
        else:
            g = (s_here - rear) - (s_other + veh.L[j] - veh.rear[j])
            if g < fol_gap:
                fol, fol_gap = j, g
    return lead, lead_gap, fol, fol_gap


def consider_lane_change(vehicles: Vehicles, roads: RoadTables, rng: np.random.Generator,
                         threshold_mps2: float, k: int, seg: Segment, occ: Occupancy) -> bool:
    """Start a mandatory or MOBIL lane change of vehicle k when one is safe; returns whether one
    started. `threshold_mps2` is MOBIL's acceleration-gain threshold."""
    veh = vehicles
    net = roads.net
    if (seg.kind != "lane" or veh.lc[k] or veh.lc_hold[k] < LANE_CHANGE_HOLD_S or veh.v[k] < MIN_LANE_CHANGE_SPEED_MPS
            or veh.L[k] > LONG_VEHICLE_M):
        return False
    remaining = (seg.stop_s_m if seg.junction >= 0 else seg.length_m) - veh.s[k]
    lc_dist = float(np.clip(veh.v[k] * rng.uniform(*LANE_CHANGE_DURATION_S), *LANE_CHANGE_LENGTH_M))
    exit_rb = veh.routes.get(k, -1)
    allowed = roads.allowed_lanes(seg, exit_rb) if exit_rb >= 0 else list(net.roadblocks[seg.roadblock].lanes)
    mandatory = seg.index not in allowed
    if remaining < lc_dist + (MANDATORY_END_MARGIN_M if mandatory else DISCRETIONARY_END_MARGIN_M):
        return False
    candidates = []
    for side, target in ((1.0, seg.left), (-1.0, seg.right)):
        if target < 0 or not _may_target(net, seg, target, allowed, mandatory):
            continue
        gain = _gain_mps2(veh, roads, k, target, occ, mandatory)
        if gain is not None and (mandatory or gain > threshold_mps2):
            candidates.append((gain, side, target))
    if not candidates:
        return False
    _, side, target = max(candidates)
    veh.lc[k], veh.lc_target[k], veh.lc_dist[k], veh.lc_prog[k] = True, target, lc_dist, 0.0
    veh.lc_width[k] = side * 0.5 * (seg.width_m + net.segments[target].width_m)
    return True


def _may_target(network: Network, seg: Segment, target: int, allowed: list[int], mandatory: bool) -> bool:
    """Whether a change from `seg` to its neighbour `target` is one to consider: a mandatory change
    must move toward the nearest of the `allowed` lanes, a discretionary one stay among them."""
    if not mandatory:
        return target in allowed
    order = network.roadblocks[seg.roadblock].lanes
    here = order.index(seg.index)
    toward = min(allowed, key=lambda li: abs(order.index(li) - here))
    return (order.index(target) - here) * (order.index(toward) - here) > 0


def _gain_mps2(vehicles: Vehicles, roads: RoadTables, k: int, target: int, occ: Occupancy,
               mandatory: bool) -> float | None:
    """MOBIL's acceleration gain of vehicle k moving to lane `target` (inf for a mandatory change),
    or None where the gaps are too short or the new follower would brake too hard."""
    veh = vehicles

    def idm(j: int, gap: float, v_lead: float) -> float:
        return idm_accel_mps2(veh, j, gap, v_lead, roads.seg_speed)

    lead, lead_gap, fol, fol_gap = _neighbour_state(veh, roads, k, target, occ)
    if lead_gap < MIN_GAP_M + LEADER_HEADWAY_S * veh.v[k] or fol_gap < MIN_GAP_M + (
            FOLLOWER_HEADWAY_S * veh.v[fol] if fol >= 0 else 0.0):
        return None
    fol_new = idm(fol, fol_gap, veh.v[k]) if fol >= 0 else 0.0
    if fol_new < -B_SAFE_MPS2:
        return None
    if mandatory:
        return np.inf
    self_new = idm(k, lead_gap, veh.v[lead] if lead >= 0 else 0.0)
    self_old = idm(k, veh.gap[k], veh.v[veh.lead[k]] if veh.lead[k] >= 0 else 0.0)
    fol_old = (idm(fol, veh.gap[fol], veh.v[veh.lead[fol]] if veh.lead[fol] >= 0 else 0.0)
               if fol >= 0 else 0.0)
    gain: float = self_new - self_old + POLITENESS * (fol_new - fol_old)
    return gain


def advance_lateral(vehicles: Vehicles, roads: RoadTables, idx: np.ndarray, ds: np.ndarray) -> None:
    """Move the lateral offset of the lane-changing vehicles among slots `idx`, which advanced by
    `ds` along their paths; a change that reaches its end puts the vehicle on its target lane."""
    veh = vehicles
    lc = idx[veh.lc[idx]]
    if lc.size:
        veh.lc_prog[lc] += ds[veh.lc[idx]]
        u = veh.lc_prog[lc] / veh.lc_dist[lc]
        shape, dshape = _quintic(u)
        veh.d[lc] = veh.lc_width[lc] * shape
        veh.dd[lc] = veh.lc_width[lc] * dshape / veh.lc_dist[lc]
        for k in lc[u >= 1.0]:
            finish_lane_change(veh, roads, int(k))


def finish_lane_change(vehicles: Vehicles, roads: RoadTables, k: int) -> None:
    """Put vehicle k on its target lane, with the connector of its route from there."""
    veh = vehicles
    target = int(veh.lc_target[k])
    veh.s[k] = roads.mapped_s(veh, k, target)
    veh.seg[k] = target
    veh.lc[k], veh.d[k], veh.dd[k], veh.lc_hold[k] = False, 0.0, 0.0, 0.0
    exit_rb = veh.routes.get(k, -1)
    conn = roads.connector_to(target, exit_rb) if exit_rb >= 0 else -1
    veh.next_conn[k] = veh.next_seg[k] = conn
    # followers of this vehicle must look again at the next decision; keep their gaps as they are

"""nuPlan scenario-type taggers over an ego window, as pure functions of per-frame signals.

Definitions follow nuPlan's scenario types (docs/synthetic.md, Mining and tagging) where they apply; where
nuPlan's wording is ambiguous the threshold chosen here is in the code. A tag marks the frames at
which it holds; a scenario's type is the highest-priority tag in its window.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, get_args

import numpy as np

from tiwm_data.synthetic.recording import OBS_CROSSWALK, OBS_SIGNAL, OBS_STOP_SIGN, OBS_VEHICLE

#: The nuPlan scenario types tagged here, in priority order: rarer, decision-bearing types first.
ScenarioType: TypeAlias = Literal[
    "waiting_for_pedestrian_to_cross",
    "changing_lane",
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "starting_straight_stop_sign_intersection_traversal",
    "stopping_at_traffic_light_with_lead",
    "stopping_at_traffic_light_without_lead",
    "stopping_at_stop_sign_with_lead",
    "stopping_at_stop_sign_without_lead",
    "stopping_with_lead",
    "behind_long_vehicle",
    "near_multiple_vehicles",
    "stationary_in_traffic",
    "stationary_at_traffic_light_with_lead",
    "stationary_at_traffic_light_without_lead",
    "high_lateral_acceleration",
    "following_lane_with_lead",
    "low_magnitude_speed",
    "high_magnitude_speed",
    "following_lane_without_lead",
    "medium_magnitude_speed",
    "stationary",
]
PRIORITY: Final[tuple[ScenarioType, ...]] = get_args(ScenarioType)

#: A "starting_*" tag holds for the first 2 s of the manoeuvre.
START_FRAMES: Final = 40


@dataclass(frozen=True)
class EgoSignals:
    """Per-frame inputs of the taggers for one ego window; every field has shape (num_frames,).

    Attributes:
        speed_mps, accel_mps2, lateral_accel_mps2, yaw_rate_radps: ego motion.
        on_connector: the rear axle is on a lane connector.
        connector_start: the frame the ego enters a connector.
        turn_type: turn of the connector ("" on lanes).
        control: control of the junction being traversed or approached ("signal", "stop", ...).
        lead_gap_m: bumper gap to the lead vehicle (inf: none within the look-ahead).
        lead_speed_mps, lead_length_m: of that lead vehicle (0 when none).
        obstacle: what the ego is stopping for (recording.OBS_*).
        lane_change_start: a lane change starts at this frame.
        vehicles_within_8m, moving_vehicles_within_8m: counts of other vehicles.
        pedestrian_within_8m: a pedestrian is within 8 m.
    """

    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    lateral_accel_mps2: np.ndarray
    yaw_rate_radps: np.ndarray
    on_connector: np.ndarray
    connector_start: np.ndarray
    turn_type: np.ndarray
    control: np.ndarray
    lead_gap_m: np.ndarray
    lead_speed_mps: np.ndarray
    lead_length_m: np.ndarray
    obstacle: np.ndarray
    lane_change_start: np.ndarray
    vehicles_within_8m: np.ndarray
    moving_vehicles_within_8m: np.ndarray
    pedestrian_within_8m: np.ndarray


def _hold(starts: np.ndarray, frames: int) -> np.ndarray:
    """Extend each True in `starts` over the following `frames` frames."""
    out = np.zeros_like(starts, dtype=bool)
    for i in np.flatnonzero(starts):
        out[i:i + frames] = True
    return out


def _comes_to_stop(speed: np.ndarray, within_frames: int = 60) -> np.ndarray:
    """Frames after which speed falls below 0.3 m/s within `within_frames`."""
    stopped = speed < 0.3
    idx = np.flatnonzero(stopped)
    out = np.zeros_like(stopped)
    if idx.size:
        nxt = np.searchsorted(idx, np.arange(len(speed)))
        has = nxt < idx.size
        out[has] = idx[nxt[has]] - np.arange(len(speed))[has] <= within_frames
    return out


def tag_frames(sig: EgoSignals) -> dict[ScenarioType, np.ndarray]:
    """Boolean (num_frames,) mask per scenario type."""
    v, a = sig.speed_mps, sig.accel_mps2
    lead = np.isfinite(sig.lead_gap_m)
    low_accel = np.abs(a) < 1.0
    moving_in = sig.connector_start & (v > 0.3)
    decel_to_stop = (a < -0.6) & (v > 0.3) & _comes_to_stop(v)
    stationary = v < 0.3
    at_light = sig.control == "signal"
    at_stop_sign = np.isin(sig.control, ("stop", "all_way_stop"))
    queued = lead & (sig.lead_gap_m < 10.0)
    tags: dict[ScenarioType, np.ndarray] = {
        "starting_left_turn": _hold(moving_in & (sig.turn_type == "LEFT"), START_FRAMES),
        "starting_right_turn": _hold(moving_in & (sig.turn_type == "RIGHT"), START_FRAMES),
        "starting_straight_traffic_light_intersection_traversal":
            _hold(moving_in & (sig.turn_type == "STRAIGHT") & at_light, START_FRAMES),
        "starting_straight_stop_sign_intersection_traversal":
            _hold(moving_in & (sig.turn_type == "STRAIGHT") & at_stop_sign, START_FRAMES),
        "changing_lane": _hold(sig.lane_change_start, START_FRAMES),
        "stopping_at_traffic_light_with_lead": decel_to_stop & at_light & queued,
        "stopping_at_traffic_light_without_lead": decel_to_stop & (sig.obstacle == OBS_SIGNAL),
        "stopping_at_stop_sign_with_lead": decel_to_stop & at_stop_sign & queued,
        "stopping_at_stop_sign_without_lead": decel_to_stop & (sig.obstacle == OBS_STOP_SIGN),
        "stopping_with_lead": decel_to_stop & (sig.obstacle == OBS_VEHICLE) & (sig.lead_gap_m < 6.0 + v),
        "stationary_at_traffic_light_with_lead": stationary & at_light & queued & ~sig.on_connector,
        "stationary_at_traffic_light_without_lead": stationary & (sig.obstacle == OBS_SIGNAL),
        "waiting_for_pedestrian_to_cross": (sig.obstacle == OBS_CROSSWALK) & sig.pedestrian_within_8m,
        "following_lane_with_lead": (v > 3.5) & lead & (sig.lead_speed_mps > 3.5) & (sig.lead_gap_m < 7.5)
            & ~sig.on_connector,
        "following_lane_without_lead": (v > 3.5) & ~(lead & (sig.lead_gap_m < 50.0)) & ~sig.on_connector,
        "behind_long_vehicle": lead & (sig.lead_length_m > 8.0) & (sig.lead_gap_m > 3.0) & (sig.lead_gap_m < 10.0),
        "near_multiple_vehicles": (sig.moving_vehicles_within_8m > 6) & (v > 6.0),
        "stationary_in_traffic": stationary & (sig.vehicles_within_8m > 6),
        "high_lateral_acceleration": (np.abs(sig.lateral_accel_mps2) > 1.5) & (np.abs(sig.lateral_accel_mps2) < 3.0)
            & (np.abs(sig.yaw_rate_radps) > 0.2) & ~sig.on_connector,
        "high_magnitude_speed": (v > 9.0) & low_accel,
        "medium_magnitude_speed": (v >= 1.2) & (v <= 9.0) & low_accel,
        "low_magnitude_speed": (v > 0.3) & (v < 1.2) & low_accel,
        "stationary": stationary,
    }
    return tags


def scenario_type_and_tags(tags: dict[ScenarioType, np.ndarray]) -> tuple[str, tuple[str, ...]]:
    """A window's scenario type (the highest-priority tag that fires, "unknown" if none) and every
    type that fires, sorted."""
    present = {name for name, mask in tags.items() if mask.any()}
    scenario_type = next((name for name in PRIORITY if name in present), "unknown")
    return scenario_type, tuple(sorted(present))


def decision_events(sig: EgoSignals) -> np.ndarray:
    """Frames where the ego starts a manoeuvre its history cannot reveal: entering a turn, starting
    a lane change, starting to brake to a stop, or pulling away from a stop."""
    v = sig.speed_mps
    turn = sig.connector_start & np.isin(sig.turn_type, ("LEFT", "RIGHT"))
    brake = np.zeros_like(turn)
    brake[1:] = (sig.accel_mps2[1:] < -1.0) & (sig.accel_mps2[:-1] >= -1.0) & (v[1:] > 2.0)
    go = np.zeros_like(turn)
    go[1:] = (v[1:] >= 0.5) & (v[:-1] < 0.5)
    return np.flatnonzero(turn | sig.lane_change_start | brake | go)

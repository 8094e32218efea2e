"""What the traffic simulation records: one frame of every vehicle and pedestrian per step, the
ego vehicles' tagger inputs, and the signal states of the signalised connectors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# obstacle kinds recorded for the ego (used by the scenario taggers)
OBS_NONE, OBS_VEHICLE, OBS_SIGNAL, OBS_STOP_SIGN, OBS_CROSSWALK, OBS_YIELD = range(6)


@dataclass
class Frame:
    """Everything recorded at one step, in the city's local frame.

    Vehicles: (V,) arrays; rear-axle pose, rear-axle speed, yaw rate, acceleration, size, instance id,
    ego flag.
    """

    vid: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_rps: np.ndarray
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

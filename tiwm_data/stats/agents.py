"""Traffic density around the ego: agents within a radius of its rear axle, per frame."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tiwm_data.dataset.scenario import AgentTracks, EgoTrack

#: Agents nearer than this to the ego rear axle are counted per frame.
AGENT_RADIUS_M: float = 50.0


def agents_within_radius_per_frame(
    ego: EgoTrack,
    agents: AgentTracks,
    radius_m: float = AGENT_RADIUS_M,
    categories: Sequence[str] | None = None,
) -> np.ndarray:
    """Number of agent boxes whose centre is within `radius_m` of the ego rear axle, per frame.

    Args:
        ego: (num_frames,) track.
        agents: long-format boxes; rows of other frames are ignored by construction.
        radius_m: inclusive distance bound.
        categories: count only these categories (None: all).

    Returns:
        int64 (num_frames,); frames without agents count 0.
    """
    num_frames = len(ego)
    if len(agents) == 0:
        return np.zeros(num_frames, dtype=np.int64)
    frame = agents.frame_index.astype(np.int64)
    distance = np.hypot(agents.x_world_m - ego.x_world_m[frame], agents.y_world_m - ego.y_world_m[frame])
    keep = distance <= radius_m
    if categories is not None:
        # Comparing the object array directly is several times faster than converting it to str.
        keep &= np.isin(agents.category, list(categories))
    return np.bincount(frame[keep], minlength=num_frames).astype(np.int64)

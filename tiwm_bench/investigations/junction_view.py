"""What the encoder's crop shows of a junction over a sample's history frames: a sample's view group."""

from __future__ import annotations

import numpy as np
import shapely

from tiwm_data.dataset.scenario import Scenario

#: The four history frames of a sample (t - 1.5 s ... t at 20 Hz), relative to its anchor.
HISTORY_OFFSETS_FRAMES = (-30, -20, -10, 0)
#: The map layers that make a junction.
JUNCTION_LAYERS = ("INTERSECTION", "STOP_LINE", "CROSSWALK")


def ego_square(scenario: Scenario, frame: int, half_extent_m: float) -> shapely.Polygon:
    """The ego-aligned square of `half_extent_m` metres around the ego at `frame`, in world coordinates."""
    x, y, h = (float(v[frame]) for v in (scenario.ego.x_world_m, scenario.ego.y_world_m,
                                         scenario.ego.heading_world_rad))
    c, s = np.cos(h), np.sin(h)
    u = np.array([1.0, 1.0, -1.0, -1.0]) * half_extent_m
    v = np.array([1.0, -1.0, -1.0, 1.0]) * half_extent_m
    return shapely.Polygon(np.column_stack([x + c * u - s * v, y + s * u + c * v]))


def view_group(scenario: Scenario, anchor: int, half_extent_m: float) -> str:
    """"open road" when no junction polygon meets the ego's square in any history frame of the sample at
    `anchor`; else "junction in every frame" or "junction in some frames", with ", signalised" when a
    signalised intersection is among them and ", unsignalised" otherwise."""
    polygons = [(f, shapely.Polygon(f.coords_world_m)) for f in scenario.map_features if f.layer in JUNCTION_LAYERS]
    seen, signalised = [], False
    for offset in HISTORY_OFFSETS_FRAMES:
        square = ego_square(scenario, anchor + offset, half_extent_m)
        hits = [f for f, polygon in polygons if polygon.intersects(square)]
        seen.append(bool(hits))
        signalised |= any(f.layer == "INTERSECTION" and bool(f.has_traffic_light) for f in hits)
    if not any(seen):
        return "open road"
    return ("junction in every frame" if all(seen) else "junction in some frames") + (
        ", signalised" if signalised else ", unsignalised")

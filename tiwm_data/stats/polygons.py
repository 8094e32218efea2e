"""Shapely polygons of map features, shared by the lane lookup and the drivable area."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from tiwm_data.dataset.scenario import MapFeature


def polygons_of(features: Sequence[MapFeature]) -> np.ndarray:
    """Shapely polygons of polygon features, built in one vectorised call. Object (num_features,)."""
    if not features:
        return np.zeros(0, dtype=object)
    coords = np.concatenate([f.coords_world_m for f in features], axis=0)
    ring_ids = np.repeat(np.arange(len(features)), [len(f.coords_world_m) for f in features])
    # linearrings closes each ring; the data model stores rings without the repeated vertex.
    polygons: np.ndarray = shapely.polygons(shapely.linearrings(coords, indices=ring_ids))
    return polygons

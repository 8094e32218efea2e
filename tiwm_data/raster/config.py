"""The raster config (`RasterConfig`): layout, size, resolution and layer values, frozen and validated.
The two layouts, tiwm6 (the paper's input) and nuplan4 (nuPlan's RasterFeatureBuilder), are in
docs/raster.md."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Final, Literal, TypeAlias, get_args

import numpy as np

from tiwm_data.core.checks import is_int, is_number, require_bool, require_int
from tiwm_data.core.constants import LAYOUTS, PACIFICA, POLYGON_LAYERS, Layout
from tiwm_data.core.errors import ConfigError
from tiwm_data.dataset.samples import SampleSpec, input_frame_indices

#: Bump when a code change alters the pixels produced for an unchanged config: it is part of the
#: hash, so raster caches written by other code are not mistaken for current ones.
RASTER_FORMAT_VERSION: Final[int] = 1

#: Channel names per layout, in array order.
TIWM6_CHANNELS: Final[tuple[str, ...]] = ("ego", "agents", "LANE", "INTERSECTION", "STOP_LINE", "CROSSWALK")
NUPLAN4_CHANNELS: Final[tuple[str, ...]] = ("ego", "agents", "roadmap", "baseline_paths")

#: The frame a sample's history frames are drawn in: each around its own ego pose, as nuPlan's
#: RasterFeatureBuilder draws every iteration ("own"), or all in the ego frame at the sample's anchor
#: t, so the map stands still and the ego box moves back through the history by the distance driven
#: ("anchor", the ego-motion compensation of temporal BEV methods).
HistoryFrame: TypeAlias = Literal["own", "anchor"]
HISTORY_FRAMES: Final[tuple[HistoryFrame, ...]] = get_args(HistoryFrame)

#: Map layers of the tiwm6 map channels, in channel order (channels 2..5).
TIWM6_MAP_LAYERS: Final[tuple[str, ...]] = TIWM6_CHANNELS[2:]

DEFAULT_SIZE_PX: Final[dict[Layout, int]] = {"tiwm6": 256, "nuplan4": 224}

#: nuPlan's shipped `map_features` (raster_model.yaml since v0.2), in draw order: later layers
#: overwrite earlier ones, so stop lines and crosswalks read 0.5 even on top of lanes.
NUPLAN_ROADMAP_VALUES: Final[tuple[tuple[str, float], ...]] = (
    ("LANE", 1.0),
    ("INTERSECTION", 1.0),
    ("STOP_LINE", 0.5),
    ("CROSSWALK", 0.5),
)

_MIN_SIZE_PX: Final[int] = 16
#: Fixed-point vertices are int32 with up to 13 fractional bits; 4096 px keeps every vertex within
#: a few image widths of the border far from overflow.
_MAX_SIZE_PX: Final[int] = 4096


@dataclass(frozen=True)
class RasterConfig:
    """How one frame is rasterized. Frozen; validated on construction.

    Attributes:
        layout: "tiwm6" (default) or "nuplan4".
        size_px: image height = width in pixels; None means the layout's default (256 for tiwm6,
            224 for nuplan4). Between 16 and 4096.
        resolution_m_per_px: metres per pixel (> 0, finite); the image covers
            size_px * resolution_m_per_px metres on each side.
        roadmap_values: nuplan4 only: (layer, value) pairs drawn into the roadmap channel, in draw
            order (later overwrite earlier). None means nuPlan's LANE 1.0, INTERSECTION 1.0,
            STOP_LINE 0.5, CROSSWALK 0.5. A dict is accepted and kept in its key order.
        baseline_thickness_px: nuplan4 only: polyline thickness of the baseline-path channel
            (None means nuPlan's 1).
        lane_includes_connectors: tiwm6 only: draw LANE_CONNECTOR polygons into the LANE channel
            too. None means False, as nuPlan's LANE layer (connectors lie inside intersections,
            which have their own channel).
        ego_width_m, ego_rear_axle_to_front_m, ego_rear_axle_to_rear_m: the ego box (nuPlan's
            Pacifica by default); nuplan4 truncates them to whole pixels as nuPlan does.
        history_frame: tiwm6 only: "own" (default) or "anchor" (`HistoryFrame`; `view_frame_indices`).
            A config with "own" hashes as one without the field.

    Derived: `channels`, `num_channels`, `shape` ((C, H, W) for tiwm6, (H, W, C) for nuplan4),
    `dtype`, `half_extent_m`, `ego_rear_axle_to_center_m`.
    """

    layout: Layout = "tiwm6"
    size_px: int | None = None
    resolution_m_per_px: float = 0.5
    roadmap_values: tuple[tuple[str, float], ...] | None = None
    baseline_thickness_px: int | None = None
    lane_includes_connectors: bool | None = None
    ego_width_m: float = PACIFICA.width_m
    ego_rear_axle_to_front_m: float = PACIFICA.rear_axle_to_front_m
    ego_rear_axle_to_rear_m: float = PACIFICA.rear_axle_to_rear_m
    history_frame: HistoryFrame = "own"

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"RasterConfig.layout: unknown layout {self.layout!r}; known layouts are {LAYOUTS}")
        if self.history_frame not in HISTORY_FRAMES:
            raise ConfigError(f"RasterConfig.history_frame: {self.history_frame!r} is not one of {HISTORY_FRAMES}")
        if self.history_frame == "anchor" and self.layout != "tiwm6":
            raise ConfigError("RasterConfig.history_frame: 'anchor' is a tiwm6 option; nuplan4 draws every frame "
                              "around its own ego pose, as nuPlan does")
        set_ = object.__setattr__  # frozen: defaults are resolved once, here
        size = DEFAULT_SIZE_PX[self.layout] if self.size_px is None else self.size_px
        require_int("RasterConfig.size_px", size, numpy=True)
        if not _MIN_SIZE_PX <= size <= _MAX_SIZE_PX:
            raise ConfigError(f"RasterConfig.size_px: must lie in [{_MIN_SIZE_PX}, {_MAX_SIZE_PX}], got {size}")
        set_(self, "size_px", int(size))
        set_(self, "resolution_m_per_px", _positive_float(self.resolution_m_per_px, "resolution_m_per_px"))
        for name in ("ego_width_m", "ego_rear_axle_to_front_m", "ego_rear_axle_to_rear_m"):
            set_(self, name, _positive_float(getattr(self, name), name))

        nuplan = self.layout == "nuplan4"
        own = ("roadmap_values", "baseline_thickness_px") if nuplan else ("lane_includes_connectors",)
        for name in ("roadmap_values", "baseline_thickness_px", "lane_includes_connectors"):
            if name not in own and getattr(self, name) is not None:
                raise ConfigError(
                    f"RasterConfig.{name}: only applies to layout {'tiwm6' if nuplan else 'nuplan4'}, "
                    f"leave it None for {self.layout}"
                )
        if nuplan:
            values = NUPLAN_ROADMAP_VALUES if self.roadmap_values is None else self.roadmap_values
            set_(self, "roadmap_values", _roadmap_values(values))
            thickness = 1 if self.baseline_thickness_px is None else self.baseline_thickness_px
            if not is_int(thickness, numpy=True) or not 1 <= thickness <= 32:
                raise ConfigError(
                    f"RasterConfig.baseline_thickness_px: must be an integer in [1, 32], got {thickness!r}"
                )
            set_(self, "baseline_thickness_px", int(thickness))
        else:
            flag = False if self.lane_includes_connectors is None else self.lane_includes_connectors
            require_bool("RasterConfig.lane_includes_connectors", flag, numpy=True)
            set_(self, "lane_includes_connectors", bool(flag))

    @classmethod
    def for_layout(cls, layout: Layout, **overrides: Any) -> RasterConfig:
        """The layout's default config with some fields replaced (same as `RasterConfig(layout=..., ...)`)."""
        return cls(layout=layout, **overrides)

    # -- derived ---------------------------------------------------------------------------------

    @property
    def channels(self) -> tuple[str, ...]:
        return TIWM6_CHANNELS if self.layout == "tiwm6" else NUPLAN4_CHANNELS

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape of one frame: (C, H, W) for tiwm6, (H, W, C) for nuplan4."""
        size = int(self.size_px)  # type: ignore[arg-type]
        if self.layout == "tiwm6":
            return (self.num_channels, size, size)
        return (size, size, self.num_channels)

    @property
    def dtype(self) -> np.dtype[Any]:
        return np.dtype(np.uint8) if self.layout == "tiwm6" else np.dtype(np.float32)

    @property
    def half_extent_m(self) -> float:
        """Half the side of the covered square (56 m for nuPlan's 224 px at 0.5 m/px)."""
        return float(self.size_px) * self.resolution_m_per_px / 2.0  # type: ignore[arg-type]

    @property
    def ego_rear_axle_to_center_m(self) -> float:
        """Rear axle to the ego box centre along the heading (1.461 m for the Pacifica)."""
        return (self.ego_rear_axle_to_front_m + self.ego_rear_axle_to_rear_m) / 2.0 - self.ego_rear_axle_to_rear_m

    # -- serialisation ---------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Every field (defaults resolved) plus `channels` and `format_version`; JSON-ready. The
        `history_frame` "own" is left out, so configs and caches from before the field keep their hash."""
        document = asdict(self)
        if document["history_frame"] == "own":
            del document["history_frame"]
        if document["roadmap_values"] is not None:
            document["roadmap_values"] = [[layer, value] for layer, value in document["roadmap_values"]]
        document["channels"] = list(self.channels)
        document["format_version"] = RASTER_FORMAT_VERSION
        return document

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> RasterConfig:
        """Inverse of `to_dict`. Refuses unknown keys, another format version, or channels that
        do not match the layout (a cache written by different code)."""
        document = dict(document)
        version = document.pop("format_version", RASTER_FORMAT_VERSION)
        if version != RASTER_FORMAT_VERSION:
            raise ConfigError(
                f"RasterConfig.format_version: {version!r} was written by other code, "
                f"this one is {RASTER_FORMAT_VERSION}"
            )
        channels = document.pop("channels", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(document) - known)
        if unknown:
            raise ConfigError(f"RasterConfig: unknown fields {unknown}; known fields are {sorted(known)}")
        if document.get("roadmap_values") is not None:
            document["roadmap_values"] = tuple(tuple(pair) for pair in document["roadmap_values"])
        config = cls(**document)
        if channels is not None and tuple(channels) != config.channels:
            raise ConfigError(
                f"RasterConfig.channels: {channels} do not match layout {config.layout} {config.channels}"
            )
        return config

    def config_hash(self) -> str:
        """sha256 hex digest of the canonical JSON of `to_dict()` (sorted keys, no whitespace).

        Floats are written by `json` with `repr` precision, so equal configs hash equally on every
        platform; the raster cache is named after this value.
        """
        canonical = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def view_frame_indices(anchor: int | np.ndarray, spec: SampleSpec, history_frame: HistoryFrame) -> np.ndarray:
    """The frame in whose ego frame each of a sample's rasters (`input_frame_indices`) is drawn, shaped
    like them. "own": each frame's own. "anchor": the history frames' is the anchor t; the frame at
    t + step (the intent loss's target, never an input) keeps its own, so that it is exactly the
    current frame of the next sample, the representation the intent predicts."""
    frames: np.ndarray = input_frame_indices(anchor, spec)
    if history_frame == "own":
        return frames
    views: np.ndarray = frames.copy()
    views[..., :-1] = np.asarray(anchor, dtype=np.int64)[..., None]
    return views


def _positive_float(value: Any, name: str) -> float:
    if not is_number(value, numpy=True):
        raise ConfigError(f"RasterConfig.{name}: must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number) or number <= 0.0:
        raise ConfigError(f"RasterConfig.{name}: must be finite and > 0, got {value!r}")
    return number


def _roadmap_values(values: Any) -> tuple[tuple[str, float], ...]:
    pairs = tuple(values.items()) if isinstance(values, dict) else tuple(values)
    if not pairs:
        raise ConfigError("RasterConfig.roadmap_values: needs at least one (layer, value) pair")
    result: list[tuple[str, float]] = []
    for pair in pairs:
        if len(pair) != 2:
            raise ConfigError(f"RasterConfig.roadmap_values: {pair!r} is not a (layer, value) pair")
        layer, value = pair
        if layer not in POLYGON_LAYERS:
            raise ConfigError(
                f"RasterConfig.roadmap_values: layer {layer!r} is not a polygon layer {sorted(POLYGON_LAYERS)}"
            )
        if any(layer == seen for seen, _ in result):
            raise ConfigError(f"RasterConfig.roadmap_values: layer {layer!r} appears twice")
        result.append((str(layer), _positive_float(value, f"roadmap_values[{layer}]")))
    return tuple(result)

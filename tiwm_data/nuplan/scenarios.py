"""Scenario windows from a nuPlan log, cut the way nuPlan's scenario builder picks scenarios.

nuPlan enumerates scenarios from tagged lidar_pcs (`scenario_tag`, one of ~70 types), the tagged
frame being the scenario's "current" time with history before it. The choices made here:

- A window is `history_s` before a tagged lidar_pc to `duration_s - history_s` after it (default
  1.5 s + 10.5 s = 12 s, the synthetic windows), and must lie inside the log.
- Candidates are the tags in time order (at one frame, by type name), filtered by `scenario_types`;
  a candidate whose window overlaps an earlier kept window of the same log is dropped (nuPlan's
  builder has the same kind of filter, `timestamp_threshold_s`), so windows never share frames.
- The window's scenario id is the token of its first lidar_pc, its type the tag that made it, its
  tags every type tagged inside it.
- Map features are those near the ego path, selected by `tiwm_data.nuplan.maps.MapIndex.features_near`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiwm_data.constants import FRAME_INTERVAL_US
from tiwm_data.errors import ConfigError, ScenarioError, SourceError
from tiwm_data.nuplan.logs import LogContents
from tiwm_data.nuplan.maps import MAP_MARGIN_M, MapIndex
from tiwm_data.scenario import AgentTracks, EgoTrack, Scenario, ScenarioMeta, TrafficLights

__all__ = ["Window", "WindowSpec", "cut_windows", "scenario_from_window"]


@dataclass(frozen=True)
class WindowSpec:
    """How windows are cut. Frozen; validated on construction.

    Attributes:
        history_s: time before the tagged lidar_pc.
        duration_s: window length (from its first to its last frame).
        scenario_types: keep only tags of these types (None: all).
        map_margin_m: map features within this distance of the ego path go into the scenario.
    """

    history_s: float = 1.5
    duration_s: float = 12.0
    scenario_types: tuple[str, ...] | None = None
    map_margin_m: float = MAP_MARGIN_M

    def __post_init__(self) -> None:
        for name in ("history_s", "duration_s", "map_margin_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < float("inf"):
                raise ConfigError(f"WindowSpec.{name}: must be a finite number >= 0, got {value!r}")
        if self.history_s > self.duration_s:
            raise ConfigError(f"WindowSpec.history_s: {self.history_s} exceeds duration_s {self.duration_s}")


@dataclass(frozen=True)
class Window:
    """Frames [first_frame, last_frame] of a log and the tag that made them a scenario."""

    first_frame: int
    last_frame: int
    scenario_type: str


def frame_interval_us(timestamp_us: np.ndarray) -> int:
    """The lidar_pc period of a log (median spacing; nuPlan logs are 20 Hz)."""
    if len(timestamp_us) < 2:
        return FRAME_INTERVAL_US
    return int(np.median(np.diff(timestamp_us)))


def cut_windows(timestamp_us: np.ndarray, tags: list[tuple[int, str]],
                spec: WindowSpec = WindowSpec()) -> list[Window]:
    """A log's scenario windows in time order (see the module docstring).

    Args:
        timestamp_us: int64 (F,) the log's lidar_pc timestamps (`LogContents.ego.timestamp_us`).
        tags: (frame, type) sorted by frame, then type (`LogContents.tags`).
    """
    interval_us = frame_interval_us(timestamp_us)
    history = round(spec.history_s * 1e6 / interval_us)
    length = round(spec.duration_s * 1e6 / interval_us)
    windows: list[Window] = []
    for frame, kind in tags:
        if spec.scenario_types is not None and kind not in spec.scenario_types:
            continue
        first, last = frame - history, frame - history + length
        if first < 0 or last >= len(timestamp_us) or (windows and first <= windows[-1].last_frame):
            continue
        windows.append(Window(first, last, kind))
    return windows


def scenario_from_window(log: LogContents, window: Window, map_index: MapIndex, *, split: str,
                         map_version: str, spec: WindowSpec = WindowSpec(),
                         frame_rotation_rad: float = 0.0) -> Scenario:
    """The Scenario of one window: ego, agents and lights re-indexed from the window's first frame.

    Raises:
        SourceError: the scenario breaks an invariant of the data model (the message names the log).
    """
    first, last = window.first_frame, window.last_frame
    frames = slice(first, last + 1)
    ego = EgoTrack(**{name: getattr(log.ego, name)[frames] for name in EgoTrack.__dataclass_fields__})
    agents = _rows_in(log.agents, first, last)
    lights = _rows_in(log.traffic_lights, first, last)
    tags = tuple(sorted({kind for frame, kind in log.tags if first <= frame <= last}))
    meta = ScenarioMeta(
        scenario_id=log.lidar_pc_tokens[first], source="nuplan", log_name=log.logfile, location=log.location,
        map_name=log.map_name, map_version=map_version, start_timestamp_us=int(ego.timestamp_us[0]),
        end_timestamp_us=int(ego.timestamp_us[-1]), num_frames=len(ego), frame_interval_us=frame_interval_us(log.ego.timestamp_us),
        scenario_type=window.scenario_type, tags=tags, split=split,
    )
    features = map_index.features_near(ego.x_world_m, ego.y_world_m, spec.map_margin_m, frame_rotation_rad)
    if not features:  # a real log drives on its map: an empty selection means a wrong map or CRS
        min_x, min_y, max_x, max_y = map_index.bounds_world_m
        where = "inside" if (ego.x_world_m.max() >= min_x and ego.x_world_m.min() <= max_x
                             and ego.y_world_m.max() >= min_y and ego.y_world_m.min() <= max_y) else "outside"
        raise SourceError(
            f"{log.path}: window at frame {first}: no map feature within {spec.map_margin_m:g} m of the ego path "
            f"(x {ego.x_world_m.min():.1f}..{ego.x_world_m.max():.1f}, y {ego.y_world_m.min():.1f}.."
            f"{ego.y_world_m.max():.1f}), which lies {where} the extent of {map_index.path} "
            f"(x {min_x:.1f}..{max_x:.1f}, y {min_y:.1f}..{max_y:.1f}, EPSG:{map_index.epsg}); "
            "is it the log's map, in the log's coordinate system?")
    scenario = Scenario(meta, ego, agents, features, lights)
    try:
        scenario.validate()
    except ScenarioError as exc:  # name the log it came from
        raise SourceError(f"{log.path}: window at frame {first}: {exc}") from None
    return scenario


def _rows_in(table: AgentTracks | TrafficLights, first: int, last: int):
    """The rows of frames [first, last], frame_index shifted to start at 0."""
    keep = (table.frame_index >= first) & (table.frame_index <= last)
    columns = {name: getattr(table, name)[keep] for name in type(table).__dataclass_fields__}
    columns["frame_index"] = (columns["frame_index"] - first).astype(np.int32)
    return type(table)(**columns)

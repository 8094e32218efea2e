"""Scenario windows from a nuPlan log, chosen the way nuPlan's scenario builder chooses them (`cut_windows`,
docs/nuplan.md "Scenario windows"), and the `Scenario` of a window (`scenario_from_window`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, TypeVar

import numpy as np

from tiwm_data.core.checks import require_number
from tiwm_data.core.constants import FRAME_INTERVAL_US, MAP_MARGIN_M, Split
from tiwm_data.core.errors import ConfigError, ScenarioError, SourceError
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, Scenario, ScenarioMeta, TrafficLights
from tiwm_data.nuplan.logs import LogContents
from tiwm_data.nuplan.maps import MapIndex

#: How windows are chosen: as nuPlan's scenario builder does, or tiwm's non-overlapping windows.
Selection: TypeAlias = Literal["nuplan", "tiwm"]
#: Each selection's (history_s, duration_s) defaults.
SELECTIONS: Final[dict[Selection, tuple[float, float]]] = {"nuplan": (3.0, 15.0), "tiwm": (1.5, 12.0)}


@dataclass(frozen=True)
class WindowSpec:
    """How windows are chosen (docs/nuplan.md, "Scenario windows"). Frozen; validated on construction.

    "nuplan" offers the tagged lidar_pcs of the log's scenes ranked 3 .. count-2 by name, the largest type
    by name per lidar_pc, each window `history_s` before the tag and `duration_s` long by timestamp (cut
    short at the log's ends), overlapping allowed. "tiwm" takes every tag in frame order, a window
    `history_s` before it and `duration_s` long in frames, inside the log, and drops a window that
    overlaps the previous kept one.

    Attributes:
        selection: one of SELECTIONS.
        history_s: time before the tagged lidar_pc (None: the selection's default).
        duration_s: window length, first to last frame (None: the selection's default).
        scenario_types: keep only tags of these types (None: all).
        min_interval_s: "nuplan" only: nuPlan's timestamp_threshold_s (None: every tagged lidar_pc).
        map_margin_m: map features within this distance of the ego path go into the scenario.
    """

    selection: Selection = "nuplan"
    history_s: float | None = None
    duration_s: float | None = None
    scenario_types: tuple[str, ...] | None = None
    min_interval_s: float | None = None
    map_margin_m: float = MAP_MARGIN_M

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ConfigError(f"WindowSpec.selection: must be one of {sorted(SELECTIONS)}, got {self.selection!r}")
        for name in ("history_s", "duration_s", "min_interval_s", "map_margin_m"):
            value = getattr(self, name)
            if value is None and name != "map_margin_m":
                continue
            require_number(f"WindowSpec.{name}", value)
        if self.min_interval_s is not None and self.selection != "nuplan":
            raise ConfigError("WindowSpec.min_interval_s: only the 'nuplan' selection has it (tiwm windows never "
                              "overlap)")
        if self.history > self.duration:
            raise ConfigError(f"WindowSpec.history_s: {self.history} exceeds duration_s {self.duration}")

    @property
    def history(self) -> float:
        """history_s, or the selection's default."""
        return SELECTIONS[self.selection][0] if self.history_s is None else float(self.history_s)

    @property
    def duration(self) -> float:
        """duration_s, or the selection's default."""
        return SELECTIONS[self.selection][1] if self.duration_s is None else float(self.duration_s)


_Rows = TypeVar("_Rows", AgentTracks, TrafficLights)


@dataclass(frozen=True)
class Window:
    """Frames [first_frame, last_frame] of a log and the tag (at `tag_frame`) that made them a scenario."""

    first_frame: int
    last_frame: int
    scenario_type: str
    tag_frame: int


def frame_interval_us(timestamp_us: np.ndarray) -> int:
    """The lidar_pc period of a log (median spacing; nuPlan logs are 20 Hz)."""
    if len(timestamp_us) < 2:
        return FRAME_INTERVAL_US
    return int(np.median(np.diff(timestamp_us)))


def cut_windows(timestamp_us: np.ndarray, tags: list[tuple[int, str]], offered: np.ndarray,
                spec: WindowSpec = WindowSpec()) -> list[Window]:
    """A log's scenario windows in tag order, by `spec.selection` (see `WindowSpec`).

    Args:
        timestamp_us: int64 (F,) the log's lidar_pc timestamps (`LogContents.ego.timestamp_us`).
        tags: (frame, type) sorted by frame, then type (`LogContents.tags`).
        offered: bool (F,) frames nuPlan's scene filter offers as scenarios (`LogContents.offered`).
    """
    wanted = [(f, kind) for f, kind in tags if spec.scenario_types is None or kind in spec.scenario_types]
    if spec.selection == "tiwm":
        return _tiwm_windows(timestamp_us, wanted, spec)
    largest: dict[int, str] = {}
    for frame, kind in wanted:
        if offered[frame] and kind > largest.get(frame, ""):  # Python compares code points: SQLite's BINARY order
            largest[frame] = kind
    history_us, duration_us = round(spec.history * 1e6), round(spec.duration * 1e6)
    next_allowed_us: dict[str, int] = {}
    windows: list[Window] = []
    for frame in sorted(largest):
        kind, tag_us = largest[frame], int(timestamp_us[frame])
        if spec.min_interval_s is not None:
            if tag_us < next_allowed_us.get(kind, tag_us):
                continue
            next_allowed_us[kind] = tag_us + round(spec.min_interval_s * 1e6)
        start_us = tag_us - history_us
        first = int(np.searchsorted(timestamp_us, start_us, side="left"))
        last = int(np.searchsorted(timestamp_us, start_us + duration_us, side="right")) - 1
        windows.append(Window(first, last, kind, frame))
    return windows


def _tiwm_windows(timestamp_us: np.ndarray, tags: list[tuple[int, str]], spec: WindowSpec) -> list[Window]:
    interval_us = frame_interval_us(timestamp_us)
    history = round(spec.history * 1e6 / interval_us)
    length = round(spec.duration * 1e6 / interval_us)
    windows: list[Window] = []
    for frame, kind in tags:
        first, last = frame - history, frame - history + length
        if first < 0 or last >= len(timestamp_us) or (windows and first <= windows[-1].last_frame):
            continue
        windows.append(Window(first, last, kind, frame))
    return windows


def scenario_from_window(log: LogContents, window: Window, map_index: MapIndex, *, split: Split,
                         map_version: str, spec: WindowSpec = WindowSpec(),
                         frame_rotation_rad: float = 0.0) -> Scenario:
    """The Scenario of one window: ego, agents and lights re-indexed from the window's first frame.

    Its id is the token of the tagged lidar_pc, its type the tag that made it, its tags every type tagged
    inside the window; its map features are those near the ego path (`MapIndex.features_near`).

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
        scenario_id=log.lidar_pc_tokens[window.tag_frame], source="nuplan", log_name=log.logfile, location=log.location,
        map_name=log.map_name, map_version=map_version, start_timestamp_us=int(ego.timestamp_us[0]),
        end_timestamp_us=int(ego.timestamp_us[-1]), num_frames=len(ego),
        frame_interval_us=frame_interval_us(log.ego.timestamp_us),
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


def _rows_in(table: _Rows, first: int, last: int) -> _Rows:
    """The rows of frames [first, last], frame_index shifted to start at 0."""
    keep = (table.frame_index >= first) & (table.frame_index <= last)
    columns = {name: getattr(table, name)[keep] for name in type(table).__dataclass_fields__}
    columns["frame_index"] = (columns["frame_index"] - first).astype(np.int32)
    return type(table)(**columns)

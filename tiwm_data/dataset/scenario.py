"""The in-memory scenario: one time window of a log, the same type for every source.

Frames: `world` is the map frame in metres; `body` the vehicle frame at the rear axle, x forward, y
left; angles in radians, counter-clockwise from +x, wrapped to (-pi, pi]. Tracks are struct-of-arrays;
an agent not observed in a frame has no row there (no sentinel values).
"""

from __future__ import annotations

from collections.abc import Sequence, Set
from dataclasses import dataclass, field, fields

import numpy as np

from tiwm_data.core.constants import (
    AGENT_CATEGORIES,
    INTERSECTION_TYPES,
    MAP_LAYERS,
    POLYGON_LAYERS,
    SOURCES,
    SPLITS,
    STOP_LINE_TYPES,
    TRAFFIC_LIGHT_STATUSES,
    TURN_TYPES,
    SourceName,
    Split,
)
from tiwm_data.core.errors import ScenarioError


@dataclass(frozen=True)
class ScenarioMeta:
    """Identity and context of a scenario (one row of the `scenarios` table).

    Attributes:
        scenario_id: unique token; ids sort in build order.
        source: "synthetic" or "nuplan".
        log_name: the log the window was cut from.
        location: nuPlan `log.location` (e.g. "las_vegas"); "synthetic" for generated cities.
        map_name: map directory name (nuPlan `log.map_version`, e.g. "us-nv-las-vegas-strip").
        map_version: map version directory (e.g. "9.15.1915").
        start_timestamp_us: timestamp of frame 0.
        end_timestamp_us: timestamp of the last frame.
        num_frames: number of ego frames.
        frame_interval_us: time between frames (50 000 at 20 Hz).
        scenario_type: nuPlan scenario type name, or "unknown".
        tags: every scenario type that fires inside the window, sorted.
        split: "train" or "val".
        seed: generator seed (synthetic only).
        preset: generator preset (synthetic only).
    """

    scenario_id: str
    source: SourceName
    log_name: str
    location: str
    map_name: str
    map_version: str
    start_timestamp_us: int
    end_timestamp_us: int
    num_frames: int
    frame_interval_us: int
    scenario_type: str
    tags: tuple[str, ...]
    split: Split
    seed: int | None = None
    preset: str | None = None

    def validate(self) -> None:
        where = f"scenario {self.scenario_id!r}"
        if not self.scenario_id:
            raise ScenarioError("scenario_id: must be a non-empty string")
        if self.source not in SOURCES:
            raise ScenarioError(f"{where}: source {self.source!r} is not one of {SOURCES}")
        if self.split not in SPLITS:
            raise ScenarioError(f"{where}: split {self.split!r} is not one of {SPLITS}")
        if self.num_frames < 1:
            raise ScenarioError(f"{where}: num_frames must be >= 1, got {self.num_frames}")
        if self.frame_interval_us <= 0:
            raise ScenarioError(f"{where}: frame_interval_us must be > 0")
        expected_end = self.start_timestamp_us + (self.num_frames - 1) * self.frame_interval_us
        if self.end_timestamp_us != expected_end:
            raise ScenarioError(
                f"{where}: end_timestamp_us {self.end_timestamp_us} != start + (num_frames-1)*interval"
                f" = {expected_end}"
            )
        if tuple(sorted(set(self.tags))) != self.tags:
            raise ScenarioError(f"{where}: tags must be sorted and unique, got {self.tags}")


def _check_same_length(obj: object, where: str) -> int:
    lengths = {f.name: len(getattr(obj, f.name)) for f in fields(obj)}  # type: ignore[arg-type]
    if len(set(lengths.values())) > 1:
        raise ScenarioError(f"{where}: fields have different lengths {lengths}")
    return next(iter(lengths.values()))


def _check_finite(obj: object, names: tuple[str, ...], where: str) -> None:
    for name in names:
        values = getattr(obj, name)
        if not np.all(np.isfinite(values)):
            bad = int(np.flatnonzero(~np.isfinite(values))[0])
            raise ScenarioError(f"{where}: field {name} is not finite at row {bad}")


def _check_wrapped(values: np.ndarray, name: str, where: str) -> None:
    bad = np.flatnonzero((values <= -np.pi) | (values > np.pi))
    if bad.size:
        raise ScenarioError(
            f"{where}: field {name} must lie in (-pi, pi], row {int(bad[0])} is {values[bad[0]]!r}"
        )


@dataclass(frozen=True)
class EgoTrack:
    """Ego rear-axle states, one row per frame. Every field has shape (num_frames,).

    Attributes:
        timestamp_us: int64 µs, strictly increasing.
        x_world_m, y_world_m: rear-axle position, world frame.
        heading_world_rad: heading in the world frame.
        vx_body_mps, vy_body_mps: rear-axle velocity in the body frame (nuPlan ego_pose vx, vy).
        ax_body_mps2, ay_body_mps2: rear-axle acceleration in the body frame.
        yaw_rate_radps: heading rate (nuPlan angular_rate_z).
    """

    timestamp_us: np.ndarray
    x_world_m: np.ndarray
    y_world_m: np.ndarray
    heading_world_rad: np.ndarray
    vx_body_mps: np.ndarray
    vy_body_mps: np.ndarray
    ax_body_mps2: np.ndarray
    ay_body_mps2: np.ndarray
    yaw_rate_radps: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamp_us)

    def validate(self, where: str = "ego") -> None:
        _check_same_length(self, where)
        if self.timestamp_us.dtype != np.int64:
            raise ScenarioError(f"{where}: timestamp_us must be int64, got {self.timestamp_us.dtype}")
        if np.any(np.diff(self.timestamp_us) <= 0):
            raise ScenarioError(f"{where}: timestamp_us must be strictly increasing")
        floats = tuple(f.name for f in fields(self) if f.name != "timestamp_us")
        _check_finite(self, floats, where)
        _check_wrapped(self.heading_world_rad, "heading_world_rad", where)


@dataclass(frozen=True)
class AgentTracks:
    """Observed agent boxes, one row per (frame, track), sorted by frame then track_token.

    Every field has shape (num_rows,).

    Attributes:
        frame_index: int32 index into the scenario's ego frames.
        track_token: object array of str, stable for an agent across frames.
        category: object array of str, one of AGENT_CATEGORIES.
        x_world_m, y_world_m: box centre, world frame.
        heading_world_rad: box heading, world frame.
        length_m, width_m: box size (> 0).
        vx_world_mps, vy_world_mps: velocity in the world frame (as nuPlan's lidar_box).
    """

    frame_index: np.ndarray
    track_token: np.ndarray
    category: np.ndarray
    x_world_m: np.ndarray
    y_world_m: np.ndarray
    heading_world_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    vx_world_mps: np.ndarray
    vy_world_mps: np.ndarray

    def __len__(self) -> int:
        return len(self.frame_index)

    @classmethod
    def empty(cls) -> AgentTracks:
        f64 = np.zeros(0, np.float64)
        obj = np.zeros(0, object)
        return cls(np.zeros(0, np.int32), obj, obj.copy(), *(f64.copy() for _ in range(7)))

    def validate(self, num_frames: int, where: str = "agents") -> None:
        n = _check_same_length(self, where)
        if n == 0:
            return
        if self.frame_index.dtype != np.int32:
            raise ScenarioError(f"{where}: frame_index must be int32, got {self.frame_index.dtype}")
        if self.frame_index.min() < 0 or self.frame_index.max() >= num_frames:
            raise ScenarioError(f"{where}: frame_index outside [0, {num_frames})")
        order = np.lexsort((self.track_token.astype(str), self.frame_index))
        if np.any(order != np.arange(n)):
            raise ScenarioError(f"{where}: rows must be sorted by frame_index, then track_token")
        keys = np.char.add(self.frame_index.astype(str), np.char.add(":", self.track_token.astype(str)))
        if len(np.unique(keys)) != n:
            raise ScenarioError(f"{where}: a track appears twice in one frame")
        unknown = set(np.unique(self.category.astype(str))) - set(AGENT_CATEGORIES)
        if unknown:
            raise ScenarioError(f"{where}: category has unknown values {sorted(unknown)}")
        floats = ("x_world_m", "y_world_m", "heading_world_rad", "length_m", "width_m",
                  "vx_world_mps", "vy_world_mps")
        _check_finite(self, floats, where)
        _check_wrapped(self.heading_world_rad, "heading_world_rad", where)
        for name in ("length_m", "width_m"):
            if np.any(getattr(self, name) <= 0):
                raise ScenarioError(f"{where}: field {name} must be > 0")


@dataclass(frozen=True)
class MapFeature:
    """One map object near the scenario.

    Geometry: `coords_world_m` is (n, 2) float64 in the world frame. Polygons (LANE,
    LANE_CONNECTOR, INTERSECTION, STOP_LINE, CROSSWALK) store their exterior ring without repeating
    the first vertex (n >= 3); BASELINE_PATH stores its polyline in driving direction (n >= 2).
    Links that do not apply to a layer are None.

    Attributes:
        feature_id: id unique within the layer of one map (nuPlan fid as text).
        layer: one of MAP_LAYERS.
        coords_world_m: vertices, see above.
        lane_id: BASELINE_PATH -> its LANE; STOP_LINE -> the lane it stops.
        lane_connector_id: BASELINE_PATH -> its LANE_CONNECTOR. A baseline path names exactly one of the
            two, as nuPlan's baseline_paths.lane_fid / lane_connector_fid: lane and connector ids are
            separate id spaces and may be equal.
        roadblock_id: LANE -> lane group; LANE_CONNECTOR -> lane-group connector.
        lane_index: LANE -> 0 for the leftmost lane of its roadblock.
        exit_lane_id: LANE_CONNECTOR -> the lane it leaves, upstream (nuPlan's exit_lane_fid).
        entry_lane_id: LANE_CONNECTOR -> the lane it enters, downstream (nuPlan's entry_lane_fid).
        intersection_id: LANE_CONNECTOR -> its INTERSECTION.
        turn_type: LANE_CONNECTOR -> one of TURN_TYPES.
        stop_line_type: STOP_LINE -> one of STOP_LINE_TYPES.
        intersection_type: INTERSECTION -> one of INTERSECTION_TYPES.
        speed_limit_mps: LANE, LANE_CONNECTOR.
        has_traffic_light: LANE_CONNECTOR -> whether a signal controls it.
    """

    feature_id: str
    layer: str
    coords_world_m: np.ndarray
    lane_id: str | None = None
    lane_connector_id: str | None = None
    roadblock_id: str | None = None
    lane_index: int | None = None
    entry_lane_id: str | None = None
    exit_lane_id: str | None = None
    intersection_id: str | None = None
    turn_type: str | None = None
    stop_line_type: str | None = None
    intersection_type: str | None = None
    speed_limit_mps: float | None = None
    has_traffic_light: bool | None = None

    def validate(self, where: str = "map_features") -> None:
        where = f"{where}: feature {self.layer}/{self.feature_id}"
        if self.layer not in MAP_LAYERS:
            raise ScenarioError(f"{where}: layer {self.layer!r} is not one of {MAP_LAYERS}")
        coords = self.coords_world_m
        if coords.ndim != 2 or coords.shape[1] != 2 or coords.dtype != np.float64:
            raise ScenarioError(f"{where}: coords_world_m must be (n, 2) float64, got {coords.shape}")
        min_vertices = 3 if self.layer in POLYGON_LAYERS else 2
        if len(coords) < min_vertices:
            raise ScenarioError(f"{where}: needs >= {min_vertices} vertices, got {len(coords)}")
        if not np.all(np.isfinite(coords)):
            raise ScenarioError(f"{where}: coords_world_m is not finite")
        for name, allowed in (("turn_type", TURN_TYPES), ("stop_line_type", STOP_LINE_TYPES),
                              ("intersection_type", INTERSECTION_TYPES)):
            value = getattr(self, name)
            if value is not None and value not in allowed:
                raise ScenarioError(f"{where}: {name} {value!r} is not one of {allowed}")
        if self.layer == "BASELINE_PATH" and self.lane_id is not None and self.lane_connector_id is not None:
            raise ScenarioError(f"{where}: a baseline path names a lane or a lane connector, not both")

    def baseline_owner(self) -> tuple[str, str] | None:
        """(layer, feature_id) of the LANE or LANE_CONNECTOR this BASELINE_PATH belongs to; None if it names none."""
        if self.lane_id is not None:
            return ("LANE", self.lane_id)
        if self.lane_connector_id is not None:
            return ("LANE_CONNECTOR", self.lane_connector_id)
        return None


def with_linked_lanes(features: Sequence[MapFeature], near: Set[tuple[str, str]]) -> list[MapFeature]:
    """The features whose (layer, feature_id) is in `near`, plus what their links bring: a near LANE or
    LANE_CONNECTOR brings its baseline path and a near baseline path its lane or connector, so a lane
    and its centreline travel together. Links are the baseline's lane_id / lane_connector_id (nuPlan's
    lane_fid / lane_connector_fid), never equal ids. Keeps the order of `features`."""
    linked: set[tuple[str, str]] = set()
    for f in features:
        owner = f.baseline_owner() if f.layer == "BASELINE_PATH" else None
        if owner is None:
            continue
        if (f.layer, f.feature_id) in near:
            linked.add(owner)
        if owner in near:
            linked.add((f.layer, f.feature_id))
    return [f for f in features if (f.layer, f.feature_id) in near or (f.layer, f.feature_id) in linked]


@dataclass(frozen=True)
class TrafficLights:
    """Signal states, one row per (frame, lane connector), sorted by frame then connector id.

    Attributes:
        frame_index: int32, (num_rows,).
        lane_connector_id: object array of str, (num_rows,); a LANE_CONNECTOR feature_id.
        status: object array of str, (num_rows,); one of TRAFFIC_LIGHT_STATUSES.
    """

    frame_index: np.ndarray
    lane_connector_id: np.ndarray
    status: np.ndarray

    def __len__(self) -> int:
        return len(self.frame_index)

    @classmethod
    def empty(cls) -> TrafficLights:
        return cls(np.zeros(0, np.int32), np.zeros(0, object), np.zeros(0, object))

    def validate(self, num_frames: int, where: str = "traffic_lights") -> None:
        n = _check_same_length(self, where)
        if n == 0:
            return
        if self.frame_index.min() < 0 or self.frame_index.max() >= num_frames:
            raise ScenarioError(f"{where}: frame_index outside [0, {num_frames})")
        unknown = set(np.unique(self.status.astype(str))) - set(TRAFFIC_LIGHT_STATUSES)
        if unknown:
            raise ScenarioError(f"{where}: status has unknown values {sorted(unknown)}")


@dataclass(frozen=True)
class Scenario:
    """A scenario: metadata, ego track, agents, map features and traffic lights.

    Tracks are struct-of-arrays (one numpy array per field, equal lengths); map features are a tuple
    of small records, because their geometry is ragged and their links depend on the layer. World
    coordinates are UTM for nuPlan and an arbitrary large offset for synthetic cities.
    """

    meta: ScenarioMeta
    ego: EgoTrack
    agents: AgentTracks
    map_features: tuple[MapFeature, ...]
    traffic_lights: TrafficLights = field(default_factory=TrafficLights.empty)

    def validate(self) -> None:
        """Check every invariant of the data model; raises ScenarioError naming the field."""
        self.meta.validate()
        where = f"scenario {self.meta.scenario_id}"
        if len(self.ego) != self.meta.num_frames:
            raise ScenarioError(f"{where}: ego has {len(self.ego)} rows, meta says {self.meta.num_frames}")
        self.ego.validate(f"{where}: ego")
        if int(self.ego.timestamp_us[0]) != self.meta.start_timestamp_us:
            raise ScenarioError(f"{where}: ego timestamp_us[0] != start_timestamp_us")
        if np.any(np.diff(self.ego.timestamp_us) != self.meta.frame_interval_us):
            raise ScenarioError(f"{where}: ego timestamps are not spaced by frame_interval_us")
        self.agents.validate(self.meta.num_frames, f"{where}: agents")
        self.traffic_lights.validate(self.meta.num_frames, f"{where}: traffic_lights")
        seen: set[tuple[str, str]] = set()
        for feature in self.map_features:
            feature.validate(f"{where}: map_features")
            key = (feature.layer, feature.feature_id)
            if key in seen:
                raise ScenarioError(f"{where}: map feature {key} appears twice")
            seen.add(key)

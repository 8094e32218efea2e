"""One synthetic log: build a city, simulate it, mine ego windows, and emit them as Scenarios.

A log depends only on (seed, preset, log_index), never on the dataset size or the worker that
builds it (`_streams`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from typing import Final

import numpy as np
import shapely

from tiwm_data.core.constants import FRAME_INTERVAL_US, MAP_MARGIN_M
from tiwm_data.core.errors import ConfigError
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.scenario import (
    AgentTracks,
    EgoTrack,
    MapFeature,
    Scenario,
    ScenarioMeta,
    TrafficLights,
    with_linked_lanes,
)
from tiwm_data.synthetic.config import SyntheticConfig, WindowAnchor
from tiwm_data.synthetic.network import Network
from tiwm_data.synthetic.network_builder import build_network
from tiwm_data.synthetic.recording import Recording
from tiwm_data.synthetic.signals import STATUS_NAMES
from tiwm_data.synthetic.sim import Simulation
from tiwm_data.synthetic.tagging import EgoSignals, decision_events, scenario_type_and_tags, tag_frames
from tiwm_data.synthetic.vehicles import DT_S

#: Simulated before recording starts, so the city fills with traffic and the signals desynchronise.
WARMUP_S: Final = 12.0
#: Recorded per log: two 12 s windows per ego that stays in the city.
RECORD_S: Final = 26.0
#: Agents farther than this from the ego are not "detected".
AGENT_RADIUS_M: Final = 80.0
#: 2021-07-01T00:00:00Z, when nuPlan's logs were recorded.
LOG_EPOCH_US: Final = 1_625_097_600_000_000
#: Log k starts k hours after LOG_EPOCH_US, so no two logs overlap in time.
LOG_SPACING_US: Final = 3_600_000_000
#: World-frame offset of a city, like UTM coordinates, so absolute positions carry no information.
WORLD_OFFSET_X_M: Final = (3.0e5, 7.0e5)
WORLD_OFFSET_Y_M: Final = (3.9e6, 4.6e6)
#: Decimals kept of world coordinates (1 µm), box sizes and velocities, so shards do not depend
#: on the last bits of trigonometry.
WORLD_DECIMALS: Final = 6
#: `eventful` windows start this many frames (3–9 s, upper bound exclusive) before their event,
#: so the event falls inside several samples' futures.
EVENT_LEAD_FRAMES: Final = (60, 181)
#: Start spacing (frames, 3 s) of the overlapping windows used when the egos yield too few.
EXTRA_WINDOW_STRIDE: Final = 60
#: Radius of the taggers' "near" counts (nuPlan's near_multiple_vehicles), and the speed above
#: which a near vehicle counts as moving.
NEAR_M: Final = 8.0
NEAR_MOVING_MPS: Final = 0.5
#: Object ids of pedestrians and parked cars start here, above every vehicle id.
PEDESTRIAN_ID_BASE: Final = 1 << 28
PARKED_CAR_ID_BASE: Final = 1 << 29


def dataset_prefix(config: SyntheticConfig) -> str:
    """8 hex digits naming (seed, preset); scenario ids are prefix + global index, so they sort."""
    return hashlib.sha256(f"tiwm-synthetic:{config.seed}:{config.preset}".encode()).hexdigest()[:8]


def _streams(config: SyntheticConfig, log_index: int) -> list[np.random.Generator]:
    """The independent generators of log `log_index`: map, traffic, window mining, world placement.

    They are spawned from `SeedSequence(seed, spawn_key=(log_index,))`, so a log does not depend on
    how many logs the dataset has.
    """
    ss = np.random.SeedSequence(config.seed, spawn_key=(log_index,))
    return [np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(4)]


def generate_log(config: SyntheticConfig, log_index: int) -> list[Scenario]:
    """The scenarios of one log, in scenario_id order (may be fewer than scenarios_per_log only
    for the dataset's last log, which is cut to reach num_scenarios exactly)."""
    rng_map, rng_traffic, rng_mining, rng_place = _streams(config, log_index)
    network = build_network(rng_map)
    per_log = config.scenarios_per_log
    sim = Simulation(network, config.behaviour, rng_traffic, num_egos=per_log // 2 + 3)
    warmup = round(WARMUP_S / DT_S)
    window = config.frames_per_scenario
    record = max(round(RECORD_S / DT_S), window + 1)
    rec = sim.run(warmup + record, warmup)
    table = _Table.from_recording(rec, network)
    windows = _choose_windows(table, rec, network, per_log, window, config.behaviour.window_anchor, rng_mining)
    if len(windows) < per_log:
        raise RuntimeError(f"synthetic log {log_index} (seed {config.seed}): only {len(windows)} of "
                           f"{per_log} ego windows; the traffic model lost its egos")
    place = _Placement(rng_place)
    log = _Log(config, log_index, network, rec, table, _map_features(network, sim, place), place, warmup, window)
    first_index = log_index * per_log
    return [_scenario(log, first_index + k, vid, f0)
            for k, (vid, f0) in enumerate(windows[: config.scenarios_in_log(log_index)])]


def map_name_of_log(config: SyntheticConfig, log_index: int) -> str:
    """The map name of log `log_index` (each log has its own city)."""
    return f"synthetic-city-s{config.seed}-l{log_index:05d}"


def city_frame_rotation_rad(config: SyntheticConfig, map_name: str) -> float:
    """The angle that rotates the city of `map_name` into the world frame.

    A scenario's map features were chosen with a box aligned with the city's own axes, so a reader
    that re-selects them from a map file (the nuPlan round trip) needs this angle.

    Raises:
        ConfigError: `map_name` is not a map of this config's seed.
    """
    prefix = f"synthetic-city-s{config.seed}-l"
    index = map_name[len(prefix):]
    if not map_name.startswith(prefix) or not index.isdigit() or map_name_of_log(config, int(index)) != map_name:
        raise ConfigError(f"map_name: {map_name!r} is not a synthetic city of seed {config.seed}")
    return _Placement(_streams(config, int(index))[3]).theta


class _Placement:
    """Local city frame -> world frame: a random rotation and a large UTM-like offset, so that no
    model can learn anything from absolute coordinates or absolute headings."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.theta = float(rng.uniform(-np.pi, np.pi))
        self.offset = np.array([rng.uniform(*WORLD_OFFSET_X_M), rng.uniform(*WORLD_OFFSET_Y_M)])
        c, s = np.cos(self.theta), np.sin(self.theta)
        self.rot = np.array([[c, -s], [s, c]])

    def xy(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.stack([x, y], -1) @ self.rot.T + self.offset
        return np.round(p[..., 0], WORLD_DECIMALS), np.round(p[..., 1], WORLD_DECIMALS)

    def heading(self, h: np.ndarray) -> np.ndarray:
        return np.asarray(wrap_angle_rad(np.asarray(h) + self.theta))

    def coords(self, xy: np.ndarray) -> np.ndarray:
        x, y = self.xy(xy[:, 0], xy[:, 1])
        return np.column_stack([x, y])


@dataclass(frozen=True)
class _Table:
    """The recording as long arrays, one row per (step, vehicle): the step and `Frame`'s columns.
    `ped` is one row per (step, pedestrian): the step, then `Frame.peds`' six columns."""

    step: np.ndarray
    ped: np.ndarray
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

    @classmethod
    def from_recording(cls, rec: Recording, network: Network) -> _Table:
        frames = rec.frames
        step = np.concatenate([np.full(len(f.vid), i, np.int64) for i, f in enumerate(frames)])
        cols = {f.name: np.concatenate([getattr(frame, f.name) for frame in frames])
                for f in fields(cls) if f.name not in ("step", "ped")}
        peds = [np.column_stack([np.full(len(f.peds), i), f.peds]) for i, f in enumerate(frames) if len(f.peds)]
        ped = np.concatenate(peds) if peds else np.zeros((0, 7))
        return cls(step=step, ped=ped, **cols)

    def rows(self, lo: int, hi: int) -> np.ndarray:
        return np.flatnonzero((self.step >= lo) & (self.step < hi))


@dataclass(frozen=True)
class _Log:
    """What the scenarios cut from one log share.

    Attributes:
        features: every map feature of the city in the world frame, with its local geometry.
        warmup: steps simulated before the first recorded one.
        window: frames per scenario.
    """

    config: SyntheticConfig
    log_index: int
    network: Network
    rec: Recording
    table: _Table
    features: list[tuple[shapely.Geometry, MapFeature]]
    place: _Placement
    warmup: int
    window: int


def _ego_rows(table: _Table, vid: int) -> np.ndarray:
    return np.flatnonzero(table.vid == vid)


def _choose_windows(table: _Table, rec: Recording, network: Network, count: int, window: int,
                    anchor: WindowAnchor, rng: np.random.Generator) -> list[tuple[int, int]]:
    """(ego vid, first recorded step) of `count` windows, round-robin over egos."""
    per_ego: list[list[int]] = []
    for vid in rec.ego_vids:
        steps = table.step[_ego_rows(table, vid)]
        if steps.size < window:
            continue
        lo, hi = int(steps[0]), int(steps[-1]) - window + 1  # window start range (inclusive)
        primary: list[int] = []  # non-overlapping windows
        if anchor == "event":
            sig = _signals(table, rec, network, vid, int(steps[0]), int(steps[-1]) + 1)
            for e in rng.permutation(decision_events(sig) + int(steps[0])):
                start = int(e) - int(rng.integers(*EVENT_LEAD_FRAMES))
                if lo <= start <= hi and all(abs(start - s) >= window for s in primary):
                    primary.append(start)
        else:
            start = lo + int(rng.integers(0, (hi - lo) % window + 1))
            while start <= hi:
                primary.append(start)
                start += window
        # windows overlapping by up to 9 s, used only when the egos did not yield enough
        extra = [s for s in range(lo, hi + 1, EXTRA_WINDOW_STRIDE)
                 if all(abs(s - p) >= EXTRA_WINDOW_STRIDE for p in primary)]
        per_ego.append([vid, *primary, *extra])
    chosen: list[tuple[int, int]] = []
    depth = 1
    while len(chosen) < count and any(len(e) > depth for e in per_ego):
        for e in per_ego:
            if len(e) > depth and len(chosen) < count:
                chosen.append((e[0], e[depth]))
        depth += 1
    return chosen


def _signals(table: _Table, rec: Recording, network: Network, vid: int, lo: int, hi: int) -> EgoSignals:
    """Tagger inputs for ego `vid` over recorded steps [lo, hi)."""
    rows = _ego_rows(table, vid)
    rows = rows[(table.step[rows] >= lo) & (table.step[rows] < hi)]
    n = len(rows)
    v = table.speed_mps[rows]
    h = np.unwrap(table.heading_rad[rows])
    yaw_rate = np.gradient(h, DT_S) if n > 1 else np.zeros(n)
    segs = [network.segments[s] for s in table.seg[rows]]
    on_conn = np.array([s.kind == "connector" for s in segs])
    conn_start = np.zeros(n, bool)
    conn_start[1:] = on_conn[1:] & (table.seg[rows][1:] != table.seg[rows][:-1])
    turn = np.array([s.turn_type if s.kind == "connector" else "" for s in segs])
    control = np.array([network.segments[s.from_lane].control if s.kind == "connector" else s.control for s in segs])
    infos = [rec.ego[table.step[r]].get(vid) for r in rows]
    lead_gap = np.array([i.lead_gap_m if i and i.lead_vid >= 0 else np.inf for i in infos])
    obstacle = np.array([i.obstacle if i else 0 for i in infos])
    lc_start = np.array([bool(i and i.lc_started) for i in infos])
    lead_speed, lead_len = np.zeros(n), np.zeros(n)
    near, near_moving, ped_near = np.zeros(n, int), np.zeros(n, int), np.zeros(n, bool)
    for t, r in enumerate(rows):
        step = table.step[r]
        frame = rec.frames[step]
        info = infos[t]
        if info and info.lead_vid >= 0:
            hit = np.flatnonzero(frame.vid == info.lead_vid)
            if hit.size:
                lead_speed[t], lead_len[t] = frame.speed_mps[hit[0]], frame.length_m[hit[0]]
        d = np.hypot(frame.x_m - table.x_m[r], frame.y_m - table.y_m[r])
        close = (d < NEAR_M) & (frame.vid != vid)
        near[t] = int(close.sum())
        near_moving[t] = int((close & (frame.speed_mps > NEAR_MOVING_MPS)).sum())
        if len(frame.peds):
            ped_d = np.hypot(frame.peds[:, 1] - table.x_m[r], frame.peds[:, 2] - table.y_m[r])
            ped_near[t] = bool(np.any(ped_d < NEAR_M))
    return EgoSignals(v, table.accel_mps2[rows], v * yaw_rate, yaw_rate, on_conn, conn_start, turn, control,
                      lead_gap, lead_speed, lead_len, obstacle, lc_start, near, near_moving, ped_near)


def _map_features(network: Network, sim: Simulation, place: _Placement) -> list[tuple[shapely.Geometry, MapFeature]]:
    """Every map feature of the city in the world frame, with its local geometry for proximity."""
    out: list[tuple[shapely.Geometry, MapFeature]] = []
    rbs = network.roadblocks
    signalised = {int(c) for p in sim.junctions.programs.values() for c in p.connectors}
    for seg in network.segments:
        poly = seg.polygon
        ring = np.asarray(poly.exterior.coords)[:-1]
        if seg.kind == "lane":
            out.append((poly, MapFeature(seg.feature_id, "LANE", place.coords(ring),
                                         roadblock_id=rbs[seg.roadblock].feature_id, lane_index=seg.lane_index,
                                         speed_limit_mps=seg.speed_limit_mps)))
        else:
            upstream, downstream = network.segments[seg.from_lane], network.segments[seg.to_lane]
            group = network.connector_groups[(seg.junction, upstream.roadblock, downstream.roadblock)]
            # nuPlan's direction: a connector exits its upstream lane and enters its downstream lane
            out.append((poly, MapFeature(seg.feature_id, "LANE_CONNECTOR", place.coords(ring), roadblock_id=group,
                                         exit_lane_id=upstream.feature_id, entry_lane_id=downstream.feature_id,
                                         intersection_id=network.junctions[seg.junction].feature_id,
                                         turn_type=seg.turn_type, speed_limit_mps=seg.speed_limit_mps,
                                         has_traffic_light=seg.index in signalised)))
        # a baseline path takes its lane's id (an id of our choosing: the link is lane_id / lane_connector_id)
        on_lane = seg.kind == "lane"
        out.append((shapely.LineString(seg.xy), MapFeature(
            seg.feature_id, "BASELINE_PATH", place.coords(seg.xy), lane_id=seg.feature_id if on_lane else None,
            lane_connector_id=None if on_lane else seg.feature_id)))
    for j in network.junctions:
        kind = {"signal": "TRAFFIC_LIGHT", "all_way_stop": "STOP_SIGN", "two_way_stop": "STOP_SIGN"}[j.control]
        assert j.polygon is not None  # every built junction has its box
        ring = np.asarray(j.polygon.exterior.coords)[:-1]
        out.append((j.polygon, MapFeature(j.feature_id, "INTERSECTION", place.coords(ring), intersection_type=kind,
                                          has_traffic_light=j.control == "signal")))
    for sl in network.stop_lines:
        ring = np.asarray(sl.polygon.exterior.coords)[:-1]
        out.append((sl.polygon, MapFeature(sl.feature_id, "STOP_LINE", place.coords(ring),
                                           lane_id=network.segments[sl.lane].feature_id, stop_line_type=sl.stop_type)))
    for cw in network.crosswalks:
        ring = np.asarray(cw.polygon.exterior.coords)[:-1]
        out.append((cw.polygon, MapFeature(cw.feature_id, "CROSSWALK", place.coords(ring))))
    return out


def _scenario(log: _Log, index: int, vid: int, f0: int) -> Scenario:
    """Scenario `index` of the dataset: ego `vid`'s window starting at recorded step f0."""
    config, log_index, table, place, window = log.config, log.log_index, log.table, log.place, log.window
    rows = _ego_rows(table, vid)
    rows = rows[(table.step[rows] >= f0) & (table.step[rows] < f0 + window)]
    ex, ey, eh = table.x_m[rows], table.y_m[rows], table.heading_rad[rows]
    v, a, yaw_rate = table.speed_mps[rows], table.accel_mps2[rows], table.yaw_rate_rps[rows]
    log_start_us = LOG_EPOCH_US + log_index * LOG_SPACING_US
    timestamps = log_start_us + (log.warmup + f0 + np.arange(window, dtype=np.int64)) * FRAME_INTERVAL_US
    wx, wy = place.xy(ex, ey)
    ego = EgoTrack(timestamps.astype(np.int64), wx, wy, place.heading(eh),
                   # rear-axle states as nuPlan's ego_pose: a rear axle does not slip, so its velocity lies
                   # along the heading and its lateral acceleration is speed times yaw rate
                   v.copy(), np.zeros(window), a.copy(), v * yaw_rate, yaw_rate.copy())
    agents = _agents(log, vid, f0, ex, ey)
    sig = _signals(table, log.rec, log.network, vid, f0, f0 + window)
    scenario_type, tags = scenario_type_and_tags(tag_frames(sig))
    # map features near the ego path
    box = shapely.box(ex.min() - MAP_MARGIN_M, ey.min() - MAP_MARGIN_M,
                      ex.max() + MAP_MARGIN_M, ey.max() + MAP_MARGIN_M)
    near = {(f.layer, f.feature_id) for geom, f in log.features if geom.intersects(box)}
    # a lane and its baseline path travel together, as in nuPlan's map (one may reach the box alone)
    chosen = with_linked_lanes([f for _, f in log.features], near)
    chosen.sort(key=lambda f: (f.layer, f.feature_id))
    conns = sorted({f.feature_id for f in chosen if f.layer == "LANE_CONNECTOR" and f.has_traffic_light}, key=int)
    by_id = {s.feature_id: s.index for s in log.network.segments if s.kind == "connector"}
    tl_frame, tl_conn, tl_status = [], [], []
    for fid in conns:
        status = log.rec.signal_status[by_id[fid]][f0:f0 + window]
        tl_frame.append(np.arange(window, dtype=np.int32))
        tl_conn.append(np.full(window, fid, object))
        tl_status.append(np.array(STATUS_NAMES, object)[status])
    if conns:
        frame = np.concatenate(tl_frame)
        order = np.lexsort((np.concatenate(tl_conn).astype(str), frame))
        lights = TrafficLights(frame[order], np.concatenate(tl_conn)[order], np.concatenate(tl_status)[order])
    else:
        lights = TrafficLights.empty()
    scenario_id = f"{dataset_prefix(config)}{index:08x}"
    meta = ScenarioMeta(
        scenario_id=scenario_id, source="synthetic",
        log_name=f"synthetic_{config.preset}_s{config.seed}_l{log_index:05d}", location="synthetic",
        map_name=map_name_of_log(config, log_index), map_version="1.0",
        start_timestamp_us=int(timestamps[0]), end_timestamp_us=int(timestamps[-1]), num_frames=window,
        frame_interval_us=FRAME_INTERVAL_US, scenario_type=scenario_type, tags=tags,
        split=config.split_of_log(log_index), seed=config.seed, preset=config.preset)
    return Scenario(meta, ego, agents, tuple(chosen), lights)


def _agents(log: _Log, ego_vid: int, f0: int, ex: np.ndarray, ey: np.ndarray) -> AgentTracks:
    """Vehicles, pedestrians and parked cars within AGENT_RADIUS_M of the ego, per frame of the
    window starting at recorded step f0; `ex`, `ey` (window,) are the ego's rear-axle positions."""
    table, window = log.table, log.window
    prefix = dataset_prefix(log.config)
    token_base = int(hashlib.sha256(f"{prefix}:{log.log_index}".encode()).hexdigest()[:8], 16) << 32
    parts = []
    rows = table.rows(f0, f0 + window)
    rows = rows[table.vid[rows] != ego_vid]
    frame = table.step[rows] - f0
    c = table.length_m[rows] / 2 - table.rear_m[rows]
    h = table.heading_rad[rows]
    # a vehicle is logged at its box centre, whose velocity is the rear axle's plus the body's rotation
    parts.append((frame, table.vid[rows], np.zeros(len(rows), int), table.x_m[rows] + c * np.cos(h),
                  table.y_m[rows] + c * np.sin(h), h, table.length_m[rows], table.width_m[rows],
                  table.speed_mps[rows], table.yaw_rate_rps[rows] * c))
    ped = table.ped[(table.ped[:, 0] >= f0) & (table.ped[:, 0] < f0 + window)]
    if len(ped):
        parts.append((ped[:, 0].astype(np.int64) - f0, ped[:, 1].astype(np.int64) + PEDESTRIAN_ID_BASE,
                      np.ones(len(ped), int),
                      ped[:, 2], ped[:, 3], ped[:, 4], ped[:, 6], ped[:, 6], ped[:, 5], np.zeros(len(ped))))
    cars = log.network.parked_cars
    if cars:
        n = len(cars)
        frames = np.repeat(np.arange(window), n)
        idx = np.tile(np.arange(n), window)
        arr = np.array([[p.x_m, p.y_m, p.heading_rad, p.length_m, p.width_m] for p in cars])
        parts.append((frames, idx + PARKED_CAR_ID_BASE, np.zeros(len(idx), int), arr[idx, 0], arr[idx, 1], arr[idx, 2],
                      arr[idx, 3], arr[idx, 4], np.zeros(len(idx)), np.zeros(len(idx))))
    frame, oid, cat, x, y, h, length, width, v_long, v_lat = (
        np.concatenate(col) for col in zip(*parts, strict=True))
    near = np.hypot(x - ex[frame], y - ey[frame]) <= AGENT_RADIUS_M
    frame, oid, cat, x, y, h, length, width, v_long, v_lat = (
        col[near] for col in (frame, oid, cat, x, y, h, length, width, v_long, v_lat))
    tokens = np.array([f"{token_base + int(o):016x}" for o in oid], object)
    order = np.lexsort((tokens.astype(str), frame))
    wx, wy = log.place.xy(x[order], y[order])
    wh = log.place.heading(h[order])
    v_long, v_lat = v_long[order], v_lat[order]
    vx, vy = v_long * np.cos(wh) - v_lat * np.sin(wh), v_long * np.sin(wh) + v_lat * np.cos(wh)
    categories = np.array(["vehicle", "pedestrian"], object)[cat[order]]
    return AgentTracks(frame[order].astype(np.int32), tokens[order], categories, wx, wy, wh,
                       np.round(length[order], WORLD_DECIMALS), np.round(width[order], WORLD_DECIMALS),
                       np.round(vx, WORLD_DECIMALS), np.round(vy, WORLD_DECIMALS))

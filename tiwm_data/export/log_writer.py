"""Write one scenario window as a nuPlan log database, which `tiwm_data.nuplan.logs` reads back (the
conventions an exported log follows are in docs/nuplan.md, "Exports")."""

from __future__ import annotations

import hashlib
import pickle
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from tiwm_data.core.constants import AGENT_CATEGORIES
from tiwm_data.core.errors import SourceError
from tiwm_data.dataset.scenario import AgentTracks, Scenario
from tiwm_data.export.lane_graph import route_roadblock_ids
from tiwm_data.nuplan.db_schema import TOKEN_BYTES, create_tables
from tiwm_data.nuplan.logs import LIDAR_CHANNEL
from tiwm_data.storage.writer import atomic_sqlite_file

# The lidar's pose in the ego frame, pickled as the devkit unpickles it (np.array(translation),
# Quaternion(rotation) in get_sensor_transform_matrix_for_sensor_data_token_from_db): the identity,
# since an export has no point clouds. Protocol 4 fixed so that exports stay byte-identical.
_LIDAR_TRANSLATION: Final[bytes] = pickle.dumps([0.0, 0.0, 0.0], protocol=4)
_LIDAR_ROTATION: Final[bytes] = pickle.dumps([1.0, 0.0, 0.0, 0.0], protocol=4)
#: Box heights are not in the scenario model; nuPlan needs one per track.
_HEIGHT_M: Final[dict[str, float]] = {"vehicle": 1.8, "pedestrian": 1.7, "bicycle": 1.5}
_DEFAULT_HEIGHT_M: Final[float] = 1.0


def log_file_name(scenario: Scenario) -> str:
    """The logfile (and .db stem) a scenario is exported as."""
    return f"{scenario.meta.log_name}_{scenario.meta.scenario_id}"


def _token(*parts: object) -> bytes:
    """A deterministic 8-byte token for an exported row."""
    return hashlib.sha256(":".join(str(p) for p in parts).encode()).digest()[:TOKEN_BYTES]


def _hex_token(text: str, where: str) -> bytes:
    """A tiwm id that is already a 16-hex-digit nuPlan token, as its 8 bytes."""
    try:
        token = bytes.fromhex(text)
    except ValueError:
        token = b""
    if len(token) != TOKEN_BYTES:
        raise SourceError(f"{where}: {text!r} is not a nuPlan token (16 hex digits)")
    return token


def write_scenario_log(path: str | Path, scenario: Scenario, *, epsg: int = 32611, history_frames: int = 30) -> Path:
    """Write `scenario` as a nuPlan log database at `path` (atomically: never a partial file).

    Args:
        path: the .db to write (its directory must exist).
        scenario: the window to export; its id and track tokens must be 16-hex-digit tokens.
        epsg: the map's projected CRS, stored in every ego_pose row as nuPlan does.
        history_frames: frames before the first anchor, where the scenario type is tagged (clamped to n - 3:
            the tag must lie in the scene nuPlan offers).

    Raises:
        SourceError: an id that is not a nuPlan token, or a window shorter than 5 frames.
        OutputDirError: the file cannot be written.
    """
    path = Path(path)
    meta, agents, lights = scenario.meta, scenario.agents, scenario.traffic_lights
    where = f"scenario {meta.scenario_id}"
    n = len(scenario.ego)
    if n < 5:
        raise SourceError(f"{where}: {n} frames; a log needs at least 5 (five scenes)")
    tokens = _LogTokens.of(scenario, min(history_frames, n - 3), where)
    lidar_pc = tokens.lidar_pc

    with atomic_sqlite_file(path) as connection:
        create_tables(connection)
        connection.execute("BEGIN")
        _insert_log(connection, scenario, tokens, epsg)
        _insert_agents(connection, agents, lidar_pc, meta.scenario_id, where)
        connection.executemany(
            "INSERT INTO traffic_light_status VALUES (?, ?, ?, ?)",
            [(_token(meta.scenario_id, "traffic_light", i), lidar_pc[int(f)], int(c), str(s))
             for i, (f, c, s) in enumerate(zip(lights.frame_index, lights.lane_connector_id, lights.status,
                                               strict=True))])
        connection.execute("COMMIT")
    return path


@dataclass(frozen=True)
class _LogTokens:
    """The tokens of one exported log and the five scenes its n frames fall into.

    Attributes:
        log, lidar: the log's and its one lidar's tokens.
        lidar_pc, ego_pose: (n,) one token per frame; lidar_pc[anchor] is the scenario id's own token.
        scenes: the five scenes' tokens; scene_bounds their (first, last) frames.
        scene_of_frame: int (n,) the scene of each frame.
        anchor: the frame the scenario type is tagged at.
    """

    log: bytes
    lidar: bytes
    lidar_pc: list[bytes]
    ego_pose: list[bytes]
    scenes: list[bytes]
    scene_bounds: list[tuple[int, int]]
    scene_of_frame: np.ndarray
    anchor: int

    @classmethod
    def of(cls, scenario: Scenario, anchor: int, where: str) -> _LogTokens:
        sid, n = scenario.meta.scenario_id, len(scenario.ego)
        lidar_pc = [_token(sid, "lidar_pc", i) for i in range(n)]
        lidar_pc[anchor] = _hex_token(sid, f"{where}: scenario_id")  # nuPlan's scenario token
        scene_bounds = [(0, 0), (1, 1), (2, n - 3), (n - 2, n - 2), (n - 1, n - 1)]
        return cls(
            log=_token(sid, "log"), lidar=_token(sid, "lidar"), lidar_pc=lidar_pc,
            ego_pose=[_token(sid, "ego_pose", i) for i in range(n)],
            scenes=[_token(sid, "scene", k) for k in range(len(scene_bounds))], scene_bounds=scene_bounds,
            scene_of_frame=np.repeat(np.arange(len(scene_bounds)), [b - a + 1 for a, b in scene_bounds]),
            anchor=anchor)


def _insert_log(connection: sqlite3.Connection, scenario: Scenario, tokens: _LogTokens, epsg: int) -> None:
    meta, ego = scenario.meta, scenario.ego
    n = len(ego)
    log_token, lidar_pc, ego_pose = tokens.log, tokens.lidar_pc, tokens.ego_pose
    date = np.datetime64(int(meta.start_timestamp_us), "us").astype("datetime64[D]").astype(str).replace("-", ".")
    connection.execute("INSERT INTO log VALUES (?, ?, ?, ?, ?, ?, ?)",
                       (log_token, "tiwm-synthetic-ego", date, int(meta.start_timestamp_us), log_file_name(scenario),
                        meta.location, meta.map_name))
    connection.execute("INSERT INTO lidar VALUES (?, ?, ?, ?, ?, ?)",
                       (tokens.lidar, log_token, LIDAR_CHANNEL, "tiwm", _LIDAR_TRANSLATION, _LIDAR_ROTATION))
    half = ego.heading_world_rad / 2.0
    connection.executemany(
        "INSERT INTO ego_pose VALUES (?, ?, ?, ?, 0.0, ?, 0.0, 0.0, ?, ?, ?, 0.0, ?, ?, 0.0, 0.0, 0.0, ?, ?, ?)",
        [(ego_pose[i], int(ego.timestamp_us[i]), float(ego.x_world_m[i]), float(ego.y_world_m[i]),
          float(np.cos(half[i])), float(np.sin(half[i])), float(ego.vx_body_mps[i]), float(ego.vy_body_mps[i]),
          float(ego.ax_body_mps2[i]), float(ego.ay_body_mps2[i]), float(ego.yaw_rate_radps[i]), epsg, log_token)
         for i in range(n)])
    connection.executemany(
        "INSERT INTO lidar_pc VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        [(lidar_pc[i], lidar_pc[i + 1] if i + 1 < n else None, lidar_pc[i - 1] if i else None, ego_pose[i],
          tokens.lidar, tokens.scenes[int(tokens.scene_of_frame[i])], f"{LIDAR_CHANNEL}/{i:06d}.pcd",
          int(ego.timestamp_us[i]))
         for i in range(n)])
    # the devkit reads the route from the initial lidar_pc's scene, space-separated: every scene gets the window's
    route = " ".join(route_roadblock_ids(scenario.map_features, ego.x_world_m, ego.y_world_m))
    connection.executemany(
        "INSERT INTO scene VALUES (?, ?, ?, ?, ?)",
        [(token, log_token, f"scene-{k:04d}", ego_pose[b], route)
         for k, (token, (_, b)) in enumerate(zip(tokens.scenes, tokens.scene_bounds, strict=True))])
    others = [t for t in meta.tags if t != meta.scenario_type]
    tags = [(tokens.anchor, meta.scenario_type)] + [(n - 1, t) for t in others]
    connection.executemany("INSERT INTO scenario_tag VALUES (?, ?, ?, NULL)",
                           [(_token(meta.scenario_id, "tag", i), lidar_pc[f], t) for i, (f, t) in enumerate(tags)])


def _insert_agents(connection: sqlite3.Connection, agents: AgentTracks, lidar_pc: list[bytes], scenario_id: str,
                   where: str) -> None:
    categories = {name: _token("category", name) for name in AGENT_CATEGORIES}
    connection.executemany("INSERT INTO category VALUES (?, ?, ?)",
                           [(token, name, f"nuPlan category {name}") for name, token in categories.items()])
    tracks: dict[str, tuple[bytes, str, float, float]] = {}
    for i, token in enumerate(agents.track_token):
        if token not in tracks:
            tracks[token] = (_hex_token(token, f"{where}: agents.track_token"), agents.category[i],
                             float(agents.width_m[i]), float(agents.length_m[i]))
    connection.executemany(
        "INSERT INTO track VALUES (?, ?, ?, ?, ?)",
        [(blob, categories[category], width, length, _HEIGHT_M.get(category, _DEFAULT_HEIGHT_M))
         for blob, category, width, length in tracks.values()])
    connection.executemany(
        "INSERT INTO lidar_box VALUES (?, ?, ?, NULL, NULL, ?, ?, 0.0, ?, ?, ?, ?, ?, 0.0, ?, 1.0)",
        [(_token(scenario_id, "lidar_box", i), lidar_pc[int(agents.frame_index[i])], tracks[agents.track_token[i]][0],
          float(agents.x_world_m[i]), float(agents.y_world_m[i]), float(agents.width_m[i]),
          float(agents.length_m[i]), _HEIGHT_M.get(agents.category[i], _DEFAULT_HEIGHT_M),
          float(agents.vx_world_mps[i]), float(agents.vy_world_mps[i]), float(agents.heading_world_rad[i]))
         for i in range(len(agents))])

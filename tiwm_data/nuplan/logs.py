"""nuPlan log databases (docs/nuplan.md): write one scenario window as a log `.db`,
and read a log `.db` back into frames, agents, traffic lights and scenario tags.

Writing (the exporter's conventions, each chosen so that nuPlan's own queries work and our
reader gets the scenario back unchanged):

    one log per scenario window     a nuPlan log is one vehicle's drive; logfile = "<log_name>_<scenario_id>"
    lidar_pc                        one per ego frame (20 Hz); the tagged frame's token is the scenario
                                    id (16 hex digits = nuPlan's 8-byte token), the others are derived
    ego_pose                        rear axle; yaw as the quaternion (cos h/2, 0, 0, sin h/2); body-frame
                                    vx, vy and accelerations; angular_rate_z = yaw rate
    lidar_box / track / category    one box per agent observation, track token = the agent's track token
    traffic_light_status            one row per (frame, lane connector)
    scenario_tag                    the scenario type at the first anchor (t = 1.5 s, the first frame
                                    with a full history); the window's other types on the last frame,
                                    which no scenario query offers (the dataset does not record where
                                    they fire)
    scene                           five scenes, frames [0], [1], [2, n-3], [n-2], [n-1]: nuPlan's
                                    scenario query keeps scenes 3 … n-2 by name only, and the tagged
                                    frame lies in the kept one; roadblock_ids = the window's route
                                    (`lane_graph.route_roadblock_ids`), goal = the scene's last frame
    camera / image                  empty (the devkit's sensor queries join them)

Reading returns the log's frames as arrays (struct of arrays, one row per lidar_pc in timestamp
order) so that a scenario builder can cut windows from them; tokens come back as hex strings.
"""

from __future__ import annotations

import hashlib
import pickle
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from tiwm_data.constants import AGENT_CATEGORIES
from tiwm_data.errors import SourceError
from tiwm_data.geometry import wrap_angle_rad
from tiwm_data.nuplan.db_schema import TOKEN_BYTES, check_schema, check_values, create_tables
from tiwm_data.nuplan.lane_graph import route_roadblock_ids
from tiwm_data.nuplan.sqlite_ro import READ_ERRORS, connect_read_only
from tiwm_data.safe_paths import check_name
from tiwm_data.scenario import AgentTracks, EgoTrack, Scenario, TrafficLights
from tiwm_data.writer import atomic_sqlite_file

__all__ = ["LIDAR_CHANNEL", "LogContents", "log_file_name", "quaternion_yaw_rad", "read_log", "read_log_tags",
           "write_scenario_log"]

#: nuPlan's merged lidar channel: its scenario queries filter lidar_pc by this sensor.
LIDAR_CHANNEL: Final[str] = "MergedPointCloud"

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


def quaternion_yaw_rad(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions as nuPlan computes an ego heading, wrapped to (-pi, pi].

    nuPlan takes `Quaternion(qw, qx, qy, qz).yaw_pitch_roll[0]` (pyquaternion): the quaternion is
    first scaled to unit norm unless its sum of squares is within 1e-14 of 1 (a zero quaternion is
    left as is: yaw 0), then yaw = atan2(2 (w z - x y), 1 - 2 (y^2 + z^2)). Note the minus on x y,
    which is pyquaternion's and not the textbook Z-Y-X yaw (+ x y); the two differ by ~1e-4 rad at a
    few hundredths of a radian of pitch and roll, and agree for the pure-yaw quaternions
    (cos h/2, 0, 0, sin h/2) our exporter writes.
    """
    q = np.stack(np.broadcast_arrays(*(np.asarray(c, dtype=np.float64) for c in (qw, qx, qy, qz))))
    squares = (q * q).sum(axis=0)
    norm = np.sqrt(squares)
    scale = np.where((np.abs(1.0 - squares) >= 1e-14) & (norm > 0), norm, 1.0)
    w, x, y, z = q / scale
    return wrap_angle_rad(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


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
    meta, ego, agents, lights = scenario.meta, scenario.ego, scenario.agents, scenario.traffic_lights
    where = f"scenario {meta.scenario_id}"
    n = len(ego)
    if n < 5:
        raise SourceError(f"{where}: {n} frames; a log needs at least 5 (five scenes)")
    anchor = min(history_frames, n - 3)
    lidar_pc = [_token(meta.scenario_id, "lidar_pc", i) for i in range(n)]
    lidar_pc[anchor] = _hex_token(meta.scenario_id, f"{where}: scenario_id")  # nuPlan's scenario token
    ego_pose = [_token(meta.scenario_id, "ego_pose", i) for i in range(n)]
    log_token, lidar_token = _token(meta.scenario_id, "log"), _token(meta.scenario_id, "lidar")
    scene_bounds = [(0, 0), (1, 1), (2, n - 3), (n - 2, n - 2), (n - 1, n - 1)]
    scenes = [_token(meta.scenario_id, "scene", k) for k in range(len(scene_bounds))]
    scene_of_frame = np.repeat(np.arange(len(scene_bounds)), [b - a + 1 for a, b in scene_bounds])

    with atomic_sqlite_file(path) as connection:
        create_tables(connection)
        connection.execute("BEGIN")
        _insert_log(connection, scenario, log_token, lidar_token, lidar_pc, ego_pose, scenes, scene_bounds,
                    scene_of_frame, epsg, anchor)
        _insert_agents(connection, agents, lidar_pc, meta.scenario_id, where)
        connection.executemany(
            "INSERT INTO traffic_light_status VALUES (?, ?, ?, ?)",
            [(_token(meta.scenario_id, "traffic_light", i), lidar_pc[int(f)], int(c), str(s))
             for i, (f, c, s) in enumerate(zip(lights.frame_index, lights.lane_connector_id, lights.status))])
        connection.execute("COMMIT")
    return path


def _insert_log(connection: sqlite3.Connection, scenario: Scenario, log_token: bytes, lidar_token: bytes,
                lidar_pc: list[bytes], ego_pose: list[bytes], scenes: list[bytes],
                scene_bounds: list[tuple[int, int]], scene_of_frame: np.ndarray, epsg: int,
                anchor: int) -> None:
    meta, ego = scenario.meta, scenario.ego
    n = len(ego)
    date = np.datetime64(int(meta.start_timestamp_us), "us").astype("datetime64[D]").astype(str).replace("-", ".")
    connection.execute("INSERT INTO log VALUES (?, ?, ?, ?, ?, ?, ?)",
                       (log_token, "tiwm-synthetic-ego", date, int(meta.start_timestamp_us), log_file_name(scenario),
                        meta.location, meta.map_name))
    connection.execute("INSERT INTO lidar VALUES (?, ?, ?, ?, ?, ?)",
                       (lidar_token, log_token, LIDAR_CHANNEL, "tiwm", _LIDAR_TRANSLATION, _LIDAR_ROTATION))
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
          lidar_token, scenes[int(scene_of_frame[i])], f"{LIDAR_CHANNEL}/{i:06d}.pcd", int(ego.timestamp_us[i]))
         for i in range(n)])
    # the devkit reads the route from the initial lidar_pc's scene, space-separated: every scene gets the window's
    route = " ".join(route_roadblock_ids(scenario.map_features, ego.x_world_m, ego.y_world_m))
    connection.executemany(
        "INSERT INTO scene VALUES (?, ?, ?, ?, ?)",
        [(token, log_token, f"scene-{k:04d}", ego_pose[b], route)
         for k, (token, (_, b)) in enumerate(zip(scenes, scene_bounds))])
    others = [t for t in meta.tags if t != meta.scenario_type]
    tags = [(anchor, meta.scenario_type)] + [(n - 1, t) for t in others]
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


@dataclass(frozen=True)
class LogContents:
    """One log database, every lidar_pc of the merged-lidar sensor in timestamp order.

    Attributes:
        path: the .db file.
        logfile, location, map_name: from the `log` table (nuPlan's map_version holds the map name).
        lidar_pc_tokens: (F,) hex tokens; scene_names: (F,) name of each frame's scene.
        offered: bool (F,), the frames nuPlan's scenario query offers: those of the log's scenes ranked
            3 .. count-2 by name (`offered_frames`).
        ego: EgoTrack of the F frames (rear axle, yaw from the quaternion).
        agents: AgentTracks, frame_index into the F frames, track tokens as hex.
        traffic_lights: TrafficLights, lane connector ids as text.
        tags: (frame_index, type) of every scenario_tag row, sorted.
    """

    path: Path
    logfile: str
    location: str
    map_name: str
    lidar_pc_tokens: list[str]
    scene_names: list[str]
    offered: np.ndarray
    ego: EgoTrack
    agents: AgentTracks
    traffic_lights: TrafficLights
    tags: list[tuple[int, str]]


def _connect_read_only(path: Path) -> sqlite3.Connection:
    if not path.is_file():
        raise SourceError(f"{path}: no such log database")
    try:
        with open(path, "rb") as handle:
            header = handle.read(16)
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if header != b"SQLite format 3\x00":
        raise SourceError(f"{path}: not an SQLite database")
    connection = None
    try:
        connection = connect_read_only(path)
        problems = [str(row[0]) for row in connection.execute("PRAGMA quick_check")]
    except READ_ERRORS as exc:
        problems = [str(exc)]
    if problems != ["ok"]:
        if connection is not None:
            connection.close()
        raise SourceError(f"{path}: unreadable SQLite database ({problems[0] if problems else 'no quick_check'})")
    return connection


def _with_log(path: str | Path, read, tables: tuple[str, ...] | None = None):
    """`read(connection, path)` on one read-only connection, after the schema and the values of `tables`
    (default: all) are checked; SQLite errors name the file."""
    path = Path(path)
    connection = _connect_read_only(path)
    try:
        check_schema(connection, str(path))
        check_values(connection, str(path), tables)
        return read(connection, path)
    except READ_ERRORS as exc:
        raise SourceError(f"{path}: unreadable SQLite database ({exc})") from None
    finally:
        connection.close()


def read_log(path: str | Path) -> LogContents:
    """Read a nuPlan log database (one read-only connection).

    Raises:
        SourceError: not SQLite, truncated or corrupt, a table or column missing, a NULL, mistyped or
            infinite value in a read column (named with its table, column and row), a logfile or
            map_version that is not a safe file name, no merged lidar, two frames at one timestamp,
            a box of an unknown category (the message names the file).
    """
    return _with_log(path, _read)


def read_log_tags(path: str | Path) -> tuple[np.ndarray, list[tuple[int, str]], np.ndarray]:
    """Only what window cutting needs: int64 (F,) lidar_pc timestamps, the sorted (frame, type) tags
    and the offered frames, as in `read_log` but without ego poses, boxes or lights (cheap, for
    counting windows)."""

    def read(connection: sqlite3.Connection, path: Path) -> tuple[np.ndarray, list[tuple[int, str]], np.ndarray]:
        frames = _merged_lidar_frames(connection, path, "lp.token, lp.timestamp, lp.scene_token", "")
        index_of = {bytes(r[0]): i for i, r in enumerate(frames)}
        return (np.array([r[1] for r in frames], dtype=np.int64), _read_tags(connection, index_of),
                offered_frames(connection, [r[2] for r in frames]))

    return _with_log(path, read, ("lidar_pc", "lidar", "scenario_tag", "scene"))


def offered_frames(connection: sqlite3.Connection, scene_tokens: list[bytes | None]) -> np.ndarray:
    """bool (F,): whether each frame's scene ranks 3 .. count-2 by name among all the log's scenes, the
    scene filter of nuPlan's `get_scenarios_from_db` (ROW_NUMBER() OVER (ORDER BY name), row_num >= 3
    AND row_num < count - 1). A frame outside every scene is not offered."""
    scenes = sorted(((name is not None, str(name or "")), bytes(token))  # SQLite sorts NULL first
                    for token, name in connection.execute("SELECT token, name FROM scene"))
    valid = {token for _, token in scenes[2:len(scenes) - 2]}
    return np.array([token is not None and bytes(token) in valid for token in scene_tokens], dtype=bool)


def _merged_lidar_frames(connection: sqlite3.Connection, path: Path, columns: str, joins: str) -> list:
    """The merged-lidar lidar_pc rows in timestamp order; `columns` start with lp.token, lp.timestamp.
    SourceError if there are none or two share a timestamp."""
    frames = connection.execute(
        f"""SELECT {columns}
            FROM lidar_pc AS lp
            JOIN lidar AS ld ON ld.token = lp.lidar_token
            {joins}
            WHERE ld.channel = ?
            ORDER BY lp.timestamp""", (LIDAR_CHANNEL,)).fetchall()
    if not frames:
        raise SourceError(f"{path}: no lidar_pc of the {LIDAR_CHANNEL} sensor")
    for previous, frame in zip(frames, frames[1:]):
        if frame[1] <= previous[1]:  # frames are cut into windows by time
            raise SourceError(f"{path}: table 'lidar_pc' column 'timestamp': {frame[1]} is repeated in the row "
                              f"with token {bytes(frame[0]).hex()}")
    return frames


def _read_tags(connection: sqlite3.Connection, index_of: dict[bytes, int]) -> list[tuple[int, str]]:
    return sorted((index_of[bytes(t)], str(kind)) for t, kind in
                  connection.execute("SELECT lidar_pc_token, type FROM scenario_tag") if bytes(t) in index_of)


def _read(connection: sqlite3.Connection, path: Path) -> LogContents:
    row = connection.execute("SELECT logfile, location, map_version FROM log").fetchone()
    if row is None:
        raise SourceError(f"{path}: table 'log' is empty")
    logfile, location, map_name = row
    # Both become path components: the exported <logfile>_<scenario>.db, <map root>/<map_version>/.
    check_name(logfile, f"{path}: table 'log' column 'logfile'", SourceError)
    check_name(map_name, f"{path}: table 'log' column 'map_version'", SourceError)
    map_name = map_name.replace(".gpkg", "")  # as the devkit names the map (map_factory.py, gpkg_mapsdb.py)
    frames = _merged_lidar_frames(
        connection, path,
        """lp.token, lp.timestamp, s.name, lp.scene_token, ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, ep.vx, ep.vy,
           ep.acceleration_x, ep.acceleration_y, ep.angular_rate_z""",
        """JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token
           LEFT JOIN scene AS s ON s.token = lp.scene_token""")
    tokens = [bytes(r[0]).hex() for r in frames]
    index_of = {bytes(r[0]): i for i, r in enumerate(frames)}
    numbers = np.array([r[4:] for r in frames], dtype=np.float64)
    ego = EgoTrack(
        timestamp_us=np.array([r[1] for r in frames], dtype=np.int64),
        x_world_m=numbers[:, 0], y_world_m=numbers[:, 1],
        heading_world_rad=quaternion_yaw_rad(numbers[:, 2], numbers[:, 3], numbers[:, 4], numbers[:, 5]),
        vx_body_mps=numbers[:, 6], vy_body_mps=numbers[:, 7], ax_body_mps2=numbers[:, 8],
        ay_body_mps2=numbers[:, 9], yaw_rate_radps=numbers[:, 10],
    )
    return LogContents(
        path=path, logfile=str(logfile), location=str(location), map_name=str(map_name), lidar_pc_tokens=tokens,
        scene_names=[str(r[2]) if r[2] is not None else "" for r in frames],
        offered=offered_frames(connection, [r[3] for r in frames]), ego=ego,
        agents=_read_agents(connection, path, index_of), traffic_lights=_read_lights(connection, index_of),
        tags=_read_tags(connection, index_of),
    )


def _read_agents(connection: sqlite3.Connection, path: Path, index_of: dict[bytes, int]) -> AgentTracks:
    rows = connection.execute(
        """SELECT lb.lidar_pc_token, lb.track_token, c.name, lb.x, lb.y, lb.yaw, lb.length, lb.width, lb.vx, lb.vy
           FROM lidar_box AS lb
           JOIN track AS t ON t.token = lb.track_token
           JOIN category AS c ON c.token = t.category_token""").fetchall()
    rows = [r for r in rows if bytes(r[0]) in index_of]
    unknown = sorted({r[2] for r in rows} - set(AGENT_CATEGORIES))
    if unknown:
        raise SourceError(f"{path}: category.name {unknown[0]!r} is not a nuPlan category {AGENT_CATEGORIES}")
    if not rows:
        return AgentTracks.empty()
    frame = np.array([index_of[bytes(r[0])] for r in rows], dtype=np.int32)
    track = np.array([bytes(r[1]).hex() for r in rows], dtype=object)
    order = np.lexsort((track, frame))  # the scenario model sorts by frame, then track token
    numbers = np.array([r[3:] for r in rows], dtype=np.float64)[order]
    return AgentTracks(
        frame_index=frame[order], track_token=track[order],
        category=np.array([r[2] for r in rows], dtype=object)[order],
        x_world_m=numbers[:, 0], y_world_m=numbers[:, 1], heading_world_rad=_wrapped(numbers[:, 2]),
        length_m=numbers[:, 3], width_m=numbers[:, 4], vx_world_mps=numbers[:, 5], vy_world_mps=numbers[:, 6],
    )


def _wrapped(yaw_rad: np.ndarray) -> np.ndarray:
    """lidar_box.yaw in (-pi, pi]: nuPlan passes it through unwrapped (its own test logs hold yaws
    like 9 rad). Values already in range are kept bit for bit (a wrap would move some by an ulp)."""
    outside = (yaw_rad > np.pi) | (yaw_rad <= -np.pi)
    return np.where(outside, wrap_angle_rad(yaw_rad), yaw_rad)


def _read_lights(connection: sqlite3.Connection, index_of: dict[bytes, int]) -> TrafficLights:
    rows = [(index_of[bytes(t)], str(c), str(s)) for t, c, s in connection.execute(
        "SELECT lidar_pc_token, lane_connector_id, status FROM traffic_light_status") if bytes(t) in index_of]
    if not rows:
        return TrafficLights.empty()
    rows.sort()  # by frame, then connector id as text: the scenario model's order
    return TrafficLights(np.array([r[0] for r in rows], dtype=np.int32), np.array([r[1] for r in rows], dtype=object),
                         np.array([r[2] for r in rows], dtype=object))

"""nuPlan log databases (docs/nuplan.md): read a log `.db` back into frames, agents, traffic lights and
scenario tags. The writer, and the conventions an exported log follows, are `tiwm_data.export.log_writer`.

Reading returns the log's frames as arrays (struct of arrays, one row per lidar_pc in timestamp
order) so that a scenario builder can cut windows from them; tokens come back as hex strings.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any, Final, TypeVar

import numpy as np

from tiwm_data.core.constants import AGENT_CATEGORIES
from tiwm_data.core.errors import SourceError
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, TrafficLights
from tiwm_data.nuplan.db_schema import check_schema, check_values
from tiwm_data.nuplan.sqlite_ro import READ_ERRORS, connect_read_only
from tiwm_data.storage.safe_paths import check_name

#: nuPlan's merged lidar channel: its scenario queries filter lidar_pc by this sensor.
LIDAR_CHANNEL: Final[str] = "MergedPointCloud"

_Read = TypeVar("_Read")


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
    assert connection is not None  # its quick_check said "ok"
    return connection


def _with_log(path: str | Path, read: Callable[[sqlite3.Connection, Path], _Read],
              tables: tuple[str, ...] | None = None) -> _Read:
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


def _merged_lidar_frames(connection: sqlite3.Connection, path: Path, columns: str,
                         joins: str) -> list[tuple[Any, ...]]:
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
    for previous, frame in pairwise(frames):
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

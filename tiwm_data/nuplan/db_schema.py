"""nuPlan's log database layout: the tables and columns a log `.db` has, as CREATE TABLE statements for
the exporter and as a checklist for the reader.

Types follow nuPlan's ORM and its test-database generator: tokens are 8-byte BLOBs (`HexLen8`),
timestamps INTEGER microseconds, poses FLOAT in the map frame (UTM metres).
"""

from __future__ import annotations

import sqlite3
from typing import Final

from tiwm_data.core.errors import SourceError

#: nuPlan tokens are 8 random bytes; in Python they appear as 16 hex characters.
TOKEN_BYTES: Final[int] = 8

#: (column, SQL type) per table, in nuPlan's column order. `lidar.translation` / `rotation` and the camera
#: intrinsics are pickled BLOBs in nuPlan; nothing here reads them.
TABLES: Final[dict[str, tuple[tuple[str, str], ...]]] = {
    "log": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("vehicle_name", "VARCHAR(64)"), ("date", "VARCHAR(64)"),
        ("timestamp", "INTEGER"), ("logfile", "VARCHAR(64)"), ("location", "VARCHAR(64)"),
        ("map_version", "VARCHAR(64)"),
    ),
    "ego_pose": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("timestamp", "INTEGER"),
        *((name, "FLOAT") for name in ("x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz",
                                       "acceleration_x", "acceleration_y", "acceleration_z",
                                       "angular_rate_x", "angular_rate_y", "angular_rate_z")),
        ("epsg", "INTEGER"), ("log_token", "BLOB NOT NULL"),
    ),
    "lidar": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("log_token", "BLOB NOT NULL"), ("channel", "VARCHAR(64)"),
        ("model", "VARCHAR(64)"), ("translation", "BLOB"), ("rotation", "BLOB"),
    ),
    "lidar_pc": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("next_token", "BLOB"), ("prev_token", "BLOB"),
        ("ego_pose_token", "BLOB NOT NULL"), ("lidar_token", "BLOB NOT NULL"), ("scene_token", "BLOB"),
        ("filename", "VARCHAR(128)"), ("timestamp", "INTEGER"),
    ),
    "lidar_box": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("lidar_pc_token", "BLOB NOT NULL"),
        ("track_token", "BLOB NOT NULL"), ("next_token", "BLOB"), ("prev_token", "BLOB"),
        *((name, "FLOAT") for name in ("x", "y", "z", "width", "length", "height", "vx", "vy", "vz", "yaw",
                                       "confidence")),
    ),
    "track": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("category_token", "BLOB NOT NULL"),
        ("width", "FLOAT"), ("length", "FLOAT"), ("height", "FLOAT"),
    ),
    "category": (("token", "BLOB NOT NULL PRIMARY KEY"), ("name", "VARCHAR(64)"), ("description", "TEXT")),
    "scene": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("log_token", "BLOB NOT NULL"), ("name", "TEXT"),
        ("goal_ego_pose_token", "BLOB"), ("roadblock_ids", "TEXT"),
    ),
    "scenario_tag": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("lidar_pc_token", "BLOB NOT NULL"), ("type", "TEXT"),
        ("agent_track_token", "BLOB"),
    ),
    "traffic_light_status": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("lidar_pc_token", "BLOB NOT NULL"),
        ("lane_connector_id", "INTEGER"), ("status", "VARCHAR(8)"),
    ),
    # Written empty (we have no cameras): the devkit's sensor queries join them unconditionally.
    "camera": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("log_token", "BLOB NOT NULL"), ("channel", "VARCHAR(64)"),
        ("model", "VARCHAR(64)"), ("translation", "BLOB"), ("rotation", "BLOB"), ("intrinsic", "BLOB"),
        ("distortion", "BLOB"), ("width", "FLOAT"), ("height", "FLOAT"),
    ),
    "image": (
        ("token", "BLOB NOT NULL PRIMARY KEY"), ("next_token", "BLOB"), ("prev_token", "BLOB"),
        ("ego_pose_token", "BLOB NOT NULL"), ("camera_token", "BLOB NOT NULL"), ("filename_jpg", "VARCHAR(128)"),
        ("timestamp", "INTEGER"),
    ),
}

#: The columns the reader needs, per table: a log lacking one of them cannot be converted.
READ_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "log": ("token", "location", "map_version", "logfile"),
    "ego_pose": ("token", "x", "y", "qw", "qx", "qy", "qz", "vx", "vy", "acceleration_x", "acceleration_y",
                 "angular_rate_z"),
    "lidar_pc": ("token", "ego_pose_token", "lidar_token", "scene_token", "timestamp"),
    "lidar": ("token", "channel"),
    "lidar_box": ("lidar_pc_token", "track_token", "x", "y", "yaw", "vx", "vy", "width", "length"),
    "track": ("token", "category_token"),
    "category": ("token", "name"),
    "scene": ("token", "name"),
    "scenario_tag": ("lidar_pc_token", "type"),
    "traffic_light_status": ("lidar_pc_token", "lane_connector_id", "status"),
}

#: The columns of READ_COLUMNS that may be NULL (a lidar_pc outside every scene, a scene without a
#: name); every other read column must hold a value of its declared type (`check_values`).
NULLABLE_COLUMNS: Final[frozenset[tuple[str, str]]] = frozenset({("lidar_pc", "scene_token"), ("scene", "name")})

#: SQLite storage classes (`typeof`) a column may hold, by the first word of its type in TABLES.
_STORAGE_CLASSES: Final[dict[str, tuple[str, ...]]] = {
    "BLOB": ("blob",), "INTEGER": ("integer",), "FLOAT": ("real", "integer"), "VARCHAR": ("text",), "TEXT": ("text",),
}
_DECLARED: Final[dict[tuple[str, str], str]] = {
    (table, name): sql_type.split("(")[0].split()[0] for table, columns in TABLES.items() for name, sql_type in columns
}


def create_tables(connection: sqlite3.Connection) -> None:
    """Create every table of `TABLES` (empty) in `connection`."""
    for table, columns in TABLES.items():
        body = ", ".join(f'"{name}" {sql_type}' for name, sql_type in columns)
        connection.execute(f'CREATE TABLE "{table}" ({body})')


def check_schema(connection: sqlite3.Connection, where: str) -> None:
    """Raise SourceError naming `where` (the file) and the first missing table or column of `READ_COLUMNS`."""
    present = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    for table, needed in READ_COLUMNS.items():
        if table not in present:
            raise SourceError(f"{where}: not a nuPlan log database: table {table!r} is missing")
        columns = {row[1] for row in connection.execute(f'PRAGMA table_info("{table}")')}
        missing = [name for name in needed if name not in columns]
        if missing:
            raise SourceError(f"{where}: table {table!r} lacks column {missing[0]!r} "
                              f"(has {', '.join(sorted(columns))})")


def check_values(connection: sqlite3.Connection, where: str, tables: tuple[str, ...] | None = None) -> None:
    """Raise SourceError naming `where` (the file), the table, column and row (token, or rowid) of the first
    value in a read column of `tables` (default: all of READ_COLUMNS) that is NULL (outside NULLABLE_COLUMNS),
    not of its declared type, or an infinite float (SQLite stores NaN as NULL).

    One scan per table; the values are tested with `typeof` in SQL, so no text is decoded here.
    """
    for table in READ_COLUMNS if tables is None else tables:
        columns = READ_COLUMNS[table]
        allowed = [_STORAGE_CLASSES[_DECLARED[(table, c)]] + (("null",) if (table, c) in NULLABLE_COLUMNS else ())
                   for c in columns]
        infinite = [f'"{c}" IN (9e999, -9e999)' if _DECLARED[(table, c)] == "FLOAT" else "0" for c in columns]
        wrong = [f'typeof("{c}") NOT IN ({", ".join(repr(k) for k in kinds)})'
                 for c, kinds in zip(columns, allowed, strict=True)]
        has_token = any(info[1] == "token" for info in connection.execute(f'PRAGMA table_info("{table}")'))
        token = """CASE typeof("token") WHEN 'blob' THEN lower(hex("token")) END""" if has_token else "NULL"
        row = connection.execute(
            f"""SELECT rowid, {token}, {", ".join(f'typeof("{c}")' for c in columns)}, {", ".join(infinite)}
                FROM "{table}" WHERE {" OR ".join(wrong + infinite)} LIMIT 1""").fetchone()
        if row is None:
            continue
        at = f"in the row with token {row[1]}" if row[1] is not None else f"in rowid {row[0]}"
        kinds, infinities = row[2:2 + len(columns)], row[2 + len(columns):]
        for column, kind, ok, is_infinite in zip(columns, kinds, allowed, infinities, strict=True):
            field = f"{where}: table {table!r} column {column!r}"
            if kind not in ok:
                raise SourceError(f"{field} is NULL {at}" if kind == "null" else
                                  f"{field} holds a {kind} {at}, expected {' or '.join(k for k in ok if k != 'null')}")
            if is_infinite:
                raise SourceError(f"{field} is infinite {at}")

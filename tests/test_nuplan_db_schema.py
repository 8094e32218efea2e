"""nuPlan's log tables: created as nuPlan's ORM declares them, and the reader's checklist names
the missing table or column."""

from __future__ import annotations

import sqlite3

import pytest

from tiwm_data.core.errors import SourceError
from tiwm_data.nuplan.db_schema import READ_COLUMNS, TABLES, check_schema, create_tables


def test_created_tables_have_nuplan_columns_and_pass_the_check() -> None:
    connection = sqlite3.connect(":memory:")
    create_tables(connection)
    check_schema(connection, "mem.db")
    for table, columns in TABLES.items():
        info = connection.execute(f'PRAGMA table_info("{table}")').fetchall()
        assert [row[1] for row in info] == [name for name, _ in columns]
        assert info[0][1] == "token" and info[0][2] == "BLOB" and info[0][5] == 1  # primary key
    assert set(READ_COLUMNS) <= set(TABLES)
    for table, needed in READ_COLUMNS.items():
        assert set(needed) <= {name for name, _ in TABLES[table]}, table


def test_missing_table_and_column_are_named() -> None:
    connection = sqlite3.connect(":memory:")
    create_tables(connection)
    connection.execute("DROP TABLE scenario_tag")
    with pytest.raises(SourceError, match="mem.db: not a nuPlan log database: table 'scenario_tag' is missing"):
        check_schema(connection, "mem.db")
    connection = sqlite3.connect(":memory:")
    create_tables(connection)
    connection.execute("ALTER TABLE lidar_box DROP COLUMN yaw")
    with pytest.raises(SourceError, match="mem.db: table 'lidar_box' lacks column 'yaw'"):
        check_schema(connection, "mem.db")

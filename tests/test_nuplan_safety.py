"""nuPlan inputs and the nuPlan exporter cannot be turned against the user (issue 10): names from input files
stay inside their roots, --overwrite deletes only an earlier export, SQLite files open read-only whatever their
path holds, and a NULL or mistyped value is an error naming the file, table, column and row."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from factories import (
    assert_one_line_error,
    copy_with_sql,
    run_cli,
    tree_snapshot,
)

from tiwm_data import cli
from tiwm_data.build.builder import build_dataset
from tiwm_data.core.errors import ConfigError, DatasetError, SourceError
from tiwm_data.dataset.scenario import MapFeature, Scenario
from tiwm_data.export.exporter import EXPORT_MARKER, ExportOptions, export_nuplan
from tiwm_data.export.map_writer import write_map_gpkg
from tiwm_data.nuplan.db_schema import NULLABLE_COLUMNS, READ_COLUMNS
from tiwm_data.nuplan.files import EXPORT_FILE
from tiwm_data.nuplan.gpkg import GeoPackage
from tiwm_data.nuplan.logs import read_log
from tiwm_data.nuplan.maps import MapIndex
from tiwm_data.nuplan.source import NuPlanConfig, NuPlanSource
from tiwm_data.nuplan.sqlite_ro import connect_read_only
from tiwm_data.storage.locking import LOCK_FILE, exclusive_lock


@pytest.fixture(scope="module")
def scenario(nuplan_scenario: Scenario) -> Scenario:
    return nuplan_scenario


@pytest.fixture(scope="module")
def log_db(nuplan_root: Path) -> Path:
    (db,) = (nuplan_root / "splits" / "mini").glob("*.db")
    return db


def _crafted_dataset(out: Path, scenario: Scenario, **meta: str) -> Path:
    """A tiwm dataset of `scenario` with some meta fields replaced (what a downloaded dataset may hold)."""

    class Crafted:
        name = "fake"

        def config_dict(self) -> dict[str, Any]:
            return {"source": "fake", "crafted": sorted(meta.items())}

        def fingerprint(self) -> dict[str, Any]:
            return {"generator": "test_nuplan_safety"}

        def num_parts(self) -> int:
            return 1

        def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
            yield dataclasses.replace(scenario, meta=dataclasses.replace(scenario.meta, **meta))

    build_dataset(Crafted(), out, executor="sequential", progress=False)
    return out


def _row_name(db: Path, table: str, rowid: int) -> str:
    """How check_values names a row: by token when it has one, else by rowid."""
    connection = sqlite3.connect(db)
    try:
        (token,) = connection.execute(f'SELECT "token" FROM "{table}" WHERE rowid = ?', (rowid,)).fetchone()
    finally:
        connection.close()
    return f"the row with token {token.hex()}" if isinstance(token, bytes) else f"rowid {rowid}"


# ---------------------------------------------------------------------------------- 1. names that become paths


@pytest.mark.parametrize("column", ["logfile", "map_version"])
@pytest.mark.parametrize("value", ["../../x", "/etc/x", "a/b", "..", ".hidden", "", "a b"])
def test_log_names_that_are_not_file_names_are_refused(log_db: Path, tmp_path: Path, column: str,
                                                       value: str) -> None:
    db = copy_with_sql(log_db, tmp_path / log_db.name, f"UPDATE log SET {column} = '{value}'")
    with pytest.raises(SourceError, match=rf"{db.name}: table 'log' column '{column}': '.*' is not a safe name"):
        read_log(db)


def test_build_refuses_a_map_version_that_leaves_the_map_root(
        nuplan_root: Path, scenario: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    maps = tmp_path / "inputs" / "maps"
    shutil.copytree(nuplan_root / "maps", maps)
    outside = maps.parent / "y" / "map.gpkg"  # where maps/<map>/../../y leads: a valid map the build must not read
    outside.parent.mkdir()
    shutil.copy(next(maps.glob("*/*/map.gpkg")), outside)
    (maps / "nuplan-maps-v1.0.json").write_text(json.dumps({scenario.meta.map_name: {"version": "../../y"}}))
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root",
                           str(nuplan_root / "splits" / "mini"), "--map-root", str(maps),
                           "--out", str(tmp_path / "out"), "--executor", "sequential", "--no-progress")
    assert_one_line_error(code, err, "tiwm-data", f"nuplan-maps-v1.0.json: map '{scenario.meta.map_name}' \"version\"")
    assert "'../../y' is not a safe name" in err
    assert not (tmp_path / "out" / "manifest.json").exists()


@pytest.mark.parametrize("entry", [None, "1.0", {"layers": {}}, {"version": 1.0}])
def test_a_malformed_map_index_entry_is_named(nuplan_root: Path, scenario: Scenario, tmp_path: Path,
                                              entry: object) -> None:
    maps = tmp_path / "maps"
    shutil.copytree(nuplan_root / "maps", maps)
    (maps / "nuplan-maps-v1.0.json").write_text(json.dumps({scenario.meta.map_name: entry}))
    source = NuPlanSource(NuPlanConfig(str(nuplan_root / "splits" / "mini"), str(maps)))
    with pytest.raises(SourceError, match=rf"nuplan-maps-v1.0.json: map '{scenario.meta.map_name}'"):
        list(source.part_scenarios(0))


@pytest.mark.parametrize("field", ["log_name", "scenario_id", "map_name", "map_version"])
def test_export_refuses_dataset_names_that_leave_out(scenario: Scenario, tmp_path: Path, field: str) -> None:
    data = _crafted_dataset(tmp_path / "data", scenario, **{field: "../../x"})
    before = tree_snapshot(tmp_path)
    with pytest.raises(DatasetError, match=rf"scenario '.*': {field}: '\.\./\.\./x' is not a safe name"):
        export_nuplan(data, tmp_path / "out")
    after = tree_snapshot(tmp_path)
    written = sorted(set(after) - set(before))
    assert all(p.startswith("out") for p in written), written  # nothing outside --out
    assert not any(p.endswith((".db", ".gpkg")) for p in written), written


def test_split_dir_must_be_a_name(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"--split-dir: '\.\./z' is not a safe name"):
        export_nuplan(tmp_path / "no-dataset-needed", tmp_path / "out", ExportOptions(split_dir="../z"))
    assert not (tmp_path / "out").exists() and not (tmp_path / "z").exists()


# --------------------------------------------------------------------------------- 2. --overwrite and the lock


@pytest.fixture(scope="module")
def dataset(scenario: Scenario, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _crafted_dataset(tmp_path_factory.mktemp("dataset") / "data", scenario)


@pytest.mark.parametrize("foreign", ["whole-root", "maps", "splits", "document", "symlinked-maps"])
def test_overwrite_refuses_what_an_export_did_not_write(dataset: Path, nuplan_root: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str], foreign: str) -> None:
    out = tmp_path / "out"
    if foreign == "whole-root":
        shutil.copytree(nuplan_root, out)  # a real nuPlan root: maps/ and splits/mini/, no markers
    else:
        assert cli.main(["export-nuplan", str(dataset), "--out", str(out)]) == 0
        if foreign == "maps":
            (out / "maps" / EXPORT_MARKER).unlink()
        elif foreign == "splits":
            (out / "splits" / "mini" / EXPORT_MARKER).unlink()
        elif foreign == "document":
            (out / EXPORT_FILE).write_text('{"format": "someone else"}')
        else:
            shutil.move(out / "maps", tmp_path / "users-maps")
            (out / "maps").symlink_to(tmp_path / "users-maps")
    before = tree_snapshot(tmp_path, lock_file=False)
    code, _, err = run_cli(cli.main, capsys, "export-nuplan", str(dataset), "--out", str(out), "--overwrite")
    expected = "outside" if foreign == "symlinked-maps" else "not written by export-nuplan"
    assert_one_line_error(code, err, "tiwm-data", expected)
    assert tree_snapshot(tmp_path, lock_file=False) == before  # nothing deleted, nothing written


def test_overwrite_replaces_an_earlier_or_interrupted_export(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = export_nuplan(dataset, out)
    assert (out / "maps" / EXPORT_MARKER).is_file() and (out / "splits" / "mini" / EXPORT_MARKER).is_file()
    (out / EXPORT_FILE).unlink()  # interrupted before the document
    (out / "splits" / "mini" / "stale.db").write_bytes(b"old")
    (out / "notes.txt").write_text("the user's")  # not an export's: kept
    assert export_nuplan(dataset, out, overwrite=True) == first
    assert not (out / "splits" / "mini" / "stale.db").exists() and (out / "notes.txt").read_text() == "the user's"


def test_export_holds_the_lock_of_out(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    with exclusive_lock(out):
        code, _, err = run_cli(cli.main, capsys, "export-nuplan", str(dataset), "--out", str(out))
        assert_one_line_error(code, err, "tiwm-data", f"{out}: in use by pid {os.getpid()}")
        assert [p.name for p in out.iterdir()] == [LOCK_FILE]
    # A lock file left behind (by a killed export) does not make --out "not empty".
    assert export_nuplan(dataset, out)["logs"]


# ------------------------------------------------------------------------------------ 3. read-only SQLite URIs


@pytest.mark.parametrize("directory", ["a#b", "a?mode=rwc", "a%23b", "a%", "a b", "ünï ∂ir", "a#b?c%20d e"])
def test_any_path_character_opens_the_right_file_read_only(log_db: Path, nuplan_root: Path, tmp_path: Path,
                                                           directory: str) -> None:
    folder = tmp_path / directory
    folder.mkdir()
    db = folder / "log.db"
    gpkg = folder / "map.gpkg"
    shutil.copy(log_db, db)
    shutil.copy(next((nuplan_root / "maps").glob("*/*/map.gpkg")), gpkg)
    before = tree_snapshot(tmp_path)
    mtimes_ns = (db.stat().st_mtime_ns, gpkg.stat().st_mtime_ns)

    assert read_log(db).lidar_pc_tokens == read_log(log_db).lidar_pc_tokens
    assert MapIndex.open(gpkg).features
    connection = connect_read_only(db)
    try:
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            connection.execute("CREATE TABLE stray (x)")
    finally:
        connection.close()
    with pytest.raises(SourceError, match=r"missing\.db: no such log database"):
        read_log(folder / "missing.db")
    with pytest.raises(SourceError, match=r"missing\.gpkg: no such file"):
        GeoPackage.open(folder / "missing.gpkg")

    assert tree_snapshot(tmp_path) == before  # no stray file (such as tmp_path/"a"), nothing changed
    assert (db.stat().st_mtime_ns, gpkg.stat().st_mtime_ns) == mtimes_ns


# -------------------------------------------------------------------------------- 4. NULL and mistyped values

_REQUIRED = [(t, c) for t, columns in READ_COLUMNS.items() for c in columns if (t, c) not in NULLABLE_COLUMNS]


def _without_constraints(table: str) -> tuple[str, ...]:
    """SQL that rebuilds `table` without NOT NULL (a crafted file need not declare it)."""
    return (f'CREATE TABLE "tmp_{table}" AS SELECT * FROM "{table}"', f'DROP TABLE "{table}"',
            f'ALTER TABLE "tmp_{table}" RENAME TO "{table}"')


def _middle_rowid(db: Path, table: str) -> int:
    connection = sqlite3.connect(db)
    try:
        rowids = [r for (r,) in connection.execute(f'SELECT rowid FROM "{table}" ORDER BY rowid')]
    finally:
        connection.close()
    return rowids[len(rowids) // 2]


@pytest.mark.parametrize(("table", "column"), _REQUIRED, ids=[f"{t}.{c}" for t, c in _REQUIRED])
def test_a_null_in_any_required_column_names_table_column_and_row(log_db: Path, tmp_path: Path, table: str,
                                                                  column: str) -> None:
    rowid = _middle_rowid(log_db, table)
    db = copy_with_sql(log_db, tmp_path / "log.db", *_without_constraints(table),
                       f'UPDATE "{table}" SET "{column}" = NULL WHERE rowid = {rowid}')
    with pytest.raises(SourceError) as caught:
        read_log(db)
    assert str(caught.value) == f"{db}: table '{table}' column '{column}' is NULL in {_row_name(db, table, rowid)}"


@pytest.mark.parametrize(("table", "column"), [("ego_pose", "x"), ("lidar_pc", "timestamp"), ("log", "logfile"),
                                               ("scenario_tag", "type")])
def test_the_reported_nulls_fail_the_build_with_one_line(log_db: Path, nuplan_root: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str], table: str,
                                                         column: str) -> None:
    # Before: a ValueError in the map selection, a TypeError, the log name 'None', the scenario type 'None'.
    rowid = _middle_rowid(log_db, table)
    (tmp_path / "mini").mkdir()
    db = copy_with_sql(log_db, tmp_path / "mini" / log_db.name, f'UPDATE "{table}" SET "{column}" = NULL '
                       f"WHERE rowid = {rowid}")
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root", str(db.parent),
                           "--map-root", str(nuplan_root / "maps"), "--out", str(tmp_path / "out"),
                           "--executor", "sequential", "--no-progress")
    assert_one_line_error(code, err, "tiwm-data",
                          f"{db.name}: table '{table}' column '{column}' is NULL in {_row_name(db, table, rowid)}")


@pytest.mark.parametrize(("update", "expected"), [
    ("UPDATE lidar_pc SET timestamp = 'soon' WHERE rowid = 3", "table 'lidar_pc' column 'timestamp' holds a text"),
    ("UPDATE lidar_pc SET timestamp = 1.5 WHERE rowid = 3", "column 'timestamp' holds a real in the row with token"),
    ("UPDATE ego_pose SET y = 9e999 WHERE rowid = 3", "table 'ego_pose' column 'y' is infinite in the row with token"),
    ("UPDATE ego_pose SET qw = x'00' WHERE rowid = 3", "column 'qw' holds a blob in the row with token"),
    ("UPDATE scenario_tag SET lidar_pc_token = 'abc'", "column 'lidar_pc_token' holds a text"),
    ("UPDATE lidar_pc SET timestamp = (SELECT timestamp FROM lidar_pc WHERE rowid = 1) WHERE rowid = 2",
     "table 'lidar_pc' column 'timestamp': "),
])
def test_mistyped_values_are_named(log_db: Path, tmp_path: Path, update: str, expected: str) -> None:
    db = copy_with_sql(log_db, tmp_path / "log.db", update)
    with pytest.raises(SourceError) as caught:
        read_log(db)
    assert str(caught.value).startswith(f"{db}: ") and expected in str(caught.value)


def test_nullable_columns_stay_optional(log_db: Path, tmp_path: Path) -> None:
    db = copy_with_sql(log_db, tmp_path / "log.db", "UPDATE lidar_pc SET scene_token = NULL WHERE rowid = 1",
                       "UPDATE scene SET name = NULL")
    assert read_log(db).scene_names[:2] == ["", ""]


@pytest.mark.parametrize("document", [{"maps": []}, {"logs": {"LOG": "train"}},
                                      {"maps": {"MAP": {"frame_rotation_rad": "x"}}}])
def test_a_malformed_export_document_is_named(nuplan_root: Path, scenario: Scenario, tmp_path: Path,
                                              document: dict[str, Any]) -> None:
    root = tmp_path / "nuplan"
    shutil.copytree(nuplan_root, root)
    text = json.dumps(document).replace("LOG", read_log(next(root.glob("splits/mini/*.db"))).logfile)
    (root / EXPORT_FILE).write_text(text.replace("MAP", scenario.meta.map_name))
    source = NuPlanSource(NuPlanConfig(str(root / "splits" / "mini"), str(root / "maps")))
    with pytest.raises(SourceError, match=r"tiwm-export\.json: (maps|logs)\."):
        list(source.part_scenarios(0))


@pytest.mark.parametrize(("update", "expected"), [
    ("UPDATE gpkg_contents SET min_x = '' WHERE table_name = 'crosswalks'",
     "gpkg_contents row 'crosswalks' column 'min_x': '' is not of type int or float"),
    ("UPDATE gpkg_geometry_columns SET srs_id = 'utm' WHERE table_name = 'crosswalks'",
     "gpkg_geometry_columns row 'crosswalks' column 'srs_id': 'utm' is not of type int"),
    ("UPDATE gpkg_geometry_columns SET column_name = x'67656f6d' WHERE table_name = 'crosswalks'",
     "gpkg_geometry_columns row 'crosswalks' column 'column_name': b'geom' is not of type str"),
])
def test_mistyped_geopackage_metadata_is_named(nuplan_root: Path, tmp_path: Path, update: str, expected: str) -> None:
    gpkg = copy_with_sql(next((nuplan_root / "maps").glob("*/*/map.gpkg")), tmp_path / "map.gpkg", update)
    with pytest.raises(SourceError) as caught:
        MapIndex.open(gpkg)
    assert str(caught.value) == f"{gpkg}: {expected}"


@pytest.mark.parametrize("where", ["inside", "outside"])
def test_an_empty_map_selection_is_an_error(nuplan_root: Path, scenario: Scenario, tmp_path: Path, where: str) -> None:
    """A map in another CRS, or the wrong map, used to give scenarios without map features and no error."""
    maps = tmp_path / "maps"
    shutil.copytree(nuplan_root / "maps", maps)
    (gpkg,) = maps.glob("*/*/map.gpkg")
    x_m, y_m = float(scenario.ego.x_world_m.mean()), float(scenario.ego.y_world_m.mean())
    corners = [(x_m - 5000.0, y_m - 5000.0), (x_m + 5000.0, y_m + 5000.0)] if where == "inside" else [(5.0, 5.0)]
    lanes = [MapFeature(str(i + 1), "LANE", np.array([[x, y], [x + 10, y], [x + 10, y + 3], [x, y + 3]]),
                        roadblock_id="1", lane_index=0, speed_limit_mps=10.0) for i, (x, y) in enumerate(corners)]
    gpkg.unlink()
    write_map_gpkg(gpkg, lanes, utm_epsg=32611)
    source = NuPlanSource(NuPlanConfig(str(nuplan_root / "splits" / "mini"), str(maps)))
    with pytest.raises(SourceError) as error:
        list(source.part_scenarios(0))
    message = str(error.value)
    assert "no map feature within" in message and f"which lies {where} the extent of {gpkg}" in message

"""`tiwm-data export-nuplan`: nuPlan's layout, readable by our readers and by GDAL, refusals."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
from pathlib import Path
from typing import Any

import pytest
from factories import assert_one_line_error, assert_same_tracks_and_map, copy_with_sql, run_cli, written_files

from tiwm_data import cli
from tiwm_data.build.builder import build_dataset
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.export import exporter
from tiwm_data.export.exporter import NUPLAN_LOCATIONS, export_nuplan
from tiwm_data.export.log_writer import log_file_name
from tiwm_data.export.map_writer import write_map_gpkg
from tiwm_data.nuplan import source as nuplan_source
from tiwm_data.nuplan.logs import read_log
from tiwm_data.nuplan.maps import MapIndex
from tiwm_data.nuplan.source import NuPlanConfig, NuPlanSource


@pytest.fixture(scope="module")
def export_dir(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "synth-nuplan"
    assert cli.main(["export-nuplan", str(small_synth), "--out", str(out)]) == 0
    return out


def test_layout_and_index(export_dir: Path, small_synth: Path) -> None:
    scenarios = list(open_dataset(small_synth).iter_scenarios())
    dbs = sorted(p.name for p in (export_dir / "splits" / "mini").glob("*.db"))
    assert dbs == sorted(f"{log_file_name(s)}.db" for s in scenarios)
    index = json.loads((export_dir / "maps" / "nuplan-maps-v1.0.json").read_text())
    ours = {s.meta.map_name for s in scenarios}
    assert set(index) == ours | set(NUPLAN_LOCATIONS)  # the devkit's loader opens all four of its locations
    for location, (version, epsg) in NUPLAN_LOCATIONS.items():
        assert index[location] == {"version": version, "layers": {}}
        stub = MapIndex.open(export_dir / "maps" / location / version / "map.gpkg")
        assert stub.epsg == epsg and stub.features == ()
    for name in ours:
        assert index[name] == {"version": "1.0", "layers": {}}
        map_index = MapIndex.open(export_dir / "maps" / name / "1.0" / "map.gpkg")
        assert map_index.epsg == 32611
        lanes = [f for f in map_index.features if f.layer == "LANE"]
        assert lanes and all(lane.roadblock_id in map_index.roadblock_polygons for lane in lanes)
    document = json.loads((export_dir / "tiwm-export.json").read_text())
    assert document["source_dataset"]["content_hash"] == open_dataset(small_synth).content_hash
    assert {v["split"] for v in document["logs"].values()} == {"train", "val"}
    assert all(isinstance(m["frame_rotation_rad"], float) for m in document["maps"].values())
    log = read_log(export_dir / "splits" / "mini" / dbs[0])
    assert log.map_name in index


def test_gdal_reads_the_exported_maps(export_dir: Path) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    (gpkg,) = list((export_dir / "maps").glob("*/1.0/map.gpkg"))[:1]
    layers = {name for name, _ in pyogrio.list_layers(gpkg)}
    assert {"lanes_polygons", "lane_connectors", "baseline_paths", "meta"} <= layers


def test_refuses_a_non_empty_directory(export_dir: Path, small_synth: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(cli.main, capsys, "export-nuplan", str(small_synth), "--out", str(export_dir))
    assert_one_line_error(code, err, "tiwm-data", "not empty; choose another --out or pass --overwrite")
    code, out, err = run_cli(cli.main, capsys, "export-nuplan", str(small_synth), "--out", str(export_dir),
                             "--overwrite")
    assert code == 0, err
    assert "10 logs in splits/mini, 2 maps" in out


def test_round_trip_build_gives_the_same_scenarios(export_dir: Path, small_synth: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    lonlat = tmp_path / "lonlat"  # maps stored as the released nuPlan maps are said to be: reprojected on read
    assert cli.main(["export-nuplan", str(small_synth), "--out", str(lonlat), "--map-storage", "lonlat"]) == 0
    direct = {s.meta.scenario_id: s for s in open_dataset(small_synth).iter_scenarios()}
    for root, map_tolerance_m in ((export_dir, 0.0), (lonlat, 1e-6)):
        out = tmp_path / f"rt-{root.name}"
        code, stdout, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root",
                                    str(root / "splits" / "mini"), "--map-root", str(root / "maps"),
                                    "--out", str(out), "--executor", "sequential", "--no-progress")
        assert code == 0, err
        back = {s.meta.scenario_id: s for s in open_dataset(out).iter_scenarios()}
        assert sorted(back) == sorted(direct)
        for sid, got in back.items():
            want = direct[sid]
            assert got.meta == dataclasses.replace(want.meta, source="nuplan", log_name=log_file_name(want),
                                                   seed=None, preset=None)
            # 1e-9 rad: the heading tolerance
            assert_same_tracks_and_map(got, want, heading_atol_rad=1e-9, map_atol_m=map_tolerance_m, where=sid)

    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root", str(export_dir / "splits"
                                                                                            / "mini"),
                           "--map-root", str(export_dir / "maps"), "--out", str(tmp_path / "lim"), "--limit", "3",
                           "--executor", "sequential", "--no-progress")
    assert code == 0, err
    assert open_dataset(tmp_path / "lim").num_scenarios == 3


def test_build_bad_inputs(export_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root", str(empty),
                           "--map-root", str(export_dir / "maps"), "--out", str(tmp_path / "x"))
    assert_one_line_error(code, err, "tiwm-data", "no log databases (*.db)")
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--out", str(tmp_path / "x"))
    assert_one_line_error(code, err, "tiwm-data", "--source nuplan needs --db-root and --map-root")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.db").write_text("not sqlite")
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root", str(bad),
                           "--map-root", str(export_dir / "maps"), "--out", str(tmp_path / "y"),
                           "--executor", "sequential", "--no-progress")
    assert_one_line_error(code, err, "tiwm-data", "broken.db: not an SQLite database")


def test_log_whose_map_is_absent(export_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "nuplan-maps-v1.0.json").write_text("{}")
    code, _, err = run_cli(cli.main, capsys, "build", "--source", "nuplan", "--db-root",
                           str(export_dir / "splits" / "mini"), "--map-root", str(maps), "--out", str(tmp_path / "z"),
                           "--executor", "sequential", "--no-progress")
    assert_one_line_error(code, err, "tiwm-data", "is not in")
    assert "(log.map_version)" in err and ".db: map 'synthetic-city-s0-l0000" in err
    assert not (tmp_path / "z" / "manifest.json").exists()  # no dataset, no partial shard


def test_on_error_skip_converts_the_other_logs(export_dir: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    db_root = tmp_path / "dbs"
    db_root.mkdir()
    good = sorted((export_dir / "splits" / "mini").glob("*.db"))[:3]
    for path in good:
        (db_root / path.name).write_bytes(path.read_bytes())
    (db_root / "0000-broken.db").write_text("not sqlite")  # sorts first: part 0
    truncated = db_root / f"{good[0].stem}-truncated.db"  # "-" sorts before ".": part 1, just before its original
    truncated.write_bytes(good[0].read_bytes()[:20000])
    argv = ["build", "--source", "nuplan", "--db-root", str(db_root), "--map-root", str(export_dir / "maps"),
            "--executor", "sequential", "--no-progress"]
    code, _, err = run_cli(cli.main, capsys, *argv, "--out", str(tmp_path / "strict"))
    assert_one_line_error(code, err, "tiwm-data", "0000-broken.db: not an SQLite database")
    code, _, err = run_cli(cli.main, capsys, *argv, "--out", str(tmp_path / "skip"), "--on-error", "skip")
    assert code == 0, err
    assert "skipped part 0" in err and "0000-broken.db: not an SQLite database" in err
    dataset = open_dataset(tmp_path / "skip")
    assert dataset.num_scenarios == 3 and dataset.num_parts == 5
    skipped = dataset.manifest.skipped_parts
    assert [entry.part for entry in skipped] == [0, 1]
    assert "0000-broken.db" in skipped[0].error and "-truncated.db" in skipped[1].error
    code, _, err = run_cli(cli.main, capsys, "validate", str(tmp_path / "skip"))
    assert code == 0, err  # the empty parts of skipped logs are whole, valid parts


def test_bad_log_and_map_from_the_command_line(export_dir: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    one = sorted((export_dir / "splits" / "mini").glob("*.db"))[0]
    db_root = tmp_path / "dbs"
    db_root.mkdir()
    broken = copy_with_sql(one, db_root / one.name, "DROP TABLE scenario_tag")
    argv = ["build", "--source", "nuplan", "--db-root", str(db_root), "--executor", "sequential", "--no-progress"]
    code, _, err = run_cli(cli.main, capsys, *argv, "--map-root", str(export_dir / "maps"),
                           "--out", str(tmp_path / "a"))
    assert_one_line_error(code, err, "tiwm-data", f"{one.name}: not a nuPlan log database: table 'scenario_tag'")

    broken.write_bytes(one.read_bytes())
    maps = tmp_path / "maps"
    shutil.copytree(export_dir / "maps", maps)
    (gpkg,) = list(maps.glob(f"{read_log(broken).map_name}/*/map.gpkg"))
    copy_with_sql(export_dir / "maps" / gpkg.relative_to(maps), gpkg,
                  "UPDATE gpkg_geometry_columns SET geometry_type_name = 'CURVEPOLYGON' "
                  "WHERE table_name = 'crosswalks'")
    code, _, err = run_cli(cli.main, capsys, *argv, "--map-root", str(maps), "--out", str(tmp_path / "b"))
    assert_one_line_error(code, err, "tiwm-data", "map.gpkg: layer 'crosswalks'")
    assert "CURVEPOLYGON" in err and not (tmp_path / "b" / "manifest.json").exists()


def _scenario_rows(root: Path) -> list[list[tuple[str, int]]]:
    """Each part's (scenario_id, start_timestamp_us), in the part's order."""
    dataset = open_dataset(root)
    columns = ["scenario_id", "start_timestamp_us"]
    return [list(zip(*dataset.read_file("scenarios", k, columns).to_pydict().values(), strict=True))
            for k in range(dataset.num_parts)]


def test_limit_takes_the_first_windows_in_file_order_and_reads_each_log_once(
        export_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    db_root = tmp_path / "dbs"
    db_root.mkdir()
    logs = sorted((export_dir / "splits" / "mini").glob("*.db"))
    for i, path in enumerate(logs):  # 1 to 4 windows a log: extra tags every 1 to 3 s
        copy_with_sql(path, db_root / path.name, *([] if i % 4 == 0 else [
            "INSERT INTO scenario_tag SELECT randomblob(16), token, 'extra', NULL FROM lidar_pc "
            f"WHERE rowid % {20 * (i % 4)} = 0"]))
    calls: list[Path] = []
    read_log_tags = nuplan_source.read_log_tags
    monkeypatch.setattr(nuplan_source, "read_log_tags", lambda path: calls.append(path) or read_log_tags(path))

    def config(limit: int | None) -> NuPlanConfig:
        return NuPlanConfig(str(db_root), str(export_dir / "maps"), limit=limit, selection="tiwm", history_s=0.5,
                            duration_s=2.0)

    def build(limit: int | None, name: str, on_error: str = "raise") -> list[list[tuple[str, int]]]:
        build_dataset(NuPlanSource(config(limit)), tmp_path / name, executor="sequential", progress=False,
                      on_error=on_error)
        return _scenario_rows(tmp_path / name)

    full = build(None, "all")
    assert not calls  # no limit: no counting
    counts = [len(part) for part in full]
    assert len(set(counts)) > 1 and sum(counts) > len(logs)
    for limit in (1, counts[0] + 1, sum(counts[:5]), sum(counts) - 1, sum(counts) + 5):
        calls.clear()
        got = build(limit, f"limit-{limit}")
        assert len(calls) <= len(logs) - 1  # each log's tags once per build (it was once per later log)
        left = limit
        for part, (mine, whole) in enumerate(zip(got, full, strict=True)):
            first = sorted(sorted(whole, key=lambda row: row[1])[:max(0, left)])  # the earliest windows of the log
            assert mine == first, (limit, part)
            left -= len(whole)
        assert sum(map(len, got)) == min(limit, sum(counts))

    source = NuPlanSource(config(sum(counts[:3])))
    calls.clear()
    shipped = pickle.loads(pickle.dumps(source))  # as a task carries it: counted once, before it leaves
    assert len(calls) == len(logs) - 1
    assert [len(list(shipped.part_scenarios(k))) for k in range(len(logs))] == [*counts[:3], *[0] * (len(logs) - 3)]
    assert len(calls) == len(logs) - 1  # the workers read no earlier log again

    broken = db_root / f"{logs[4].stem}-broken.db"  # "-" sorts before ".": part 4, just before its original
    broken.write_text("not sqlite")
    build(sum(counts), "skip", on_error="skip")
    dataset = open_dataset(tmp_path / "skip")  # the logs after an unreadable one cannot know their share
    assert [entry.part for entry in dataset.manifest.skipped_parts] == list(range(4, len(logs) + 1))
    assert all("-broken.db: not an SQLite database" in entry.error for entry in dataset.manifest.skipped_parts)
    assert dataset.num_scenarios == sum(counts[:4])


def test_each_map_is_written_once_its_last_part_is_merged(small_synth: Path, export_dir: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    dataset = open_dataset(small_synth)
    last_part = {name: k for k in range(dataset.num_parts)
                 for name in dataset.read_file("scenarios", k, ["map_name"]).column("map_name").to_pylist()}
    assert min(last_part.values()) < dataset.num_parts - 1  # a map the driver can let go of early
    events: list[tuple[str, Any]] = []
    export_part, write_map = exporter.export_part, exporter._write_map
    monkeypatch.setattr(exporter, "export_part", lambda *args: events.append(("part", args[1])) or export_part(*args))
    monkeypatch.setattr(exporter, "_write_map",
                        lambda path, *args: events.append(("map", path)) or write_map(path, *args))
    out = tmp_path / "export"
    export_nuplan(small_synth, out, executor="sequential")
    for name, last in last_part.items():
        at = events.index(("map", str(out / "maps" / name / "1.0" / "map.gpkg")))
        assert events.index(("part", last)) < at  # after the last part that uses it ...
        assert last == dataset.num_parts - 1 or at < events.index(("part", last + 1))  # ... and before the next one
    assert len(events) == dataset.num_parts + len(last_part) + len(NUPLAN_LOCATIONS)

    assert written_files(out) == written_files(export_dir)  # the same files as the default (local pool) export
    merged: dict[str, dict[tuple[str, str], Any]] = {}  # every map's features in dataset order, first copy wins
    for scenario in dataset.iter_scenarios():
        for feature in scenario.map_features:
            merged.setdefault(scenario.meta.map_name, {}).setdefault((feature.layer, feature.feature_id), feature)
    for name, features in merged.items():
        alone = tmp_path / name / "map.gpkg"
        alone.parent.mkdir()
        write_map_gpkg(alone, list(features.values()), utm_epsg=32611)
        assert written_files(alone.parent) == written_files(out / "maps" / name / "1.0"), name

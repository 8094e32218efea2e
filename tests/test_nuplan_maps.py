"""nuPlan map.gpkg export and import (tiwm_data.export.map_writer, tiwm_data.nuplan.maps): synthetic maps
round trip exactly, GDAL reads them the way nuPlan's GPKGMapsDB does, and bad files get errors naming the file,
layer and column."""

from __future__ import annotations

import struct
from collections import defaultdict
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import shapely
from factories import copy_with_sql, placement_rotation_rad

from tiwm_data.core.constants import MAP_MARGIN_M
from tiwm_data.core.errors import ScenarioError, SourceError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.scenario import MapFeature, Scenario
from tiwm_data.export.map_writer import write_map_gpkg
from tiwm_data.nuplan.gpkg import GeoPackage
from tiwm_data.nuplan.maps import MapIndex, load_map_index, parse_projected_crs, read_map_features

NUPLAN_LAYERS = ("lanes_polygons", "lane_connectors", "gen_lane_connectors_scaled_width_polygons", "baseline_paths",
                 "intersections", "stop_polygons", "crosswalks", "lane_groups_polygons")


@pytest.fixture(scope="module")
def exported(small_synth: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Scenario], dict[str, Path]]:
    scenarios = list(open_dataset(small_synth).iter_scenarios())
    by_map: dict[str, list[MapFeature]] = defaultdict(list)
    for scenario in scenarios:
        by_map[scenario.meta.map_name].extend(scenario.map_features)
    out = tmp_path_factory.mktemp("maps")
    paths = {}
    for name, features in by_map.items():
        paths[name] = out / name / "1.0" / "map.gpkg"
        paths[name].parent.mkdir(parents=True)
        write_map_gpkg(paths[name], features, utm_epsg=32611)
    return scenarios, paths


def _assert_same_features(got: tuple[MapFeature, ...], want: tuple[MapFeature, ...], where: str,
                          atol_m: float = 1e-9) -> None:
    assert [(f.layer, f.feature_id) for f in got] == [(f.layer, f.feature_id) for f in want], where
    for g, w in zip(got, want, strict=True):
        for f in fields(MapFeature):
            a, b = getattr(g, f.name), getattr(w, f.name)
            if f.name == "coords_world_m":
                assert a.shape == b.shape and a.dtype == np.float64, (where, g.layer, g.feature_id)
                np.testing.assert_allclose(a, b, rtol=0, atol=atol_m, err_msg=f"{where} {g.layer}/{g.feature_id}")
            else:
                assert a == b, (where, g.layer, g.feature_id, f.name, a, b)


def test_round_trip_reproduces_every_scenarios_features(exported) -> None:
    scenarios, paths = exported
    assert len(scenarios) == 10 and len(paths) >= 2
    for scenario in scenarios:
        got = read_map_features(paths[scenario.meta.map_name], scenario.ego.x_world_m, scenario.ego.y_world_m,
                                MAP_MARGIN_M, frame_rotation_rad=placement_rotation_rad(scenario), expected_epsg=32611)
        _assert_same_features(got, scenario.map_features, scenario.meta.scenario_id)
    # the cache reads each map once
    index = load_map_index(paths[scenarios[0].meta.map_name])
    assert load_map_index(paths[scenarios[0].meta.map_name]) is index and index.epsg == 32611


def test_world_frame_query_contains_every_feature_touching_the_box(exported) -> None:
    scenarios, paths = exported
    scenario = scenarios[0]
    index = MapIndex.open(paths[scenario.meta.map_name])
    x, y = scenario.ego.x_world_m, scenario.ego.y_world_m
    got = index.features_near(x, y, 30.0)
    assert got and list(got) == sorted(got, key=lambda f: (f.layer, f.feature_id))
    box = shapely.box(x.min() - 30, y.min() - 30, x.max() + 30, y.max() + 30)
    keys = {(f.layer, f.feature_id) for f in got}
    for f in index.features:
        geom = (shapely.LineString(f.coords_world_m) if f.layer == "BASELINE_PATH"
                else shapely.Polygon(f.coords_world_m))
        if geom.intersects(box):
            assert (f.layer, f.feature_id) in keys
    for f in got:  # a lane and its baseline path come together, whichever reached the box
        if f.layer in ("LANE", "LANE_CONNECTOR"):
            assert ("BASELINE_PATH", f.feature_id) in keys
        elif f.layer == "BASELINE_PATH":
            assert ("LANE", f.lane_id) in keys or ("LANE_CONNECTOR", f.lane_id) in keys
    assert len(index.features_near(x, y, 200.0)) >= len(got)


def test_maps_without_tiwm_columns_read_as_nuplan(exported, tmp_path: Path) -> None:
    """A real nuPlan map has none of our tiwm_ columns: those fields read as None, and a connector's
    has_traffic_light is the devkit's bool(traffic_light_stop_line_fids)."""
    scenarios, paths = exported
    source = paths[scenarios[0].meta.map_name]
    plain = copy_with_sql(source, tmp_path / "plain.gpkg",
                  "ALTER TABLE lane_connectors DROP COLUMN tiwm_turn_type",
                  "ALTER TABLE lane_connectors DROP COLUMN tiwm_has_traffic_light",
                  "ALTER TABLE intersections DROP COLUMN tiwm_intersection_type",
                  "ALTER TABLE intersections DROP COLUMN tiwm_has_traffic_light",
                  "ALTER TABLE stop_polygons DROP COLUMN tiwm_lane_fid")
    full, bare = MapIndex.open(source).features, MapIndex.open(plain).features
    assert [(f.layer, f.feature_id) for f in full] == [(f.layer, f.feature_id) for f in bare]
    for f, g in zip(full, bare, strict=True):
        np.testing.assert_array_equal(f.coords_world_m, g.coords_world_m)
        assert (g.turn_type, g.intersection_type) == (None, None)
        if f.layer == "LANE_CONNECTOR":
            assert (f.entry_lane_id, f.exit_lane_id, f.roadblock_id, f.speed_limit_mps) == (
                g.entry_lane_id, g.exit_lane_id, g.roadblock_id, g.speed_limit_mps)
            assert g.has_traffic_light == f.has_traffic_light  # every signalised connector here has a light stop line
        if f.layer == "STOP_LINE":
            assert (g.lane_id, g.stop_line_type) == (None, f.stop_line_type)


def test_gdal_reads_the_map_as_nuplan_does(exported) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    geopandas = pytest.importorskip("geopandas")
    scenarios, paths = exported
    path = paths[scenarios[0].meta.map_name]
    meta = geopandas.read_file(path, layer="meta", engine="pyogrio")
    crs = meta.loc[meta["key"] == "projectedCoordSystem", "value"].iloc[0]
    assert crs == "EPSG:32611"
    frames = {}
    for layer in NUPLAN_LAYERS:
        frame = pyogrio.read_dataframe(path, layer=layer, fid_as_index=True)
        assert frame.crs.to_epsg() == 32611, layer
        frames[layer] = frame.to_crs(crs)
    index = MapIndex.open(path)
    by_key = {(f.layer, f.feature_id): f for f in index.features}
    baselines_of = {f.baseline_owner(): f for f in index.features if f.layer == "BASELINE_PATH"}
    lanes = frames["lanes_polygons"]
    assert {"lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps"} <= set(lanes.columns)
    conns = frames["lane_connectors"]
    assert {"entry_lane_fid", "exit_lane_fid", "lane_group_connector_fid", "speed_limit_mps",
            "traffic_light_stop_line_fids", "intersection_fid"} <= set(conns.columns)
    assert set(conns.geometry.geom_type) == {"LineString"}
    for fid in lanes.index[:5]:
        lane = by_key[("LANE", str(fid))]
        row = lanes.loc[fid]
        assert (str(int(row.lane_group_fid)), int(row.lane_index), float(row.speed_limit_mps)) == (
            lane.roadblock_id, lane.lane_index, lane.speed_limit_mps)
        np.testing.assert_array_equal(np.asarray(row.geometry.exterior.coords)[:-1], lane.coords_world_m)
    signalised = 0
    for fid in conns.index[:20]:
        conn = by_key[("LANE_CONNECTOR", str(fid))]
        row = conns.loc[fid]
        assert (str(int(row.entry_lane_fid)), str(int(row.exit_lane_fid)), str(int(row.lane_group_connector_fid)),
                str(int(row.intersection_fid))) == (conn.entry_lane_id, conn.exit_lane_id, conn.roadblock_id,
                                                    conn.intersection_id)
        # the devkit's has_traffic_lights(): bool(traffic_light_stop_line_fids)
        assert isinstance(row.traffic_light_stop_line_fids, str)
        assert bool(row.traffic_light_stop_line_fids) == conn.has_traffic_light
        for stop_fid in filter(None, row.traffic_light_stop_line_fids.split(",")):
            stop = by_key[("STOP_LINE", stop_fid)]
            assert (stop.stop_line_type, stop.lane_id) == ("TRAFFIC_LIGHT", conn.exit_lane_id)  # the upstream lane
        signalised += bool(conn.has_traffic_light)
        # the connector's LINESTRING is its baseline path
        baseline = baselines_of[("LANE_CONNECTOR", str(fid))]
        np.testing.assert_array_equal(np.asarray(row.geometry.coords), baseline.coords_world_m)
        # nuPlan's direction: the connector leaves its exit_lane_fid lane and enters its entry_lane_fid lane
        line = np.asarray(row.geometry.coords)
        upstream, downstream = (baselines_of[("LANE", str(int(v)))].coords_world_m
                                for v in (row.exit_lane_fid, row.entry_lane_fid))
        np.testing.assert_allclose(line[0], upstream[-1], atol=1e-6)
        np.testing.assert_allclose(line[-1], downstream[0], atol=1e-6)
    gen = frames["gen_lane_connectors_scaled_width_polygons"]
    assert set(gen.lane_connector_fid) == set(conns.index)
    paths_df = frames["baseline_paths"]
    on_lane = paths_df.lane_fid.notna()
    assert (on_lane ^ paths_df.lane_connector_fid.notna()).all()
    assert set(paths_df.lane_fid[on_lane].astype(int)) == set(lanes.index)
    assert set(paths_df.lane_connector_fid[~on_lane].astype(int)) == set(conns.index)
    stops = frames["stop_polygons"]
    types = ("PED_CROSSING", "STOP_SIGN", "TRAFFIC_LIGHT", "TURN_STOP", "YIELD", "UNKNOWN")
    for fid in stops.index:
        assert types[int(stops.loc[fid, "stop_polygon_type_fid"])] == by_key[("STOP_LINE", str(fid))].stop_line_type
    groups = frames["lane_groups_polygons"]
    assert set(groups.index) == {int(lane.roadblock_id) for key, lane in by_key.items() if key[0] == "LANE"}
    assert set(groups.geometry.geom_type) == {"Polygon"}
    counts = {layer: sum(f.layer == layer for f in index.features) for layer in ("INTERSECTION", "CROSSWALK")}
    assert (len(frames["intersections"]), len(frames["crosswalks"])) == (counts["INTERSECTION"], counts["CROSSWALK"])
    assert min(counts.values()) > 0, counts  # the synthetic city has both
    # What the devkit's lane graph needs: every layer it opens, and id columns GDAL reads as integers (one NULL
    # would make a column float, and str(12.0) misses the fid index).
    for layer in ("boundaries", "lane_group_connectors", "road_segments", "walkways", "carpark_areas",
                  "generic_drivable_areas"):
        frames[layer] = pyogrio.read_dataframe(path, layer=layer, fid_as_index=True)
    for layer, columns in {"lanes_polygons": ("lane_group_fid", "left_boundary_fid", "right_boundary_fid"),
                           "lane_connectors": ("entry_lane_fid", "exit_lane_fid", "lane_group_connector_fid"),
                           "gen_lane_connectors_scaled_width_polygons": ("left_boundary_fid", "right_boundary_fid"),
                           "lane_group_connectors": ("from_lane_group_fid", "to_lane_group_fid", "intersection_fid")
                           }.items():
        for column in columns:
            assert frames[layer][column].dtype.kind == "i", (layer, column)
    boundaries = frames["boundaries"]
    sides = list(lanes.left_boundary_fid) + list(lanes.right_boundary_fid)
    sides += list(gen.left_boundary_fid) + list(gen.right_boundary_fid)
    assert sorted(sides) == sorted(boundaries.index)  # one per side, each used once
    for fid in lanes.index[:5]:  # the left boundary lies left of the baseline's start, the right one right of it
        start, second = baselines_of[("LANE", str(fid))].coords_world_m[:2]
        for column, sign in (("left_boundary_fid", 1.0), ("right_boundary_fid", -1.0)):
            first = np.asarray(boundaries.loc[lanes.loc[fid, column]].geometry.coords)[0]
            d, o = second - start, first - start
            assert sign * (d[0] * o[1] - d[1] * o[0]) > 0
    rbc = frames["lane_group_connectors"]
    assert set(rbc.index) == {int(c.roadblock_id) for key, c in by_key.items() if key[0] == "LANE_CONNECTOR"}
    for fid in conns.index[:20]:
        conn, row = by_key[("LANE_CONNECTOR", str(fid))], rbc.loc[int(conns.loc[fid, "lane_group_connector_fid"])]
        assert (str(row.from_lane_group_fid), str(row.to_lane_group_fid)) == (
            by_key[("LANE", conn.exit_lane_id)].roadblock_id, by_key[("LANE", conn.entry_lane_id)].roadblock_id)
    assert set(frames["road_segments"].index) == set(groups.index)


def test_projected_crs_strings() -> None:
    assert parse_projected_crs("epsg:32611") == 32611
    assert parse_projected_crs("+proj=utm +zone=19 +datum=WGS84 +units=m +no_defs") == 32619
    assert parse_projected_crs("+proj=utm +zone=48 +south +datum=WGS84") == 32748
    with pytest.raises(ValueError, match="projectedCoordSystem"):
        parse_projected_crs("WGS84")


def _lane(fid: str, **kw) -> MapFeature:
    coords = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 3.0], [0.0, 3.0]])
    return MapFeature(fid, "LANE", coords, roadblock_id="1", lane_index=0, speed_limit_mps=10.0, **kw)


def test_write_refuses_bad_features(tmp_path: Path) -> None:
    out = tmp_path / "map.gpkg"
    with pytest.raises(ScenarioError, match="LANE/017.*canonical"):
        write_map_gpkg(out, [_lane("017")])
    with pytest.raises(ScenarioError, match="LANE/a1"):
        write_map_gpkg(out, [_lane("a1")])
    with pytest.raises(ScenarioError, match="LANE/5: roadblock_id"):
        write_map_gpkg(out, [replace(_lane("5"), roadblock_id="x")])
    moved = replace(_lane("5"), coords_world_m=_lane("5").coords_world_m + 1.0)
    with pytest.raises(ScenarioError, match="LANE/5: two copies differ in coords_world_m"):
        write_map_gpkg(out, [_lane("5"), moved])
    with pytest.raises(ScenarioError, match="LANE/5: two copies differ in speed_limit_mps"):
        write_map_gpkg(out, [_lane("5"), replace(_lane("5"), speed_limit_mps=3.0)])
    with pytest.raises(ScenarioError, match="LANE/5: field turn_type"):
        write_map_gpkg(out, [_lane("5", turn_type="LEFT")])
    path = MapFeature("9", "BASELINE_PATH", np.array([[0.0, 1.5], [10.0, 1.5]]), lane_id="6")
    with pytest.raises(ScenarioError, match="BASELINE_PATH/9: lane_id '6' names no LANE"):
        write_map_gpkg(out, [_lane("5"), path])
    with pytest.raises(ValueError, match="utm_epsg"):
        write_map_gpkg(out, [_lane("5")], utm_epsg=4326)
    assert not out.exists()
    write_map_gpkg(out, [_lane("5"), _lane("5"), replace(path, lane_id="5")])  # identical copies merge
    features = MapIndex.open(out).features
    assert [(f.layer, f.feature_id) for f in features] == [("BASELINE_PATH", "9"), ("LANE", "5")]


@pytest.fixture()
def good_map(tmp_path: Path) -> Path:
    out = tmp_path / "good.gpkg"
    path = MapFeature("9", "BASELINE_PATH", np.array([[0.0, 1.5], [10.0, 1.5]]), lane_id="5")
    write_map_gpkg(out, [_lane("5"), path], utm_epsg=32619)
    return out


def test_read_errors_name_the_file_layer_and_column(good_map: Path, tmp_path: Path) -> None:
    assert MapIndex.open(good_map).epsg == 32619
    with pytest.raises(SourceError, match="expected EPSG:32611"):
        MapIndex.open(good_map, expected_epsg=32611)
    no_layer = copy_with_sql(good_map, tmp_path / "no_layer.gpkg", "DROP TABLE crosswalks",
                     "DELETE FROM gpkg_contents WHERE table_name = 'crosswalks'",
                     "DELETE FROM gpkg_geometry_columns WHERE table_name = 'crosswalks'")
    with pytest.raises(SourceError, match=r"no_layer\.gpkg: no layer 'crosswalks'"):
        MapIndex.open(no_layer)
    no_column = copy_with_sql(good_map, tmp_path / "no_column.gpkg",
                              "ALTER TABLE lanes_polygons DROP COLUMN lane_index")
    with pytest.raises(SourceError, match=r"no_column\.gpkg: layer 'lanes_polygons' has no column 'lane_index'"):
        MapIndex.open(no_column)
    curve = copy_with_sql(good_map, tmp_path / "curve.gpkg",
                  "UPDATE gpkg_geometry_columns SET geometry_type_name = 'CURVEPOLYGON' "
                  "WHERE table_name = 'crosswalks'")
    with pytest.raises(SourceError, match=r"curve\.gpkg: layer 'crosswalks'.*CURVEPOLYGON"):
        MapIndex.open(curve)
    no_meta = copy_with_sql(good_map, tmp_path / "no_meta.gpkg", "DELETE FROM meta WHERE key = 'projectedCoordSystem'")
    with pytest.raises(SourceError, match=r"no_meta\.gpkg: layer 'meta' has no 'projectedCoordSystem'"):
        MapIndex.open(no_meta)
    bad_type = copy_with_sql(good_map, tmp_path / "bad_type.gpkg", "UPDATE lanes_polygons SET lane_index = 'left'")
    with pytest.raises(SourceError, match=r"bad_type\.gpkg: layer 'lanes_polygons' fid 5 column 'lane_index'"):
        MapIndex.open(bad_type)
    with pytest.raises(SourceError, match="missing.gpkg"):
        read_map_features(tmp_path / "missing.gpkg", np.zeros(1), np.zeros(1))
    old = copy_with_sql(good_map, tmp_path / "old.gpkg", "UPDATE meta SET value = '1' WHERE key = 'tiwm_map_format'")
    with pytest.raises(SourceError, match=r"old\.gpkg: layer 'meta': tiwm_map_format '1'.*reversed"):
        MapIndex.open(old)


def test_baselines_join_their_lane_or_connector_by_link_not_by_equal_id(tmp_path: Path) -> None:
    # As on real maps: lane and connector fids are separate id spaces (both 5 here), and a baseline
    # path's own fid is unrelated to its lane's.
    lane = _lane("5")
    connector = MapFeature("5", "LANE_CONNECTOR", np.array([[10.0, 0.0], [30.0, 0.0], [30.0, 3.0], [10.0, 3.0]]),
                           roadblock_id="7", exit_lane_id="5", entry_lane_id="6", intersection_id="8",
                           speed_limit_mps=10.0, has_traffic_light=False)
    downstream = replace(_lane("6"), coords_world_m=_lane("6").coords_world_m + [30.0, 0.0])
    lane_path = MapFeature("100", "BASELINE_PATH", np.array([[0.0, 1.5], [10.0, 1.5]]), lane_id="5")
    conn_path = MapFeature("101", "BASELINE_PATH", np.array([[10.0, 1.5], [30.0, 1.5]]), lane_connector_id="5")
    out = tmp_path / "map.gpkg"
    write_map_gpkg(out, [lane, connector, downstream, lane_path, conn_path])
    index = MapIndex.open(out)
    by_key = {(f.layer, f.feature_id): f for f in index.features}
    assert by_key[("BASELINE_PATH", "101")].baseline_owner() == ("LANE_CONNECTOR", "5")
    assert by_key[("BASELINE_PATH", "100")].baseline_owner() == ("LANE", "5")
    # a box on the lane alone (x < 9, margin 0.5) brings the lane's baseline, not the connector's
    near = index.features_near(np.array([2.0, 8.0]), np.array([1.5, 1.5]), margin_m=0.5)
    assert [(f.layer, f.feature_id) for f in near] == [("BASELINE_PATH", "100"), ("LANE", "5")]
    # a box on the connector alone brings its baseline
    near = index.features_near(np.array([20.0]), np.array([1.5]), margin_m=0.5)
    assert [(f.layer, f.feature_id) for f in near] == [("BASELINE_PATH", "101"), ("LANE_CONNECTOR", "5")]
    with pytest.raises(ScenarioError, match="BASELINE_PATH/101: lane_connector_id '9' names no LANE_CONNECTOR"):
        write_map_gpkg(tmp_path / "bad.gpkg", [lane, replace(conn_path, lane_connector_id="9")])
    with pytest.raises(ScenarioError, match="BASELINE_PATH/100.*not both"):
        write_map_gpkg(tmp_path / "bad.gpkg", [lane, connector, replace(lane_path, lane_connector_id="5")])


def _stored_in_lonlat(source: Path, target: Path, layers: tuple[str, ...] = NUPLAN_LAYERS) -> Path:
    """A copy of the UTM map `source` whose feature `layers` are stored in WGS 84 longitude/latitude
    (EPSG:4326, a GeoPackage's mandatory SRS row) while `meta` still names the UTM zone: how the
    released nuPlan maps are stored, by third-party accounts."""
    import pyproj

    to_lonlat = pyproj.Transformer.from_crs(32611, 4326, always_xy=True)
    statements = []
    with GeoPackage.open(source) as gpkg:
        for name in layers:
            layer = gpkg.read_layer(name, columns=[])
            for fid, geometry in zip(layer.fids, layer.geometries, strict=True):
                lonlat = shapely.transform(
                    geometry, lambda xy: np.column_stack(to_lonlat.transform(xy[:, 0], xy[:, 1])))
                blob = b"GP" + bytes([0, 1]) + struct.pack("<i", 4326) + shapely.to_wkb(lonlat, byte_order=1)
                statements.append(f"UPDATE {name} SET geom = X'{blob.hex()}' WHERE fid = {int(fid)}")
            statements.append(f"UPDATE gpkg_geometry_columns SET srs_id = 4326 WHERE table_name = '{name}'")
            statements.append(f"UPDATE gpkg_contents SET srs_id = 4326 WHERE table_name = '{name}'")
    return copy_with_sql(source, target, *statements)


def test_layers_stored_in_another_crs_are_reprojected_to_the_maps(exported, tmp_path: Path) -> None:
    scenarios, paths = exported
    source = paths[scenarios[0].meta.map_name]
    lonlat = _stored_in_lonlat(source, tmp_path / "lonlat.gpkg")
    with GeoPackage.open(lonlat) as gpkg:  # the fixture really stores degrees
        x, y = gpkg.read_layer("lanes_polygons", columns=[]).geometries[0].exterior.coords[0]
        assert -180 <= x <= 180 and -90 <= y <= 90 and gpkg.srs(4326).organization == "EPSG"
    utm, projected = MapIndex.open(source), MapIndex.open(lonlat)
    assert projected.epsg == 32611
    assert [(f.layer, f.feature_id) for f in projected.features] == [(f.layer, f.feature_id) for f in utm.features]
    for f, g in zip(utm.features, projected.features, strict=True):
        np.testing.assert_allclose(g.coords_world_m, f.coords_world_m, rtol=0, atol=1e-6)
    for fid, polygon in utm.roadblock_polygons.items():
        assert shapely.equals_exact(projected.roadblock_polygons[fid], polygon, tolerance=1e-6)
    scenario = scenarios[0]
    near = projected.features_near(scenario.ego.x_world_m, scenario.ego.y_world_m, MAP_MARGIN_M,
                                   placement_rotation_rad(scenario))
    _assert_same_features(near, scenario.map_features, "lon/lat map", atol_m=1e-6)  # measured: ~1.4e-9 m
    # a map already in its own CRS is read without a transform: the round trip stays exact
    assert all(np.array_equal(f.coords_world_m, g.coords_world_m)
               for f, g in zip(utm.features, MapIndex.open(source).features, strict=True))


@pytest.mark.parametrize(
    "sql, message",
    [
        ("UPDATE gpkg_geometry_columns SET srs_id = 0 WHERE table_name = 'crosswalks'",
         "layer 'crosswalks': srs_id 0 is an undefined coordinate system"),
        ("UPDATE gpkg_geometry_columns SET srs_id = 999 WHERE table_name = 'crosswalks'",
         "no srs_id 999 in gpkg_spatial_ref_sys (the CRS of layer 'crosswalks')"),
        ("INSERT INTO gpkg_spatial_ref_sys VALUES ('mystery', 998, 'ACME', 1, 'not a wkt', '')",
         "layer 'crosswalks': gpkg_spatial_ref_sys row 998 ('mystery') is not a usable CRS"),
    ],
    ids=["undefined", "missing-row", "bad-definition"],
)
def test_a_layer_whose_crs_cannot_be_resolved_is_named(good_map: Path, tmp_path: Path, sql: str, message: str) -> None:
    statements = [sql]
    if "998" in sql:
        statements.append("UPDATE gpkg_geometry_columns SET srs_id = 998 WHERE table_name = 'crosswalks'")
    broken = copy_with_sql(good_map, tmp_path / "broken.gpkg", *statements)
    with pytest.raises(SourceError) as error:
        MapIndex.open(broken)
    assert str(broken) in str(error.value) and message in str(error.value)

"""GeoPackage reader/writer (`tiwm_data.nuplan.gpkg`, `tiwm_data.export.gpkg_writer`): round trips,
determinism, GDAL interop, bad inputs.

The GDAL tests (pyogrio, geopandas) read our files the way nuPlan's `GPKGMapsDB` does and write files for our reader;
they are skipped when pyogrio is not installed.

The `meta` values follow what nuPlan maps are reported to hold (`projectedCoordSystem` = "epsg:326zz", e.g.
"epsg:32619" for Boston, with `geographicCoordSystem` = "epsg:4326"); nuPlan passes the value to `to_crs`, which
accepts either an EPSG string or a PROJ string, so the exact spelling does not matter to it.
"""

from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

import numpy as np
import pyproj
import pytest
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon

from tiwm_data.core.errors import OutputDirError, SourceError
from tiwm_data.export.gpkg_writer import LayerSpec, write_geopackage
from tiwm_data.nuplan.gpkg import GeoPackage, list_layers, read_layer, read_meta
from tiwm_data.nuplan.gpkg_format import GPKG_APPLICATION_ID, GPKG_USER_VERSION, SrsSpec

VEGAS_SRS = SrsSpec.utm_wgs84(11)  # EPSG:32611, nuPlan's us-nv-las-vegas-strip
X0_M, Y0_M = 664_000.0, 3_997_000.0  # a point in Las Vegas, UTM 11N metres


def _square(x_m: float, y_m: float, size_m: float) -> list[tuple[float, float]]:
    return [(x_m, y_m), (x_m + size_m, y_m), (x_m + size_m, y_m + size_m), (x_m, y_m + size_m)]


def _sample_layers() -> list[LayerSpec]:
    lane_with_hole = Polygon(_square(X0_M, Y0_M, 10.0), [_square(X0_M + 2.0, Y0_M + 2.0, 3.0)])
    lanes = LayerSpec(
        name="lanes_polygons",
        geometry_type_name="POLYGON",
        columns={"lane_fid": "INTEGER", "lane_index": "INTEGER", "speed_limit_mps": "REAL", "name": "TEXT"},
        fids=[7, 3, 12],  # not sorted: the reader returns rows by fid
        values={
            "lane_fid": [70, 30, 120],
            "lane_index": [0, None, 1],
            "speed_limit_mps": [13.4, 8.9, None],
            "name": ["a", None, "ünïcode"],
        },
        geometries=[lane_with_hole, Polygon(_square(X0_M + 20.0, Y0_M, 5.0)), Polygon(_square(X0_M, Y0_M - 9.5, 1.25))],
    )
    baselines = LayerSpec(
        name="baseline_paths",
        geometry_type_name="LINESTRING",
        columns={"lane_fid": "INTEGER", "lane_connector_fid": "INTEGER"},
        fids=np.array([1, 2], dtype=np.int64),
        values={"lane_fid": [70, None], "lane_connector_fid": [None, 5]},
        geometries=[
            LineString([(X0_M, Y0_M), (X0_M + 10.0, Y0_M + 0.5), (X0_M + 20.0, Y0_M + 2.0)]),
            LineString([(X0_M + 20.0, Y0_M + 2.0), (X0_M + 30.123456789, Y0_M + 9.87654321)]),
        ],
    )
    intersections = LayerSpec(
        name="intersections",
        geometry_type_name="MULTIPOLYGON",
        columns={},
        fids=[1, 2],
        values={},
        geometries=[
            MultiPolygon([Polygon(_square(X0_M + 40.0, Y0_M, 4.0)), Polygon(_square(X0_M + 50.0, Y0_M, 2.0))]),
            None,  # a NULL geometry
        ],
    )
    mixed = LayerSpec(
        name="traffic_lights",
        geometry_type_name="GEOMETRY",
        columns={"score": "REAL"},
        fids=[1, 2, 3],
        values={"score": np.array([0.5, np.nan, 2.0])},  # NaN is stored as NULL
        geometries=[Point(X0_M, Y0_M), LineString([(X0_M, Y0_M), (X0_M + 1, Y0_M + 1)]), Polygon()],
    )
    meta = LayerSpec(
        name="meta",
        geometry_type_name=None,
        columns={"key": "TEXT", "value": "TEXT"},
        fids=[1, 2],
        values={"key": ["projectedCoordSystem", "geographicCoordSystem"], "value": ["epsg:32611", "epsg:4326"]},
    )
    return [lanes, baselines, intersections, mixed, meta]


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("gpkg") / "map.gpkg"
    write_geopackage(path, _sample_layers(), VEGAS_SRS)
    return path


def _expected(spec: LayerSpec) -> tuple[list[int], dict[str, list], list]:
    """The spec's rows sorted by fid, with NaN as None (SQLite has no NaN)."""
    order = np.argsort(np.asarray(spec.fids))
    values = {}
    for name, column in spec.values.items():
        items = list(column.tolist() if isinstance(column, np.ndarray) else column)
        values[name] = [None if v is None or v != v else v for v in (items[i] for i in order)]
    geometries = [spec.geometries[i] for i in order] if spec.geometries is not None else None
    return [int(np.asarray(spec.fids)[i]) for i in order], values, geometries


def _assert_same_geometries(got: list, expected: list) -> None:
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        if e is None:
            assert g is None
        elif e.is_empty:
            assert g.is_empty and g.geom_type == e.geom_type
        else:
            assert shapely.equals_exact(g, e, tolerance=1e-9), (g, e)


# --- our writer, our reader -----------------------------------------------------------------------------------------


def test_round_trip_every_layer(written: Path) -> None:
    with GeoPackage.open(written) as gpkg:
        for spec in _sample_layers():
            layer = gpkg.read_layer(spec.name)
            fids, values, geometries = _expected(spec)
            assert layer.fids.dtype == np.int64 and layer.fids.tolist() == fids
            assert list(layer.columns) == list(spec.columns)
            for name in spec.columns:
                got = layer.columns[name]
                assert (got.tolist() if isinstance(got, np.ndarray) else got) == values[name], name
            if spec.geometry_type_name is None:
                assert layer.geometries is None and layer.srs_id is None
            else:
                assert layer.srs_id == 32611 and layer.geometry_type_name == spec.geometry_type_name
                _assert_same_geometries(layer.geometries, geometries)


def test_column_types_on_read(written: Path) -> None:
    layer = read_layer(written, "lanes_polygons")
    assert layer.columns["lane_fid"].dtype == np.int64  # no NULL: an array
    assert layer.columns["lane_index"] == [None, 0, 1]  # a NULL: a list, rows by fid 3, 7, 12
    assert read_layer(written, "traffic_lights").columns["score"] == [0.5, None, 2.0]
    subset = read_layer(written, "lanes_polygons", columns=["name", "lane_fid"])
    assert list(subset.columns) == ["name", "lane_fid"] and len(subset) == 3


def test_layers_srs_and_meta(written: Path) -> None:
    with GeoPackage.open(written) as gpkg:
        infos = {info.name: info for info in gpkg.layers()}
        assert list(infos) == [spec.name for spec in _sample_layers()]
        assert infos["meta"].data_type == "attributes" and infos["meta"].geometry_column is None
        lanes = infos["lanes_polygons"]
        assert (lanes.data_type, lanes.geometry_column, lanes.geometry_type_name) == ("features", "geom", "POLYGON")
        assert lanes.bounds == (X0_M, Y0_M - 9.5, X0_M + 25.0, Y0_M + 10.0)
        assert gpkg.srs(32611) == VEGAS_SRS
        assert gpkg.srs(4326).organization == "EPSG"
        assert gpkg.read_meta()["projectedCoordSystem"] == "epsg:32611"
    assert read_meta(written) == {"projectedCoordSystem": "epsg:32611", "geographicCoordSystem": "epsg:4326"}
    assert [info.name for info in list_layers(written)] == list(infos)


def test_file_header_pragmas(written: Path) -> None:
    connection = sqlite3.connect(written)
    try:
        assert connection.execute("PRAGMA application_id").fetchone()[0] == GPKG_APPLICATION_ID
        assert connection.execute("PRAGMA user_version").fetchone()[0] == GPKG_USER_VERSION
        rows = connection.execute("SELECT srs_id, organization FROM gpkg_spatial_ref_sys ORDER BY srs_id").fetchall()
        assert rows == [(-1, "NONE"), (0, "NONE"), (4326, "EPSG"), (32611, "EPSG")]
        (blob,) = connection.execute("SELECT geom FROM lanes_polygons WHERE fid = 7").fetchone()
    finally:
        connection.close()
    # magic, version 0, flags: little-endian + envelope indicator 1; srs_id; envelope minx, maxx, miny, maxy
    assert blob[:4] == b"GP\x00\x03"
    assert struct.unpack_from("<i4d", blob, 4) == (32611, X0_M, X0_M + 10, Y0_M, Y0_M + 10)


def test_rewrite_is_byte_identical(tmp_path: Path, written: Path) -> None:
    again = tmp_path / "again.gpkg"
    write_geopackage(again, _sample_layers(), VEGAS_SRS)
    first = again.read_bytes()
    write_geopackage(again, _sample_layers(), VEGAS_SRS)  # overwrite in place
    assert again.read_bytes() == first == written.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.gpkg"]  # no temp or journal files left


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "map.gpkg"
    path.write_bytes(b"old")
    bad = LayerSpec("meta", None, {"key": "TEXT"}, [1], {"key": [3]})  # an int in a TEXT column
    with pytest.raises(ValueError, match=r"layer 'meta' column 'key' fid 1"):
        write_geopackage(path, [bad], VEGAS_SRS)
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["map.gpkg"]
    with pytest.raises(OutputDirError, match="no-such-dir"):
        write_geopackage(tmp_path / "no-such-dir" / "map.gpkg", _sample_layers(), VEGAS_SRS)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(geometry_type_name="POLYGON", geometries=[LineString([(0, 0), (1, 1)])]), "a LineString in a POLYGON"),
        (dict(geometry_type_name="LINESTRING", geometries=[LineString([(0, 0, 1), (1, 1, 1)])]), "z coordinates"),
        (dict(geometry_type_name="CIRCULARSTRING", geometries=[None]), "geometry_type_name must be one of"),
        (dict(fids=[1, 1], values={"v": [1, 2]}), "fids must be distinct"),
        (dict(fids=[-1]), "non-negative"),
        (dict(values={"v": [1.5]}), "not a valid INTEGER"),
        (dict(columns={"fid": "INTEGER"}, values={"fid": [1]}), "invalid or duplicate column name"),
        (dict(columns={"v": "DATE"}), "has type 'DATE'"),
        (dict(name="gpkg_x"), "invalid table name"),
        (dict(values={"v": [1, 2]}), "2 values for 1 fids"),
    ],
    ids=["wrong-type", "z", "curve", "dup-fid", "neg-fid", "float-in-int", "fid-column", "date", "name", "length"],
)
def test_writer_rejects_bad_specs(tmp_path: Path, kwargs: dict, message: str) -> None:
    fields = dict(name="layer", geometry_type_name=None, columns={"v": "INTEGER"}, fids=[1], values={"v": [1]})
    fields.update(kwargs)
    with pytest.raises(ValueError, match=message):
        write_geopackage(tmp_path / "x.gpkg", [LayerSpec(**fields)], VEGAS_SRS)
    assert not list(tmp_path.iterdir())


def test_utm_srs_definitions() -> None:
    assert pyproj.CRS.from_wkt(SrsSpec.utm_wgs84(11).definition).to_epsg() == 32611
    south = SrsSpec.utm_wgs84(48, north=False)
    assert (south.srs_id, pyproj.CRS.from_wkt(south.definition).to_epsg()) == (32748, 32748)


# --- bad inputs -----------------------------------------------------------------------------------------------------


def _tamper(written: Path, tmp_path: Path, sql: str, *params: object) -> Path:
    path = tmp_path / "tampered.gpkg"
    path.write_bytes(written.read_bytes())
    connection = sqlite3.connect(path)
    connection.execute(sql, params)
    connection.commit()
    connection.close()
    return path


def test_text_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "map.gpkg"
    path.write_text("lanes, not a database\n")
    with pytest.raises(SourceError, match=r"map\.gpkg: not a GeoPackage \(not an SQLite database\)"):
        GeoPackage.open(path)
    with pytest.raises(SourceError, match="no such file"):
        GeoPackage.open(tmp_path / "missing.gpkg")


def test_truncated_file_is_refused(tmp_path: Path, written: Path) -> None:
    path = tmp_path / "half.gpkg"
    data = written.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match=r"half\.gpkg: truncated GeoPackage"):
        read_layer(path, "lanes_polygons")


def test_corrupt_pages_are_refused(tmp_path: Path, written: Path) -> None:
    path = tmp_path / "corrupt.gpkg"
    data = bytearray(written.read_bytes())
    data[4096:] = b"\xa5" * (len(data) - 4096)  # keep page 1 (the schema), garble every table's pages
    path.write_bytes(bytes(data))
    with pytest.raises(SourceError, match=r"corrupt\.gpkg: cannot read gpkg_\w+ \(database disk image is malformed\)"):
        GeoPackage.open(path)


def test_sqlite_without_gpkg_contents_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "plain.db"
    connection = sqlite3.connect(path)
    connection.execute("CREATE TABLE lanes (fid INTEGER PRIMARY KEY)")
    connection.commit()
    connection.close()
    with pytest.raises(SourceError, match=r"plain\.db: not a GeoPackage \(no gpkg_contents table\)"):
        GeoPackage.open(path)


def test_missing_layer_and_column_are_named(written: Path) -> None:
    with GeoPackage.open(written) as gpkg:
        with pytest.raises(SourceError, match=r"no layer 'lanes'; layers are: lanes_polygons, baseline_paths"):
            gpkg.read_layer("lanes")
        with pytest.raises(SourceError, match=r"layer 'lanes_polygons': no attribute column 'lane_id'"):
            gpkg.read_layer("lanes_polygons", columns=["lane_id"])


def test_unknown_geometry_type_name_is_refused(tmp_path: Path, written: Path) -> None:
    path = _tamper(written, tmp_path, "UPDATE gpkg_geometry_columns SET geometry_type_name = 'CIRCULARSTRING'")
    with pytest.raises(SourceError, match=r"tampered\.gpkg: layer 'lanes_polygons': unsupported geometry type "):
        read_layer(path, "lanes_polygons")


@pytest.mark.parametrize(
    "blob, message",
    [
        (b"XY\x00\x01" + struct.pack("<i", 32611) + shapely.to_wkb(Point(1, 2)), "not a GeoPackage geometry blob"),
        (b"GP\x00\x21" + struct.pack("<i", 32611) + shapely.to_wkb(Point(1, 2)), "ExtendedGeoPackageBinary"),
        (b"GP\x00\x0b" + struct.pack("<i", 32611), "invalid envelope indicator 5"),
        (b"GP\x00\x03" + struct.pack("<i", 32611) + b"\x00" * 8, "truncated or corrupt WKB"),
        (
            b"GP\x00\x01" + struct.pack("<i", 32611)
            + shapely.to_wkb(shapely.from_wkt("GEOMETRYCOLLECTION (POINT (1 2))")),
            "unsupported geometry type GEOMETRYCOLLECTION",
        ),
        (b"GP\x00\x01" + struct.pack("<i", 32611) + b"\x01\x03\x00\x00\x00\xff", "corrupt WKB geometry"),
    ],
    ids=["magic", "extended", "envelope", "short", "collection", "corrupt-wkb"],
)
def test_bad_geometry_blob_names_the_fid(tmp_path: Path, written: Path, blob: bytes, message: str) -> None:
    path = _tamper(written, tmp_path, "UPDATE traffic_lights SET geom = ? WHERE fid = 2", blob)
    with pytest.raises(SourceError, match=rf"tampered\.gpkg: layer 'traffic_lights' fid 2: {message}"):
        read_layer(path, "traffic_lights")


# --- GDAL interop ---------------------------------------------------------------------------------------------------


def test_gdal_reads_our_file_like_nuplan(written: Path) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    geopandas = pytest.importorskip("geopandas")
    assert [tuple(row) for row in pyogrio.list_layers(written)] == [
        ("lanes_polygons", "Polygon"), ("baseline_paths", "LineString"), ("intersections", "MultiPolygon"),
        ("traffic_lights", "Unknown"), ("meta", None),
    ]
    # nuPlan's GPKGMapsDB.load_vector_layer: the CRS from `meta`, then the layer by fid, then to_crs.
    meta = geopandas.read_file(written, layer="meta", engine="pyogrio")
    projection = meta[meta["key"] == "projectedCoordSystem"]["value"].iloc[0]
    for spec in _sample_layers()[:-1]:
        frame = pyogrio.read_dataframe(written, layer=spec.name, fid_as_index=True)
        assert frame.crs.to_epsg() == 32611
        frame = frame.to_crs(projection)  # same CRS: a no-op
        fids, values, geometries = _expected(spec)
        assert frame.index.tolist() == fids
        for name in spec.columns:
            got = [None if v is None or v != v else v for v in frame[name].tolist()]  # pandas NaN for NULL
            assert got == values[name], (spec.name, name)
        _assert_same_geometries([None if g is None else g for g in frame.geometry], geometries)


def test_our_reader_reads_a_gdal_file(tmp_path: Path) -> None:
    pyogrio = pytest.importorskip("pyogrio")
    geopandas = pytest.importorskip("geopandas")
    import pandas

    path = tmp_path / "gdal.gpkg"
    polygons = [Polygon(_square(X0_M, Y0_M, 4.0), [_square(X0_M + 1, Y0_M + 1, 1.0)]), None, Polygon()]
    frame = geopandas.GeoDataFrame(
        {
            "lane_fid": pandas.array([5, None, 7], dtype="Int64"),
            "speed_limit_mps": [1.5, None, 2.5],
            "name": ["x", None, "z"],
        },
        geometry=polygons,
        crs="EPSG:32611",
    )
    pyogrio.write_dataframe(frame, path, layer="lanes_polygons", driver="GPKG")
    lines = [LineString([(X0_M, Y0_M, 600.0), (X0_M + 1, Y0_M, 601.5)]), LineString([(0, 0, 0), (1, 1, 1)])]
    pyogrio.write_dataframe(geopandas.GeoDataFrame({"n": [1, 2]}, geometry=lines, crs="EPSG:32611"), path,
                            layer="lines")
    points = geopandas.GeoDataFrame(geometry=[Point(X0_M, Y0_M), Point(1, 2)], crs="EPSG:32611")
    pyogrio.write_dataframe(points, path, layer="points")  # GDAL writes points without an envelope
    meta = pandas.DataFrame({"key": ["projectedCoordSystem"], "value": ["epsg:32611"]})
    pyogrio.write_dataframe(meta, path, layer="meta", driver="GPKG")

    with GeoPackage.open(path) as gpkg:
        assert [info.name for info in gpkg.layers()] == ["lanes_polygons", "lines", "points", "meta"]
        lanes = gpkg.read_layer("lanes_polygons")
        assert lanes.fids.tolist() == [1, 2, 3] and lanes.srs_id == 32611
        assert lanes.columns == {"lane_fid": [5, None, 7], "speed_limit_mps": [1.5, None, 2.5],
                                 "name": ["x", None, "z"]}
        _assert_same_geometries(lanes.geometries, polygons)
        z_lines = gpkg.read_layer("lines")
        assert z_lines.columns["n"].tolist() == [1, 2]
        _assert_same_geometries(z_lines.geometries, lines)  # z is kept
        assert all(g.has_z for g in z_lines.geometries)
        _assert_same_geometries(gpkg.read_layer("points").geometries, list(points.geometry))
        assert gpkg.read_meta() == {"projectedCoordSystem": "epsg:32611"}
        assert gpkg.srs(32611).organization_coordsys_id == 32611

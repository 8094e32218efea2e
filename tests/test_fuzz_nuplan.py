"""Property-based fuzzing of the nuPlan log reader and the GeoPackage map reader (issue 10).

A valid log and map, generated at test time, are corrupted at random: NULLs and values of any type in the
columns the reader reads, deleted rows, flipped bytes, a truncated file; for the map also mutated geometry
blobs (WKB), bad `gpkg_spatial_ref_sys` / `gpkg_contents` / `gpkg_geometry_columns` rows and attributes.
Every read must give a TiwmError (one line, naming the file) or a result that holds the data model's
invariants, never another exception, and nothing may be written: the files read keep their bytes and no
stray file appears. Examples are few (the suite has a minute for all fuzzing) and derandomized, so CI is
reproducible; raise TIWM_FUZZ_EXAMPLES locally to search longer.
"""

from __future__ import annotations

import shutil
import sqlite3
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from factories import fuzz_settings, tree_snapshot
from hypothesis import event, given
from hypothesis import strategies as st

from tiwm_data.core.errors import TiwmError
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.nuplan.db_schema import READ_COLUMNS
from tiwm_data.nuplan.gpkg import GeoPackage
from tiwm_data.nuplan.logs import read_log, read_log_tags
from tiwm_data.nuplan.map_layers import GEN_CONNECTOR_POLYGONS, GPKG_LAYERS, LANE_GROUPS, META_LAYER
from tiwm_data.nuplan.maps import MapIndex
from tiwm_data.nuplan.source import NuPlanConfig, NuPlanSource

_FUZZ = fuzz_settings(30)

_INT64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
_VALUES = st.one_of(st.none(), _INT64, st.floats(allow_nan=True, allow_infinity=True),
                    st.text(st.characters(blacklist_categories=("Cs",)), max_size=12), st.binary(max_size=12))


@contextmanager
def _copy(root: Path) -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="tiwm-fuzz-") as directory:
        copy = Path(directory) / "nuplan"
        shutil.copytree(root, copy)
        yield copy


def _rebuilt_without_constraints(connection: sqlite3.Connection, table: str) -> None:
    """Rebuild `table` without NOT NULL / PRIMARY KEY, so that any value can be stored (a crafted file)."""
    connection.execute(f'CREATE TABLE "fuzz_{table}" AS SELECT * FROM "{table}"')
    connection.execute(f'DROP TABLE "{table}"')
    connection.execute(f'ALTER TABLE "fuzz_{table}" RENAME TO "{table}"')


def _nth_rowid(connection: sqlite3.Connection, table: str, n: int) -> int | None:
    rowids = [r for (r,) in connection.execute(f'SELECT rowid FROM "{table}" ORDER BY rowid')]
    return rowids[n % len(rowids)] if rowids else None


def _apply_sql(path: Path, mutate: Callable[[sqlite3.Connection], None]) -> None:
    """Edit the file with SQL; one that an earlier mutation broke beyond editing, or whose constraints refuse
    the edit, stays as it is (still a test input)."""
    connection = sqlite3.connect(path, isolation_level=None)
    try:
        mutate(connection)
    except (sqlite3.Error, UnicodeDecodeError):
        pass
    finally:
        connection.close()


def _flip_bytes(path: Path, flips: list[tuple[int, int]]) -> None:
    data = bytearray(path.read_bytes())
    for offset, value in flips if data else ():
        data[offset % len(data)] = value
    path.write_bytes(bytes(data))


def _truncate(path: Path, fraction: float) -> None:
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * fraction)])


def _unchanged(root: Path, read: Callable[[], None]) -> None:
    """Run `read`: a TiwmError naming a file of the tree, or a result, is fine; any other exception, or a
    changed tree, fails."""
    before = tree_snapshot(root)
    try:
        read()
        event("read: a result")
    except TiwmError as exc:
        assert str(root) in str(exc), exc
        event(f"read: {type(exc).__name__}")
    assert tree_snapshot(root) == before, "a read wrote to its input tree"


# ------------------------------------------------------------------------------------------------ log reader

_LOG_CELLS = st.sampled_from([(t, c) for t, columns in READ_COLUMNS.items() for c in columns])

_LOG_MUTATIONS = st.one_of(
    st.tuples(st.just("value"), _LOG_CELLS, st.integers(0, 10_000), _VALUES),
    st.tuples(st.just("delete"), st.sampled_from(sorted(READ_COLUMNS)), st.integers(1, 5), st.integers(0, 4)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 2**31), st.integers(0, 255)), min_size=1,
                                         max_size=8)),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, exclude_max=True)),
)


def _corrupt_log(db: Path, mutation: tuple[Any, ...]) -> None:
    kind = mutation[0]
    if kind == "value":
        _, (table, column), n, value = mutation

        def update(connection: sqlite3.Connection) -> None:
            _rebuilt_without_constraints(connection, table)
            rowid = _nth_rowid(connection, table, n)
            connection.execute(f'UPDATE "{table}" SET "{column}" = ? WHERE rowid = ?', (value, rowid))

        _apply_sql(db, update)
    elif kind == "delete":  # every `every`-th row, from `first`
        _, table, every, first = mutation
        _apply_sql(db, lambda c: c.execute(f'DELETE FROM "{table}" WHERE rowid % ? = ?', (every, first % every)))
    elif kind == "flip":
        _flip_bytes(db, mutation[1])
    else:
        _truncate(db, mutation[1])


def _check_log_contents(db: Path) -> None:
    log = read_log(db)
    frames = len(log.lidar_pc_tokens)
    assert len(log.scene_names) == frames and len(log.ego.timestamp_us) == frames
    assert np.all(np.diff(log.ego.timestamp_us) > 0)
    assert np.all(np.isfinite(log.ego.x_world_m)) and np.all(np.isfinite(log.ego.y_world_m))
    for table in (log.agents, log.traffic_lights):
        assert np.all((table.frame_index >= 0) & (table.frame_index < frames))
    assert all(0 <= frame < frames and isinstance(kind, str) for frame, kind in log.tags)
    timestamps_us, tags, offered = read_log_tags(db)  # every merged lidar_pc, also those without an ego pose
    assert np.all(np.diff(timestamps_us) > 0) and len(timestamps_us) >= frames and offered.shape == timestamps_us.shape
    assert all(0 <= frame < len(timestamps_us) for frame, _ in tags)


@_FUZZ
@given(mutations=st.lists(_LOG_MUTATIONS, min_size=1, max_size=3))
def test_fuzzed_logs_give_a_clean_error_or_valid_scenarios(nuplan_root: Path, mutations: list[tuple[Any, ...]]) -> None:
    with _copy(nuplan_root) as root:
        (db,) = (root / "splits" / "mini").glob("*.db")
        for mutation in mutations:
            _corrupt_log(db, mutation)
        _unchanged(root, lambda: _check_log_contents(db))
        source = NuPlanSource(NuPlanConfig(str(db.parent), str(root / "maps")))

        def build() -> None:
            for scenario in source.part_scenarios(0):
                scenario.validate()

        _unchanged(root, build)


_EGO_FLOATS = {"x": "x_world_m", "y": "y_world_m", "vx": "vx_body_mps", "vy": "vy_body_mps",
               "acceleration_x": "ax_body_mps2", "acceleration_y": "ay_body_mps2", "angular_rate_z": "yaw_rate_radps"}


@_FUZZ
@given(column=st.sampled_from(sorted(_EGO_FLOATS)), n=st.integers(0, 10_000),
       value=st.floats(allow_nan=False, allow_infinity=False))
def test_a_changed_value_reads_back_exactly(nuplan_root: Path, column: str, n: int, value: float) -> None:
    """The correct-result half of the property: any finite value stored in a read column comes back as is."""
    with _copy(nuplan_root) as root:
        (db,) = (root / "splits" / "mini").glob("*.db")
        original = read_log(db)
        token: list[bytes] = []

        def update(connection: sqlite3.Connection) -> None:
            rowid = _nth_rowid(connection, "ego_pose", n)
            connection.execute(f'UPDATE ego_pose SET "{column}" = ? WHERE rowid = ?', (value, rowid))
            token.extend(t for (t,) in connection.execute(
                "SELECT lp.token FROM lidar_pc AS lp JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token "
                "WHERE ep.rowid = ?", (rowid,)))

        _apply_sql(db, update)
        got = getattr(read_log(db).ego, _EGO_FLOATS[column])
        want = getattr(original.ego, _EGO_FLOATS[column]).copy()
        want[original.lidar_pc_tokens.index(token[0].hex())] = value
        np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------------------------------------ map reader

_FEATURE_LAYERS = sorted({*GPKG_LAYERS.values(), GEN_CONNECTOR_POLYGONS, LANE_GROUPS})
_SRS_COLUMNS = ("srs_name", "srs_id", "organization", "organization_coordsys_id", "definition", "description")

_MAP_MUTATIONS = st.one_of(
    # A geometry blob: bytes overwritten, cut short, replaced or NULL.
    st.tuples(st.just("wkb"), st.sampled_from(_FEATURE_LAYERS), st.integers(0, 10_000),
              st.lists(st.tuples(st.integers(0, 2**16), st.integers(0, 255)), max_size=6),
              st.one_of(st.none(), st.integers(0, 200)), st.one_of(st.none(), st.binary(max_size=40))),
    st.tuples(st.just("srs"), st.sampled_from(_SRS_COLUMNS), st.integers(0, 10), _VALUES),
    st.tuples(st.just("contents"), st.sampled_from(["srs_id", "data_type", "table_name", "min_x"]),
              st.sampled_from(_FEATURE_LAYERS), _VALUES),
    st.tuples(st.just("geometry_columns"), st.sampled_from(["srs_id", "geometry_type_name", "column_name"]),
              st.sampled_from(_FEATURE_LAYERS), _VALUES),
    st.tuples(st.just("meta"), _VALUES),
    st.tuples(st.just("attribute"), st.sampled_from(sorted(GPKG_LAYERS.values())), st.integers(0, 10_000),
              st.integers(0, 20), _VALUES),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 2**31), st.integers(0, 255)), min_size=1,
                                         max_size=8)),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, exclude_max=True)),
)


def _mutated_blob(blob: bytes | None, flips: list[tuple[int, int]], cut: int | None,
                  replacement: bytes | None) -> bytes | None:
    if replacement is not None:
        return replacement
    if blob is None:
        return None
    data = bytearray(blob)
    for offset, value in flips if data else ():
        data[offset % len(data)] = value
    return bytes(data[:cut] if cut is not None else data)


def _corrupt_map(gpkg: Path, mutation: tuple[Any, ...]) -> None:
    kind = mutation[0]

    def sql(connection: sqlite3.Connection) -> None:
        if kind == "wkb":
            _, layer, n, flips, cut, replacement = mutation
            rowid = _nth_rowid(connection, layer, n)
            if rowid is not None:
                (blob,) = connection.execute(f'SELECT geom FROM "{layer}" WHERE rowid = ?', (rowid,)).fetchone()
                connection.execute(f'UPDATE "{layer}" SET geom = ? WHERE rowid = ?',
                                   (_mutated_blob(blob, flips, cut, replacement), rowid))
        elif kind == "srs":
            _, column, n, value = mutation
            _rebuilt_without_constraints(connection, "gpkg_spatial_ref_sys")
            connection.execute(f'UPDATE gpkg_spatial_ref_sys SET "{column}" = ? WHERE rowid = ?',
                               (value, _nth_rowid(connection, "gpkg_spatial_ref_sys", n)))
        elif kind in ("contents", "geometry_columns"):
            _, column, layer, value = mutation
            table = f"gpkg_{kind}"
            _rebuilt_without_constraints(connection, table)
            connection.execute(f'UPDATE "{table}" SET "{column}" = ? WHERE table_name = ?', (value, layer))
        elif kind == "meta":
            connection.execute(f'UPDATE "{META_LAYER}" SET value = ? WHERE key = ?',
                               (mutation[1], "projectedCoordSystem"))
        else:
            _, layer, n, k, value = mutation
            columns = [row[1] for row in connection.execute(f'PRAGMA table_info("{layer}")') if row[1] != "geom"]
            if columns:
                connection.execute(f'UPDATE "{layer}" SET "{columns[k % len(columns)]}" = ? WHERE rowid = ?',
                                   (value, _nth_rowid(connection, layer, n)))

    if kind == "flip":
        _flip_bytes(gpkg, mutation[1])
    elif kind == "truncate":
        _truncate(gpkg, mutation[1])
    else:
        _apply_sql(gpkg, sql)


def _read_map(gpkg: Path, scenario: Scenario) -> None:
    with GeoPackage.open(gpkg) as package:
        for info in package.layers():
            if info.srs_id is not None:
                package.srs(info.srs_id)
            package.read_layer(info.name)
    index = MapIndex.open(gpkg)
    for feature in index.features:
        feature.validate(str(gpkg))
    near = index.features_near(scenario.ego.x_world_m, scenario.ego.y_world_m)
    assert all(f in index.features for f in near)


@_FUZZ
@given(mutations=st.lists(_MAP_MUTATIONS, min_size=1, max_size=3))
def test_fuzzed_maps_give_a_clean_error_or_valid_features(nuplan_root: Path, nuplan_scenario: Scenario,
                                                          mutations: list[tuple[Any, ...]]) -> None:
    with _copy(nuplan_root) as root:
        (gpkg,) = (root / "maps").glob("*/*/map.gpkg")
        for mutation in mutations:
            _corrupt_map(gpkg, mutation)
        _unchanged(root, lambda: _read_map(gpkg, nuplan_scenario))
        if all(m[0] == "srs" for m in mutations):  # the SRS rows do not change the features
            try:
                features = MapIndex.open(gpkg).features
            except TiwmError:
                return
            original = MapIndex.open(next((nuplan_root / "maps").glob("*/*/map.gpkg"))).features
            assert [(f.layer, f.feature_id) for f in features] == [(f.layer, f.feature_id) for f in original]

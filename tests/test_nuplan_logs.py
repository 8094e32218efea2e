"""nuPlan log databases: a scenario written as a log reads back unchanged; nuPlan's table layout and
scene rule hold; bad files are named."""

from __future__ import annotations

import sqlite3
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from factories import copy_with_sql

from tiwm_data.core.errors import SourceError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.export.log_writer import log_file_name, write_scenario_log
from tiwm_data.nuplan.db_schema import create_tables
from tiwm_data.nuplan.logs import quaternion_yaw_rad, read_log, read_log_tags
from tiwm_data.nuplan.scenarios import Window, cut_windows


@pytest.fixture(scope="module")
def scenarios(small_synth: Path) -> list:
    return list(open_dataset(small_synth).iter_scenarios())


@pytest.fixture(scope="module")
def exported(scenarios: list, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    out = tmp_path_factory.mktemp("logs")
    return [write_scenario_log(out / f"{log_file_name(s)}.db", s) for s in scenarios]


def test_round_trip_is_exact(scenarios: list, exported: list[Path]) -> None:
    for scenario, path in zip(scenarios, exported, strict=True):
        log = read_log(path)
        assert log.logfile == path.stem and log.map_name == scenario.meta.map_name
        assert log.location == scenario.meta.location
        assert log.lidar_pc_tokens[30] == scenario.meta.scenario_id  # the tagged lidar_pc, nuPlan's scenario token
        for name in ("timestamp_us", "x_world_m", "y_world_m", "vx_body_mps", "vy_body_mps", "ax_body_mps2",
                     "ay_body_mps2", "yaw_rate_radps"):
            np.testing.assert_array_equal(getattr(log.ego, name), getattr(scenario.ego, name), err_msg=name)
        np.testing.assert_allclose(log.ego.heading_world_rad, scenario.ego.heading_world_rad, rtol=0, atol=1e-12)
        for name in ("frame_index", "track_token", "category", "x_world_m", "y_world_m", "heading_world_rad",
                     "length_m", "width_m", "vx_world_mps", "vy_world_mps"):
            np.testing.assert_array_equal(getattr(log.agents, name), getattr(scenario.agents, name), err_msg=name)
        for name in ("frame_index", "lane_connector_id", "status"):
            np.testing.assert_array_equal(getattr(log.traffic_lights, name), getattr(scenario.traffic_lights, name),
                                          err_msg=name)
        assert log.tags[0] == (30, scenario.meta.scenario_type)
        # the scene filter offers frames 2 .. n-3; the other types sit on the last frame, never offered
        assert np.flatnonzero(log.offered).tolist() == list(range(2, len(log.ego) - 2))
        assert all(frame == len(log.ego) - 1 for frame, _ in log.tags[1:])
        timestamps, tags, offered = read_log_tags(path)  # the light read used to count windows
        np.testing.assert_array_equal(timestamps, log.ego.timestamp_us)
        assert tags == log.tags
        np.testing.assert_array_equal(offered, log.offered)
        assert sorted({kind for _, kind in log.tags}) == sorted(scenario.meta.tags)


def test_nuplan_layout_and_scene_rule(scenarios: list, exported: list[Path]) -> None:
    connection = sqlite3.connect(exported[0])
    token, = connection.execute("SELECT token FROM log").fetchone()
    assert isinstance(token, bytes) and len(token) == 8
    assert connection.execute("SELECT typeof(token), typeof(timestamp) FROM lidar_pc LIMIT 1").fetchone() == \
        ("blob", "integer")
    # nuPlan's scenario query keeps the scenes ranked 3 … n-2 by name: the tagged lidar_pc must be in one.
    names = [name for name, in connection.execute("SELECT name FROM scene ORDER BY name")]
    kept = set(names[2:-2])
    tagged_scene, = connection.execute(
        """SELECT s.name FROM scenario_tag AS st JOIN lidar_pc AS lp ON lp.token = st.lidar_pc_token
           JOIN scene AS s ON s.token = lp.scene_token WHERE st.type = ?""",
        (scenarios[0].meta.scenario_type,)).fetchone()
    assert tagged_scene in kept
    # The ego is the rear axle of a nuPlan Pacifica log: one merged lidar, next/prev chain complete.
    assert connection.execute("SELECT channel FROM lidar").fetchall() == [("MergedPointCloud",)]
    assert connection.execute("SELECT COUNT(*) FROM lidar_pc WHERE next_token IS NULL").fetchone() == (1,)
    # The route, space-separated as the devkit splits it, the same in every scene: roadblocks and roadblock
    # connectors of the scenario's map, no id twice in a row.
    routes = {route for route, in connection.execute("SELECT roadblock_ids FROM scene")}
    (route,) = routes
    ids = route.split(" ")
    known = {f.roadblock_id for f in scenarios[0].map_features if f.layer in ("LANE", "LANE_CONNECTOR")}
    assert ids and set(ids) <= known and all(a != b for a, b in pairwise(ids))
    # The devkit's sensor queries join camera and image: present, empty.
    assert connection.execute("SELECT (SELECT COUNT(*) FROM camera) + (SELECT COUNT(*) FROM image)").fetchone() == (0,)
    connection.close()


def test_the_scene_filter_ranks_scenes_by_name(exported: list[Path], tmp_path: Path) -> None:
    # Renamed, the first scene sorts last: by name the ranks are 0001 0002 0003 0004 9999, so only
    # scene-0003 (frame n-2) is offered, as in nuPlan's ROW_NUMBER() OVER (ORDER BY name).
    renamed = copy_with_sql(exported[0], tmp_path / "renamed.db",
                            "UPDATE scene SET name = 'scene-9999' WHERE name = 'scene-0000'")
    log = read_log(renamed)
    assert np.flatnonzero(log.offered).tolist() == [len(log.ego) - 2]
    outside = copy_with_sql(exported[0], tmp_path / "outside.db", "UPDATE lidar_pc SET scene_token = NULL")
    assert not read_log(outside).offered.any()


def test_writing_is_deterministic(scenarios: list, exported: list[Path], tmp_path: Path) -> None:
    again = write_scenario_log(tmp_path / "again.db", scenarios[0])
    assert again.read_bytes() == exported[0].read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["again.db"]  # no temporary left behind


def test_bad_files_are_named(exported: list[Path], tmp_path: Path) -> None:
    text = tmp_path / "text.db"
    text.write_text("not a database")
    with pytest.raises(SourceError, match=r"text\.db: not an SQLite database"):
        read_log(text)
    truncated = tmp_path / "truncated.db"
    truncated.write_bytes(exported[0].read_bytes()[: exported[0].stat().st_size // 3])
    with pytest.raises(SourceError, match=r"truncated\.db: unreadable SQLite database"):
        read_log(truncated)
    no_table = copy_with_sql(exported[0], tmp_path / "no_table.db", "DROP TABLE lidar_box")
    with pytest.raises(SourceError, match=r"no_table\.db: not a nuPlan log database: table 'lidar_box' is missing"):
        read_log(no_table)
    no_column = copy_with_sql(exported[0], tmp_path / "no_column.db", "ALTER TABLE ego_pose DROP COLUMN qz")
    with pytest.raises(SourceError, match=r"no_column\.db: table 'ego_pose' lacks column 'qz'"):
        read_log(no_column)
    category = copy_with_sql(exported[0], tmp_path / "category.db", "UPDATE category SET name = 'unicorn'")
    with pytest.raises(SourceError, match=r"category\.db: category.name 'unicorn' is not a nuPlan category"):
        read_log(category)
    with pytest.raises(SourceError, match=r"missing\.db: no such log database"):
        read_log(tmp_path / "missing.db")


@pytest.mark.parametrize(
    "q, yaw_rad",
    [
        ((np.cos(0.35), 0.0, 0.0, np.sin(0.35)), 0.7),  # pure yaw, as we export
        ((np.cos(-1.6), 0.0, 0.0, np.sin(-1.6)), 2.0 * np.pi - 3.2),  # -3.2 rad wrapped into (-pi, pi]
        ((2.0, 0.0, 0.0, 1.0), 2.0 * np.arctan(0.5)),  # not unit: normalised first (unnormalised: 1.816)
        ((0.5, 0.5, 0.5, 0.5), 0.0),  # pyquaternion's minus on x·y: atan2(0, 0); the textbook formula gives pi/2
        ((3.0, 4.0, 5.0, 6.0), np.arctan2(-4.0, -36.0)),  # the devkit test generator's pattern
        ((0.0, 0.0, 0.0, 0.0), 0.0),  # pyquaternion leaves a zero quaternion alone
        ((np.cos(0.1), np.sin(0.1), 0.0, 0.0), 0.0),  # roll only
    ],
)
def test_ego_yaw_is_pyquaternions(q: tuple[float, ...], yaw_rad: float) -> None:
    np.testing.assert_allclose(quaternion_yaw_rad(*q), yaw_rad, rtol=0, atol=1e-12)


def test_tilted_and_unwrapped_values_read_as_nuplan_reads_them(exported: list[Path], tmp_path: Path) -> None:
    original = read_log(exported[0])
    tilted = copy_with_sql(exported[0], tmp_path / "tilted.db",
                           "UPDATE ego_pose SET qw = 2 * qw, qx = 0.1, qy = 0.2, qz = 2 * qz",
                           "UPDATE lidar_box SET yaw = yaw + 12.566370614359172")  # + 4 pi
    log = read_log(tilted)
    with sqlite3.connect(tilted) as connection:
        q = np.array(connection.execute("SELECT ep.qw, ep.qx, ep.qy, ep.qz FROM lidar_pc AS lp JOIN ego_pose AS ep "
                                        "ON ep.token = lp.ego_pose_token ORDER BY lp.timestamp").fetchall())
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    expected = np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))
    np.testing.assert_allclose(log.ego.heading_world_rad, expected, rtol=0, atol=1e-12)
    assert np.abs(log.ego.heading_world_rad - original.ego.heading_world_rad).max() > 1e-3  # the tilt shows
    # box yaws 4 pi off are read back into (-pi, pi], equal to the originals up to rounding
    heading = log.agents.heading_world_rad
    assert heading.max() <= np.pi and heading.min() > -np.pi
    np.testing.assert_allclose(np.cos(heading - original.agents.heading_world_rad), 1.0, atol=1e-12)


def test_a_map_version_with_the_file_suffix_names_the_same_map(exported: list[Path], tmp_path: Path) -> None:
    suffixed = copy_with_sql(exported[0], tmp_path / "suffixed.db",
                             "UPDATE log SET map_version = map_version || '.gpkg'")
    assert read_log(suffixed).map_name == read_log(exported[0]).map_name


def test_the_lidar_pose_is_a_pickled_identity_as_the_devkit_reads_it(exported: list[Path]) -> None:
    """The devkit's sensor-transform query unpickles lidar.translation / rotation (NULL raised TypeError)."""
    import pickle

    with sqlite3.connect(exported[0]) as connection:
        rows = connection.execute("SELECT translation, rotation FROM lidar").fetchall()
    assert [(pickle.loads(t), pickle.loads(r)) for t, r in rows] == [([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])]


def _devkit_like_log(path: Path) -> Path:
    """A log shaped like the devkit's own test databases (minimal_db_test_utils): 4-byte tokens, two lidars
    (only one the merged cloud), 1 Hz lidar_pcs, non-unit quaternions, unwrapped box yaws, boxes of
    static categories, 8 scenes of 3 frames, several tags on one lidar_pc and a tag in the last scene."""
    def token(kind: int, i: int) -> bytes:
        return bytes.fromhex(f"{kind:02d}{i:06d}")  # 4 bytes

    connection = sqlite3.connect(path)
    create_tables(connection)
    rows = {
        "log": [(token(1, 0), "car", "2021.05.12", 0, "devkit_like", "las_vegas", "us-nv-las-vegas-strip")],
        "lidar": [(token(2, 0), token(1, 0), "MergedPointCloud", "m", None, None),
                  (token(2, 1), token(1, 0), "channel_1", "m", None, None)],
        "category": [(token(3, i), name, "") for i, name in enumerate(("vehicle", "traffic_cone", "barrier"))],
        "track": [(token(4, i), token(3, i), 1.0, 1.0, 1.0) for i in range(3)],
        "scene": [(token(5, k), token(1, 0), f"scene-{k:04d}", None, f"{k} {k + 1}") for k in range(8)],
        "ego_pose": [], "lidar_pc": [], "lidar_box": [],
    }
    n = 24
    for i in range(n):
        rows["ego_pose"].append((token(6, i), i * 1_000_000 + 333, float(i), 0.0, 0.0, i + 3.0, i + 4.0, i + 5.0,
                                 i + 6.0, *([0.0] * 9), 32611, token(1, 0)))
        for lidar in (0, 1):  # each lidar has its own lidar_pc; the reader keeps the merged cloud's
            rows["lidar_pc"].append((token(7 + lidar, i), None, None, token(6, i), token(2, lidar), token(5, i // 3),
                                     f"{i}.pcd", i * 1_000_000 + lidar))
        for k in range(3):
            rows["lidar_box"].append((token(9, 3 * i + k), token(7, i), token(4, k), None, None, float(k), 5.0, 0.0,
                                      1.0, 1.0, 1.0, 0.0, 0.0, 0.0, k + 9.0, 1.0))
    rows["scenario_tag"] = [(token(10, 0), token(7, 9), "b", None), (token(10, 1), token(7, 9), "c", None),
                            (token(10, 2), token(7, 23), "z", None)]
    for table, values in rows.items():
        connection.executemany(f"INSERT INTO {table} VALUES ({', '.join('?' * len(values[0]))})", values)
    connection.commit()
    connection.close()
    return path


def test_a_log_shaped_like_the_devkits_test_databases(tmp_path: Path) -> None:
    log = read_log(_devkit_like_log(tmp_path / "devkit_like.db"))
    assert len(log.lidar_pc_tokens) == 24 and log.lidar_pc_tokens[:2] == ["07000000", "07000001"]
    np.testing.assert_array_equal(log.ego.timestamp_us, np.arange(24) * 1_000_000)  # the merged cloud's, 1 Hz
    # pyquaternion's yaw of the non-unit (i + 3, i + 4, i + 5, i + 6); box yaws k + 9 wrapped
    assert log.ego.heading_world_rad[0] == pytest.approx(quaternion_yaw_rad(3.0, 4.0, 5.0, 6.0), abs=1e-15)
    assert set(log.agents.category) == {"vehicle", "traffic_cone", "barrier"}
    assert np.all(np.abs(log.agents.heading_world_rad) <= np.pi)
    # scenes 2..5 of 8 (by name) are offered: frames 6..17; MAX(type) "c" at frame 9; frame 23 is in the last scene
    np.testing.assert_array_equal(np.flatnonzero(log.offered), np.arange(6, 18))
    (window,) = cut_windows(log.ego.timestamp_us, log.tags, log.offered)
    assert window == Window(6, 21, "c", 9)  # 3 s before the tag to 12 s after it, by timestamp

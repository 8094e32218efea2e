"""Scenario windows from nuPlan logs: a synthetic scenario exported as a log and a map comes back as
the same scenario (ids, ego, agents, lights, map features); window rules on hand-made tag lists."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from factories import assert_same_tracks_and_map, placement_rotation_rad

from tiwm_data.core.errors import ConfigError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.scenario import MapFeature
from tiwm_data.export.log_writer import log_file_name, write_scenario_log
from tiwm_data.export.map_writer import write_map_gpkg
from tiwm_data.nuplan.logs import read_log
from tiwm_data.nuplan.maps import MapIndex
from tiwm_data.nuplan.scenarios import Window, WindowSpec, cut_windows, scenario_from_window


@pytest.mark.parametrize("storage", ["utm", "lonlat"])
def test_round_trip_gives_the_same_scenarios(small_synth: Path, tmp_path: Path, storage: str) -> None:
    # "lonlat" stores the map in EPSG:4326 as the released nuPlan maps are said to be: the reader reprojects.
    scenarios = list(open_dataset(small_synth).iter_scenarios())
    by_map: dict[str, list[MapFeature]] = defaultdict(list)
    for scenario in scenarios:
        by_map[scenario.meta.map_name].extend(scenario.map_features)
    maps = {}
    for name, features in by_map.items():
        write_map_gpkg(tmp_path / f"{name}.gpkg", features, storage=storage)
        maps[name] = MapIndex.open(tmp_path / f"{name}.gpkg")
    for original in scenarios:
        log = read_log(write_scenario_log(tmp_path / f"{log_file_name(original)}.db", original))
        (window,) = cut_windows(log.ego.timestamp_us, log.tags, log.offered)
        assert (window.first_frame, window.last_frame) == (0, len(original.ego) - 1)  # cut short at the log's start
        assert cut_windows(log.ego.timestamp_us, log.tags, log.offered, WindowSpec(selection="tiwm")) == [window]
        got = scenario_from_window(log, window, maps[original.meta.map_name], split=original.meta.split,
                                   map_version=original.meta.map_version,
                                   frame_rotation_rad=placement_rotation_rad(original))
        same_meta = dataclasses.replace(original.meta, source="nuplan", log_name=log.logfile, seed=None, preset=None)
        assert got.meta == same_meta
        assert_same_tracks_and_map(got, original, heading_atol_rad=1e-12, map_atol_m=1e-9 if storage == "utm" else 1e-6)
        for a, b in zip(got.map_features, original.map_features, strict=True):
            assert dataclasses.replace(a, coords_world_m=None) == dataclasses.replace(b, coords_world_m=None)


def test_tiwm_window_rules() -> None:
    timestamps_us = 50_000 * np.arange(600, dtype=np.int64)
    log = (timestamps_us, [(10, "a"), (30, "b"), (40, "a"), (300, "c"), (590, "a")], np.ones(600, bool))
    tiwm = WindowSpec(selection="tiwm")
    # 10: no 1.5 s of history; 30: kept; 40: overlaps it; 300: kept; 590: runs past the end.
    assert cut_windows(*log, tiwm) == [Window(0, 240, "b", 30), Window(270, 510, "c", 300)]
    assert cut_windows(*log, dataclasses.replace(tiwm, scenario_types=("a",))) == [Window(10, 250, "a", 40)]
    # 0.5 s + 0.5 s windows: 30's window [20, 40] shares frame 20 with 10's [0, 20]; 590's ends past frame 599.
    assert cut_windows(*log, WindowSpec(selection="tiwm", history_s=0.5, duration_s=1.0)) == [
        Window(0, 20, "a", 10), Window(30, 50, "a", 40), Window(290, 310, "c", 300)]
    with pytest.raises(ConfigError, match="WindowSpec.history_s: 3.0 exceeds duration_s 2.0"):
        WindowSpec(history_s=3, duration_s=2)
    with pytest.raises(ConfigError, match="WindowSpec.selection"):
        WindowSpec(selection="carla")
    with pytest.raises(ConfigError, match="min_interval_s: only the 'nuplan' selection"):
        WindowSpec(selection="tiwm", min_interval_s=5.0)


def test_nuplan_window_rules() -> None:
    # 20 Hz; the scene filter offers frames 40 .. 559 (the first two and last two scenes are not).
    timestamps_us = 50_000 * np.arange(600, dtype=np.int64)
    offered = np.zeros(600, bool)
    offered[40:560] = True
    tags = [(10, "a"), (45, "b"), (45, "c"), (46, "a"), (100, "c"), (300, "c"), (550, "a"), (580, "z")]
    log = (timestamps_us, tags, offered)
    # Defaults: 3 s (60 frames) before the tag, 15 s (300 frames) long, cut short at the log's ends;
    # MAX(type) at frame 45; windows overlap; 10 and 580 lie in scenes nuPlan does not offer.
    assert cut_windows(*log) == [Window(0, 285, "c", 45), Window(0, 286, "a", 46), Window(40, 340, "c", 100),
                                 Window(240, 540, "c", 300), Window(490, 599, "a", 550)]
    # MAX among the wanted types only
    assert cut_windows(*log, WindowSpec(scenario_types=("a", "b")))[0] == Window(0, 285, "b", 45)
    # timestamp_threshold_s = 5 s, per type: "c" at 100 comes 2.75 s after "c" at 45
    assert [w.tag_frame for w in cut_windows(*log, WindowSpec(min_interval_s=5.0))] == [45, 46, 300, 550]
    # windows are chosen by timestamp: a gap in the log does not stretch them
    gapped = timestamps_us.copy()
    gapped[400:] += 10_000_000  # frame 400 is at 30 s, after the window's end at 27 s
    assert cut_windows(gapped, [(300, "c")], offered) == [Window(240, 399, "c", 300)]

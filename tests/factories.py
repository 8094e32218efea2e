"""The helpers the tests share: hand-made scenarios and ego tracks, a picklable fake source, nuPlan trees,
file-tree snapshots, command-line runners and the fuzz tests' settings.

`make_scenario` builds a scenario that passes `Scenario.validate()`: the ego drives straight east at
a constant 10 m/s, a lead vehicle follows the same lane, a pedestrian appears half-way through
(absent = no row before), and the map has one feature of every layer. `ego_track`, `straight_ego` and
`circle_ego` build ego tracks in closed form.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sqlite3
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tiwm_data.core.constants import FRAME_INTERVAL_US, MAP_LAYERS
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, MapFeature, Scenario, ScenarioMeta, TrafficLights
from tiwm_data.storage.locking import LOCK_FILE
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.log import city_frame_rotation_rad

if TYPE_CHECKING:
    from hypothesis import settings

#: Seconds between two frames (20 Hz).
DT_S = FRAME_INTERVAL_US / 1e6


def make_scenario(
    scenario_id: str = "s-0000",
    num_frames: int = 8,
    seed: int = 0,
    split: str = "train",
    log_name: str = "log-0000",
    start_timestamp_us: int = 1_000_000,
) -> Scenario:
    """A valid scenario; `seed` perturbs positions so that different seeds give different data."""
    rng = np.random.default_rng(seed)
    dt_s = FRAME_INTERVAL_US / 1e6
    t_us = start_timestamp_us + FRAME_INTERVAL_US * np.arange(num_frames, dtype=np.int64)
    x0_m = float(rng.uniform(0.0, 100.0))
    speed_mps = 10.0
    ego_x = x0_m + speed_mps * dt_s * np.arange(num_frames)
    zeros = np.zeros(num_frames)
    ego = EgoTrack(
        timestamp_us=t_us,
        x_world_m=ego_x,
        y_world_m=zeros + 1.5,
        heading_world_rad=zeros.copy(),
        vx_body_mps=zeros + speed_mps,
        vy_body_mps=zeros.copy(),
        ax_body_mps2=zeros.copy(),
        ay_body_mps2=zeros.copy(),
        yaw_rate_radps=zeros.copy(),
    )

    # Lead vehicle in every frame; pedestrian (heading pi, walking west) only in the second half.
    frames: list[int] = []
    tokens: list[str] = []
    categories: list[str] = []
    xs: list[float] = []
    headings: list[float] = []
    lengths: list[float] = []
    widths: list[float] = []
    vxs: list[float] = []
    for k in range(num_frames):
        frames.append(k)
        tokens.append("a-lead")
        categories.append("vehicle")
        xs.append(ego_x[k] + 20.0)
        headings.append(0.0)
        lengths.append(4.8)
        widths.append(2.0)
        vxs.append(speed_mps)
        if k >= num_frames // 2:
            frames.append(k)
            tokens.append("b-ped")
            categories.append("pedestrian")
            xs.append(x0_m + 30.0 - 1.2 * dt_s * k)
            headings.append(float(np.pi))
            lengths.append(0.6)
            widths.append(0.6)
            vxs.append(-1.2)
    n = len(frames)
    agents = AgentTracks(
        frame_index=np.array(frames, dtype=np.int32),
        track_token=np.array(tokens, dtype=object),
        category=np.array(categories, dtype=object),
        x_world_m=np.array(xs),
        y_world_m=np.full(n, 1.5) + rng.normal(0.0, 0.01, n),
        heading_world_rad=np.array(headings),
        length_m=np.array(lengths),
        width_m=np.array(widths),
        vx_world_mps=np.array(vxs),
        vy_world_mps=np.zeros(n),
    )

    def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)

    # Features listed in (layer, feature_id) order, the order they come back from the tables.
    features = (
        MapFeature("bp-1", "BASELINE_PATH", np.array([[0.0, 1.5], [50.0, 1.5], [100.0, 1.5]]), lane_id="lane-1"),
        MapFeature("cw-1", "CROSSWALK", box(120.0, -3.0, 124.0, 6.0)),
        MapFeature("ix-1", "INTERSECTION", box(120.0, -10.0, 140.0, 10.0), intersection_type="TRAFFIC_LIGHT"),
        MapFeature("lane-1", "LANE", box(0.0, 0.0, 120.0, 3.0), roadblock_id="rb-1", lane_index=0,
                   speed_limit_mps=13.4),
        MapFeature("lane-2", "LANE", box(0.0, -3.0, 120.0, 0.0), roadblock_id="rb-1", lane_index=1,
                   speed_limit_mps=13.4),
        MapFeature(
            "lc-1", "LANE_CONNECTOR", box(120.0, 0.0, 140.0, 3.0), roadblock_id="rbc-1",
            exit_lane_id="lane-1", entry_lane_id="lane-3", intersection_id="ix-1", turn_type="STRAIGHT",
            speed_limit_mps=13.4, has_traffic_light=True,
        ),
        MapFeature("sl-1", "STOP_LINE", box(118.0, 0.0, 119.0, 3.0), lane_id="lane-1", stop_line_type="TRAFFIC_LIGHT"),
    )
    lights_frames = np.repeat(np.arange(num_frames, dtype=np.int32), 2)
    lights = TrafficLights(
        frame_index=lights_frames,
        lane_connector_id=np.array(["lc-1", "lc-2"] * num_frames, dtype=object),
        status=np.array(
            ["green" if k < num_frames - 2 else "yellow" for k in range(num_frames) for _ in (0, 1)],
            dtype=object,
        ),
    )
    meta = ScenarioMeta(
        scenario_id=scenario_id,
        source="synthetic",
        log_name=log_name,
        location="synthetic",
        map_name="fake-city",
        map_version="0.0.1",
        start_timestamp_us=start_timestamp_us,
        end_timestamp_us=int(t_us[-1]),
        num_frames=num_frames,
        frame_interval_us=FRAME_INTERVAL_US,
        scenario_type="following_lane_with_lead",
        tags=("following_lane_with_lead", "on_pickup_dropoff"),
        split=split,
        seed=seed,
        preset="nuplan-like",
    )
    scenario = Scenario(meta, ego, agents, features, lights)
    scenario.validate()
    if sorted(MAP_LAYERS) != sorted({f.layer for f in features}):
        raise RuntimeError("factory must cover every map layer")
    return scenario


class FakeSource:
    """A picklable ScenarioSource: `num_parts` parts of `scenarios_per_part` hand-made scenarios.

    `fail_part` makes `part_scenarios` raise in that part while the file `fail_flag` exists, so a
    test can crash a build (even in a worker process) and then let the re-run succeed. `delay_s`
    slows every part down so a test can kill a build mid-way.
    """

    name = "synthetic"

    def __init__(
        self,
        num_parts: int = 3,
        scenarios_per_part: int = 2,
        seed: int = 0,
        num_frames: int = 8,
        fail_part: int | None = None,
        fail_flag: str | None = None,
        delay_s: float = 0.0,
    ) -> None:
        self.num_parts_ = num_parts
        self.scenarios_per_part = scenarios_per_part
        self.seed = seed
        self.num_frames = num_frames
        self.fail_part = fail_part
        self.fail_flag = fail_flag
        self.delay_s = delay_s

    def config_dict(self) -> dict[str, Any]:
        # Failure injection and delay are not config: a crashed build and its re-run must match.
        return {
            "source": "fake",
            "num_parts": self.num_parts_,
            "scenarios_per_part": self.scenarios_per_part,
            "seed": self.seed,
            "num_frames": self.num_frames,
        }

    def fingerprint(self) -> dict[str, Any]:
        return {"generator": "tests.factories.FakeSource", "generator_version": "1"}

    def num_parts(self) -> int:
        return self.num_parts_

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        if self.delay_s:
            time.sleep(self.delay_s)
        if part_index == self.fail_part and self.fail_flag and os.path.exists(self.fail_flag):
            raise RuntimeError(f"injected failure in part {part_index}")
        for k in range(self.scenarios_per_part):
            index = part_index * self.scenarios_per_part + k
            yield make_scenario(
                scenario_id=f"s-{self.seed:03d}-{index:05d}",
                num_frames=self.num_frames,
                seed=self.seed * 100_003 + index,
                split="val" if index % 10 == 9 else "train",
                log_name=f"log-{part_index:04d}",
                start_timestamp_us=1_000_000 + index * 10_000_000,
            )


def values_equal(a: Any, b: Any) -> bool:
    """Deep equality for dataclasses, tuples and numpy arrays (arrays: same dtype kind, exact values)."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(
            values_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a_arr, b_arr = np.asarray(a), np.asarray(b)
        return a_arr.dtype == b_arr.dtype and a_arr.shape == b_arr.shape and bool(np.all(a_arr == b_arr))
    if isinstance(a, (tuple, list)):
        return (
            isinstance(b, type(a)) and len(a) == len(b) and all(values_equal(x, y) for x, y in zip(a, b, strict=True))
        )
    return type(a) is type(b) and a == b


def run_cli(main, capsys, *argv: str) -> tuple[int, str, str]:
    """Run a console entry point in-process: (exit code, stdout, stderr)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse exits for bad options and --help
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, program: str, expected: str) -> None:
    """The error contract of every command line: exit 2 and one line `<program>: error: ...`."""
    from tiwm_data.commands.console import EXIT_ERROR

    assert code == EXIT_ERROR, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{program}: error: "), err
    assert expected in lines[0], err


def placement_rotation_rad(scenario: Scenario) -> float:
    """The world rotation of a synthetic log's city (the generator draws its map box in the city's frame)."""
    return city_frame_rotation_rad(SyntheticConfig(seed=scenario.meta.seed or 0), scenario.meta.map_name)


def copy_with_sql(src: Path, dst: Path, *statements: str) -> Path:
    """A copy of the SQLite file `src` at `dst` with `statements` applied (to break a fixture on purpose)."""
    shutil.copy(src, dst)
    connection = sqlite3.connect(dst)
    try:
        for statement in statements:
            connection.execute(statement)
        connection.commit()
    finally:
        connection.close()
    return dst


def synthetic_nuplan_scenario(seed: int = 0) -> Scenario:
    """One synthetic scenario (241 frames): hex-token ids and integer map ids, as the nuPlan writers need."""
    from tiwm_data.synthetic.source import SyntheticSource

    source = SyntheticSource(SyntheticConfig(num_scenarios=1, logs_per_part=1, seed=seed))
    return next(iter(source.part_scenarios(0)))


def write_nuplan_root(root: Path, scenario: Scenario, split_dir: str = "mini") -> tuple[Path, Path]:
    """A nuPlan tree holding `scenario` as real nuPlan data would: root/splits/<split_dir>/<logfile>.db and
    root/maps/ (nuplan-maps-v1.0.json, <map>/<version>/map.gpkg), with no export markers. Returns (db, gpkg)."""
    import json

    from tiwm_data.export.log_writer import log_file_name, write_scenario_log
    from tiwm_data.export.map_writer import write_map_gpkg

    meta = scenario.meta
    logs = root / "splits" / split_dir
    gpkg = root / "maps" / meta.map_name / meta.map_version / "map.gpkg"
    logs.mkdir(parents=True, exist_ok=True)
    gpkg.parent.mkdir(parents=True, exist_ok=True)
    db = write_scenario_log(logs / f"{log_file_name(scenario)}.db", scenario)
    write_map_gpkg(gpkg, scenario.map_features)
    (root / "maps" / "nuplan-maps-v1.0.json").write_text(
        json.dumps({meta.map_name: {"version": meta.map_version, "layers": {}}}), encoding="utf-8")
    return db, gpkg


def tree_snapshot(root: Path, *, files_only: bool = False, lock_file: bool = True) -> dict[str, Any]:
    """Every path under `root` (relative, sorted; links not followed): a file's bytes, ("link", target) for a
    symbolic link, None for a directory. To assert that a command changed nothing, wrote nothing outside its
    output, or wrote the same files as another run. `files_only`: without the directories; `lock_file=False`:
    without the lock files (`LOCK_FILE`: they record who ran last)."""
    def content(p: Path) -> Any:
        if p.is_symlink():
            return ("link", os.readlink(p))
        return None if p.is_dir() else p.read_bytes()

    return {str(p.relative_to(root)): content(p) for p in sorted(root.rglob("*"))
            if (lock_file or p.name != LOCK_FILE) and not (files_only and p.is_dir() and not p.is_symlink())}


def written_files(root: Path) -> dict[str, Any]:
    """The files under `root` and their bytes, the lock files aside: what a command wrote, to compare with what
    another run wrote or with what was there before (`tree_snapshot` with files_only and without lock files)."""
    return tree_snapshot(root, files_only=True, lock_file=False)


def crash_in_epoch_2(monkeypatch: Any) -> None:
    """Make `tiwm_bench.training.train.run_epoch` raise RuntimeError("simulated crash") in epoch 2 (a run
    killed after its first checkpoint; undo with `monkeypatch.undo()`)."""
    from tiwm_bench.training import train

    real_epoch = train.run_epoch

    def crash(epoch: int, *args: Any, **kwargs: Any) -> dict[str, Any]:
        if epoch == 2:
            raise RuntimeError("simulated crash")
        return real_epoch(epoch, *args, **kwargs)

    monkeypatch.setattr(train, "run_epoch", crash)


class StopAfterFirst:
    """An executor that runs the first task, then is interrupted as by Ctrl-C."""

    name, workers = "sequential", 1

    def map_unordered(self, fn, tasks, *, label=None):
        yield fn(*next(iter(tasks)))
        raise KeyboardInterrupt


def fuzz_settings(default_examples: int) -> settings:
    """The fuzz tests' hypothesis settings: `default_examples` examples drawn the same way on every run, or as
    many as TIWM_FUZZ_EXAMPLES says, drawn at random; no deadline, no example database."""
    from hypothesis import HealthCheck, settings

    return settings(max_examples=int(os.environ.get("TIWM_FUZZ_EXAMPLES", str(default_examples))), deadline=None,
                    database=None, derandomize="TIWM_FUZZ_EXAMPLES" not in os.environ,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def ego_track(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray | float, vx_mps: np.ndarray | float = 0.0,
              vy_mps: np.ndarray | float = 0.0, ax_mps2: np.ndarray | float = 0.0, ay_mps2: np.ndarray | float = 0.0,
              yaw_rate_radps: np.ndarray | float = 0.0) -> EgoTrack:
    """An ego track at 20 Hz from t = 0 through the world poses (x_m, y_m, heading_rad), the heading wrapped;
    every other field an array of one value per frame or one value for all frames (body frame)."""
    n = len(x_m)

    def column(values: np.ndarray | float) -> np.ndarray:
        return np.broadcast_to(np.asarray(values, dtype=np.float64), (n,)).copy()

    return EgoTrack(
        timestamp_us=np.arange(n, dtype=np.int64) * FRAME_INTERVAL_US,
        x_world_m=column(x_m),
        y_world_m=column(y_m),
        heading_world_rad=wrap_angle_rad(column(heading_rad)),
        vx_body_mps=column(vx_mps),
        vy_body_mps=column(vy_mps),
        ax_body_mps2=column(ax_mps2),
        ay_body_mps2=column(ay_mps2),
        yaw_rate_radps=column(yaw_rate_radps),
    )


def straight_ego(num_frames: int = 241, speed_mps: float = 10.0, heading_rad: float = 0.0, *, x0_m: float = 0.0,
                 y0_m: float = 0.0, course_rad: float | None = None, vx_mps: float | None = None,
                 vy_mps: float = 0.0) -> EgoTrack:
    """Uniform straight motion from (x0_m, y0_m) at `speed_mps` along `course_rad` (default: the heading);
    body velocity (`vx_mps`, `vy_mps`), by default (speed, 0)."""
    course = heading_rad if course_rad is None else course_rad
    s = speed_mps * DT_S * np.arange(num_frames)
    return ego_track(x0_m + s * np.cos(course), y0_m + s * np.sin(course), heading_rad,
                     vx_mps=speed_mps if vx_mps is None else vx_mps, vy_mps=vy_mps)


def circle_ego(num_frames: int, radius_m: float, yaw_rate_radps: float, heading0_rad: float = 0.0) -> EgoTrack:
    """Forward on a circle at constant speed from the origin, heading `heading0_rad` at t = 0; counter-clockwise
    when yaw_rate > 0. The dynamics are exact: speed radius · |yaw rate|, lateral acceleration speed · yaw rate."""
    t = DT_S * np.arange(num_frames)
    speed = radius_m * abs(yaw_rate_radps)
    heading = heading0_rad + yaw_rate_radps * t
    sign = math.copysign(1.0, yaw_rate_radps)
    # Centre of the circle is to the left (right) of the start pose for a left (right) circle.
    cx, cy = -sign * radius_m * math.sin(heading0_rad), sign * radius_m * math.cos(heading0_rad)
    x = cx + sign * radius_m * np.sin(heading)
    y = cy - sign * radius_m * np.cos(heading)
    return ego_track(x, y, heading, vx_mps=speed, ay_mps2=speed * yaw_rate_radps, yaw_rate_radps=yaw_rate_radps)


def assert_same_tracks_and_map(got: Scenario, want: Scenario, heading_atol_rad: float, map_atol_m: float,
                               where: str = "") -> None:
    """`got`'s ego, agents and traffic lights are `want`'s (headings within `heading_atol_rad`, every other
    column exactly), and its map features are `want`'s in order, coordinates within `map_atol_m`."""
    for table in ("ego", "agents", "traffic_lights"):
        for name in type(getattr(want, table)).__dataclass_fields__:
            a, b = getattr(getattr(got, table), name), getattr(getattr(want, table), name)
            if name == "heading_world_rad":
                np.testing.assert_allclose(a, b, rtol=0, atol=heading_atol_rad, err_msg=f"{where} {table}.{name}")
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{where} {table}.{name}")
    assert [(f.layer, f.feature_id) for f in got.map_features] == [(f.layer, f.feature_id) for f in want.map_features]
    for a, b in zip(got.map_features, want.map_features, strict=True):
        np.testing.assert_allclose(a.coords_world_m, b.coords_world_m, rtol=0, atol=map_atol_m,
                                   err_msg=f"{where} {a.layer}/{a.feature_id}")


_HOLD_LOCK = textwrap.dedent("""
    import sys
    from tiwm_data.storage.locking import exclusive_lock
    with exclusive_lock(sys.argv[1]):
        print("held", flush=True)
        sys.stdin.readline()
""")


def start_lock_holder(directory: Path) -> subprocess.Popen[str]:
    """Another process, holding `directory`'s lock (`exclusive_lock`) once this returns, until it reads a line."""
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(directory)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    return holder


@contextmanager
def lock_held(directory: Path) -> Iterator[int]:
    """Another process holds `directory`'s lock for the block; yields its pid."""
    holder = start_lock_holder(directory)
    try:
        yield holder.pid
    finally:
        holder.communicate("\n", timeout=60)

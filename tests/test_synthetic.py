"""The synthetic city: determinism, map invariants, physical sanity, configuration errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely

from tiwm_data.core.errors import ConfigError
from tiwm_data.core.geometry import wrap_angle_rad
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.stats.accumulator import compute_statistics
from tiwm_data.stats.kinematics import WALKING_PACE_MPS, is_slipping, rear_axle_slip
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.log import generate_log
from tiwm_data.synthetic.network_builder import build_network
from tiwm_data.synthetic.source import SyntheticSource


def _equal(a: object, b: object) -> bool:
    """Exact, array-aware equality of (nested) dataclasses."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and bool(
            np.all(a == b)
        )
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.fixture(scope="module")
def log0() -> list:
    return generate_log(SyntheticConfig(num_scenarios=16, seed=3), 0)


def test_log_is_deterministic(log0: list) -> None:
    again = generate_log(SyntheticConfig(num_scenarios=16, seed=3), 0)
    assert _equal(log0, again)


def test_other_seed_gives_other_log(log0: list) -> None:
    other = generate_log(SyntheticConfig(num_scenarios=16, seed=4), 0)
    assert not np.allclose(other[0].ego.x_world_m[:5], log0[0].ego.x_world_m[:5])


def test_log_does_not_depend_on_dataset_size(log0: list) -> None:
    # the last log of a 13-scenario dataset is log 1 cut to 5 scenarios; log 0 is the same
    short = generate_log(SyntheticConfig(num_scenarios=13, seed=3), 0)
    assert _equal(short, log0)
    cut = generate_log(SyntheticConfig(num_scenarios=13, seed=3), 1)
    full = generate_log(SyntheticConfig(num_scenarios=16, seed=3), 1)
    assert len(cut) == 5 and _equal(cut, full[:5])


def test_scenarios_are_valid_and_shaped_for_sixteen_samples(log0: list) -> None:
    assert len(log0) == 8
    ids = [s.meta.scenario_id for s in log0]
    assert ids == sorted(ids) and len(set(ids)) == 8
    for scenario in log0:
        scenario.validate()
        assert scenario.meta.num_frames == 241  # 12 s at 20 Hz: 16 samples of 1.5 s history + 3 s future
        layers = {f.layer for f in scenario.map_features}
        assert {"LANE", "LANE_CONNECTOR", "INTERSECTION", "BASELINE_PATH"} <= layers
        assert scenario.meta.split == "train"
        # every lane and connector comes with its baseline path, and every path with its lane
        lanes = {(f.layer, f.feature_id) for f in scenario.map_features if f.layer in ("LANE", "LANE_CONNECTOR")}
        owners = [f.baseline_owner() for f in scenario.map_features if f.layer == "BASELINE_PATH"]
        assert sorted(owners) == sorted(lanes)  # type: ignore[type-var]


def test_every_tenth_log_is_validation() -> None:
    config = SyntheticConfig(num_scenarios=80)
    assert [config.split_of_log(i) for i in range(10)] == ["train"] * 9 + ["val"]


def test_ego_has_pacifica_motion_within_comfort_and_no_overlaps(log0: list) -> None:
    stats = compute_statistics(log0)
    assert stats["physical"]["vehicle_overlap_frames"] == 0
    assert stats["comfort"]["share_frames_within_all"] >= 0.95


@pytest.fixture(scope="module")
def turning_logs(log0: list[Scenario]) -> list[Scenario]:
    """log0 and an eventful log (windows around turns, lane changes and stops)."""
    return [*log0, *generate_log(SyntheticConfig(num_scenarios=16, seed=5, preset="eventful"), 0)]


def _step_slip(x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(direction of each 20 Hz step minus the mean of its two headings, the step's speed m/s), (n - 1,)."""
    dx, dy = np.diff(x_m), np.diff(y_m)
    mean_heading = heading_rad[:-1] + np.asarray(wrap_angle_rad(np.diff(heading_rad))) / 2
    return np.asarray(wrap_angle_rad(np.arctan2(dy, dx) - mean_heading)), np.hypot(dx, dy) / 0.05


def test_the_ego_rear_axle_moves_along_its_heading_in_turns_too(turning_logs: list[Scenario]) -> None:
    turning = 0
    for scenario in turning_logs:
        ego = scenario.ego
        slip, speed = _step_slip(ego.x_world_m, ego.y_world_m, ego.heading_world_rad)
        moving = speed > WALKING_PACE_MPS
        assert np.all(np.abs(slip[moving]) < np.radians(0.01)), scenario.meta.scenario_id
        # no slip, so no lateral body velocity: logged 0, and the motion implies none
        assert np.all(ego.vy_body_mps == 0.0) and np.all(np.abs(speed * np.sin(slip))[moving] < 0.005)
        assert not is_slipping(rear_axle_slip(ego))
        # yaw rate: the heading's derivative (each step turns by the mean of its ends' rates, to the
        # jump of a path's curvature where a lane meets a connector); lateral acceleration: speed · yaw rate
        turned = np.diff(np.unwrap(ego.heading_world_rad)) / 0.05
        np.testing.assert_allclose(turned, (ego.yaw_rate_radps[1:] + ego.yaw_rate_radps[:-1]) / 2, atol=0.01)
        np.testing.assert_allclose(ego.ay_body_mps2, ego.vx_body_mps * ego.yaw_rate_radps)
        turning += int(np.count_nonzero(moving & (np.abs(ego.yaw_rate_radps[1:]) > 0.15)))
    assert turning > 50  # the check covers turns, where the generator used to slip


def test_agent_velocities_follow_their_box_centres(turning_logs: list[Scenario]) -> None:
    # agents are logged at the box centre, whose velocity carries the slip a turning car's centre has
    slipping_in_turns = 0
    for scenario in turning_logs:
        agents = scenario.agents
        order = np.lexsort((agents.frame_index, agents.track_token))
        token, frame = agents.track_token[order], agents.frame_index[order]
        x, y, heading = agents.x_world_m[order], agents.y_world_m[order], agents.heading_world_rad[order]
        vx, vy = agents.vx_world_mps[order], agents.vy_world_mps[order]
        step = (token[1:] == token[:-1]) & (frame[1:] == frame[:-1] + 1) & (agents.category[order][1:] == "vehicle")
        dx, dy = np.diff(x), np.diff(y)
        moving = step & (np.hypot(dx, dy) / 0.05 > WALKING_PACE_MPS)
        mean_vx, mean_vy = (vx[1:] + vx[:-1]) / 2, (vy[1:] + vy[:-1]) / 2
        off = np.asarray(wrap_angle_rad(np.arctan2(dy, dx) - np.arctan2(mean_vy, mean_vx)))
        assert np.all(np.abs(off[moving]) < np.radians(0.5)), scenario.meta.scenario_id
        slip = np.asarray(wrap_angle_rad(np.arctan2(mean_vy, mean_vx) - heading[1:]))
        slipping_in_turns += int(np.count_nonzero(moving & (np.abs(slip) > np.radians(2.0))))
    assert slipping_in_turns > 0


def test_network_invariants() -> None:
    network = build_network(np.random.default_rng(11))
    lanes, connectors = network.lanes, network.connectors
    assert connectors and len(network.junctions) >= 4
    for c in connectors:
        assert network.segments[c.from_lane].kind == "lane" and network.segments[c.to_lane].kind == "lane"
        # a connector starts where its upstream lane ends and ends where its downstream lane starts
        assert np.allclose(c.xy[0], network.segments[c.from_lane].xy[-1])
        assert np.allclose(c.xy[-1], network.segments[c.to_lane].xy[0])
        assert network.junctions[c.junction].polygon.buffer(0.5).contains(shapely.LineString(c.xy))
    for lane in lanes:
        assert lane.polygon.is_valid
        if lane.junction >= 0:
            assert lane.successors, "every lane that reaches a junction continues through it"
    for stop in network.stop_lines:
        assert stop.polygon.is_valid and stop.polygon.area > 1.0
        assert network.segments[stop.lane].polygon.buffer(0.1).contains(stop.polygon)


def test_network_error_names_the_number_of_draws() -> None:
    # seed 0's first city fails the geometry checks (most first draws do); its next draws pass
    with pytest.raises(RuntimeError, match=r"no valid city in 1 draw;"):
        build_network(np.random.default_rng(0), max_attempts=1)
    assert build_network(np.random.default_rng(0)).junctions


@pytest.mark.parametrize(
    "field, value",
    [("num_scenarios", 0), ("num_scenarios", 10**12), ("seed", -1), ("preset", "rainy"),
     ("scenario_duration_s", 3.0), ("scenarios_per_log", 0), ("num_scenarios", 2.5)],
)
def test_config_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        SyntheticConfig(**{field: value})


def test_source_parts_cover_the_dataset_exactly() -> None:
    config = SyntheticConfig(num_scenarios=70, scenarios_per_log=8, logs_per_part=4)
    source = SyntheticSource(config)
    assert source.num_parts() == 3
    logs = [list(config.logs_in_part(p)) for p in range(source.num_parts())]
    assert logs == [[0, 1, 2, 3], [4, 5, 6, 7], [8]]
    assert sum(config.scenarios_in_log(i) for i in range(config.num_logs)) == 70
    assert SyntheticSource.from_config_dict(source.config_dict()).config == config

"""The statistics as the text lines `tiwm-data info` prints (`format_statistics`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from tiwm_data.stats.accumulator import COUNT_PERCENTILES, SPEED_PERCENTILES, TAIL_PERCENTILES


def _num(value: Any, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, int):
        return f"{value:,}"
    return f"{value:.{digits}f}"


def _pct(value: Any) -> str:
    return "n/a" if value is None else f"{100.0 * value:.1f}%"


def _percentile_text(block: dict[str, Any], qs: Sequence[float], digits: int = 2) -> str:
    return "  ".join(f"p{q:g} {_num(block.get(f'p{q:g}'), digits)}" for q in qs)


def format_statistics(stats: dict[str, Any]) -> list[str]:
    """Human-readable lines of `compute_statistics` output, for `tiwm-data info`."""
    lines: list[str] = []
    lines.append(
        f"scenarios {_num(stats['num_scenarios'])}  frames {_num(stats['num_frames'])}"
        f" ({_num(stats['duration_h'])} h)  samples {_num(stats['num_samples'])}"
    )
    speed = stats["ego_speed_mps"]
    lines.append(
        f"ego speed [m/s]: mean {_num(speed['mean'])}  {_percentile_text(speed, SPEED_PERCENTILES)}"
        f"  stopped (<{speed['stopped_below_mps']:g} m/s) {_pct(speed['stopped_share'])}"
    )
    edges, counts = speed["histogram_edges_mps"], speed["histogram_counts"]
    total = max(1, sum(counts))
    for k, count in enumerate(counts):
        label = f"{edges[k]:g}-{edges[k + 1]:g}" if k + 1 < len(edges) else f">={edges[k]:g}"
        share = count / total
        lines.append(f"  {label:>7} m/s {'#' * int(round(40 * share)):<40} {100 * share:5.1f}%")
    for key, label in (("ego_lon_accel_mps2", "ego lon accel [m/s²]"),
                       ("ego_lat_accel_mps2", "ego lat accel [m/s²]"),
                       ("ego_yaw_rate_radps", "ego yaw rate [rad/s]")):
        digits = 3 if "yaw" in key else 2
        lines.append(f"{label}: {_percentile_text(stats[key], TAIL_PERCENTILES, digits)}")

    comfort = stats["comfort"]
    lines.append(
        f"nuPlan comfort (Savitzky-Golay at {comfort['filters']['dt_s']:g} s): frames within all bounds "
        f"{_pct(comfort['share_frames_within_all'])}, scenarios fully within "
        f"{_pct(comfort['share_scenarios_within_all'])}"
    )
    for name, block in comfort["quantities"].items():
        low, high = block["bounds"]
        lines.append(
            f"  {name:<17} [{low:g}, {high:g}]: {_pct(block['share_frames_within'])} of frames"
            f"  (p1 {_num(block['p1'])}, p99 {_num(block['p99'])}, min {_num(block['min'])},"
            f" max {_num(block['max'])})"
        )
    parts = []
    for group, block in stats["agents_within_50m"].items():
        parts.append(
            f"{group} mean {_num(block['mean'], 1)} "
            + " ".join(f"p{q:g} {_num(block[f'p{q:g}'])}" for q in COUNT_PERCENTILES)
            + f" max {_num(block['max'])}"
        )
    lines.append("agents within 50 m per frame: " + "; ".join(parts))
    samples = stats["samples"]
    lines.append(
        f"samples' 3 s future: turns {_pct(samples['share_turning'])} (left {_pct(samples['share_turning_left'])},"
        f" right {_pct(samples['share_turning_right'])}), stops {_pct(samples['share_stopping'])},"
        f" starts {_pct(samples['share_starting'])}, changes lane {_pct(samples['share_changing_lane'])},"
        f" straight at constant speed {_pct(samples['share_straight_constant_speed'])}"
    )
    for key, label in (("scenario_types", "scenario types"), ("tags", "tags (share of scenarios)")):
        block = stats[key]
        entries = [f"{name} {count} ({_pct(block['shares'][name])})" for name, count in block["counts"].items()]
        lines.append(f"{label}: " + (", ".join(entries) if entries else "none"))
    physical = stats["physical"]
    lines.append(
        f"vehicle box overlaps: {_num(physical['vehicle_overlap_frames'])} frames"
        f" ({_num(physical['vehicle_overlap_pairs'])} pairs, {_num(physical['ego_overlap_frames'])} frames"
        f" with the ego) in {_num(physical['scenarios_with_overlap'])} scenarios"
    )
    lines.append(
        f"moving vehicles off the drivable area ({physical['drivable_tolerance_m']:g} m tolerance):"
        f" {_pct(physical['share_moving_off_drivable'])} ({_num(physical['moving_off_drivable'])} of"
        f" {_num(physical['moving_vehicle_observations'])}; ego {_num(physical['ego_off_drivable_frames'])}"
        f" frames) in {_num(physical['scenarios_with_off_drivable'])} scenarios"
    )
    kinematics = stats["kinematics"]
    slip = kinematics["ego_rear_axle_slip_deg"]
    lines.append(
        f"ego rear axle's motion vs its heading over {kinematics['span_s']:g} s: p50 {_num(slip['p50'], 2)}°,"
        f" p99 {_num(slip['p99'], 2)}°, max {_num(slip['max'], 2)}°; over {kinematics['slip_limit_deg']:g}°:"
        f" {_pct(kinematics['share_spans_over_limit'])} of {_num(kinematics['spans'])} spans;"
        f" {_num(kinematics['scenarios_slipping'])} scenarios slip"
    )
    return lines

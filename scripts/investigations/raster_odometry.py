"""How much of the ego's speed the rasters themselves show: classical registration of two history frames.

    python scripts/investigations/raster_odometry.py --data data/synth [--crop-px 128] [--json OUT.json]

Frames are ego-centred, so the ego's travel between t - 0.5 s and t exists in the rasters only as the
shift of the static map (LANE, INTERSECTION, STOP_LINE, CROSSWALK) between the two frames. For every
validation sample this script warps the map channels of frame t - 0.5 s into frame t under a range of
travel distances d (0 … 12 m in 0.25 m steps, i.e. 0 … 24 m/s; the heading change and the direction
of travel are taken from the logged poses, so only the distance is searched), scores each by the sum of
absolute differences of the (bilinearly warped) map pixels inside the encoder's central --crop-px
window, and calls every d whose score is within 1 % of the window's map pixels (at least 2) of the best
one "as good". The speed estimate is the middle of those distances / 0.5 s. No learning: it says what
the input holds, not what a network reads from it.

Per band of ego speed it prints the share of samples whose "as good" distances span more than 1 m,
i.e. 2 m/s ("ambiguous": e.g. a straight road of filled lane polygons looks the same whatever the
travel), and on the other samples (where the map pins the speed down) the estimate's mean absolute
error and the MAX ADE of constant velocity against "raster constant velocity", the same straight line
driven at the estimated speed: what the raster's speed is worth to a planner that extrapolates it.
With --by-view the samples at >= 6 m/s are split as in scripts/investigations/split_fast_samples.py.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from itertools import pairwise
from pathlib import Path

import numpy as np

from tiwm_bench.investigations.junction_view import view_group
from tiwm_bench.metrics.open_loop import l2_at_horizons_m, per_step_l2_m
from tiwm_bench.report.breakdowns import SPEED_BAND_EDGES_MPS
from tiwm_bench.training.diagnostics import TRAVEL_GRID_M, ego_speed_mps, map_registration_costs
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.raster.rasterize import pixel_from_ego

MAP_CHANNELS = slice(2, 6)  # LANE, INTERSECTION, STOP_LINE, CROSSWALK
TOLERANCE_SHARE = 0.01
AMBIGUOUS_SPAN_M = 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/synth"))
    parser.add_argument("--crop-px", type=int, default=128, help="window scored (default 128: the cpu profile's)")
    parser.add_argument("--by-view", action="store_true", help="also split samples >= 6 m/s by junction view")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()

    dataset = RasterSampleDataset(args.data, split="val")
    step_s = dataset.spec.step_s
    matrix = pixel_from_ego(dataset.config)
    estimate, ambiguous = [], []
    for i in range(len(dataset)):
        sample = dataset[i]
        rasters = sample["rasters"].numpy()
        pose = sample["history_poses"].numpy()[-2]  # t - 0.5 s in the ego frame at t
        costs = map_registration_costs(rasters[-3, MAP_CHANNELS], rasters[-2, MAP_CHANNELS], pose, matrix, args.crop_px)
        lo, hi = (rasters.shape[-1] - args.crop_px) // 2, (rasters.shape[-1] + args.crop_px) // 2
        map_pixels = max(1, int(np.count_nonzero(rasters[-2, MAP_CHANNELS, lo:hi, lo:hi])))
        as_good = TRAVEL_GRID_M[costs <= costs.min() + max(2.0, TOLERANCE_SHARE * map_pixels)]
        estimate.append((as_good.min() + as_good.max()) / 2 / step_s)
        ambiguous.append(as_good.max() - as_good.min() > AMBIGUOUS_SPAN_M)
    speed_a = ego_speed_mps(dataset.history_poses, step_s)
    estimate_a, ambiguous_a = np.array(estimate), np.array(ambiguous)
    error = np.abs(estimate_a - speed_a)
    steps = np.arange(1, dataset.spec.future_steps + 1, dtype=np.float64)[None, :, None]
    cv_step = -dataset.history_poses[:, -2, :2].astype(np.float64)  # constant velocity's step: the last 0.5 s
    norm = np.linalg.norm(cv_step, axis=1, keepdims=True)
    direction = np.where(norm > 1e-6, cv_step / np.maximum(norm, 1e-12), np.array([[1.0, 0.0]]))
    target_a = dataset.target_poses[:, :, :2].astype(np.float64)

    def max_ade(step_xy_m: np.ndarray) -> np.ndarray:
        return l2_at_horizons_m(per_step_l2_m(steps * step_xy_m[:, None], target_a), step_s=step_s).mean(axis=1)

    ade_cv, ade_raster_cv = max_ade(cv_step), max_ade(direction * (estimate_a * step_s)[:, None])
    pinned = ~ambiguous_a

    def pinned_error(mask: np.ndarray) -> tuple[float | None, float | None]:
        m = mask & pinned
        return (float(error[m].mean()), float(np.median(error[m]))) if m.any() else (None, None)

    def pinned_ade(mask: np.ndarray) -> tuple[float | None, float | None]:
        m = mask & pinned
        return (float(ade_cv[m].mean()), float(ade_raster_cv[m].mean())) if m.any() else (None, None)

    def cell(value: float | None, width: int) -> str:
        return f"{value:{width}.3f}" if value is not None else f"{'-':>{width}}"


    edges = (0.0, *SPEED_BAND_EDGES_MPS, math.inf)
    rows = []
    print(f"{len(speed_a)} validation samples, registration of frames t-0.5 s -> t over the central {args.crop_px} px")
    print(f"ambiguous: {100 * ambiguous_a.mean():.1f} % of the samples; on the other {int(pinned.sum())}, MAX ADE of "
          f"constant velocity {ade_cv[pinned].mean():.3f} m, "
          f"raster constant velocity {ade_raster_cv[pinned].mean():.3f} m")
    print("|err|, median, CV*, raster CV*: on the samples of the row that are not ambiguous (CV*: MAX ADE, m)")
    print(f"{'band m/s':>10} {'n':>5} {'|err| m/s':>10} {'median':>8} {'ambig. %':>8} {'CV*':>8} {'raster CV*':>10}")
    for low, high in pairwise(edges):
        mask = (speed_a >= low) & (speed_a < high)
        row = {"low_mps": low, "high_mps": None if math.isinf(high) else high, "num_samples": int(mask.sum()),
               "ambiguous_share": float(ambiguous_a[mask].mean())}
        row["pinned_abs_err_mps"], row["pinned_median_abs_err_mps"] = pinned_error(mask)
        row["pinned_ade_cv_m"], row["pinned_ade_raster_cv_m"] = pinned_ade(mask)
        rows.append(row)
        band = f"{low:g}-" + ("" if math.isinf(high) else f"{high:g}")
        print(f"{band:>10} {row['num_samples']:>5} {cell(row['pinned_abs_err_mps'], 10)} "
              f"{cell(row['pinned_median_abs_err_mps'], 8)} "
              f"{100 * row['ambiguous_share']:8.1f} {cell(row['pinned_ade_cv_m'], 8)} "
              f"{cell(row['pinned_ade_raster_cv_m'], 10)}")
    views = {}
    if args.by_view:
        from tiwm_data.dataset.reader import open_dataset

        scenarios = {s.meta.scenario_id: s for s in open_dataset(args.data).iter_scenarios() if s.meta.split == "val"}
        groups: dict[str, list[int]] = defaultdict(list)
        half_extent_m = args.crop_px * dataset.config.resolution_m_per_px / 2
        for i in np.flatnonzero(speed_a >= 6.0):
            scenario = scenarios[dataset.scenario_ids[i]]
            groups[view_group(scenario, int(dataset.anchor_frames[i]), half_extent_m)].append(int(i))
        print(f"\nsamples >= 6 m/s by what the window shows of a junction\n{'group':>40} {'n':>5} {'|err| m/s':>10} "
              f"{'ambig. %':>8} {'CV*':>8} {'raster CV*':>10}")
        for group in sorted(groups):
            idx = np.array(groups[group])
            mask = np.zeros(len(speed_a), bool)
            mask[idx] = True
            views[group] = v = {"num_samples": len(idx), "ambiguous_share": float(ambiguous_a[idx].mean())}
            v["pinned_abs_err_mps"], _ = pinned_error(mask)
            v["pinned_ade_cv_m"], v["pinned_ade_raster_cv_m"] = pinned_ade(mask)
            print(f"{group:>40} {len(idx):>5} {cell(v['pinned_abs_err_mps'], 10)} {100 * v['ambiguous_share']:8.1f} "
                  f"{cell(v['pinned_ade_cv_m'], 8)} {cell(v['pinned_ade_raster_cv_m'], 10)}")
    if args.json:
        args.json.write_text(json.dumps({"crop_px": args.crop_px, "ambiguous_share": float(ambiguous_a.mean()),
                                         "pinned_ade_cv_m": float(ade_cv[pinned].mean()),
                                         "pinned_ade_raster_cv_m": float(ade_raster_cv[pinned].mean()),
                                         "bands": rows, "views": views},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Where a TIWM run loses the ego's speed: in its tokens, or between its tokens and its plan.

    python scripts/investigations/speed_readout.py RUN --data data/synth [--train-samples 3000] [--json OUT.json]

RUN is one training run (a directory with run.json and last.pt). For every validation sample the
script runs the model once and compares, per band of ego speed at t (as the report's speed table):

- v_t: the logged speed over the last history step (what constant velocity extrapolates);
- probe: a ridge read-out of that speed from the belief tokens T_t, fitted on a strided subset of
  the training split and scored on validation (|err|: its mean absolute error). A probe that is
  close means the tokens hold the speed;
- the mean speed over the 3 s future of the logged trajectory, of the top-1 (highest-weight) plan,
  of the best-of-K plan (the oracle's pick) and of the fastest mode;
- ADE over all waypoints of the top-1 and of the best-of-K plan, and the mode accuracy.

A probe that reads speed well while the top-1 plan is slower than the best-of-K one says the mode
weights lose it; a probe that under-reads says the tokens never had it. With --by-view the samples at
>= 6 m/s are also split as in scripts/investigations/split_fast_samples.py (compare
scripts/investigations/raster_odometry.py, which says where the rasters show the speed at all).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from itertools import pairwise
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from tiwm_bench.evaluation.run import load_tiwm_model
from tiwm_bench.investigations.junction_view import view_group
from tiwm_bench.metrics.open_loop import per_mode_l2_m
from tiwm_bench.model.inference import LoaderPredictions, predict_loader
from tiwm_bench.report.breakdowns import SPEED_BAND_EDGES_MPS
from tiwm_bench.training.data import strided_indices
from tiwm_bench.training.diagnostics import ego_speed_mps, ridge_fit
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.raster.loader import RasterSampleDataset

HORIZON_S = 3.0


def mean_speed_mps(xy_m: np.ndarray) -> np.ndarray:
    """(..., T, 2) waypoints from the origin -> (...) path length over the horizon / HORIZON_S."""
    start = np.zeros_like(xy_m[..., :1, :])
    return np.linalg.norm(np.diff(np.concatenate([start, xy_m], axis=-2), axis=-2), axis=-1).sum(-1) / HORIZON_S


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a training run directory (run.json, last.pt)")
    parser.add_argument("--data", type=Path, default=Path("data/synth"), help="its dataset")
    parser.add_argument("--train-samples", type=int, default=3000, help="training samples that fit the probe")
    parser.add_argument("--by-view", action="store_true", help="also split samples >= 6 m/s by junction view")
    parser.add_argument("--json", type=Path, help="also write the table here")
    args = parser.parse_args()

    model, checkpoint = load_tiwm_model(args.run)
    config = model.config

    def predict(split: str, limit: int | None) -> tuple[LoaderPredictions, RasterSampleDataset]:
        dataset = RasterSampleDataset(args.data, split=split)
        subset = Subset(dataset, strided_indices(len(dataset), limit)) if limit else dataset
        loader = DataLoader(subset, batch_size=64, num_workers=0)
        return predict_loader(model, loader, config.input_size_px, torch.device("cpu"), with_tokens=True), dataset

    fit, train_set = predict("train", args.train_samples)
    val, val_set = predict("val", None)
    step_s = train_set.spec.step_s
    train_speed = ego_speed_mps(fit.history_poses, step_s)
    probe = ridge_fit(fit.belief_tokens.astype(np.float64), train_speed,
                      alpha=float(fit.belief_tokens.shape[1]))(val.belief_tokens.astype(np.float64))
    speed = ego_speed_mps(val.history_poses, step_s)
    rows_idx = np.arange(len(speed))
    per_mode_ade = per_mode_l2_m(val.modes_xy_m, val.target_xy_m).mean(axis=2)  # (S, K), all waypoints
    top1, best = val.mode_weights.argmax(1), per_mode_ade.argmin(1)
    mode_speeds = mean_speed_mps(val.modes_xy_m)  # (S, K)
    columns = {
        "v_t_mps": speed, "probe_mps": probe, "probe_abs_err_mps": np.abs(probe - speed),
        "logged_future_mps": mean_speed_mps(val.target_xy_m), "top1_plan_mps": mode_speeds[rows_idx, top1],
        "best_of_k_plan_mps": mode_speeds[rows_idx, best], "fastest_mode_mps": mode_speeds.max(1),
        "ade_all_steps_top1_m": per_mode_ade[rows_idx, top1], "ade_all_steps_best_of_k_m": per_mode_ade[rows_idx, best],
        "mode_accuracy": (top1 == best).astype(np.float64),
    }
    def means(mask: np.ndarray) -> dict[str, float | None]:
        return {"num_samples": int(mask.sum()),
                **{k: float(v[mask].mean()) if mask.any() else None for k, v in columns.items()}}

    edges = (0.0, *SPEED_BAND_EDGES_MPS, math.inf)
    table = [{"low_mps": low, "high_mps": None if math.isinf(high) else high, **means((speed >= low) & (speed < high))}
             for low, high in pairwise(edges)]
    views: dict[str, dict[str, float | None]] = {}
    if args.by_view:
        scenarios = {s.meta.scenario_id: s for s in open_dataset(args.data).iter_scenarios() if s.meta.split == "val"}
        half_extent_m = (config.input_crop_px or 256) * val_set.config.resolution_m_per_px / 2
        groups: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(len(speed), bool))
        for row, i in enumerate(val.index):
            if speed[row] >= 6.0:
                sid = val_set.scenario_ids[i]
                groups[view_group(scenarios[sid], int(val_set.anchor_frames[i]), half_extent_m)][row] = True
        views = {group: means(mask) for group, mask in sorted(groups.items())}
    r2 = 1.0 - float(((probe - speed) ** 2).sum() / ((speed - speed.mean()) ** 2).sum())

    print(f"{args.run}: {checkpoint['variant']}, epoch {checkpoint['epoch']}")
    print(f"speed probe: fitted on {len(train_speed)} training samples, validation R² {r2:.3f}")
    heads = ["band m/s", "n", *columns]
    labelled = [(f"{row['low_mps']:g}-" + ("" if row["high_mps"] is None else f"{row['high_mps']:g}"), row)
                for row in table] + [(group, row) for group, row in views.items()]
    width = max(len(label) for label, _ in labelled)
    print("  ".join([f"{heads[0]:>{width}}", *(f"{h:>18}" for h in heads[1:])]))
    for label, row in labelled:
        cells = [f"{row[k]:18.3f}" if row[k] is not None else f"{'-':>18}" for k in columns]
        print("  ".join([f"{label:>{width}}", f"{row['num_samples']:>18}", *cells]))
    if args.json:
        args.json.write_text(json.dumps({"run": str(args.run), "probe_r2": r2, "bands": table, "views": views},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()

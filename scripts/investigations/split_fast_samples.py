"""ADE of the fast validation samples split by what the encoder's crop shows of a junction.

    python scripts/investigations/split_fast_samples.py runs/abl-cpu-v2 --data data/synth \
        [--min-speed 6] [--half-extent 32]

For every validation sample whose ego speed at t is at least --min-speed (m/s), it looks at the four
history frames (t - 1.5 s … t): does an INTERSECTION, STOP_LINE or CROSSWALK polygon meet the ego-aligned
square of --half-extent metres around the ego (the cpu profile's 128 px crop at 0.5 m/px) in all of them,
in some, or in none; and is a signalised intersection among them. It prints each planner's mean ADE (MAX
protocol, top-1, each sample averaged over the planner's seeds) per group, from the eval-samples.parquet
files under RUN. A planner that loses only where junctions are in view has not learnt to keep its speed
through them; one that loses on open road cannot see its speed where nothing in the raster moves.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from tiwm_bench.evaluation.scoring import read_samples
from tiwm_bench.investigations.junction_view import view_group
from tiwm_data.dataset.reader import open_dataset


def seed_averaged(run: Path) -> dict[str, dict[tuple[str, int], tuple[float, float]]]:
    """{planner: {(scenario_id, anchor): (ADE averaged over seeds, speed)}} of every per-sample file under `run`."""
    files: dict[str, list[Path]] = defaultdict(list)
    for path in sorted(run.rglob("eval-samples.parquet")):
        planner = path.parent.parent.name if path.parent.name.startswith("seed-") else path.parent.name
        files[planner].append(path)
    out = {}
    for planner, paths in files.items():
        values: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
        for path in paths:
            scores = read_samples(path)
            for sid, anchor, ade, speed in zip(scores.scenario_ids, scores.anchor_frames, scores.ade_m,
                                               scores.speed_mps, strict=True):
                values[(str(sid), int(anchor))].append((float(ade), float(speed)))
        out[planner] = {k: (float(np.mean([a for a, _ in v])), v[0][1]) for k, v in values.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="an all-ablations directory")
    parser.add_argument("--data", type=Path, default=Path("data/synth"), help="its dataset")
    parser.add_argument("--min-speed", type=float, default=6.0, help="m/s (default 6)")
    parser.add_argument("--half-extent", type=float, default=32.0, help="m (default 32: 128 px at 0.5 m/px)")
    args = parser.parse_args()
    planners = seed_averaged(args.run)
    scenarios = {s.meta.scenario_id: s for s in open_dataset(args.data).iter_scenarios() if s.meta.split == "val"}
    reference = planners.get("constant-velocity") or next(iter(planners.values()))
    groups: dict[str, list[tuple[str, int]]] = defaultdict(list)
    for key, (_, speed) in sorted(reference.items()):
        if speed >= args.min_speed:
            groups[view_group(scenarios[key[0]], key[1], args.half_extent)].append(key)
    names = sorted(planners)
    print(f"validation samples at >= {args.min_speed:g} m/s, mean ADE (m) per planner")
    print(f"{'group':<40} {'n':>4} " + " ".join(f"{name[:24]:>24}" for name in names))
    for group in sorted(groups):
        keys = groups[group]
        cells = [np.mean([planners[name][k][0] for k in keys]) if all(k in planners[name] for k in keys) else np.nan
                 for name in names]
        print(f"{group:<40} {len(keys):>4} " + " ".join(f"{cell:24.3f}" for cell in cells))


if __name__ == "__main__":
    main()

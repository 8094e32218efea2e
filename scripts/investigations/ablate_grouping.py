"""Does grouping consecutive anchors into batches cost accuracy? Validation ADE at equal steps.

Trains one variant with a profile's recipe twice per seed, once with shuffled single samples
(anchors_per_group 1) and once with grouped batches (anchors_per_group G), on all training samples,
so both runs take the same optimizer steps over the same samples and differ only in how batches
are composed. Prints the final validation ADE (MAX protocol, top-1) of each run and the paired
difference per seed, and writes JSON. Throughput is `scripts/benchmarks/bench_train.py`'s job; this script
only compares accuracy, so it may run beside other work.

    python scripts/investigations/ablate_grouping.py --data data/synth --profile cpu --epochs 1 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from dataclasses import replace
from pathlib import Path

from tiwm_bench.model.profiles import PROFILE_NAMES, get_profile
from tiwm_bench.training.train import TrainOptions, train_variant


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/synth"))
    parser.add_argument("--profile", choices=PROFILE_NAMES, default="cpu")
    parser.add_argument("--variant", default="future-no-intent")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--groups", type=int, default=8, help="anchors per group of the grouped runs")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--out", type=Path, default=Path("bench-results/ablate_grouping.json"))
    args = parser.parse_args()

    base = get_profile(args.profile)
    rows = []
    with tempfile.TemporaryDirectory(prefix="tiwm-grouping-") as tmp:
        for seed in args.seeds:
            row = {"seed": seed}
            for label, groups in (("shuffled", 1), ("grouped", args.groups)):
                prof = replace(base, train=replace(base.train, anchors_per_group=groups))
                result = train_variant(args.data, args.variant, prof, Path(tmp) / f"{label}-{seed}",
                                       TrainOptions(epochs=args.epochs, seed=seed, progress=False))
                row[f"{label}_val_ade_m"] = result.final.val_ade_m
                row[f"{label}_steps"] = result.final.steps
            row["grouped_minus_shuffled_m"] = row["grouped_val_ade_m"] - row["shuffled_val_ade_m"]
            print(f"seed {seed}: shuffled {row['shuffled_val_ade_m']:.3f} m, grouped (G={args.groups}) "
                  f"{row['grouped_val_ade_m']:.3f} m, difference {row['grouped_minus_shuffled_m']:+.3f} m "
                  f"({row['shuffled_steps']} / {row['grouped_steps']} steps)", flush=True)
            rows.append(row)
    differences = [r["grouped_minus_shuffled_m"] for r in rows]
    summary = {"benchmark": "ablate_grouping", "profile": args.profile, "variant": args.variant,
               "epochs": args.epochs, "groups": args.groups, "data": str(args.data), "runs": rows,
               "mean_difference_m": statistics.fmean(differences)}
    print(f"mean grouped - shuffled: {summary['mean_difference_m']:+.3f} m over {len(rows)} seed(s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

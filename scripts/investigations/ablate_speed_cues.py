"""Do the rasters' speed cues help a raster-only TIWM? Validation ADE of one variant with each cue.

Trains one variant with a profile's recipe ("recipe") and once with each change below, same seed
and data, and prints the final validation ADE (MAX protocol, top-1), the mode accuracy and the
speed-probe R² of T_t of each run:

    ego-motion-head   a training-only head reads the ego's past poses back from T_t
                      (`ModelConfig.ego_motion_head`, weight `--motion-weight`)
    stride-16         the encoder without its last stage: an 8 × 8 feature map of 8 m cells
                      instead of 4 × 4 of 16 m at the cpu crop, so token positions are finer
    motion-token      the predictor also reads a CNN token of the map channels of frames
                      t - 0.5 s and t and their difference (`ModelConfig.motion_token`)

All three stay raster-only at inference. The runs are kept under --runs (one directory per change),
so `scripts/investigations/speed_readout.py` can read them afterwards. Accuracy only (throughput is
scripts/benchmarks/bench_train.py's job), so it may run beside other work.

    python scripts/investigations/ablate_speed_cues.py --data data/synth --profile cpu --seed 0 --runs runs/speed-cues
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from tiwm_bench.model.profiles import PROFILE_NAMES, Profile, get_profile
from tiwm_bench.training.train import TrainOptions, train_variant

CUES = ("recipe", "ego-motion-head", "stride-16", "motion-token")


def with_cue(profile: Profile, cue: str, motion_weight: float) -> Profile:
    """`profile` with one speed cue switched on ("recipe": unchanged)."""
    model, train = profile.model, profile.train
    if cue == "ego-motion-head":
        model, train = replace(model, ego_motion_head=True), replace(train, ego_motion_loss_weight=motion_weight)
    elif cue == "stride-16":
        model = replace(model, encoder_widths=model.encoder_widths[:-1], encoder_blocks=model.encoder_blocks[:-1])
    elif cue == "motion-token":
        model = replace(model, motion_token=True)
    elif cue != "recipe":
        raise ValueError(f"unknown cue {cue!r}; known: {CUES}")
    return replace(profile, model=model, train=train)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/synth"))
    parser.add_argument("--profile", choices=PROFILE_NAMES, default="cpu")
    parser.add_argument("--variant", default="future-no-intent")
    parser.add_argument("--epochs", type=int, help="default: the profile's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cues", nargs="+", choices=CUES, default=list(CUES))
    parser.add_argument("--motion-weight", type=float, default=1.0, help="weight of the ego-motion head's term")
    parser.add_argument("--runs", type=Path, default=Path("runs/speed-cues"), help="where the runs are kept")
    parser.add_argument("--out", type=Path, default=Path("bench-results/ablate_speed_cues.json"))
    args = parser.parse_args()

    base = get_profile(args.profile)
    rows = []
    for cue in args.cues:
        result = train_variant(args.data, args.variant, with_cue(base, cue, args.motion_weight), args.runs / cue,
                               TrainOptions(epochs=args.epochs, seed=args.seed, resume=True, progress=False))
        final = result.final
        row = {"cue": cue, "run": str(args.runs / cue), "val_ade_m": final.val_ade_m,
               "val_mode_accuracy": final.val_mode_accuracy, "speed_probe_r2": final.speed_probe_r2,
               "parameters": result.num_parameters}
        rows.append(row)
        print(f"{cue:>16}: val ADE {row['val_ade_m']:.3f} m, mode accuracy {100 * row['val_mode_accuracy']:.1f} %, "
              f"speed probe R² {row['speed_probe_r2']:.3f}, {row['parameters']:,} parameters", flush=True)
    summary = {"benchmark": "ablate_speed_cues", "profile": args.profile, "variant": args.variant,
               "epochs": args.epochs or base.train.epochs, "seed": args.seed, "data": str(args.data), "runs": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

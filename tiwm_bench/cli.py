"""`tiwm-bench`: score planners on a dataset, train TIWM variants and write reports; it parses arguments
and calls the layers below. Exit codes: 0 success; 2 bad input (any TiwmError or bad option), printed as
one line `tiwm-bench: error: <message>` on stderr."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from tiwm_bench.core.labels import TOP1_MAX_PROTOCOL
from tiwm_bench.core.run_dir import RUN_FILE
from tiwm_bench.model.profiles import PRECISIONS, PROFILE_NAMES
from tiwm_bench.model.variants import VARIANT_NAMES
from tiwm_bench.planners.baselines import BASELINE_NAMES
from tiwm_bench.training.mlp_baseline import PLANNER as MLP_BASELINE
from tiwm_data.commands.console import OneLineParser, report_error
from tiwm_data.core.errors import OutputDirError, TiwmError
from tiwm_data.raster.config import HISTORY_FRAMES, HistoryFrame, RasterConfig
from tiwm_data.raster.loader import SPLITS
from tiwm_data.storage.writer import atomic_write_json

PROG: Final[str] = "tiwm-bench"
#: The splits a planner may be scored on, the default (val) first.
SPLIT_CHOICES: Final[tuple[str, ...]] = ("val", *(split for split in SPLITS if split != "val"))
ALL_ABLATIONS: Final[str] = "all-ablations"
RUN_CHOICES: Final[tuple[str, ...]] = (*VARIANT_NAMES, ALL_ABLATIONS, MLP_BASELINE)

def _cmd_baseline(args: argparse.Namespace) -> int:
    from tiwm_bench.evaluation.run import evaluate_reference, format_eval

    document = evaluate_reference(args.name, args.data, split=args.split)
    if args.json is not None:
        atomic_write_json(args.json, document)
    print("\n".join(format_eval(document)))
    return 0


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _note_raster_source(data: Path, history_frame: HistoryFrame = "own") -> None:
    """Say so when training or scoring will rasterize on the fly (slower) for want of a cache."""
    from tiwm_data.dataset.reader import open_dataset
    from tiwm_data.raster.cache_format import open_raster_cache

    if open_raster_cache(open_dataset(data), RasterConfig(history_frame=history_frame)) is None:
        option = "" if history_frame == "own" else f" --history-frame {history_frame}"
        print(f"{PROG}: note: {data} has no tiwm6 raster cache{option and ' for' + option}; rasterizing on the "
              f"fly (slower). `tiwm-data raster {data}{option}` builds it once.", file=sys.stderr)


def _cmd_run(args: argparse.Namespace) -> int:
    if args.variant == MLP_BASELINE:
        return _run_mlp(args)
    from tiwm_bench.model.profiles import get_profile

    history_frame = args.history_frame or get_profile(args.profile).train.history_frame
    _note_raster_source(args.data, history_frame)
    if args.variant == ALL_ABLATIONS:
        from tiwm_bench.experiments.ablations import AblationOptions, run_all_ablations

        result = run_all_ablations(args.data, args.profile, args.out, AblationOptions(
            seeds=args.seeds, seed=args.seed, epochs=args.epochs, resume=args.resume, overwrite=args.overwrite,
            progress=not args.no_progress, num_workers=args.workers, device=args.device,
            performance=_performance(args), history_frame=args.history_frame))
        print((result.report_dir / "summary.txt").read_text(encoding="utf-8"), end="")
        print("MAX protocol on the validation split, highest-weight mode; ± over seeds where there are several.")
        print(f"report    {result.report_dir / 'report.md'}  ({result.wall_s:.0f} s)")
        return 0
    from tiwm_bench.core.run_dir import seed_run_dir
    from tiwm_bench.training.train import TrainOptions, train_variant

    first = args.seed if args.seed is not None else get_profile(args.profile).train.seed
    seeds = [args.seed] if args.seeds == 1 else [first + i for i in range(args.seeds)]
    for seed in seeds:
        run_dir = seed_run_dir(args.out, seed, args.seeds)
        options = TrainOptions(epochs=args.epochs, seed=seed, resume=args.resume, overwrite=args.overwrite,
                               progress=not args.no_progress, num_workers=args.workers, device=args.device,
                               performance=_performance(args), history_frame=args.history_frame)
        trained = train_variant(args.data, args.variant, args.profile, run_dir, options)
        final = trained.final
        if final.val_ade_m is None:  # a non-zero rank under torchrun: rank 0 reports
            continue
        done = "already complete" if trained.start_epoch >= trained.epochs else (
            f"resumed, epochs {trained.start_epoch + 1}-{trained.epochs}" if trained.start_epoch
            else f"{trained.epochs} epoch{'s' if trained.epochs != 1 else ''}")
        print(f"run       {trained.run_dir} ({trained.variant}, profile {trained.profile}, {done})")
        print(f"val ADE   {final.val_ade_m:.3f} m  ({TOP1_MAX_PROTOCOL})")
        print(f"val FDE   {final.val_fde_m:.3f} m")
    return 0


def _run_mlp(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from tiwm_bench.training.mlp_baseline import MLPBaselineConfig, train_mlp_baseline

    config = MLPBaselineConfig()
    overrides = {k: v for k, v in (("seed", args.seed), ("epochs", args.epochs)) if v is not None}
    result = train_mlp_baseline(args.data, args.out, replace(config, **overrides), resume=args.resume,
                                overwrite=args.overwrite)
    print(f"run       {args.out} ({MLP_BASELINE})")
    print(f"val ADE   {result.final.val_ade_m:.3f} m  (MAX protocol)")
    return 0


def _run_dirs(root: Path) -> list[Path]:
    """`root` if it is a run directory, else every run directory below it (sorted)."""
    if (root / RUN_FILE).is_file():
        return [root]
    found = sorted(path.parent for path in root.rglob(RUN_FILE))
    if not found:
        raise OutputDirError(f"{root}: no run directory (run.json) here or below; "
                             f"train one with `{PROG} run`")
    return found


def _cmd_eval(args: argparse.Namespace) -> int:
    from tiwm_bench.evaluation.run import EvalOptions, evaluate_run, format_eval

    _note_raster_source(args.data)
    options = EvalOptions(split=args.split, checkpoint=args.checkpoint, num_workers=args.workers, device=args.device)
    for index, run_dir in enumerate(_run_dirs(args.run_path)):
        document = evaluate_run(run_dir, args.data, options)
        if index:
            print()
        print(f"run       {run_dir}")
        print("\n".join(format_eval(document)))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from tiwm_bench.report.write import write_report

    epochs = None
    if args.epochs is not None:
        try:
            epochs = [int(text) for text in args.epochs.split(",") if text.strip()]
        except ValueError:
            raise OutputDirError(f"--epochs: expected comma-separated epochs like 1,10,100, got {args.epochs!r}") \
                from None
    report_dir = write_report(args.run_dir, out_dir=args.out, long_run=args.long, table2_epochs=epochs)
    print((Path(report_dir) / "report.md").read_text(encoding="utf-8"))
    print(f"report    {report_dir}")
    return 0


def _add_device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, metavar="DEVICE",
                        help="torch device: cpu, cuda, cuda:N (default: cuda when available, else cpu)")


def _performance(args: argparse.Namespace) -> dict[str, Any]:
    """The performance settings given on the command line (`train_variant(performance=...)`)."""
    given = {"precision": args.precision, "channels_last": args.channels_last,
             "packed_transfer": args.packed_transfer, "compile": args.compile}
    return {name: value for name, value in given.items() if value is not None}


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Train TIWM variants and baselines on a tiwm dataset and score them "
                    "(open-loop L2 under the MAX and AVG protocols, best-of-K, collision rate).",
        epilog="exit status: 0 ok, 2 bad input or error (one line on stderr)",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    baseline = commands.add_parser("baseline", help="score a reference planner that needs no training "
                                                     "(mean-trajectory: fitted on the training split)")
    baseline.add_argument("name", choices=BASELINE_NAMES, metavar="BASELINE",
                          help=f"which baseline: {', '.join(BASELINE_NAMES)}")
    baseline.add_argument("--data", required=True, type=Path, help="dataset directory")
    baseline.add_argument("--split", choices=SPLIT_CHOICES, default="val", help="samples to score (default val)")
    baseline.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the report as JSON")
    baseline.set_defaults(run=_cmd_baseline)

    run = commands.add_parser("run", help="train a TIWM variant, the MLP baseline, or all-ablations "
                                          "(every variant and baseline, scored, with the report)")
    run.add_argument("variant", choices=RUN_CHOICES, metavar="VARIANT",
                     help=f"what to train: {', '.join(RUN_CHOICES)}")
    run.add_argument("--data", required=True, type=Path, help="dataset directory")
    run.add_argument("--profile", choices=PROFILE_NAMES, default="cpu",
                     help=f"model + training profile: {', '.join(PROFILE_NAMES)} (default cpu)")
    run.add_argument("--out", required=True, type=Path, help="run directory")
    run.add_argument("--epochs", type=_positive_int, default=None, help="override the profile's epochs")
    run.add_argument("--seed", type=_non_negative_int, default=None, help="override the profile's seed")
    run.add_argument("--seeds", type=_positive_int, default=1,
                     help="train each variant with this many seeds (seed, seed+1, ...; runs in OUT/.../seed-S)")
    run.add_argument("--history-frame", choices=HISTORY_FRAMES, default=None,
                     help="history rasters around their own ego poses (own) or all in the ego frame at t (anchor); "
                          "default: the profile's (needs `tiwm-data raster --history-frame anchor` for a cache)")
    existing = run.add_mutually_exclusive_group()
    existing.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    existing.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    run.add_argument("--workers", type=_non_negative_int, default=0, help="DataLoader worker processes (default 0)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_device_argument(run)
    gpu = run.add_argument_group(
        "performance settings", "override the profile's (docs/cluster.md); the profile's own apply on CUDA only, "
                                "these on any device (on CPU: bf16 is CPU autocast, often slower)")
    gpu.add_argument("--precision", choices=PRECISIONS, default=None,
                     help="forward passes in bf16 autocast (fp32 master weights) or fp32 (bf16: said in run.json)")
    for name, text in (("channels-last", "channels-last (NHWC) convolutions and frames"),
                       ("packed-transfer", "ship rasters bit-packed and unpack them on the device"),
                       ("compile", "torch.compile the training step (experimental)")):
        gpu.add_argument(f"--{name}", action=argparse.BooleanOptionalAction, default=None, help=text)
    run.set_defaults(run=_cmd_run)

    evaluate = commands.add_parser("eval", help="score a trained run (or every run below a directory): "
                                                "MAX/AVG L2, ADE/FDE, minADE_K, collision; writes eval.json")
    evaluate.add_argument("run_path", type=Path, metavar="RUN", help="run directory, or a directory of runs")
    evaluate.add_argument("--data", required=True, type=Path, help="dataset directory")
    evaluate.add_argument("--split", choices=SPLIT_CHOICES, default="val", help="samples to score (default val)")
    evaluate.add_argument("--checkpoint", type=_positive_int, default=None, metavar="EPOCH",
                          help="score this epoch's checkpoint (default the last; writes eval-epoch-NNN.json)")
    evaluate.add_argument("--workers", type=_non_negative_int, default=0, help="DataLoader worker processes")
    _add_device_argument(evaluate)
    evaluate.set_defaults(run=_cmd_eval)

    report = commands.add_parser("report", help="Table I/II (md, csv, json) and Fig. 2/3 (png) from scored runs")
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="an all-ablations directory or a run")
    report.add_argument("--out", type=Path, default=None, help="report directory (default RUN_DIR/report)")
    report.add_argument("--long", type=Path, default=None, metavar="RUN",
                        help="the long run for Fig. 3 (default: the best variant's run in RUN_DIR)")
    report.add_argument("--epochs", default=None, metavar="E1,E2,...", help="Table II epochs (default: chosen)")
    report.set_defaults(run=_cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `tiwm-bench` console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except TiwmError as exc:
        return report_error(PROG, exc)


if __name__ == "__main__":
    sys.exit(main())

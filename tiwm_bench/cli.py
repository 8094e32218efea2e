"""`tiwm-bench`: score planners on a dataset and train TIWM variants. A thin layer over
`tiwm_bench.baselines`, `.metrics` and `.train`.

Exit codes: 0 success; 2 bad input (any TiwmError or bad option), printed as one line
`tiwm-bench: error: <message>` on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from tiwm_bench.baselines import BASELINES, evaluate_baseline, get_baseline
from tiwm_bench.metrics import PROTOCOL_HORIZONS_S, MetricInputError
from tiwm_bench.profiles import PROFILE_NAMES
from tiwm_bench.variants import VARIANT_NAMES
from tiwm_data.console import OneLineParser, report_error
from tiwm_data.dataset import Dataset, open_dataset
from tiwm_data.errors import OutputDirError, TiwmError
from tiwm_data.samples import SampleSpec
from tiwm_data.scenario import Scenario

PROG = "tiwm-bench"
SPLIT_CHOICES = ("val", "train", "all")

# (label, PlanningMetrics field) in table order.
TABLE_ROWS: tuple[tuple[str, str], ...] = (
    ("ADE  (MAX: mean of L2@1,2,3 s)", "ade_m"),
    ("FDE  (MAX: L2@3 s)", "fde_m"),
    ("L2@1s  MAX", "l2_1s_m"),
    ("L2@2s  MAX", "l2_2s_m"),
    ("L2@3s  MAX", "l2_3s_m"),
    ("L2@1s  AVG", "l2_avg_1s_m"),
    ("L2@2s  AVG", "l2_avg_2s_m"),
    ("L2@3s  AVG", "l2_avg_3s_m"),
    ("ADE  all steps", "ade_all_steps_m"),
)


def split_scenarios(dataset: Dataset, split: str) -> Iterator[Scenario]:
    """The dataset's scenarios of `split` ("train", "val" or "all"), part by part."""
    for scenario in dataset.iter_scenarios():
        if split == "all" or scenario.meta.split == split:
            yield scenario


def score_baseline(data_dir: Path, name: str, split: str, spec: SampleSpec = SampleSpec()) -> dict[str, Any]:
    """Score baseline `name` on the samples of `split` in the dataset at `data_dir`; JSON-ready report."""
    baseline = get_baseline(name)
    dataset = open_dataset(data_dir)
    try:
        metrics = evaluate_baseline(split_scenarios(dataset, split), baseline, spec)
    except MetricInputError as exc:
        raise MetricInputError(f"{dataset.path} split {split!r}: {exc}") from None
    return {
        "planner": name,
        "dataset": str(dataset.path),
        "content_hash": dataset.content_hash,
        "split": split,
        "protocol": {
            "step_s": float(spec.step_s),
            "future_steps": spec.future_steps,
            "horizons_s": list(PROTOCOL_HORIZONS_S),
        },
        "metrics": metrics.to_dict(),
    }


def format_report(report: dict[str, Any]) -> list[str]:
    """The report as a small text table (mean ± std over samples, metres)."""
    metrics = report["metrics"]
    lines = [
        f"planner   {report['planner']}",
        f"dataset   {report['dataset']} (content hash {report['content_hash'][:12]})",
        f"split     {report['split']}, {metrics['num_samples']} samples",
        "",
        f"{'metric':<32} {'mean ± std [m]':>17}",
    ]
    for label, field in TABLE_ROWS:
        lines.append(f"{label:<32} {metrics[field]['mean']:>8.3f} ± {metrics[field]['std']:.3f}")
    return lines


def write_json(path: Path, document: dict[str, Any]) -> None:
    """Write `document` to `path` through a temporary file; OutputDirError if it cannot be written."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        if tmp.parent.is_dir():
            tmp.unlink(missing_ok=True)
        raise OutputDirError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _cmd_baseline(args: argparse.Namespace) -> int:
    report = score_baseline(args.data, args.name, args.split)
    if args.json is not None:
        write_json(args.json, report)
    print("\n".join(format_report(report)))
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


def _cmd_run(args: argparse.Namespace) -> int:
    # Imported here: torch is only needed by the commands that train.
    from tiwm_bench.train import train_variant

    result = train_variant(args.data, args.variant, args.profile, args.out, epochs=args.epochs, seed=args.seed,
                           resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress,
                           num_workers=args.workers)
    final = result.final
    if "val_ade_m" not in final:  # a non-zero rank under torchrun: rank 0 reports
        return 0
    done = "already complete" if result.start_epoch >= result.epochs else (
        f"resumed, epochs {result.start_epoch + 1}-{result.epochs}" if result.start_epoch
        else f"{result.epochs} epoch{'s' if result.epochs != 1 else ''}")
    print(f"run       {result.run_dir} ({result.variant}, profile {result.profile}, {done})")
    print(f"val ADE   {final['val_ade_m']:.3f} m  (MAX protocol, highest-weight mode)")
    print(f"val FDE   {final['val_fde_m']:.3f} m")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Score planners on a tiwm dataset (open-loop L2, MAX and AVG protocols).",
        epilog="exit status: 0 ok, 2 bad input or error (one line on stderr)",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    baseline = commands.add_parser("baseline", help="score a reference planner that needs no training")
    baseline.add_argument("name", choices=sorted(BASELINES), metavar="BASELINE",
                          help=f"which baseline: {', '.join(sorted(BASELINES))}")
    baseline.add_argument("--data", required=True, type=Path, help="dataset directory")
    baseline.add_argument("--split", choices=SPLIT_CHOICES, default="val", help="samples to score (default val)")
    baseline.add_argument("--json", type=Path, default=None, metavar="OUT", help="also write the report as JSON")
    baseline.set_defaults(run=_cmd_baseline)

    run = commands.add_parser("run", help="train one TIWM variant (checkpoint every epoch, resumable)")
    run.add_argument("variant", choices=VARIANT_NAMES, metavar="VARIANT",
                     help=f"which variant: {', '.join(VARIANT_NAMES)}")
    run.add_argument("--data", required=True, type=Path, help="dataset directory")
    run.add_argument("--profile", choices=PROFILE_NAMES, default="cpu",
                     help=f"model + training profile: {', '.join(PROFILE_NAMES)} (default cpu)")
    run.add_argument("--out", required=True, type=Path, help="run directory")
    run.add_argument("--epochs", type=_positive_int, default=None, help="override the profile's epochs")
    run.add_argument("--seed", type=_non_negative_int, default=None, help="override the profile's seed")
    existing = run.add_mutually_exclusive_group()
    existing.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    existing.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    run.add_argument("--workers", type=_non_negative_int, default=0, help="DataLoader worker processes (default 0)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(run=_cmd_run)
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

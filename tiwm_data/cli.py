"""`tiwm-data`: build, describe, validate, rasterize and draw datasets; it parses arguments and calls the layers.

Exit codes: 0 success; 1 `validate` found problems in the dataset, one line each; 2 bad input or a command
that cannot run (any TiwmError or bad option), one line `tiwm-data: error: <message>` on stderr.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tiwm_data.build.builder import ON_ERROR_CHOICES, build_dataset
from tiwm_data.build.sources import ScenarioSource
from tiwm_data.commands.console import OneLineParser, report_error
from tiwm_data.core.constants import LAYOUTS, SOURCES
from tiwm_data.core.errors import ConfigError, TiwmError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.executors.base import Executor
from tiwm_data.executors.factory import EXECUTOR_NAMES, get_executor
from tiwm_data.nuplan.map_layers import MAP_STORAGE_CRS
from tiwm_data.nuplan.scenarios import SELECTIONS
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.config import HISTORY_FRAMES, RasterConfig
from tiwm_data.synthetic.config import PRESETS, SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource

PROG = "tiwm-data"
EXIT_INVALID = 1


def make_source(args: argparse.Namespace) -> ScenarioSource:
    """The source named by `--source`, with its config validated."""
    if args.source == "nuplan":
        from tiwm_data.nuplan.source import NuPlanConfig, NuPlanSource

        if args.db_root is None or args.map_root is None:
            raise ConfigError("--source nuplan needs --db-root and --map-root")
        return NuPlanSource(NuPlanConfig(
            db_root=str(args.db_root.resolve()), map_root=str(args.map_root.resolve()),
            scenario_types=tuple(args.scenario_types) if args.scenario_types else None,
            log_names=tuple(args.logs) if args.logs else None, limit=args.limit, selection=args.selection,
            min_interval_s=args.min_interval_s))
    config = SyntheticConfig(num_scenarios=args.scenarios, seed=args.seed, preset=args.preset)
    return SyntheticSource(config)


def _executor(args: argparse.Namespace) -> Executor:
    """The executor of --executor, --workers and --ray-address."""
    return get_executor(args.executor, args.workers, args.ray_address)


def executor_options(sub: argparse.ArgumentParser) -> None:
    """--workers, --executor, --ray-address: where the parts of a command run."""
    sub.add_argument("--workers", type=int, default=None,
                     help="parallel tasks (default: all cores; with ray and --ray-address: the cluster's CPUs)")
    sub.add_argument("--executor", choices=EXECUTOR_NAMES, default="local",
                     help="where parts run: local processes (default), sequential in this process, or ray")
    sub.add_argument("--ray-address", default=None, metavar="ADDR",
                     help="with --executor ray: join the cluster at ADDR (host:port, or auto for the one "
                          "`ray start` made on this node); default: start a local Ray instance")


def _cmd_build(args: argparse.Namespace) -> int:
    source = make_source(args)
    result = build_dataset(
        source,
        args.out,
        executor=_executor(args),
        overwrite=args.overwrite,
        progress=not args.no_progress,
        on_error=args.on_error,
    )
    manifest = result.manifest
    if result.already_complete:
        print(f"{result.path}: already complete, nothing to do (content hash {manifest.content_hash})")
    else:
        resumed = f", {result.parts_reused} reused from an interrupted build" if result.parts_reused else ""
        print(
            f"{result.path}: built {manifest.num_scenarios} scenarios in {manifest.num_parts} parts"
            f"{resumed}; content hash {manifest.content_hash}"
        )
    for entry in manifest.skipped_parts:
        print(f"{PROG}: skipped part {entry.part}: {entry.error}", file=sys.stderr)
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    # Imported here so that the other commands do not load the statistics modules (scipy).
    from tiwm_data.commands.info import collect_info, format_info

    info = collect_info(open_dataset(args.dir))
    print(json.dumps(info.to_dict(), indent=2, sort_keys=True) if args.json else "\n".join(format_info(info)))
    return 0


def _raster_config(args: argparse.Namespace) -> RasterConfig:
    return RasterConfig(layout=args.layout, size_px=args.size, resolution_m_per_px=args.resolution,
                        history_frame=args.history_frame)


def _cmd_raster(args: argparse.Namespace) -> int:
    config = _raster_config(args)
    result = build_raster_cache(args.dir, config, executor=_executor(args), overwrite=args.overwrite,
                                progress=not args.no_progress)
    frames = sum(record.num_rows for record in result.manifest.parts)
    size_mb = sum(record.num_bytes for record in result.manifest.parts) / 1e6
    done = "already complete" if result.parts_built == 0 else f"cached {frames} frames"
    resumed = f" ({result.parts_reused} parts reused)" if result.parts_built and result.parts_reused else ""
    history = "" if config.history_frame == "own" else ", history in the anchor's frame"
    print(f"{result.path}: {done}{resumed}; {config.layout} {config.size_px}px @ "
          f"{config.resolution_m_per_px} m/px{history}, {size_mb:.1f} MB")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from tiwm_data.commands.show import (  # matplotlib: only here, render_frame, render_sample_strip, save_png
        find_scenario,
        render_frame,
        render_sample_strip,
        save_png,
    )

    scenario = find_scenario(open_dataset(args.dir), args.scenario)
    config = _raster_config(args)
    figure = (render_sample_strip if args.strip else render_frame)(scenario, args.frame, config)
    save_png(figure, args.out)
    print(f"{args.out}: {'sample strip' if args.strip else 'frame'} {args.frame} of {args.scenario}")
    return 0


def _cmd_validate(args: argparse.Namespace) -> int:
    from tiwm_data.commands.validate import validate_dataset  # polars: ≈ 0.9 s to import, only this command needs it

    report = validate_dataset(args.dir)
    for warning in report.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if report.ok:
        rows = ", ".join(f"{name} {n}" for name, n in report.num_rows.items())
        caches = f"; raster caches {', '.join(report.raster_caches)}" if report.raster_caches else ""
        print(f"{report.path}: OK ({report.num_files} files; {rows}; content hash {report.content_hash}{caches})")
        return 0
    for problem in report.problems:
        print(problem, file=sys.stderr)
    if report.suppressed:
        print(f"... and {report.suppressed} more problems", file=sys.stderr)
    total = len(report.problems) + report.suppressed
    print(f"{PROG}: {report.path}: INVALID ({total} problems)", file=sys.stderr)
    return EXIT_INVALID


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Build, describe, validate, rasterize and draw tiwm datasets.",
        epilog="exit status: 0 ok, 1 validate found problems in the dataset, 2 bad input or cannot run "
               "(one line on stderr)",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    build = commands.add_parser("build", help="build a dataset (resumes an interrupted build)")
    build.add_argument("--source", choices=SOURCES, required=True, help="scenario source")
    build.add_argument("--db-root", type=Path, default=None, help="nuplan: directory of log .db files")
    build.add_argument("--map-root", type=Path, default=None, help="nuplan: maps root (nuplan-maps-v1.0.json)")
    build.add_argument("--scenario-types", nargs="+", default=None, metavar="TYPE",
                       help="nuplan: keep only windows of these scenario types")
    build.add_argument("--logs", nargs="+", default=None, metavar="LOG", help="nuplan: read only these logs")
    build.add_argument("--selection", choices=tuple(SELECTIONS), default="nuplan",
                       help="nuplan: windows as nuPlan's scenario builder chooses them (default: 3 s before each "
                            "tag, 15 s long, may overlap) or tiwm's (1.5 s + 10.5 s, never overlapping)")
    build.add_argument("--min-interval-s", type=float, default=None, metavar="S",
                       help="nuplan selection: keep a tag only S seconds after the last kept one of its type "
                            "(nuPlan's timestamp_threshold_s)")
    build.add_argument("--limit", type=int, default=None, help="nuplan: at most this many scenarios")
    build.add_argument("--on-error", choices=ON_ERROR_CHOICES, default="raise",
                       help="a bad input (e.g. a broken log): stop (default) or skip it, listed in the manifest")
    build.add_argument("--out", required=True, type=Path, help="output dataset directory")
    build.add_argument("--scenarios", type=int, default=720, help="number of scenarios (default 720)")
    build.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    build.add_argument("--preset", choices=sorted(PRESETS), default="nuplan-like", help="generator preset")
    executor_options(build)
    build.add_argument("--overwrite", action="store_true",
                       help="replace a different tiwm dataset or build in --out (never foreign files)")
    build.add_argument("--no-progress", action="store_true", help="no progress bar")
    build.set_defaults(run=_cmd_build)

    def raster_options(sub: argparse.ArgumentParser) -> None:
        sub.add_argument("--layout", choices=LAYOUTS, default="tiwm6",
                         help="tiwm6 (paper input, 6 channels) or nuplan4 (nuPlan's RasterFeatureBuilder)")
        sub.add_argument("--size", type=int, default=None, help="pixels per side (default 256 tiwm6, 224 nuplan4)")
        sub.add_argument("--resolution", type=float, default=0.5, help="metres per pixel (default 0.5)")
        sub.add_argument("--history-frame", choices=HISTORY_FRAMES, default="own",
                         help="draw a sample's history frames around their own ego poses (own, as nuPlan) or "
                              "all in the ego frame at the anchor t (anchor, tiwm6 only); default own")

    raster = commands.add_parser("raster", help="cache the rasters of every sample frame (resumable)")
    raster.add_argument("dir", type=Path, help="dataset directory")
    raster_options(raster)
    executor_options(raster)
    raster.add_argument("--overwrite", action="store_true", help="rebuild a stale cache of the same config")
    raster.add_argument("--no-progress", action="store_true", help="no progress bar")
    raster.set_defaults(run=_cmd_raster)

    show = commands.add_parser("show", help="draw a frame (or a sample's five frames) as a PNG")
    show.add_argument("dir", type=Path, help="dataset directory")
    show.add_argument("--scenario", required=True, help="scenario_id")
    show.add_argument("--frame", type=int, required=True, help="frame index (the sample's frame t with --strip)")
    show.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG to write (default frame.png)")
    show.add_argument("--strip", action="store_true", help="the sample's frames t-1.5 ... t and t+0.5 s")
    raster_options(show)
    show.set_defaults(run=_cmd_show)

    info = commands.add_parser("info", help="counts, split, statistics, schema version")
    info.add_argument("dir", type=Path, help="dataset directory")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(run=_cmd_info)

    validate = commands.add_parser("validate", help="check checksums, schemas and invariants")
    validate.add_argument("dir", type=Path, help="dataset directory")
    validate.set_defaults(run=_cmd_validate)

    export = commands.add_parser("export-nuplan", help="write a dataset as nuPlan log databases and map GeoPackages")
    export.add_argument("dir", type=Path, help="dataset directory")
    export.add_argument("--out", required=True, type=Path, help="export root (splits/<split-dir>/*.db, maps/)")
    export.add_argument("--split-dir", default="mini", help="directory under OUT/splits for the logs (default mini)")
    export.add_argument("--map-storage", choices=MAP_STORAGE_CRS, default="utm",
                        help="CRS of the map layers: the map's UTM zone (default) or longitude/latitude, as the "
                             "released nuPlan maps (readers reproject them to meta's UTM zone)")
    export.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    executor_options(export)
    export.set_defaults(run=_cmd_export_nuplan)
    return parser


def _cmd_export_nuplan(args: argparse.Namespace) -> int:
    from tiwm_data.export.exporter import ExportOptions, export_nuplan

    options = ExportOptions(split_dir=args.split_dir, map_storage=args.map_storage)
    document = export_nuplan(args.dir, args.out, options, overwrite=args.overwrite, executor=_executor(args))
    print(f"{args.out}: {len(document['logs'])} logs in splits/{args.split_dir}, {len(document['maps'])} maps in "
          f"maps/ (from {args.dir}, content hash {document['source_dataset']['content_hash'][:12]})")
    return 0


def _terminate(signum: int, frame: Any) -> None:
    # SIGTERM takes the same clean path as Ctrl-C: stop workers, drop unfinished parts.
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `tiwm-data` console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    try:
        return int(args.run(args))
    except TiwmError as exc:
        return report_error(PROG, exc)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

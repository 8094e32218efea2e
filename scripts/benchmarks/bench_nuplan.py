"""Benchmark the nuPlan source: export a dataset to nuPlan's files, convert them back, and report
lidar_pc frames/s and peak memory of each step (the conversion streams: one log per worker).

    python scripts/benchmarks/bench_nuplan.py                                   # data/synth, 2 workers
    python scripts/benchmarks/bench_nuplan.py --data data/synth --work /tmp/bench-nuplan \
        --out bench-results/bench_nuplan.json

Each step runs as its own `tiwm-data` process (the peak RSS of its whole process tree sampled by
`tiwm_bench.benchmarks.process_tree.run_measured`), so the figures are what a user's command costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
from pathlib import Path

from tiwm_bench.benchmarks.process_tree import run_measured
from tiwm_data.dataset.reader import open_dataset


def run_step(argv: list[str]) -> dict[str, float]:
    """Run a command; wall seconds and peak tree RSS (sampled every 50 ms)."""
    run = run_measured(argv, poll_s=0.05)
    if run.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({run.returncode}): {run.stderr.strip()[-500:]}")
    return {"wall_s": run.wall_s, "peak_rss_mb": run.peak_rss_bytes / 1e6, "stdout": run.stdout.strip()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/synth"), help="dataset to export (default data/synth)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench-nuplan"), help="scratch directory (replaced)")
    parser.add_argument("--workers", type=int, default=2, help="conversion worker processes (default 2)")
    parser.add_argument("--out", type=Path, default=Path("bench-results/bench_nuplan.json"))
    args = parser.parse_args()

    dataset = open_dataset(args.data)
    frames = dataset.num_rows("ego")
    shutil.rmtree(args.work, ignore_errors=True)
    export_dir, rt_dir = args.work / "synth-nuplan", args.work / "rt"
    tool = [sys.executable, "-m", "tiwm_data.cli"]
    export = run_step([*tool, "export-nuplan", str(args.data), "--out", str(export_dir)])
    convert = run_step([*tool, "build", "--source", "nuplan", "--db-root", str(export_dir / "splits" / "mini"),
                        "--map-root", str(export_dir / "maps"), "--out", str(rt_dir), "--workers",
                        str(args.workers), "--no-progress"])
    logs = sorted((export_dir / "splits" / "mini").glob("*.db"))
    results = {
        "export": {**export, "lidar_pc_per_s": frames / export["wall_s"]},
        "convert": {**convert, "lidar_pc_per_s": frames / convert["wall_s"], "workers": args.workers},
        "num_logs": len(logs), "lidar_pc_frames": frames,
        "export_bytes": sum(p.stat().st_size for p in export_dir.rglob("*") if p.is_file()),
        "largest_log_mb": max(p.stat().st_size for p in logs) / 1e6,
    }
    for step in ("export", "convert"):
        r = results[step]
        print(f"{step:<8} {r['wall_s']:7.1f} s  {r['lidar_pc_per_s']:8.0f} lidar_pc/s  "
              f"peak RSS {r['peak_rss_mb']:6.0f} MB")
    print(f"{len(logs)} logs, {frames} lidar_pc, {results['export_bytes'] / 1e6:.0f} MB exported")
    document = {"benchmark": "bench_nuplan", "data": str(args.data), "content_hash": dataset.content_hash,
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

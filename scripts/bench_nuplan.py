"""Benchmark the nuPlan source: export a dataset to nuPlan's files, convert them back, and report
lidar_pc frames/s and peak memory of each step (the conversion streams: one log per worker).

    python scripts/bench_nuplan.py                                   # data/synth, 2 workers
    python scripts/bench_nuplan.py --data data/synth --work /tmp/bench-nuplan --out bench-results/bench_nuplan.json

Each step runs as its own `tiwm-data` process under /usr/bin/time-like accounting (the peak RSS
of the whole process tree, sampled), so the figures are what a user's command costs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tiwm_data.dataset import open_dataset


def _tree_rss_bytes(pid: int) -> int:
    """Resident memory of `pid` and its descendants (Linux /proc), 0 where unreadable."""
    total, stack = 0, [pid]
    while stack:
        current = stack.pop()
        try:
            with open(f"/proc/{current}/status", encoding="ascii") as handle:
                for line in handle:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
            with open(f"/proc/{current}/task/{current}/children", encoding="ascii") as handle:
                stack.extend(int(child) for child in handle.read().split())
        except (OSError, ValueError):
            continue
    return total


def run_step(argv: list[str]) -> dict[str, float]:
    """Run a command; wall seconds and peak tree RSS (sampled every 50 ms)."""
    started = time.perf_counter()
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0
    while process.poll() is None:
        peak = max(peak, _tree_rss_bytes(process.pid))
        time.sleep(0.05)
    out, err = process.communicate()
    if process.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({process.returncode}): {err.strip()[-500:]}")
    return {"wall_s": time.perf_counter() - started, "peak_rss_mb": peak / 1e6, "stdout": out.strip()}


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
        print(f"{step:<8} {r['wall_s']:7.1f} s  {r['lidar_pc_per_s']:8.0f} lidar_pc/s  peak RSS {r['peak_rss_mb']:6.0f} MB")
    print(f"{len(logs)} logs, {frames} lidar_pc, {results['export_bytes'] / 1e6:.0f} MB exported")
    document = {"benchmark": "bench_nuplan", "data": str(args.data), "content_hash": dataset.content_hash,
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

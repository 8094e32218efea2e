"""Benchmark `tiwm-data build --source synthetic`: scenarios/s and peak memory at several sizes.

Peak memory is the largest total RSS of the build's whole process tree (parent and workers),
sampled every 0.1 s from /proc. Compare sizes by their ratio within one run: this machine is noisy.

    python scripts/bench_build.py                       # 720 and 7200 scenarios, all cores
    python scripts/bench_build.py --sizes 720 --workers 2 --out bench-results/build.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path

from benchlib import run_measured


def bench_one(num_scenarios: int, workers: int, seed: int, workdir: Path) -> dict:
    out = workdir / f"synth-{num_scenarios}"
    cmd = [sys.executable, "-m", "tiwm_data.cli", "build", "--source", "synthetic", "--out", str(out),
           "--scenarios", str(num_scenarios), "--seed", str(seed), "--workers", str(workers), "--no-progress"]
    run = run_measured(cmd)
    if run.returncode != 0:
        raise SystemExit(f"build of {num_scenarios} scenarios failed:\n{run.stderr}")
    wall_s, peak = run.wall_s, run.peak_rss_bytes
    disk = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    shutil.rmtree(out)
    return {"num_scenarios": num_scenarios, "workers": workers, "wall_s": round(wall_s, 2),
            "scenarios_per_s": round(num_scenarios / wall_s, 2), "peak_rss_mb": round(peak / 2**20, 1),
            "disk_mb": round(disk / 2**20, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[720, 7200])
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench-results/bench_build.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="tiwm-bench-") as tmp:
        runs = []
        for size in args.sizes:
            run = bench_one(size, args.workers, args.seed, Path(tmp))
            runs.append(run)
            print(f"{size:>7} scenarios: {run['wall_s']:7.1f} s  {run['scenarios_per_s']:6.1f} scenarios/s  "
                  f"peak RSS {run['peak_rss_mb']:7.1f} MB  disk {run['disk_mb']:7.1f} MB", flush=True)
    result = {"benchmark": "build_synthetic", "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                                            "python": platform.python_version()},
              "runs": runs}
    if len(runs) > 1:
        result["peak_rss_ratio_largest_to_smallest"] = round(runs[-1]["peak_rss_mb"] / runs[0]["peak_rss_mb"], 3)
        print(f"peak RSS ratio {runs[-1]['num_scenarios']} / {runs[0]['num_scenarios']}: "
              f"{result['peak_rss_ratio_largest_to_smallest']:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

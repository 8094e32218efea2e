"""Benchmark the data pipeline's scaling: local pool vs Ray, and the cost of each stage at two sizes.

One run prints, and writes to one JSON file, side by side:

(a) executors: at one size (default 720 scenarios), `build` (and `raster`) with the local pool and with
    Ray at 1 and 2 workers: wall s, scenarios/s, CPU s, peak memory of the process tree, and the ratios
    ray / local and 2 workers / 1 worker;
(b) stages: at several sizes (default 720 and 7,200), every stage — build (synthetic), raster (the
    cache), export (nuPlan .db logs + map .gpkg) and convert (`build --source nuplan` of that export) —
    at one executor and worker count (default local, 2): wall s, s and CPU s per scenario, peak memory,
    output bytes (and per scenario), and the largest / smallest size ratio of each.

Every step is its own `tiwm-data` process, measured by `tiwm_bench.benchmarks.process_tree.run_measured`:
the peak RSS and PSS of its whole process tree (a local Ray instance's gcs_server, raylet, agents and
workers included), the shared-memory part of that RSS (Ray's object store), and its CPU seconds, sampled
every 0.1 s (PSS every second and at each new RSS peak); `process_tree.Measured` says how each is
counted. The ratios come from one run: compare within a run, and run it on a quiet machine.

Ray runs start their own local instance (the executor asks for a new one even where `ray start` left a
cluster running). The default sizes need about 11 GB free under --work (the 7,200-scenario build, its
nuPlan export and the conversion at once).

    python scripts/benchmarks/bench_build.py                                  # (a) at 720, (b) at 720 and 7200
    python scripts/benchmarks/bench_build.py --parts compare --compare-size 720 --compare-stages build
    python scripts/benchmarks/bench_build.py --parts stages --sizes 720 7200 --stages build raster --workers 2
    python scripts/benchmarks/bench_build.py --compare-size 40 --sizes 40 80   # a smoke run (~2 min, not a benchmark)
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tiwm_bench.benchmarks.process_tree import run_measured

#: The stages in the order they run, and the stage whose output each one reads.
STAGES = ("build", "raster", "export", "convert")
NEEDS: dict[str, str | None] = {"build": None, "raster": "build", "export": "build", "convert": "export"}
EXECUTORS = ("local", "ray")


def tiwm_data(*args: str) -> list[str]:
    return [sys.executable, "-m", "tiwm_data.cli", *args]


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def manifest(dataset: Path) -> dict:
    return json.loads((dataset / "manifest.json").read_text(encoding="utf-8"))


def with_prerequisites(stages: list[str]) -> list[str]:
    """The stages to run for `stages`: those and every stage they read from, in STAGES order."""
    wanted = set(stages)
    for stage in stages:
        needed = NEEDS[stage]
        while needed is not None:
            wanted.add(needed)
            needed = NEEDS[needed]
    return [s for s in STAGES if s in wanted]


def stage_command(stage: str, paths: dict[str, Path], num_scenarios: int, seed: int, executor: str,
                  workers: int) -> list[str]:
    run_on = ["--executor", executor, "--workers", str(workers)]
    if stage == "build":
        return tiwm_data("build", "--source", "synthetic", "--scenarios", str(num_scenarios), "--seed", str(seed),
                         "--out", str(paths["build"]), *run_on, "--no-progress")
    if stage == "raster":
        return tiwm_data("raster", str(paths["build"]), *run_on, "--no-progress")
    if stage == "export":
        return tiwm_data("export-nuplan", str(paths["build"]), "--out", str(paths["export"]), *run_on)
    return tiwm_data("build", "--source", "nuplan", "--db-root", str(paths["export"] / "splits" / "mini"),
                     "--map-root", str(paths["export"] / "maps"), "--out", str(paths["convert"]), *run_on,
                     "--no-progress")


def stage_output(stage: str, paths: dict[str, Path]) -> tuple[int, int, int]:
    """(scenarios, lidar_pc frames, bytes on disk) of what `stage` wrote."""
    if stage == "raster":
        dataset, written = manifest(paths["build"]), dir_bytes(paths["build"] / "rasters")
    elif stage == "export":
        dataset, written = manifest(paths["build"]), dir_bytes(paths["export"])
    else:
        root = paths[stage]
        dataset = manifest(root)
        written = dir_bytes(root) - (dir_bytes(root / "rasters") if (root / "rasters").exists() else 0)
    return dataset["num_scenarios"], dataset["tables"]["ego"]["num_rows"], written


def measure_stage(stage: str, paths: dict[str, Path], num_scenarios: int, seed: int, executor: str,
                  workers: int) -> dict:
    argv = stage_command(stage, paths, num_scenarios, seed, executor, workers)
    run = run_measured(argv)
    if run.returncode != 0:
        raise SystemExit(f"{stage} ({executor}, {workers} workers, {num_scenarios} scenarios) failed "
                         f"({run.returncode}):\n{run.stderr.strip()[-2000:]}")
    scenarios, frames, output_bytes = stage_output(stage, paths)
    return {
        "stage": stage, "executor": executor, "workers": workers, "num_scenarios": scenarios,
        "lidar_pc_frames": frames, "wall_s": round(run.wall_s, 2),
        "scenarios_per_s": round(scenarios / run.wall_s, 2),
        "wall_s_per_scenario": round(run.wall_s / scenarios, 5),
        "cpu_s": round(run.cpu_s, 2), "cpu_s_per_scenario": round(run.cpu_s / scenarios, 5),
        "cpu_utilization": round(run.cpu_s / (run.wall_s * workers), 3),
        "peak_rss_mb": round(run.peak_rss_bytes / 2**20, 1), "peak_pss_mb": round(run.peak_pss_bytes / 2**20, 1),
        "peak_process_rss_mb": round(run.peak_process_rss_bytes / 2**20, 1),
        "peak_process_name": run.peak_process_name,
        "peak_rss_shmem_mb": round(run.peak_rss_shmem_bytes / 2**20, 1),
        "peak_shm_mb": round(run.peak_shm_bytes / 2**20, 1),
        "output_bytes": output_bytes, "bytes_per_scenario": round(output_bytes / scenarios),
        "processes_seen": sum(run.process_names.values()), "process_names": run.process_names,
        "lingering_processes": run.lingering, "sampler_cpu_s": round(run.sampler_cpu_s, 2),
        "command": " ".join(argv[2:]),
    }


def run_pipeline(num_scenarios: int, stages: list[str], executor: str, workers: int, seed: int,
                 workdir: Path) -> list[dict]:
    """Run `stages` (and what they read) on a fresh synthetic build of `num_scenarios`; one row per stage run.

    Every output is deleted once no later stage reads it, so the disk holds at most one build, its export
    and one conversion.
    """
    base = workdir / f"{executor}-w{workers}-n{num_scenarios}"
    paths = {"build": base / "synth", "export": base / "nuplan-export", "convert": base / "converted"}
    shutil.rmtree(base, ignore_errors=True)
    rows = []
    for stage in with_prerequisites(stages):
        row = measure_stage(stage, paths, num_scenarios, seed, executor, workers)
        rows.append(row)
        print(format_row(row), flush=True)
        if stage == "convert":
            shutil.rmtree(paths["convert"])
    shutil.rmtree(base, ignore_errors=True)
    return rows


def warm_up(executors: list[str], workdir: Path) -> None:
    """One small untimed build per executor: the first start of Python, the package and Ray reads cold files."""
    for executor in executors:
        out = workdir / f"warm-up-{executor}"
        run = run_measured(tiwm_data("build", "--source", "synthetic", "--scenarios", "8", "--out", str(out),
                                     "--executor", executor, "--workers", "1", "--no-progress"))
        if run.returncode != 0:
            raise SystemExit(f"warm-up build with {executor} failed:\n{run.stderr.strip()[-2000:]}")
        shutil.rmtree(out)


def ratio(a: float, b: float) -> float | None:
    return round(a / b, 3) if b else None


def compare_ratios(rows: list[dict]) -> list[dict]:
    """Per stage and worker count: ray / local; per stage and executor: most workers / fewest."""
    by_key = {(r["stage"], r["executor"], r["workers"]): r for r in rows}
    ratios = []
    for (stage, executor, workers), ray_row in by_key.items():
        local_row = by_key.get((stage, "local", workers))
        if executor == "ray" and local_row is not None:
            ratios.append({"stage": stage, "workers": workers, "compare": "ray / local",
                           "wall_s": ratio(ray_row["wall_s"], local_row["wall_s"]),
                           "cpu_s": ratio(ray_row["cpu_s"], local_row["cpu_s"]),
                           "peak_rss_mb": ratio(ray_row["peak_rss_mb"], local_row["peak_rss_mb"]),
                           "peak_pss_mb": ratio(ray_row["peak_pss_mb"], local_row["peak_pss_mb"]),
                           "extra_wall_s": round(ray_row["wall_s"] - local_row["wall_s"], 2),
                           "extra_pss_mb": round(ray_row["peak_pss_mb"] - local_row["peak_pss_mb"], 1)})
    for stage in dict.fromkeys(r["stage"] for r in rows):
        for executor in dict.fromkeys(r["executor"] for r in rows):
            runs = sorted((r for r in rows if r["stage"] == stage and r["executor"] == executor),
                          key=lambda r: r["workers"])
            if len(runs) > 1:
                few, many = runs[0], runs[-1]
                ratios.append({"stage": stage, "executor": executor,
                               "compare": f"speed-up {many['workers']} / {few['workers']} workers",
                               "scenarios_per_s": ratio(many["scenarios_per_s"], few["scenarios_per_s"]),
                               "peak_pss_mb": ratio(many["peak_pss_mb"], few["peak_pss_mb"])})
    return ratios


def size_ratios(rows: list[dict]) -> list[dict]:
    """Per stage: the largest size's figures over the smallest's (1.0: linear time, flat memory)."""
    ratios = []
    for stage in dict.fromkeys(r["stage"] for r in rows):
        runs = sorted((r for r in rows if r["stage"] == stage), key=lambda r: r["num_scenarios"])
        if len(runs) > 1:
            small, large = runs[0], runs[-1]
            ratios.append({"stage": stage, "compare": f"{large['num_scenarios']} / {small['num_scenarios']} scenarios",
                           "peak_rss_mb": ratio(large["peak_rss_mb"], small["peak_rss_mb"]),
                           "peak_pss_mb": ratio(large["peak_pss_mb"], small["peak_pss_mb"]),
                           "wall_s_per_scenario": ratio(large["wall_s_per_scenario"], small["wall_s_per_scenario"]),
                           "cpu_s_per_scenario": ratio(large["cpu_s_per_scenario"], small["cpu_s_per_scenario"]),
                           "bytes_per_scenario": ratio(large["bytes_per_scenario"], small["bytes_per_scenario"])})
    return ratios


HEADER = (f"{'stage':<8}{'executor':>9}{'workers':>8}{'scenarios':>10}{'wall s':>9}{'scen/s':>8}{'ms/scen':>9}"
          f"{'cpu ms/scen':>12}{'cpu use':>8}{'RSS MiB':>8}{'PSS MiB':>8}{'shm MiB':>8}{'out MB':>9}{'kB/scen':>9}"
          f"{'procs':>6}")


def format_row(r: dict) -> str:
    return (f"{r['stage']:<8}{r['executor']:>9}{r['workers']:>8}{r['num_scenarios']:>10}{r['wall_s']:>9.1f}"
            f"{r['scenarios_per_s']:>8.1f}{r['wall_s_per_scenario'] * 1e3:>9.1f}{r['cpu_s_per_scenario'] * 1e3:>12.1f}"
            f"{r['cpu_utilization']:>8.2f}{r['peak_rss_mb']:>8.0f}{r['peak_pss_mb']:>8.0f}{r['peak_rss_shmem_mb']:>8.1f}"
            f"{r['output_bytes'] / 1e6:>9.1f}{r['bytes_per_scenario'] / 1e3:>9.1f}{r['processes_seen']:>6}")


def format_ratio(r: dict) -> str:
    figures = "  ".join(f"{k} {v}" for k, v in r.items() if k not in ("stage", "compare", "workers", "executor"))
    who = f", {r['workers']} workers" if "workers" in r else (f", {r['executor']}" if "executor" in r else "")
    return f"{r['stage']:<8}{r['compare']}{who}: {figures}"


LEGEND = ("RSS / PSS MiB: peak sum over the process tree; shm MiB: the shared-memory part of RSS (Ray's object "
          "store); out MB: bytes written (10^6); cpu use: CPU s / (wall s x workers); procs: processes seen")


def print_table(title: str, rows: list[dict], ratios: list[dict]) -> None:
    print(f"\n{title}\n{HEADER}")
    for row in rows:
        print(format_row(row))
    for r in ratios:
        print(format_ratio(r))
    lingering = [f"{r['stage']}/{r['executor']}/{r['workers']}: {r['lingering_processes']}"
                 for r in rows if r["lingering_processes"]]
    if lingering:
        print("processes still alive after their command (not measured after it):", "; ".join(lingering))


def machine_info() -> dict:
    cpu_model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                      if line.startswith("model name")), platform.processor())
    mem_kib = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines()
                   if line.startswith("MemTotal:"))
    try:
        ray_version = importlib.metadata.version("ray")
    except importlib.metadata.PackageNotFoundError:
        ray_version = None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"cpu_model": cpu_model, "cpus": os.cpu_count(), "usable_cpus": len(os.sched_getaffinity(0)),
            "ram_gib": round(mem_kib / 2**20, 1), "platform": platform.platform(),
            "python": platform.python_version(), "ray": ray_version, "tiwm": importlib.metadata.version("tiwm"),
            "git_commit": commit}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", nargs="+", choices=["compare", "stages"], default=["compare", "stages"],
                        help="(a) the executor comparison, (b) the stage costs at sizes (default both)")
    parser.add_argument("--compare-size", type=int, default=720, help="(a): scenarios (default 720)")
    parser.add_argument("--compare-stages", nargs="+", choices=STAGES, default=["build", "raster"],
                        help="(a): stages to time per executor (default build raster)")
    parser.add_argument("--executors", nargs="+", choices=EXECUTORS, default=list(EXECUTORS),
                        help="(a): executors (default local ray)")
    parser.add_argument("--compare-workers", type=int, nargs="+", default=[1, 2],
                        help="(a): worker counts (default 1 2)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[720, 7200], help="(b): scenarios (default 720 7200)")
    parser.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES),
                        help="(b): stages (default all; a stage's inputs are built and reported too)")
    parser.add_argument("--executor", choices=EXECUTORS, default="local", help="(b): executor (default local)")
    parser.add_argument("--workers", type=int, default=2, help="(b): workers (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                        help="skip the untimed 8-scenario build per executor before the timed runs")
    parser.add_argument("--work", type=Path, default=None, help="scratch directory (default: a temporary one)")
    parser.add_argument("--out", type=Path, default=Path("bench-results/bench_build.json"))
    args = parser.parse_args()

    result: dict = {"benchmark": "bench_build", "machine": machine_info(),
                    "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                    "load_average_at_start": list(os.getloadavg()),
                    "memory_counting": "peak_rss_mb: largest sum of RSS over the process tree (shared pages once per "
                                       "process); peak_pss_mb: largest sum of PSS (shared pages once in all); "
                                       "peak_process_rss_mb: largest RSS of one process (peak_process_name); "
                                       "peak_rss_shmem_mb: largest sum of the shared-memory part of RSS "
                                       "(Ray's object store once mapped); peak_shm_mb: largest rise of /dev/shm use, "
                                       "machine-wide; MB = 2**20 bytes"}
    started = time.perf_counter()
    if args.work is not None:
        args.work.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="tiwm-bench-build-", dir=args.work) as tmp:
        workdir = Path(tmp)
        if args.warm_up:
            warm_up(args.executors if "compare" in args.parts else [args.executor], workdir)
        if "compare" in args.parts:
            print(f"(a) executors at {args.compare_size} scenarios\n{HEADER}", flush=True)
            rows = [row for executor in args.executors for workers in args.compare_workers
                    for row in run_pipeline(args.compare_size, args.compare_stages, executor, workers, args.seed,
                                            workdir)]
            result["comparison"] = {"num_scenarios": args.compare_size, "rows": rows, "ratios": compare_ratios(rows)}
        if "stages" in args.parts:
            print(f"(b) stages with {args.executor}, {args.workers} workers\n{HEADER}", flush=True)
            rows = [row for size in args.sizes
                    for row in run_pipeline(size, args.stages, args.executor, args.workers, args.seed, workdir)]
            result["stages"] = {"executor": args.executor, "workers": args.workers, "rows": rows,
                                "ratios": size_ratios(rows)}
    result["total_wall_s"] = round(time.perf_counter() - started, 1)
    result["load_average_at_end"] = list(os.getloadavg())

    if "comparison" in result:
        print_table(f"(a) executors at {args.compare_size} scenarios", result["comparison"]["rows"],
                    result["comparison"]["ratios"])
    if "stages" in result:
        print_table(f"(b) stages with {args.executor}, {args.workers} workers", result["stages"]["rows"],
                    result["stages"]["ratios"])
    m = result["machine"]
    print(f"\n{LEGEND}\n{m['cpu_model']}, {m['usable_cpus']} CPUs, {m['ram_gib']} GiB, Python {m['python']}, "
          f"ray {m['ray']}; load average {result['load_average_at_start'][0]:.2f} at start, "
          f"{result['load_average_at_end'][0]:.2f} at end; {result['total_wall_s']:.0f} s in all")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

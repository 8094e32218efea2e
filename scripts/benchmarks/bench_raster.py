"""Benchmark the rasterizer (frames/s on one core per layout), the raster cache (time and size to
cache a whole dataset) and the PyTorch Dataset (samples/s with 0 and 2 workers, cached and on the fly).

Frames are drawn the way a loader draws them: one `ScenarioRasterizer` per scenario (its set-up
time is counted), then `frame(k)` for sampled frames k in random order. The process is pinned to
one CPU and OpenCV/BLAS to one thread. Reading the scenarios from Parquet is not counted.

    python scripts/benchmarks/bench_raster.py                                   # data/synth, 2,000 frames
    python scripts/benchmarks/bench_raster.py --frames 4000 --scenarios 20 --out bench-results/bench_raster.json

The JSON has one entry per benchmark family under "results": "caching", "dataset", "raster".
Caching and the Dataset run first, with all cores; the rasterizer then runs pinned to one core.
"""

from __future__ import annotations

import os

# One thread everywhere, set before numpy/OpenCV load their thread pools.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from tiwm_data.dataset.reader import open_dataset  # noqa: E402
from tiwm_data.dataset.scenario import Scenario  # noqa: E402
from tiwm_data.raster.cache import build_raster_cache  # noqa: E402
from tiwm_data.raster.cache_format import cache_path  # noqa: E402
from tiwm_data.raster.config import RasterConfig  # noqa: E402
from tiwm_data.raster.rasterize import ScenarioRasterizer  # noqa: E402


def pin_to_one_core() -> int | None:
    """Pin this process to one CPU (Linux) and OpenCV to one thread; returns the CPU or None."""
    cv2.setNumThreads(1)
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def load_scenarios(data: Path, num_scenarios: int) -> list[Scenario]:
    """`num_scenarios` scenarios spread evenly over the dataset (every n-th in file order)."""
    dataset = open_dataset(data)
    step = max(1, dataset.num_scenarios // num_scenarios)
    chosen: list[Scenario] = []
    for index, scenario in enumerate(dataset.iter_scenarios()):
        if index % step == 0:
            chosen.append(scenario)
            if len(chosen) == num_scenarios:
                break
    return chosen


def sample_frames(scenarios: list[Scenario], num_frames: int, seed: int) -> list[np.ndarray]:
    """Per scenario, num_frames / len(scenarios) distinct frame indices in random order."""
    rng = np.random.default_rng(seed)
    per_scenario = max(1, num_frames // len(scenarios))
    return [rng.permutation(s.meta.num_frames)[:per_scenario] for s in scenarios]


def bench_raster(scenarios: list[Scenario], frames: list[np.ndarray], config: RasterConfig, repeats: int) -> dict:
    """frames/s of `config` over the sampled frames, best and median of `repeats` passes."""
    rates, setup_shares = [], []
    total = int(sum(len(f) for f in frames))
    for _ in range(repeats):
        setup_s = 0.0
        start = time.perf_counter()
        for scenario, ks in zip(scenarios, frames, strict=True):
            t0 = time.perf_counter()
            rasterizer = ScenarioRasterizer(scenario, config)
            setup_s += time.perf_counter() - t0
            for k in ks:
                rasterizer.frame(int(k))
        wall_s = time.perf_counter() - start
        rates.append(total / wall_s)
        setup_shares.append(setup_s / wall_s)
    return {
        "layout": config.layout,
        "size_px": config.size_px,
        "resolution_m_per_px": config.resolution_m_per_px,
        "config_hash": config.config_hash(),
        "frames": total,
        "scenarios": len(scenarios),
        "repeats": repeats,
        "frames_per_s_best": round(max(rates), 1),
        "frames_per_s_median": round(statistics.median(rates), 1),
        "setup_share_of_time": round(statistics.median(setup_shares), 4),
        "ms_per_frame_median": round(1000.0 / statistics.median(rates), 4),
    }


def bench_caching(data: Path, config: RasterConfig, workers: int) -> dict:
    """Time `build_raster_cache` from scratch into a copy-free temporary cache directory."""
    root = cache_path(data, config)
    backup = root.with_name(root.name + ".bench-backup")
    if root.exists():
        root.rename(backup)
    try:
        start = time.perf_counter()
        result = build_raster_cache(data, config, workers=workers, progress=False)
        wall_s = time.perf_counter() - start
        frames = sum(p.num_rows for p in result.manifest.parts)
        size = sum(p.num_bytes for p in result.manifest.parts)
    finally:
        if backup.exists():
            shutil.rmtree(root, ignore_errors=True)
            backup.rename(root)
    return {"layout": config.layout, "workers": workers, "wall_s": round(wall_s, 2), "frames": frames,
            "frames_per_s": round(frames / wall_s, 1), "disk_mb": round(size / 2**20, 2)}


def bench_dataset(data: Path, source: str, num_workers: int, num_samples: int, packed: bool = False,
                  batch_size: int = 32) -> dict:
    """Samples/s through a shuffled DataLoader (the first batch, which loads the files, excluded)."""
    from torch.utils.data import DataLoader

    from tiwm_data.raster.loader import RasterSampleDataset

    ds = RasterSampleDataset(data, split="train", source=source, packed=packed)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=num_workers,
                        generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    next(it)
    start, seen = time.perf_counter(), 0
    for batch in it:
        seen += batch["rasters"].shape[0]
        if seen >= num_samples:
            break
    wall_s = time.perf_counter() - start
    return {"source": source, "packed": packed, "num_workers": num_workers, "samples": seen,
            "samples_per_s": round(seen / wall_s, 1)}


def machine_info(cpu: int | None) -> dict:
    return {"cpus": os.cpu_count(), "pinned_cpu": cpu, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version(),
            "numpy": np.__version__, "opencv": cv2.__version__}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data/synth"))
    parser.add_argument("--frames", type=int, default=2000, help="frames per layout and pass")
    parser.add_argument("--scenarios", type=int, default=10, help="scenarios the frames are drawn from")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--samples", type=int, default=3000, help="samples per Dataset measurement")
    parser.add_argument("--out", type=Path, default=Path("bench-results/bench_raster.json"))
    args = parser.parse_args()

    caching = [bench_caching(args.data, RasterConfig(layout=layout), workers=os.cpu_count() or 1)
               for layout in ("tiwm6", "nuplan4")]
    for run in caching:
        print(f"caching {run['layout']:>8}: {run['frames']} frames in {run['wall_s']:.1f} s "
              f"({run['frames_per_s']:.0f} frames/s, {run['workers']} workers), {run['disk_mb']:.1f} MB", flush=True)
    build_raster_cache(args.data, RasterConfig(), progress=False)  # the Dataset reads the tiwm6 cache
    loading = [bench_dataset(args.data, source, workers, args.samples, packed)
               for source, packed in (("cache", False), ("cache", True), ("onthefly", False)) for workers in (0, 2)]
    for run in loading:
        print(f"Dataset {run['source']:>8}{' packed' if run['packed'] else '       '}, {run['num_workers']} workers: "
              f"{run['samples_per_s']:8.1f} samples/s ({run['samples']} shuffled samples, first batch excluded)",
              flush=True)

    cpu = pin_to_one_core()
    scenarios = load_scenarios(args.data, args.scenarios)
    frames = sample_frames(scenarios, args.frames, args.seed)
    runs = []
    for config in (RasterConfig(layout="tiwm6"), RasterConfig(layout="nuplan4")):
        run = bench_raster(scenarios, frames, config, args.repeats)
        runs.append(run)
        print(f"{run['layout']:>8} {run['size_px']}^2: {run['frames_per_s_median']:8.1f} frames/s median, "
              f"{run['frames_per_s_best']:8.1f} best ({run['frames']} frames from {run['scenarios']} scenarios, "
              f"set-up {100 * run['setup_share_of_time']:.1f}% of the time)", flush=True)
    result = {"benchmark": "raster", "data": str(args.data), "machine": machine_info(cpu),
              "results": {"caching": caching, "dataset": loading, "raster": runs}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

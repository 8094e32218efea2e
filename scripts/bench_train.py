"""Benchmark training throughput: samples/s of the real training loop per profile and variant.

Each measurement is one `train_variant` epoch over N training samples of the dataset (raster
cache, forward + backward + AdamW, the intent target pass where the variant has one), so the
figure is what `tiwm-bench run` achieves, data loading included. The validation pass is not
counted (`samples_per_s` covers the training steps only). Every profile and variant is measured
with shuffled single samples (anchors_per_group 1, as before grouped batches existed) and with
grouped batches of consecutive anchors (`--groups`, default 1 and 8), side by side in one run,
so the ratio is what the grouping buys on this machine. `--models` adds model-config variants
measured the same way (e.g. the settings before a throughput change, beside the current ones).

    python scripts/bench_train.py                                    # data/synth, smoke + cpu + paper
    python scripts/bench_train.py --profiles cpu --groups 8 --models profile "before:input_crop_px=None,dropout=0.1"
    python scripts/bench_train.py --profiles paper --samples paper=2048 --out bench-results/bench_train_gpu.json

On a GPU machine the JSON also has the peak GPU memory per run.
"""

from __future__ import annotations

import argparse
import ast
import itertools
import json
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from tiwm_bench.profiles import PROFILE_NAMES, get_profile
from tiwm_bench.train import train_variant

#: Training samples per measurement on CPU: enough steps to amortise the first batch's warm-up.
DEFAULT_SAMPLES = {"smoke": 2048, "cpu": 512, "paper": 96}
VARIANTS = ("future-no-intent", "future-intent")  # without and with the extra frame-t+1 encoder pass


def parse_samples(items: list[str]) -> dict[str, int]:
    samples = dict(DEFAULT_SAMPLES)
    for item in items:
        name, _, value = item.partition("=")
        if name not in PROFILE_NAMES or not value.isdigit():
            raise SystemExit(f"--samples: expected PROFILE=N with PROFILE in {PROFILE_NAMES}, got {item!r}")
        samples[name] = int(value)
    return samples


def parse_model(item: str) -> tuple[str, dict[str, object]]:
    """"LABEL" or "LABEL:FIELD=VALUE,..." -> (label, ModelConfig overrides); values are Python literals."""
    label, _, assignments = item.partition(":")
    overrides: dict[str, object] = {}
    for assignment in filter(None, assignments.split(",")):
        name, _, value = assignment.partition("=")
        try:
            overrides[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise SystemExit(f"--models: {assignment!r} in {item!r} is not FIELD=<Python literal>") from None
    return label, overrides


def measure(data: Path, profile: str, variant: str, num_samples: int, workers: int, anchors_per_group: int,
            model: dict[str, object]) -> dict:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    prof = get_profile(profile)
    prof = replace(prof, model=replace(prof.model, **model),
                   train=replace(prof.train, anchors_per_group=anchors_per_group))
    with tempfile.TemporaryDirectory(prefix="bench-train-") as out:
        started = time.perf_counter()
        result = train_variant(data, variant, prof, Path(out) / "run", epochs=1, progress=False,
                               num_workers=workers, max_train_samples=num_samples, max_val_samples=32)
        wall_s = time.perf_counter() - started
    record = {
        "profile": profile, "variant": variant, "device": device, "anchors_per_group": anchors_per_group,
        "model_overrides": {k: repr(v) for k, v in model.items()},
        "train_samples": result.final["train_samples"],
        "batch_size": prof.train.batch_size, "samples_per_s": result.final["samples_per_s"],
        "train_wall_s": result.final["train_wall_s"], "wall_s_with_setup_and_val": wall_s,
        "num_parameters": result.num_parameters, "workers": workers,
    }
    if device == "cuda":
        record["peak_gpu_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30
        record["gpu"] = torch.cuda.get_device_name()
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/synth"), help="dataset with a tiwm6 raster cache")
    parser.add_argument("--profiles", nargs="+", choices=PROFILE_NAMES, default=["smoke", "cpu", "paper"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    parser.add_argument("--samples", nargs="*", default=[], metavar="PROFILE=N",
                        help=f"training samples per measurement (defaults {DEFAULT_SAMPLES})")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers (default 0, as tiwm-bench run)")
    parser.add_argument("--groups", nargs="+", type=int, default=[1, 8], metavar="G",
                        help="anchors_per_group settings to measure side by side (default 1 8)")
    parser.add_argument("--models", nargs="+", default=["profile"], metavar="LABEL[:FIELD=VALUE,...]",
                        help="model-config variants to measure side by side (default: the profile's own)")
    parser.add_argument("--out", type=Path, default=Path("bench-results/bench_train.json"))
    args = parser.parse_args()
    samples = parse_samples(args.samples)
    models = [parse_model(item) for item in args.models]

    results = []
    for profile in args.profiles:
        for variant in args.variants:
            for (label, model), group in itertools.product(models, args.groups):
                record = measure(args.data, profile, variant, samples[profile], args.workers, group, model)
                record["model"] = label
                results.append(record)
                memory = f", peak GPU memory {record['peak_gpu_memory_gib']:.2f} GiB" \
                    if "peak_gpu_memory_gib" in record else ""
                print(f"{profile:<6} {variant:<18} {label:<8} G={group:<3} {record['samples_per_s']:8.1f} samples/s on "
                      f"{record['device']} "
                      f"({record['train_samples']} samples, batch {record['batch_size']}, "
                      f"{record['num_parameters'] / 1e6:.2f} M parameters{memory})", flush=True)
    document = {
        "benchmark": "bench_train",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                    "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                    "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None},
        "data": str(args.data),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

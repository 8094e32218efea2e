"""Benchmark integrity on read: what checking each part costs when a dataset is read.

Reads every part file of a dataset (all five tables, and the raster cache parts if there are any)
in four ways, several passes each, with the files in the page cache (the first pass warms it):

- plain:           `pq.read_table(path)`, no check;
- sha256:          read the bytes once, sha256 them, parse Parquet from the same buffer (tiwm's
                   first read of a file in a process; later reads are plain);
- page checksums:  a copy of each part written with `write_page_checksum=True`, read with
                   `page_checksum_verification=True` (CRC32 of every data page);
- page-plain:      that copy read without verification (separates the cost of the check from the
                   slightly larger files).

It also flips one byte at several places of one part (a copy) and counts which check notices,
because page checksums do not cover the footer or the page headers. Compare ratios within one
run: this machine is noisy.

    python scripts/benchmarks/bench_integrity.py                                  # builds a 72-scenario dataset
    python scripts/benchmarks/bench_integrity.py --data data/synth --passes 5 --out bench-results/integrity.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_data.build.builder import build_dataset
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.raster.cache_format import validate_raster_caches
from tiwm_data.storage.schema import TABLE_NAMES
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource


def part_files(data: Path) -> list[Path]:
    dataset = open_dataset(data)
    files = [f for name in TABLE_NAMES for f in dataset.table_files(name)]
    return files + sorted((data / "rasters").glob("*/part-*.parquet"))


def read_plain(path: Path) -> pa.Table:
    return pq.read_table(path)


def read_sha256(path: Path) -> pa.Table:
    data = path.read_bytes()
    hashlib.sha256(data).hexdigest()
    return pq.read_table(pa.BufferReader(data))


def read_page_checked(path: Path) -> pa.Table:
    return pq.read_table(path, page_checksum_verification=True)


def with_page_checksums(files: list[Path], out: Path) -> list[Path]:
    """Copies of `files` rewritten with page checksums (same compression as each original)."""
    copies = []
    for index, file in enumerate(files):
        meta = pq.ParquetFile(file).metadata
        codec = meta.row_group(0).column(0).compression if meta.num_row_groups and meta.num_columns else "NONE"
        target = out / f"{index:05d}-{file.name}"
        codec = {"uncompressed": "none"}.get(codec.lower(), codec.lower())  # metadata vs writer spelling
        pq.write_table(pq.read_table(file), target, compression=codec, row_group_size=1 << 20,
                       write_page_checksum=True)
        copies.append(target)
    return copies


def time_passes(read: Callable[[Path], pa.Table], files: list[Path], passes: int) -> float:
    """Median seconds to read every file once (after one warm-up pass)."""
    for file in files:
        read(file)
    times = []
    for _ in range(passes):
        start = time.perf_counter()
        for file in files:
            read(file)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def detection(file: Path, work: Path, flips: int) -> dict[str, int]:
    """Flip one byte at `flips` evenly spaced offsets of a copy of `file`; count which check notices."""
    original = file.read_bytes()
    expected_sha = hashlib.sha256(original).hexdigest()
    reference = pq.read_table(pa.BufferReader(original))
    counts = {"flips": flips, "sha256": 0, "page_checksums": 0, "plain_read_error_or_changed_data": 0}
    checked_copy = with_page_checksums([file], work)[0]
    checked_bytes = checked_copy.read_bytes()
    for k in range(flips):
        offset = (k * len(original)) // flips + 4  # skip the leading magic, it is trivially checked
        damaged = bytearray(original)
        damaged[offset] ^= 0x5A
        if hashlib.sha256(bytes(damaged)).hexdigest() != expected_sha:
            counts["sha256"] += 1
        try:
            if not pq.read_table(pa.BufferReader(bytes(damaged))).equals(reference):
                counts["plain_read_error_or_changed_data"] += 1
        except (pa.ArrowException, OSError):
            counts["plain_read_error_or_changed_data"] += 1
        damaged_checked = bytearray(checked_bytes)
        damaged_checked[(k * len(checked_bytes)) // flips + 4] ^= 0x5A
        try:
            pq.read_table(pa.BufferReader(bytes(damaged_checked)), page_checksum_verification=True)
        except (pa.ArrowException, OSError):
            counts["page_checksums"] += 1
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=None, help="dataset to read (default: build a small one)")
    parser.add_argument("--scenarios", type=int, default=72, help="size of the dataset built without --data")
    parser.add_argument("--passes", type=int, default=3, help="timed passes per method (median)")
    parser.add_argument("--flips", type=int, default=40, help="byte flips for the detection count")
    parser.add_argument("--workers", type=int, default=1, help="build workers (without --data)")
    parser.add_argument("--out", type=Path, default=Path("bench-results/integrity.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="tiwm-bench-integrity-") as tmp:
        work = Path(tmp)
        data = args.data
        if data is None:
            data = work / "synth"
            build_dataset(SyntheticSource(SyntheticConfig(num_scenarios=args.scenarios)), data, progress=False,
                          workers=args.workers)
        names, problems = validate_raster_caches(open_dataset(data))
        if problems:
            raise SystemExit(f"{data}: raster cache problems: {problems[0]}")
        files = part_files(data)
        copies_dir = work / "page-checksums"
        copies_dir.mkdir()
        copies = with_page_checksums(files, copies_dir)
        plain_s = time_passes(read_plain, files, args.passes)
        sha_s = time_passes(read_sha256, files, args.passes)
        page_plain_s = time_passes(read_plain, copies, args.passes)
        page_s = time_passes(read_page_checked, copies, args.passes)
        biggest = max(files, key=lambda f: f.stat().st_size)
        detected = detection(biggest, work, args.flips)
        size = sum(f.stat().st_size for f in files)
    result = {
        "benchmark": "integrity_on_read",
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "pyarrow": pa.__version__, "load_average": list(os.getloadavg())},
        "dataset": str(args.data) if args.data is not None else f"synthetic, {args.scenarios} scenarios (temporary)",
        "raster_caches": names,
        "files": len(files),
        "bytes": size,
        "passes": args.passes,
        "seconds": {"plain": round(plain_s, 4), "sha256": round(sha_s, 4),
                    "page_checksums_plain": round(page_plain_s, 4), "page_checksums": round(page_s, 4)},
        "ratio_to_plain": {"sha256": round(sha_s / plain_s, 3), "page_checksums": round(page_s / plain_s, 3),
                           "page_checksums_vs_same_files_unchecked": round(page_s / page_plain_s, 3)},
        "detection_in_largest_part": {"file": biggest.name, **detected},
    }
    print(f"{len(files)} part files, median of {args.passes} passes (files in the page cache):")
    for key, seconds in result["seconds"].items():
        print(f"  {key:<22} {seconds:8.4f} s")
    for key, ratio in result["ratio_to_plain"].items():
        print(f"  ratio {key:<40} {ratio:6.3f}")
    print(f"  flipped bytes noticed, of {detected['flips']} in {biggest.name}: sha256 {detected['sha256']}, "
          f"page checksums {detected['page_checksums']}, a plain read (error or other data) "
          f"{detected['plain_read_error_or_changed_data']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""`tiwm-data info`: what a dataset holds — counts, splits, samples, schema, content hash, build
config and the realism statistics of `tiwm_data.stats` — as a JSON-ready dict and as text lines."""

from __future__ import annotations

import json
from typing import Any

from tiwm_data.dataset.reader import Dataset
from tiwm_data.dataset.samples import sample_anchor_frames
from tiwm_data.stats.accumulator import compute_statistics
from tiwm_data.stats.formatting import format_statistics


def collect_info(dataset: Dataset) -> dict[str, Any]:
    """Counts, split, samples, schema, hash, build config and realism statistics of a dataset."""
    scenarios = dataset.scan("scenarios").select("log_name", "split", "num_frames").collect()
    splits = {row["split"]: row["len"] for row in scenarios.group_by("split").len().sort("split").iter_rows(named=True)}
    num_samples = sum(len(sample_anchor_frames(int(n))) for n in scenarios["num_frames"])
    return {
        "path": str(dataset.path),
        "schema_version": dataset.schema_version,
        "content_hash": dataset.content_hash,
        "counts": {
            "scenarios": dataset.num_rows("scenarios"),
            "logs": scenarios["log_name"].n_unique(),
            "frames": dataset.num_rows("ego"),
            "agent_rows": dataset.num_rows("agents"),
            "map_features": dataset.num_rows("map_features"),
            "traffic_light_rows": dataset.num_rows("traffic_lights"),
            "samples": num_samples,
            "parts": dataset.num_parts,
            "bytes": sum(dataset.manifest["tables"][t]["num_bytes"] for t in dataset.manifest["tables"]),
        },
        "splits": splits,
        "build_config": dataset.build_config,
        "source_fingerprint": dict(dataset.manifest["source_fingerprint"]),
        "statistics": compute_statistics(dataset.iter_scenarios()),
    }


def format_info(info: dict[str, Any]) -> list[str]:
    """`collect_info`'s dict as the lines `tiwm-data info` prints."""
    counts = info["counts"]
    return [
        f"dataset        {info['path']}",
        f"schema         {info['schema_version']}",
        f"content hash   {info['content_hash']}",
        f"scenarios      {counts['scenarios']} from {counts['logs']} logs, {counts['parts']} parts, "
        f"{counts['bytes'] / 1e6:.1f} MB",
        "split          " + ", ".join(f"{k} {v}" for k, v in info["splits"].items()),
        f"samples        {counts['samples']}",
        f"frames         {counts['frames']}",
        f"agent rows     {counts['agent_rows']}",
        f"map features   {counts['map_features']}",
        f"light rows     {counts['traffic_light_rows']}",
        "build config   " + json.dumps(info["build_config"], sort_keys=True),
        "",
        *format_statistics(info["statistics"]),
    ]

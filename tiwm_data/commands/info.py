"""`tiwm-data info`: what a dataset holds — counts, splits, samples, schema, content hash, build
config and the realism statistics of `tiwm_data.stats` — as a JSON-ready dict and as text lines."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from tiwm_data.dataset.reader import Dataset
from tiwm_data.dataset.samples import sample_anchor_frames
from tiwm_data.stats.accumulator import compute_statistics
from tiwm_data.stats.formatting import format_statistics


@dataclass(frozen=True)
class DatasetCounts:
    """How much a dataset holds: rows of each table, logs, samples (default sample spec), parts, bytes."""

    scenarios: int
    logs: int
    frames: int
    agent_rows: int
    map_features: int
    traffic_light_rows: int
    samples: int
    parts: int
    bytes: int


@dataclass(frozen=True)
class DatasetInfo:
    """What `tiwm-data info` reports about a dataset.

    Attributes:
        path: the dataset root, as given.
        schema_version, content_hash, build_config, source_fingerprint: from the manifest.
        counts: how much it holds.
        splits: split name -> scenarios, by split name.
        statistics: the realism statistics of `tiwm_data.stats.accumulator.compute_statistics`.
    """

    path: str
    schema_version: str
    content_hash: str
    counts: DatasetCounts
    splits: dict[str, int]
    build_config: dict[str, Any]
    source_fingerprint: dict[str, Any]
    statistics: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """The document `tiwm-data info --json` prints."""
        return asdict(self)


def collect_info(dataset: Dataset) -> DatasetInfo:
    """Counts, split, samples, schema, hash, build config and realism statistics of a dataset."""
    scenarios = dataset.scan("scenarios").select("log_name", "split", "num_frames").collect()
    splits = {row["split"]: row["len"] for row in scenarios.group_by("split").len().sort("split").iter_rows(named=True)}
    num_samples = sum(len(sample_anchor_frames(int(n))) for n in scenarios["num_frames"])
    counts = DatasetCounts(
        scenarios=dataset.num_rows("scenarios"),
        logs=scenarios["log_name"].n_unique(),
        frames=dataset.num_rows("ego"),
        agent_rows=dataset.num_rows("agents"),
        map_features=dataset.num_rows("map_features"),
        traffic_light_rows=dataset.num_rows("traffic_lights"),
        samples=num_samples,
        parts=dataset.num_parts,
        bytes=sum(record.num_bytes for table in dataset.manifest.tables.values() for record in table.parts),
    )
    return DatasetInfo(str(dataset.path), dataset.schema_version, dataset.content_hash, counts, splits,
                       dataset.build_config, dict(dataset.manifest.source_fingerprint),
                       compute_statistics(dataset.iter_scenarios()))


def format_info(info: DatasetInfo) -> list[str]:
    """`collect_info`'s result as the lines `tiwm-data info` prints."""
    counts = info.counts
    return [
        f"dataset        {info.path}",
        f"schema         {info.schema_version}",
        f"content hash   {info.content_hash}",
        f"scenarios      {counts.scenarios} from {counts.logs} logs, {counts.parts} parts, "
        f"{counts.bytes / 1e6:.1f} MB",
        "split          " + ", ".join(f"{k} {v}" for k, v in info.splits.items()),
        f"samples        {counts.samples}",
        f"frames         {counts.frames}",
        f"agent rows     {counts.agent_rows}",
        f"map features   {counts.map_features}",
        f"light rows     {counts.traffic_light_rows}",
        "build config   " + json.dumps(info.build_config, sort_keys=True),
        "",
        *format_statistics(info.statistics),
    ]

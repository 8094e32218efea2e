"""Validate a dataset: manifest, checksums, schemas, and the data-model invariants, part by part.

Checks are vectorised polars expressions over one part at a time, so memory holds one part and
~7 M agent rows validate in seconds. Every problem names the file and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import polars as pl
import pyarrow as pa

from tiwm_data.core.constants import (
    AGENT_CATEGORIES,
    INTERSECTION_TYPES,
    MAP_LAYERS,
    POLYGON_LAYERS,
    SOURCES,
    SPLITS,
    STOP_LINE_TYPES,
    TRAFFIC_LIGHT_STATUSES,
    TURN_TYPES,
)
from tiwm_data.core.errors import DatasetError, SchemaError
from tiwm_data.dataset.manifest import MANIFEST_NAME
from tiwm_data.dataset.reader import Dataset, load_dataset
from tiwm_data.stats.kinematics import SLIP_LIMIT_RAD, SLIP_SPAN_S, SLIPPING_SHARE, is_slipping, rear_axle_slip_of
from tiwm_data.storage.locking import directory_entries
from tiwm_data.storage.schema import SCHEMA_VERSION, TABLE_NAMES, TableName, load_schema, validate_table
from tiwm_data.storage.writer import META_TABLE_KEY, META_VERSION_KEY

#: Stop listing problems after this many; the count of the rest is still reported.
MAX_PROBLEMS: Final[int] = 100


def _frame(table: pa.Table) -> pl.DataFrame:
    """A polars frame of a table (from_arrow gives a Series only for an array)."""
    frame = pl.from_arrow(table)
    assert isinstance(frame, pl.DataFrame)
    return frame


@dataclass
class ValidationReport:
    """Result of `validate_dataset`.

    Attributes:
        path: dataset root.
        problems: one line per problem, each naming a file and field (empty = valid).
        num_files: part files checked.
        num_rows: table name -> rows.
        content_hash: the manifest's content hash (recomputed and compared).
        suppressed: problems found beyond MAX_PROBLEMS.
        raster_caches: names of the raster caches checked (`rasters/<layout>-<hash>`).
        warnings: what a reader may want to know but does not make the dataset invalid, one line each
            (e.g. an ego track whose rear axle slips sideways).
    """

    path: Path
    problems: list[str] = field(default_factory=list)
    num_files: int = 0
    num_rows: dict[str, int] = field(default_factory=dict)
    content_hash: str = ""
    suppressed: int = 0
    raster_caches: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, message: str) -> None:
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(message)
        else:
            self.suppressed += 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "ok": self.ok,
            "problems": list(self.problems),
            "suppressed": self.suppressed,
            "warnings": list(self.warnings),
            "num_files": self.num_files,
            "num_rows": dict(self.num_rows),
            "content_hash": self.content_hash,
        }


def _strictly_increasing(keys: tuple[str, ...]) -> tuple[pl.Expr, pl.Expr]:
    """(row > previous row lexicographically, row == previous row) over `keys`; first row passes."""
    greater: pl.Expr = pl.lit(False)
    equal: pl.Expr = pl.lit(True)
    for key in keys:
        current, previous = pl.col(key), pl.col(key).shift(1)
        greater = greater | (equal & (current > previous))
        equal = equal & (current == previous)
    return greater.fill_null(True), equal.fill_null(False)


class _PartChecker:
    """Checks one part (all five tables) and the ordering across part boundaries."""

    def __init__(self, report: ValidationReport) -> None:
        self.report = report
        self.last_keys: dict[str, tuple[Any, ...]] = {}
        #: (ego file, scenario_id, p99 slip in degrees, p99 lateral-velocity error in m/s) per slipping track
        self.slipping: list[tuple[str, str, float, float]] = []

    def flag(self, frame: pl.DataFrame, ok: pl.Expr, file: str, column: str, what: str) -> None:
        """Add a problem if any row fails `ok`, naming the first such row."""
        bad = frame.filter(~ok.fill_null(False))
        if bad.height:
            first = bad.row(0, named=True)
            where = f"row {first['_row']}"
            if "scenario_id" in first:
                where += f", scenario_id {first['scenario_id']!r}"
            self.report.add(f"{file}: field {column}: {what} ({bad.height} rows; first at {where})")

    def order(self, table: TableName, frame: pl.DataFrame, file: str) -> None:
        keys = load_schema(table).sort_by
        greater, equal = _strictly_increasing(keys)
        key_text = ", ".join(keys)
        self.flag(frame, ~equal, file, key_text, f"duplicate ({key_text})")
        self.flag(frame, greater | equal, file, key_text, f"rows not sorted by ({key_text})")
        if frame.height:
            first = tuple(frame.row(0, named=True)[k] for k in keys)
            previous = self.last_keys.get(table)
            if previous is not None and not first > previous:
                self.report.add(
                    f"{file}: field {key_text}: first row {first} does not follow the previous part's "
                    f"last row {previous}"
                )
            self.last_keys[table] = tuple(frame.row(frame.height - 1, named=True)[k] for k in keys)

    def vocabulary(self, frame: pl.DataFrame, file: str, column: str, allowed: tuple[str, ...]) -> None:
        self.flag(frame, pl.col(column).is_null() | pl.col(column).is_in(list(allowed)), file, column,
                  f"value not in {allowed}")

    def finite(self, frame: pl.DataFrame, file: str, columns: tuple[str, ...]) -> None:
        for column in columns:
            self.flag(frame, pl.col(column).is_finite(), file, column, "not finite")

    def heading(self, frame: pl.DataFrame, file: str) -> None:
        self.flag(frame, (pl.col("heading_world_rad") > -math.pi) & (pl.col("heading_world_rad") <= math.pi),
                  file, "heading_world_rad", "outside (-pi, pi]")

    def timed(self, table: TableName, frame: pl.DataFrame, scenarios: pl.DataFrame, file: str) -> pl.DataFrame:
        """Join per-frame rows to their scenario; checks membership, frame range and timestamps."""
        joined = frame.join(
            scenarios.select("scenario_id", "num_frames", "start_timestamp_us", "frame_interval_us",
                             pl.lit(True).alias("_known")),
            on="scenario_id", how="left",
        )
        self.flag(joined, pl.col("_known").is_not_null(), file, "scenario_id",
                  "not in this part of the scenarios table")
        known = joined.filter(pl.col("_known").is_not_null())
        self.flag(known, (pl.col("frame_index") >= 0) & (pl.col("frame_index") < pl.col("num_frames")),
                  file, "frame_index", "outside [0, num_frames)")
        expected = pl.col("start_timestamp_us") + pl.col("frame_index").cast(pl.Int64) * pl.col("frame_interval_us")
        self.flag(known, pl.col("timestamp_us") == expected, file, "timestamp_us",
                  "not start_timestamp_us + frame_index * frame_interval_us")
        return known

    def rear_axle(self, ego: pl.DataFrame, file: str) -> None:
        """Note the ego tracks whose rear axle moves sideways (`tiwm_data.stats.kinematics`); `slip_warning`
        reports them once for the dataset."""
        for (scenario_id, *_), track in ego.sort("scenario_id", "frame_index").group_by("scenario_id",
                                                                                        maintain_order=True):
            slip = rear_axle_slip_of(track["timestamp_us"].to_numpy(), track["x_world_m"].to_numpy(),
                                     track["y_world_m"].to_numpy(), track["heading_world_rad"].to_numpy(),
                                     track["vx_body_mps"].to_numpy(), track["vy_body_mps"].to_numpy())
            if is_slipping(slip):
                p99_deg = float(np.degrees(np.percentile(np.abs(slip.slip_rad), 99)))
                vy_error = float(np.percentile(np.abs(slip.implied_vy_mps - slip.logged_vy_mps), 99))
                self.slipping.append((file, str(scenario_id), p99_deg, vy_error))

    def slip_warning(self) -> str | None:
        """One line for every slipping ego track found, naming the worst; None if there is none."""
        if not self.slipping:
            return None
        file, scenario_id, p99_deg, vy_error = max(self.slipping, key=lambda row: row[2])
        count = f"{len(self.slipping)} scenario{'s' if len(self.slipping) != 1 else ''}"
        limit = f"{math.degrees(SLIP_LIMIT_RAD):g}° off the heading in more than {100 * SLIPPING_SHARE:g} %"
        worst = f"worst {scenario_id!r}: p99 {p99_deg:.1f}°, vy_body_mps off that motion by {vy_error:.2f} m/s at p99"
        return (f"{file}: field heading_world_rad: in {count} the ego's rear axle moves sideways, over {limit} of "
                f"its {SLIP_SPAN_S:g} s spans ({worst}); a rear axle does not slip, so the pose may not be the "
                "rear axle's or the heading not the vehicle's")

    def check_part(self, files: dict[str, str], tables: dict[str, pa.Table]) -> None:
        frames = {name: _frame(table).with_row_index("_row") for name, table in tables.items()}
        scen, ego, agents = frames["scenarios"], frames["ego"], frames["agents"]
        lights, features = frames["traffic_lights"], frames["map_features"]
        for name in TABLE_NAMES:
            self.order(name, frames[name], files[name])

        file = files["scenarios"]
        self.vocabulary(scen, file, "source", SOURCES)
        self.vocabulary(scen, file, "split", SPLITS)
        self.flag(scen, pl.col("num_frames") >= 1, file, "num_frames", "must be >= 1")
        self.flag(scen, pl.col("frame_interval_us") > 0, file, "frame_interval_us", "must be > 0")
        self.flag(
            scen,
            pl.col("end_timestamp_us") == pl.col("start_timestamp_us")
            + (pl.col("num_frames").cast(pl.Int64) - 1) * pl.col("frame_interval_us"),
            file, "end_timestamp_us", "not start + (num_frames - 1) * frame_interval_us",
        )

        file = files["ego"]
        self.timed("ego", ego, scen, file)
        self.heading(ego, file)
        self.finite(ego, file, tuple(c for c in ego.columns if c.endswith(("_m", "_rad", "_mps", "_mps2", "_radps"))))
        per_scenario = ego.group_by("scenario_id").agg(
            pl.len().alias("_rows"),
            pl.col("frame_index").min().alias("_min"),
            pl.col("frame_index").max().alias("_max"),
        )
        # Rows are strictly increasing per scenario, so count + min + max pin down frames 0..n-1.
        coverage = scen.join(per_scenario, on="scenario_id", how="left")
        exact = (
            (pl.col("_rows") == pl.col("num_frames"))
            & (pl.col("_min") == 0)
            & (pl.col("_max") == pl.col("num_frames") - 1)
        )
        self.flag(coverage, exact, files["ego"], "frame_index",
                  "ego rows of the scenario are not exactly frames 0..num_frames-1")
        self.rear_axle(ego, files["ego"])

        file = files["agents"]
        self.timed("agents", agents, scen, file)
        self.vocabulary(agents, file, "category", AGENT_CATEGORIES)
        self.heading(agents, file)
        self.finite(agents, file, ("x_world_m", "y_world_m", "heading_world_rad", "length_m", "width_m",
                                   "vx_world_mps", "vy_world_mps"))
        for column in ("length_m", "width_m"):
            self.flag(agents, pl.col(column) > 0, file, column, "must be > 0")

        file = files["traffic_lights"]
        self.timed("traffic_lights", lights, scen, file)
        self.vocabulary(lights, file, "status", TRAFFIC_LIGHT_STATUSES)

        file = files["map_features"]
        known = features.join(scen.select("scenario_id", pl.lit(True).alias("_known")), on="scenario_id", how="left")
        self.flag(known, pl.col("_known").is_not_null(), file, "scenario_id", "not in this part of the scenarios table")
        self.vocabulary(features, file, "layer", MAP_LAYERS)
        self.vocabulary(features, file, "turn_type", TURN_TYPES)
        self.vocabulary(features, file, "stop_line_type", STOP_LINE_TYPES)
        self.vocabulary(features, file, "intersection_type", INTERSECTION_TYPES)
        lengths = features.with_columns(
            pl.col("xs_world_m").list.len().alias("_nx"), pl.col("ys_world_m").list.len().alias("_ny")
        )
        self.flag(lengths, pl.col("_nx") == pl.col("_ny"), file, "ys_world_m", "length differs from xs_world_m")
        minimum = pl.when(pl.col("layer").is_in(sorted(POLYGON_LAYERS))).then(3).otherwise(2)
        self.flag(lengths, pl.col("_nx") >= minimum, file, "xs_world_m",
                  "too few vertices (polygons need >= 3, polylines >= 2)")
        for column in ("xs_world_m", "ys_world_m"):
            self.flag(features, pl.col(column).list.eval(pl.element().is_finite()).list.all(),
                      file, column, "not finite")


def _read_part_file(report: ValidationReport, dataset: Dataset, table: TableName, part_index: int) -> pa.Table | None:
    """Read and check one part file (checksum, footer, rows, schema); None if it cannot be trusted."""
    file = dataset.path / dataset.part_records(table)[part_index].path
    report.num_files += 1
    try:
        table_data = dataset.read_file(table, part_index, recheck=True)
    except DatasetError as exc:
        report.add(str(exc))
        return None
    metadata = table_data.schema.metadata or {}
    if metadata.get(META_TABLE_KEY) != table.encode():
        report.add(f"{file}: footer key tiwm.table is {metadata.get(META_TABLE_KEY)!r}, expected {table!r}")
    version = (metadata.get(META_VERSION_KEY) or b"").decode(errors="replace")
    if version.split(".")[:1] != SCHEMA_VERSION.split(".")[:1]:
        report.add(f"{file}: footer key tiwm.schema_version is {version!r}, expected {SCHEMA_VERSION}")
    try:
        validate_table(table, table_data, str(file))
    except SchemaError as exc:
        report.add(str(exc))
        return None
    return table_data


def _check_stray_files(report: ValidationReport, dataset: Dataset) -> None:
    """Files in a table directory that the manifest does not list: `*.parquet` globs would read them."""
    for name in TABLE_NAMES:
        listed = {dataset.path / record.path for record in dataset.part_records(name)}
        table_dir = dataset.path / name
        if table_dir.is_symlink():
            continue  # where it leads is not ours to list; its part paths were checked already
        for entry in directory_entries(table_dir):
            if entry not in listed:
                report.add(f"{entry}: not listed in {MANIFEST_NAME} (a stray file; readers that glob "
                           f"{name}/*.parquet would read it): delete it")


def validate_dataset(path: str | Path) -> ValidationReport:
    """Check everything a reader relies on; returns a report listing every problem found.

    Raises DatasetError / SchemaError only if there is no manifest to check against (no directory, no
    or a foreign or unparsable manifest, incompatible schema version): `tiwm-data validate` exits 2
    for those and 1 for a report with problems (missing, truncated or modified parts, unsafe paths,
    stray files, broken invariants).
    """
    dataset, manifest_problems = load_dataset(path)
    report = ValidationReport(dataset.path, content_hash=dataset.content_hash)
    unreadable: set[int] = set()
    for problem in manifest_problems:
        report.add(problem.message)
        if problem.part_index is not None:
            unreadable.add(problem.part_index)
    for name in TABLE_NAMES:
        report.num_rows[name] = sum(r.num_rows for r in dataset.part_records(name))
    _check_stray_files(report, dataset)

    checker = _PartChecker(report)
    for part_index in range(dataset.num_parts):
        if part_index in unreadable:
            continue  # never opened: its path is unsafe or its file is missing or of another size
        tables: dict[str, pa.Table] = {}
        files: dict[str, str] = {}
        for name in TABLE_NAMES:
            files[name] = str(dataset.path / dataset.part_records(name)[part_index].path)
            table = _read_part_file(report, dataset, name, part_index)
            if table is not None:
                tables[name] = table
        if len(tables) == len(TABLE_NAMES):
            checker.check_part(files, tables)
    warning = checker.slip_warning()
    if warning is not None:
        report.warnings.append(warning)
    _check_raster_caches(report, dataset)
    return report


def _check_raster_caches(report: ValidationReport, dataset: Dataset) -> None:
    """Raster caches inside the dataset: intact parts, matching config hash, made from this dataset."""
    from tiwm_data.raster.cache_format import validate_raster_caches  # pyarrow readers only when needed

    names, problems = validate_raster_caches(dataset)
    for problem in problems:
        report.add(problem)
    report.raster_caches.extend(names)

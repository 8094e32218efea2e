"""validate_dataset: a clean build passes; each kind of damage is reported naming file and field."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from factories import FakeSource, run_cli

from tiwm_data import cli
from tiwm_data.build.builder import build_dataset
from tiwm_data.commands.validate import validate_dataset
from tiwm_data.core.errors import DatasetError
from tiwm_data.dataset.manifest import content_hash
from tiwm_data.storage.schema import TABLE_NAMES
from tiwm_data.storage.writer import FileRecord


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("validate") / "ds"
    build_dataset(FakeSource(num_parts=2), out, executor="sequential", progress=False)
    return out


@pytest.fixture
def copy(clean: Path, tmp_path: Path) -> Path:
    target = tmp_path / "ds"
    shutil.copytree(clean, target)
    return target


def _rewrite(root: Path, table: str, part: int, edit: Callable[[pa.Table], pa.Table]) -> None:
    """Replace one part with edited data and re-record it in the manifest, so only invariants fail."""
    relative = f"{table}/part-{part:05d}.parquet"
    file = root / relative
    data = edit(pq.read_table(file))
    pq.write_table(data, file, compression="zstd")
    manifest = json.loads((root / "manifest.json").read_text())
    record = manifest["tables"][table]["parts"][part]
    record.update(num_rows=data.num_rows, num_bytes=file.stat().st_size,
                  sha256=hashlib.sha256(file.read_bytes()).hexdigest())
    manifest["tables"][table]["num_rows"] = sum(p["num_rows"] for p in manifest["tables"][table]["parts"])
    ordered = [FileRecord(**p) for name in TABLE_NAMES for p in manifest["tables"][name]["parts"]]
    manifest["content_hash"] = content_hash(ordered)
    (root / "manifest.json").write_text(json.dumps(manifest))


def _set(table: pa.Table, column: str, row: int, value: object) -> pa.Table:
    values = table.column(column).to_pylist()
    values[row] = value
    index = table.column_names.index(column)
    return table.set_column(index, column, pa.array(values, table.schema.field(column).type))


def test_clean_dataset_is_valid(clean: Path) -> None:
    report = validate_dataset(clean)
    assert report.ok, report.problems
    assert report.num_files == 10
    assert report.num_rows["scenarios"] == 4


CASES = {
    "heading": ("agents", lambda t: _set(t, "heading_world_rad", 3, 3.5),
                "field heading_world_rad: outside (-pi, pi]"),
    "category": ("agents", lambda t: _set(t, "category", 0, "unicorn"), "field category: value not in"),
    "size": ("agents", lambda t: _set(t, "width_m", 2, 0.0), "field width_m: must be > 0"),
    "nan": ("ego", lambda t: _set(t, "vx_body_mps", 1, float("nan")), "field vx_body_mps: not finite"),
    "duplicate": ("agents", lambda t: pa.concat_tables([t.slice(0, 1), t]),
                  "duplicate (scenario_id, frame_index, track_token)"),
    "unsorted": ("agents", lambda t: t.take(pa.array([1, 0, *range(2, t.num_rows)])), "rows not sorted by"),
    "missing ego frame": ("ego", lambda t: t.slice(1), "not exactly frames 0..num_frames-1"),
    "timestamp": ("ego", lambda t: _set(t, "timestamp_us", 2, 7), "field timestamp_us: not start_timestamp_us"),
    "orphan": ("traffic_lights", lambda t: _set(t, "scenario_id", t.num_rows - 1, "zz-unknown"),
               "field scenario_id: not in this part of the scenarios table"),
    "frame range": ("traffic_lights", lambda t: _set(t, "frame_index", t.num_rows - 1, 99),
                    "outside [0, num_frames)"),
    "status": ("traffic_lights", lambda t: _set(t, "status", 0, "blue"), "field status: value not in"),
    "split": ("scenarios", lambda t: _set(t, "split", 0, "test"), "field split: value not in"),
    "layer": ("map_features", lambda t: _set(t, "layer", 0, "PARKING_LOT"), "field layer: value not in"),
    "vertices": ("map_features", lambda t: _set(_set(t, "xs_world_m", 0, [1.0]), "ys_world_m", 0, [1.0]),
                 "too few vertices"),
    "ragged": ("map_features", lambda t: _set(t, "ys_world_m", 0, [1.0, 2.0, 3.0, 4.0, 5.0]),
               "length differs from xs_world_m"),
    "schema": ("ego", lambda t: t.set_column(1, "frame_index", pc.cast(t.column("frame_index"), pa.int64())),
               "column frame_index has type int64, expected int32"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_damage_is_reported_with_file_and_field(copy: Path, case: str) -> None:
    table, edit, expected = CASES[case]
    _rewrite(copy, table, 1, edit)
    report = validate_dataset(copy)
    assert not report.ok
    assert any(expected in p for p in report.problems), report.problems
    assert all(str(copy) in p for p in report.problems), report.problems
    assert any(f"{table}/part-00001.parquet" in p for p in report.problems), report.problems


def test_order_across_parts_is_checked(copy: Path) -> None:
    first = pq.read_table(copy / "scenarios" / "part-00000.parquet")
    _rewrite(copy, "scenarios", 1, lambda t: _set(t, "scenario_id", 0, first.column("scenario_id")[0].as_py()))
    report = validate_dataset(copy)
    assert any("does not follow the previous part" in p for p in report.problems), report.problems


def test_checksum_mismatch_with_same_size(copy: Path) -> None:
    file = copy / "ego" / "part-00000.parquet"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    file.write_bytes(bytes(data))
    report = validate_dataset(copy)
    assert any("ego/part-00000.parquet: sha256 differs" in p for p in report.problems)


def test_content_hash_mismatch(copy: Path) -> None:
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["content_hash"] = "0" * 64
    (copy / "manifest.json").write_text(json.dumps(manifest))
    report = validate_dataset(copy)
    assert any("field content_hash" in p for p in report.problems)


def test_missing_part_is_a_problem_and_no_manifest_raises(copy: Path) -> None:
    # A damaged dataset is a report (exit 1); a directory with no manifest to check is an error (exit 2).
    (copy / "map_features" / "part-00001.parquet").unlink()
    report = validate_dataset(copy)
    assert [p for p in report.problems if "part file missing" in p] == [
        f"{copy}/map_features/part-00001.parquet: part file missing (listed in manifest.json)"]
    (copy / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="not a tiwm dataset"):
        validate_dataset(copy)


def test_a_rear_axle_moving_sideways_is_a_warning_not_a_problem(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    # 40 frames at 10 m/s along +x: one scenario's heading turned by 0.2 rad (11.5°) says the car points
    # one way while its rear axle moves another, which a car cannot do
    out = tmp_path / "ds"
    build_dataset(FakeSource(num_parts=1, num_frames=40), out, executor="sequential", progress=False)
    assert validate_dataset(out).warnings == []

    def crab(table: pa.Table) -> pa.Table:
        first = pc.equal(table.column("scenario_id"), table.column("scenario_id")[0])
        heading = pc.if_else(first, pa.scalar(0.2), table.column("heading_world_rad"))
        return table.set_column(table.column_names.index("heading_world_rad"), "heading_world_rad", heading)

    _rewrite(out, "ego", 0, crab)
    report = validate_dataset(out)
    assert report.ok, report.problems
    [warning] = report.warnings
    assert "ego/part-00000.parquet: field heading_world_rad: in 1 scenario the ego's rear axle moves" in warning
    assert "p99 11.5°" in warning and "vy_body_mps off that motion by 1.99 m/s" in warning  # 10 m/s · sin(0.2)
    code, stdout, stderr = run_cli(cli.main, capsys, "validate", str(out))
    assert code == 0 and ": OK (" in stdout and stderr == f"warning: {warning}\n"

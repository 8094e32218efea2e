"""Schema files: loading, arrow types, table validation, version compatibility."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from importlib import resources
from pathlib import Path

import pyarrow as pa
import pytest
from factories import make_scenario

from tiwm_data.core.errors import SchemaError
from tiwm_data.dataset.tables import scenarios_to_tables
from tiwm_data.storage.schema import (
    SCHEMA_VERSION,
    TABLE_NAMES,
    arrow_schema,
    check_version_compatible,
    load_schema,
    validate_table,
)


@pytest.mark.parametrize("table", TABLE_NAMES)
def test_every_schema_file_loads_and_documents_its_columns(table: str) -> None:
    schema = load_schema(table)
    assert schema.version == SCHEMA_VERSION
    assert schema.column_names[0] == "scenario_id"
    assert schema.sort_by[0] == "scenario_id"
    assert all(c.description for c in schema.columns)
    # Units are in the names: every column with a unit has a suffix, and vice versa for the common ones.
    for column in schema.columns:
        if column.name.endswith(("_m", "_mps", "_rad", "_us")):
            assert column.unit is not None, column.name


@pytest.mark.parametrize("table", TABLE_NAMES)
def test_schema_files_are_package_resources(table: str) -> None:
    text = resources.files("tiwm_data.storage.schemas").joinpath(f"{table}.json").read_text()
    assert json.loads(text)["table"] == table


def test_arrow_types_and_nullability() -> None:
    scenarios = arrow_schema("scenarios")
    assert scenarios.field("tags").type == pa.list_(pa.string())
    assert scenarios.field("seed").nullable and not scenarios.field("num_frames").nullable
    assert scenarios.field("num_frames").type == pa.int32()
    features = arrow_schema("map_features")
    assert features.field("xs_world_m").type == pa.list_(pa.float64())
    assert features.field("has_traffic_light").type == pa.bool_()
    assert arrow_schema("agents").field("timestamp_us").type == pa.int64()


def _ego_table() -> pa.Table:
    return scenarios_to_tables([make_scenario()])["ego"]


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda t: t.drop_columns(["yaw_rate_radps"]), "missing columns ['yaw_rate_radps']"),
        (lambda t: t.append_column("extra", pa.array([0] * t.num_rows)), "unexpected columns ['extra']"),
        (lambda t: t.select(["frame_index", "scenario_id", *t.column_names[2:]]), "out of order"),
        (lambda t: t.set_column(1, "frame_index", t.column("frame_index").cast(pa.int64())),
         "column frame_index has type int64, expected int32"),
        (lambda t: t.set_column(3, "x_world_m", pa.array([None] * t.num_rows, pa.float64())),
         "column x_world_m has"),
    ],
    ids=["missing", "extra", "order", "type", "nulls"],
)
def test_validate_table_names_table_and_column(mutate, expected: str) -> None:
    validate_table("ego", _ego_table())
    with pytest.raises(SchemaError, match="table ego") as info:
        validate_table("ego", mutate(_ego_table()))
    assert expected in str(info.value)


def test_null_list_elements_are_refused() -> None:
    table = scenarios_to_tables([make_scenario()])["scenarios"]
    table = table.set_column(11, "tags", pa.array([["a", None]], pa.list_(pa.string())))
    with pytest.raises(SchemaError, match="tags has null list elements"):
        validate_table("scenarios", table)


def test_version_compatibility() -> None:
    check_version_compatible("2.0.0", "x")
    check_version_compatible("2.7.3", "x")
    with pytest.raises(SchemaError, match=r"1\.0\.0.*2\.0\.0"):
        check_version_compatible("1.0.0", "x")
    with pytest.raises(SchemaError, match="MAJOR.MINOR.PATCH"):
        check_version_compatible("one", "x")


def test_unknown_table() -> None:
    with pytest.raises(SchemaError, match="unknown table 'lidar'"):
        load_schema("lidar")


@pytest.mark.slow
def test_regular_install_ships_the_schemas(tmp_path: Path) -> None:
    """A non-editable wheel carries tiwm_data/schemas and finds it at run time."""
    project = Path(__file__).resolve().parent.parent
    copy = tmp_path / "project"
    copy.mkdir()
    shutil.copy(project / "pyproject.toml", copy)
    for name in ("tiwm_data", "tiwm_bench", "README.md"):
        source = project / name
        if source.is_dir():
            shutil.copytree(source, copy / name, ignore=shutil.ignore_patterns("__pycache__"))
        elif source.exists():
            shutil.copy(source, copy)
    wheels = tmp_path / "wheels"
    pip = [sys.executable, "-m", "pip", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(wheels), str(copy)], check=True, capture_output=True)
    (wheel,) = wheels.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {f"tiwm_data/storage/schemas/{t}.json" for t in TABLE_NAMES} <= set(names)
    target = tmp_path / "site"
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True,
                   capture_output=True)
    code = (
        "from importlib import resources; import tiwm_data.storage.schema as s;"
        f"assert str(resources.files('tiwm_data.storage.schemas')).startswith({str(target)!r});"
        "print(len(s.load_schema('map_features').columns))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(target)})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(len(load_schema("map_features").columns))]

"""Building datasets: layout, determinism, resume after a crash, refusals, readers, executors."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from factories import FakeSource, values_equal, written_files

from tiwm_data.build.builder import build_dataset
from tiwm_data.core.errors import ConfigError, DatasetError, OutputDirError, SchemaError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.executors.factory import get_executor
from tiwm_data.executors.local import LocalProcessExecutor
from tiwm_data.executors.sequential import SequentialExecutor
from tiwm_data.storage.locking import directory_entries
from tiwm_data.storage.schema import TABLE_NAMES


def _build(source: FakeSource, out: Path, **kwargs):
    kwargs.setdefault("executor", "sequential")
    return build_dataset(source, out, progress=False, **kwargs)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted sequential build of FakeSource(seed=0)."""
    out = tmp_path_factory.mktemp("reference") / "ds"
    _build(FakeSource(), out)
    return out


def test_layout_and_manifest(reference: Path) -> None:
    assert sorted(p.name for p in directory_entries(reference)) == sorted([*TABLE_NAMES, "manifest.json"])
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["format"] == "tiwm-dataset" and manifest["schema_version"] == "2.0.0"
    assert manifest["build_config"] == FakeSource().config_dict()
    assert manifest["num_parts"] == 3 and manifest["num_scenarios"] == 6
    # what wrote it: tiwm and every library that can change the bytes, with its installed version
    assert manifest["written_by"]["tiwm"] == "0.1.0"
    assert (manifest["written_by"]["pyarrow"], manifest["written_by"]["numpy"]) == (pa.__version__,
                                                                                    np.__version__)
    assert set(manifest["written_by"]) == {"tiwm", "pyarrow", "numpy", "shapely", "pyproj"}
    for name in TABLE_NAMES:
        parts = manifest["tables"][name]["parts"]
        assert [p["path"] for p in parts] == [f"{name}/part-{k:05d}.parquet" for k in range(3)]
        for part in parts:
            file = reference / part["path"]
            assert file.stat().st_size == part["num_bytes"]
            assert pq.read_metadata(file).num_rows == part["num_rows"]
            footer = pq.read_schema(file).metadata
            assert footer[b"tiwm.table"] == name.encode()
        assert pq.ParquetFile(reference / parts[0]["path"]).metadata.row_group(0).column(0).compression == "ZSTD"
    assert "time" not in json.dumps(manifest).replace("timestamp", "")


def test_builds_are_byte_identical_across_executors(reference: Path, tmp_path: Path) -> None:
    result = _build(FakeSource(), tmp_path / "pool", executor="local", workers=2)
    assert result.parts_built == 3
    assert written_files(tmp_path / "pool") == written_files(reference)


def test_seed_changes_content_hash(reference: Path, tmp_path: Path) -> None:
    other = _build(FakeSource(seed=1), tmp_path / "other").manifest
    assert other.content_hash != open_dataset(reference).content_hash


def test_rerun_of_complete_build_is_a_no_op(reference: Path) -> None:
    before = written_files(reference)
    result = _build(FakeSource(), reference)
    assert result.already_complete and result.parts_built == 0
    assert written_files(reference) == before


@pytest.mark.parametrize("executor", ["sequential", "local"])
def test_crash_then_resume_is_byte_identical(reference: Path, tmp_path: Path, executor: str) -> None:
    flag = tmp_path / "fail"
    flag.touch()
    out = tmp_path / "ds"
    crashing = FakeSource(fail_part=1, fail_flag=str(flag))
    with pytest.raises(RuntimeError, match="injected failure in part 1"):
        _build(crashing, out, executor=executor, workers=2)
    # Nothing half-written: no manifest, no temp files, no files of the failed part.
    assert not (out / "manifest.json").exists()
    names = [p.name for p in out.rglob("*")]
    assert not [n for n in names if ".tmp-" in n]
    assert not list(out.glob("*/part-00001.parquet"))
    with pytest.raises(DatasetError, match="build incomplete: re-run the build to resume"):
        open_dataset(out)

    flag.unlink()
    result = _build(crashing, out, executor=executor, workers=2)
    assert result.parts_reused >= 1 and result.parts_built + result.parts_reused == 3
    assert written_files(out) == written_files(reference)


def test_kill_9_then_resume_is_byte_identical(tmp_path: Path) -> None:
    """SIGKILL the building process once some parts are done; the re-run completes the same bytes."""
    # The delay only slows the killed run down; it is not config, so the bytes do not depend on it.
    reference = tmp_path / "reference"
    _build(FakeSource(num_parts=8), reference)
    out = tmp_path / "ds"
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from factories import FakeSource; from tiwm_data.build.builder import build_dataset;"
        "build_dataset(FakeSource(num_parts=8, delay_s=0.3), sys.argv[2], workers=2, progress=False)"
    )
    process = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).parent), str(out)])
    try:
        deadline = time.monotonic() + 30
        while len(list((out / "_build" / "parts").glob("*.json"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
    assert not (out / "manifest.json").exists()
    result = _build(FakeSource(num_parts=8), out, executor="local", workers=2)
    assert result.parts_reused >= 2
    assert written_files(out) == written_files(reference)


def test_resume_discards_damaged_and_leftover_files(reference: Path, tmp_path: Path) -> None:
    flag = tmp_path / "fail"
    flag.touch()
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        _build(FakeSource(fail_part=2, fail_flag=str(flag)), out)
    # What a kill -9 can leave: a stale temp file, an unmarked part file; plus a tampered part.
    (out / "agents" / ".part-00002.parquet.tmp-999").write_bytes(b"half")
    (out / "ego" / "part-00002.parquet").write_bytes(b"not parquet")
    tampered = out / "agents" / "part-00001.parquet"
    tampered.write_bytes(tampered.read_bytes()[:-10] + b"0123456789")
    (out / "_build" / "parts" / "part-00000.json").write_text("{broken")
    flag.unlink()
    result = _build(FakeSource(), out)
    assert result.parts_reused == 0 and result.parts_built == 3
    assert written_files(out) == written_files(reference)


def test_refuses_foreign_non_empty_dir_even_with_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    for overwrite in (False, True):
        with pytest.raises(OutputDirError, match="not a tiwm dataset or build"):
            _build(FakeSource(), out, overwrite=overwrite)
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_different_config_is_refused_then_overwritten(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    _build(FakeSource(seed=5), out)
    with pytest.raises(OutputDirError, match=r"different config \(build_config fields \['seed'\]"):
        _build(FakeSource(), out)
    _build(FakeSource(), out, overwrite=True)
    assert written_files(out) == written_files(reference)


def test_interrupted_build_of_other_config_is_refused(tmp_path: Path) -> None:
    flag = tmp_path / "fail"
    flag.touch()
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        _build(FakeSource(seed=3, fail_part=0, fail_flag=str(flag)), out)
    with pytest.raises(OutputDirError, match="interrupted tiwm build of a different config"):
        _build(FakeSource(), out)
    _build(FakeSource(), out, overwrite=True)
    open_dataset(out)


def test_foreign_manifest_is_never_deleted(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"name": "someone else's"}))
    with pytest.raises(OutputDirError, match="not a tiwm manifest"):
        _build(FakeSource(), out)
    with pytest.raises(OutputDirError, match="refusing to delete"):
        _build(FakeSource(), out, overwrite=True)
    assert (out / "manifest.json").exists()


def test_corrupted_manifest_of_our_dataset_can_be_overwritten(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    _build(FakeSource(), out)
    (out / "manifest.json").write_text("{not json")
    with pytest.raises(OutputDirError, match="corrupted"):
        _build(FakeSource(), out)
    _build(FakeSource(), out, overwrite=True)
    assert written_files(out) == written_files(reference)


def test_unwritable_output(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputDirError, match="cannot create"):
        _build(FakeSource(), blocker / "ds")
    with pytest.raises(OutputDirError, match="not a directory"):
        _build(FakeSource(), blocker)


def test_open_dataset_errors(reference: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset directory"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a tiwm dataset"):
        open_dataset(tmp_path / "empty")

    out = tmp_path / "ds"
    _build(FakeSource(), out)
    manifest_path = out / "manifest.json"
    good = manifest_path.read_text()
    manifest_path.write_text(good[:50])
    with pytest.raises(DatasetError, match="manifest.json: corrupted, not valid JSON"):
        open_dataset(out)
    manifest_path.write_text("[1, 2]")
    with pytest.raises(DatasetError, match="not a tiwm dataset manifest"):
        open_dataset(out)
    document = json.loads(good)
    document["schema_version"] = "1.0.0"  # before lane connectors took nuPlan's direction
    manifest_path.write_text(json.dumps(document))
    with pytest.raises(SchemaError, match=r"1\.0\.0 is incompatible with this tiwm's schema version 2\.0\.0"):
        open_dataset(out)
    del document["tables"]
    document["schema_version"] = "2.0.0"
    manifest_path.write_text(json.dumps(document))
    with pytest.raises(DatasetError, match="missing field 'tables'"):
        open_dataset(out)
    manifest_path.write_text(good)
    part = out / "agents" / "part-00001.parquet"
    part.write_bytes(part.read_bytes()[:-7])
    with pytest.raises(DatasetError, match=r"agents/part-00001.parquet: size .* \(truncated or modified\)"):
        open_dataset(out)


def test_dataset_reader_api(reference: Path) -> None:
    dataset = open_dataset(reference)
    source = FakeSource()
    expected = [s for k in range(source.num_parts()) for s in source.part_scenarios(k)]
    restored = list(dataset.iter_scenarios())
    assert len(restored) == len(expected)
    assert all(values_equal(a, b) for a, b in zip(expected, restored, strict=True))
    assert dataset.read_table("agents").num_rows == dataset.num_rows("agents")
    frame = dataset.scan("ego").collect()
    assert frame.height == sum(s.meta.num_frames for s in expected)
    assert dataset.read_table("scenarios", columns=["split"]).column_names == ["split"]


def test_third_party_readers_without_tiwm(reference: Path) -> None:
    """pyarrow, polars and duckdb read the shards with no tiwm import (run in a clean interpreter)."""
    code = f"""
import sys
import duckdb, polars as pl, pyarrow.parquet as pq
root = {str(reference)!r}
agents = pq.read_table(root + "/agents")
assert agents.schema.field("x_world_m").type == "double", agents.schema
lazy = pl.scan_parquet(root + "/ego/*.parquet")
assert lazy.select(pl.len()).collect().item() == 48
features = pl.read_parquet(root + "/map_features/*.parquet")
assert features["xs_world_m"].dtype == pl.List(pl.Float64)
con = duckdb.connect()
agents_glob = root + "/agents/*.parquet"
rows = con.execute(f"SELECT count(*), count(DISTINCT scenario_id) FROM read_parquet('{{agents_glob}}')").fetchall()[0]
assert rows == (agents.num_rows, 6), rows
scenarios_glob = root + "/scenarios/*.parquet"
query = f"SELECT tags FROM read_parquet('{{scenarios_glob}}') ORDER BY scenario_id LIMIT 1"
tags = con.execute(query).fetchall()[0][0]
assert tags == ["following_lane_with_lead", "on_pickup_dropoff"], tags
assert not any(name.startswith("tiwm") for name in sys.modules)
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_executors() -> None:
    tasks = [(i,) for i in range(7)]
    assert sorted(SequentialExecutor().map_unordered(abs, tasks)) == list(range(7))
    assert sorted(LocalProcessExecutor(2).map_unordered(abs, tasks)) == list(range(7))
    assert get_executor("local").workers >= 1
    with pytest.raises(ConfigError, match="unknown executor 'dask'; known executors: local, sequential, ray"):
        get_executor("dask")
    for bad in (0, -1, 10**6, True):
        with pytest.raises(ConfigError, match="workers"):
            get_executor("local", bad)

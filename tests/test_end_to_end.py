"""End to end with the real synthetic city through the `tiwm-data` command line (slow)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import polars as pl
import pyarrow.parquet as pq
import pytest

pytestmark = pytest.mark.slow

# 40 scenarios = 5 logs = 2 parts (4 logs + 1 log)
BUILD = ["build", "--source", "synthetic", "--scenarios", "40", "--no-progress"]


def _cli(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([sys.executable, "-m", "tiwm_data.cli", *argv], capture_output=True, text=True)
    if check and result.returncode != 0:
        raise AssertionError(f"tiwm-data {' '.join(argv)} failed:\n{result.stderr}")
    return result


def _hash(path: Path) -> str:
    return json.loads((path / "manifest.json").read_text())["content_hash"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("e2e") / "synth"
    _cli(*BUILD, "--out", str(out), "--workers", "2")
    return out


def test_build_validates_and_reads_without_tiwm(reference: Path) -> None:
    assert "OK" in _cli("validate", str(reference)).stdout
    info = json.loads(_cli("info", str(reference), "--json").stdout)
    assert info["counts"]["scenarios"] == 40
    agents = str(reference / "agents" / "*.parquet")
    rows = pq.ParquetDataset(str(reference / "agents")).read().num_rows
    assert pl.scan_parquet(agents).select(pl.len()).collect().item() == rows
    assert duckdb.connect().execute(f"SELECT count(*) FROM read_parquet('{agents}')").fetchone()[0] == rows


def test_same_seed_same_hash_other_seed_other_hash(reference: Path, tmp_path: Path) -> None:
    _cli(*BUILD, "--out", str(tmp_path / "again"), "--workers", "1")
    _cli(*BUILD, "--out", str(tmp_path / "other"), "--seed", "1")
    assert _hash(tmp_path / "again") == _hash(reference)
    assert _hash(tmp_path / "other") != _hash(reference)


def test_killed_build_resumes_to_identical_bytes(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "tiwm_data.cli", *BUILD, "--out", str(out), "--workers", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    while not list((out / "_build" / "parts").glob("*.json")) and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group, workers included
    proc.wait()
    assert not (out / "manifest.json").exists()
    assert _cli("validate", str(out), check=False).returncode != 0
    _cli(*BUILD, "--out", str(out), "--workers", "2")
    assert _hash(out) == _hash(reference)
    for table in ("scenarios", "ego", "agents", "map_features", "traffic_lights"):
        for part in sorted((reference / table).glob("*.parquet")):
            assert (out / table / part.name).read_bytes() == part.read_bytes()

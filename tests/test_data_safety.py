"""Data safety of the dataset core (issue 10): one writer per directory, integrity on read, manifest
paths kept inside the dataset, one-line errors for dead workers and corrupt caches, and --overwrite
and raster resumes that only trust and delete what tiwm wrote."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from factories import FakeSource, StopAfterFirst, assert_one_line_error, lock_held, run_cli, written_files

from tiwm_data import cli
from tiwm_data.build.builder import build_dataset
from tiwm_data.commands.validate import validate_dataset
from tiwm_data.core.errors import DatasetError, OutputDirError, WorkerDiedError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.executors.local import LocalProcessExecutor
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.cache_format import cache_path, open_raster_cache
from tiwm_data.raster.config import RasterConfig
from tiwm_data.raster.loader import RasterSampleDataset
from tiwm_data.storage.locking import LOCK_FILE
from tiwm_data.storage.writer import discard_unfinished, sha256_file

TESTS_DIR = Path(__file__).parent

def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    return run_cli(cli.main, capsys, *argv)


def _flip(file: Path, offsets: tuple[float, ...] = (0.3, 0.45, 0.5, 0.6)) -> None:
    """Flip bytes inside `file` (same size), as a failing disk or a bad copy does."""
    data = bytearray(file.read_bytes())
    for fraction in offsets:
        data[int(len(data) * fraction)] ^= 0xFF
    file.write_bytes(bytes(data))


@pytest.fixture
def fake_source(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli, "make_source", lambda args: FakeSource(seed=args.seed))


@pytest.fixture
def built(tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    build_dataset(FakeSource(), out, executor="sequential", progress=False)
    return out


@pytest.fixture
def synth(small_synth: Path, tmp_path: Path) -> Path:
    """A private copy of the 10-scenario synthetic dataset with its tiwm6 cache."""
    target = tmp_path / "synth"
    shutil.copytree(small_synth, target, ignore=shutil.ignore_patterns(LOCK_FILE))
    return target


@pytest.fixture
def lock_holder(request: pytest.FixtureRequest) -> Iterator[tuple[Path, int]]:
    """Another process holding the lock of the directory given as the test's `locked_dir` fixture value."""
    directory = request.getfixturevalue(request.param)
    with lock_held(directory) as pid:
        yield directory, pid


# -- 1. one writer per directory ------------------------------------------------------------------


def test_second_build_is_refused_while_one_runs_and_the_first_completes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """Two real processes into one --out: the second gets one line naming the directory and the
    first's pid and touches nothing (it used to resume alongside and, failing, delete the parts)."""
    reference = tmp_path / "reference"
    build_dataset(FakeSource(num_parts=6), reference, executor="sequential", progress=False)
    out = tmp_path / "ds"
    script = ("import sys; sys.path.insert(0, sys.argv[1]); from factories import FakeSource;"
              "from tiwm_data.build.builder import build_dataset;"
              "build_dataset(FakeSource(num_parts=6, delay_s=0.4), sys.argv[2], executor='sequential', progress=False)")
    first = subprocess.Popen([sys.executable, "-c", script, str(TESTS_DIR), str(out)])
    try:
        deadline = time.monotonic() + 60
        while not (out / "_build" / "config.json").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        monkeypatch.setattr(cli, "make_source", lambda args: FakeSource(num_parts=6))
        for extra in ((), ("--overwrite",)):
            code, _, err = _run(capsys, "build", "--source", "synthetic", "--out", str(out), "--no-progress",
                                "--executor", "sequential", *extra)
            assert_one_line_error(code, err, "tiwm-data", f"{out}: in use by pid {first.pid}")
    finally:
        assert first.wait(timeout=120) == 0
    assert validate_dataset(out).ok
    assert written_files(out) == written_files(reference)


@pytest.mark.parametrize("lock_holder", ["synth"], indirect=True)
def test_build_and_raster_are_refused_while_another_process_holds_the_lock(
        lock_holder: tuple[Path, int], fake_source: None, capsys: pytest.CaptureFixture[str]) -> None:
    directory, pid = lock_holder
    before = written_files(directory)
    for argv in (("build", "--source", "synthetic", "--out", str(directory), "--seed", "4", "--overwrite",
                  "--no-progress", "--executor", "sequential"),
                 ("raster", str(directory), "--layout", "nuplan4", "--size", "64", "--no-progress",
                  "--executor", "sequential"),
                 ("raster", str(directory), "--overwrite", "--no-progress", "--executor", "sequential")):
        code, _, err = _run(capsys, *argv)
        assert_one_line_error(code, err, "tiwm-data", f"{directory}: in use by pid {pid}")
    assert written_files(directory) == before
    assert validate_dataset(directory).ok


def test_a_failed_run_discards_only_the_unfinished_parts_it_was_writing(tmp_path: Path) -> None:
    kept = [tmp_path / "part-00000.parquet", tmp_path / "part-00001.parquet", tmp_path / "notes.txt"]
    unfinished = [tmp_path / "part-00002.parquet", tmp_path / ".part-00002.parquet.tmp-77"]
    for file in kept + unfinished:
        file.write_bytes(b"x")
    completed = discard_unfinished([1, 2], lambda k: [tmp_path / f"part-{k:05d}.parquet"], lambda k: k == 1)
    assert completed == 1
    assert all(file.exists() for file in kept) and not any(file.exists() for file in unfinished)


# -- 2. integrity on read -------------------------------------------------------------------------


def test_flipped_bytes_are_an_error_naming_the_file_in_every_reader(
        synth: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Four flipped bytes in an ego part of the same size: never data, always the file's name."""
    part = synth / "ego" / "part-00000.parquet"
    _flip(part)
    expected = f"{part}: sha256 differs from manifest.json"
    code, _, err = _run(capsys, "info", str(synth))
    assert_one_line_error(code, err, "tiwm-data", expected)
    code, _, err = _run(capsys, "raster", str(synth), "--layout", "nuplan4", "--size", "64", "--no-progress",
                        "--executor", "sequential")
    assert_one_line_error(code, err, "tiwm-data", expected)
    for source in ("cache", "onthefly"):
        with pytest.raises(DatasetError, match="sha256 differs") as info:
            RasterSampleDataset(synth, source=source)
        assert str(part) in str(info.value)
    dataset = open_dataset(synth)
    for read in (lambda: dataset.read_table("ego"), lambda: dataset.scan("ego").collect(),
                 lambda: list(dataset.iter_scenarios())):
        with pytest.raises(DatasetError, match="sha256 differs"):
            read()
    code, _, err = _run(capsys, "validate", str(synth))
    assert code == cli.EXIT_INVALID and expected in err


def test_a_file_changed_after_it_was_verified_is_checked_again(built: Path) -> None:
    dataset = open_dataset(built)
    assert dataset.read_table("agents").num_rows == dataset.num_rows("agents")
    part = built / "agents" / "part-00001.parquet"
    time.sleep(0.01)  # a new mtime, as any write gives
    _flip(part, (0.5,))
    with pytest.raises(DatasetError, match="agents/part-00001.parquet: sha256 differs"):
        dataset.read_table("agents")


def test_flipped_bytes_in_a_raster_cache_part_are_an_error_naming_it(synth: Path) -> None:
    part = cache_path(synth, RasterConfig()) / "part-00001.parquet"
    _flip(part)
    with pytest.raises(DatasetError, match="sha256 differs from cache.json") as info:
        RasterSampleDataset(synth, source="cache")
    assert str(part) in str(info.value)
    assert any(str(part) in p for p in validate_dataset(synth).problems)


# -- 3. manifest paths stay inside the dataset ----------------------------------------------------


@pytest.mark.parametrize("escape", ["dotdot", "absolute", "symlink"])
def test_manifest_part_paths_outside_the_dataset_are_refused(
        built: Path, tmp_path: Path, escape: str, capsys: pytest.CaptureFixture[str]) -> None:
    # The outside file is an exact copy of the right part: reading it would even "work".
    outside = tmp_path / "outside.parquet"
    part = built / "ego" / "part-00000.parquet"
    shutil.copy(part, outside)
    manifest_path = built / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    record = manifest["tables"]["ego"]["parts"][0]
    if escape == "symlink":
        part.unlink()
        part.symlink_to(outside)
        expected = "resolves to"
    else:
        record["path"] = "../outside.parquet" if escape == "dotdot" else str(outside)
        expected = "is not a relative path"
        manifest_path.write_text(json.dumps(manifest))
    field = f"{manifest_path}: field tables.ego.parts[0].path"
    with pytest.raises(DatasetError, match=expected) as info:
        open_dataset(built)
    assert str(info.value).startswith(field)
    report = validate_dataset(built)
    assert any(p.startswith(field) for p in report.problems), report.problems
    code, _, err = _run(capsys, "validate", str(built))
    assert code == cli.EXIT_INVALID and field in err


def test_a_stray_file_in_a_table_directory_is_reported(built: Path) -> None:
    stray = built / "agents" / "part-00007.parquet"
    shutil.copy(built / "agents" / "part-00000.parquet", stray)
    report = validate_dataset(built)
    assert report.problems == [
        f"{stray}: not listed in manifest.json (a stray file; readers that glob agents/*.parquet would read "
        "it): delete it"]


def test_raster_cache_part_paths_outside_the_dataset_are_refused(synth: Path) -> None:
    manifest_path = cache_path(synth, RasterConfig()) / "cache.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["parts"][0]["path"] = "../../etc/passwd"
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match=r"cache.json: field parts\[0\].path: '../../etc/passwd' is not"):
        open_raster_cache(open_dataset(synth), RasterConfig())
    assert any("field parts[0].path" in p for p in validate_dataset(synth).problems)


# -- 4. one-line errors instead of tracebacks -----------------------------------------------------


class KillingSource(FakeSource):
    """FakeSource whose part `kill_part` SIGKILLs the worker running it (as the OOM killer does)
    while the file `kill_flag` exists. Only for process-pool executors."""

    def __init__(self, kill_part: int, kill_flag: str, **kwargs) -> None:
        super().__init__(**kwargs)
        self.kill_part = kill_part
        self.kill_flag = kill_flag

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        if part_index == self.kill_part and os.path.exists(self.kill_flag):
            os.kill(os.getpid(), signal.SIGKILL)
        yield from super().part_scenarios(part_index)


def _kill_self(value: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return value


def test_a_dead_worker_is_an_error_naming_its_task() -> None:
    with pytest.raises(WorkerDiedError, match=r"worker process died while running task 3 \(killed by a signal"):
        list(LocalProcessExecutor(1).map_unordered(_kill_self, [(3,)], label=lambda args: f"task {args[0]}"))


def test_a_build_whose_worker_is_killed_is_one_line_then_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    flag = tmp_path / "kill"
    flag.touch()
    out = tmp_path / "ds"
    monkeypatch.setattr(cli, "make_source", lambda args: KillingSource(kill_part=1, kill_flag=str(flag)))
    argv = ("build", "--source", "synthetic", "--out", str(out), "--no-progress", "--workers", "1")
    code, _, err = _run(capsys, *argv)
    assert_one_line_error(code, err, "tiwm-data", "a worker process died while running part 1")
    assert "re-run the same build to resume" in err
    flag.unlink()
    code, stdout, _ = _run(capsys, *argv)
    assert code == 0 and "reused from an interrupted build" in stdout
    assert validate_dataset(out).ok


def test_a_raster_that_does_not_decode_is_an_error_naming_its_part(synth: Path) -> None:
    """A cache part whose checksum matches (rewritten and re-recorded) but whose zstd blob is garbage."""
    root = cache_path(synth, RasterConfig())
    part = root / "part-00000.parquet"
    table = pq.read_table(part)
    blobs = table["raster_zstd"].to_pylist()
    blobs = [b"\x28\xb5\x2f\xfd garbage" + blob[12:] for blob in blobs]
    broken = table.set_column(2, "raster_zstd", pa.array(blobs, pa.binary()))
    pq.write_table(broken, part, compression="none")
    manifest = json.loads((root / "cache.json").read_text())
    manifest["parts"][0].update(num_bytes=part.stat().st_size, sha256=sha256_file(part))
    (root / "cache.json").write_text(json.dumps(manifest))
    dataset = RasterSampleDataset(synth, split="all", source="cache")
    with pytest.raises(DatasetError, match="does not decode") as info:
        dataset[0]
    assert str(info.value).startswith(f"{part}: a raster of scenario")


# -- 5. resume, cache matching and --overwrite trust only what tiwm wrote -----------------------


def test_a_raster_resume_does_not_adopt_a_damaged_part(synth: Path) -> None:
    config = RasterConfig(layout="nuplan4", size_px=64)
    with pytest.raises(KeyboardInterrupt):
        build_raster_cache(synth, config, executor=StopAfterFirst(), progress=False)
    part = cache_path(synth, config) / "part-00000.parquet"
    _flip(part, (0.5,))
    result = build_raster_cache(synth, config, executor="sequential", progress=False)
    assert (result.parts_built, result.parts_reused) == (2, 0)
    assert validate_dataset(synth).ok


def test_a_cache_of_another_config_under_this_name_is_not_used(synth: Path) -> None:
    default = RasterConfig()
    other = RasterConfig(resolution_m_per_px=0.25)
    build_raster_cache(synth, other, executor="sequential", progress=False)
    shutil.rmtree(cache_path(synth, default))
    cache_path(synth, other).rename(cache_path(synth, default))
    with pytest.raises(DatasetError, match=r"field parts\[0\].path: .* is not the part file of this position"):
        RasterSampleDataset(synth)
    # the same with its paths renamed too, as a cache written under this name by other code would be
    manifest_path = cache_path(synth, default) / "cache.json"
    text = manifest_path.read_text().replace(cache_path(synth, other).name, cache_path(synth, default).name)
    manifest_path.write_text(text)
    with pytest.raises(DatasetError, match="field raster_config is"):
        RasterSampleDataset(synth)
    with pytest.raises(OutputDirError, match="pass --overwrite"):
        build_raster_cache(synth, default, executor="sequential", progress=False)
    rebuilt = build_raster_cache(synth, default, executor="sequential", progress=False, overwrite=True)
    assert rebuilt.parts_built == 2 and validate_dataset(synth).ok
    assert RasterSampleDataset(synth).source == "cache"


def test_overwrite_replaces_a_dataset_with_its_rasters(built: Path) -> None:
    build_raster_cache(built, RasterConfig(), executor="sequential", progress=False)
    assert (built / "rasters").is_dir()
    result = build_dataset(FakeSource(seed=4), built, executor="sequential", progress=False, overwrite=True)
    assert result.parts_built == 3 and not (built / "rasters").exists()
    assert validate_dataset(built).ok


@pytest.mark.parametrize("where", ["_build/notes.txt", "rasters/tiwm6-0123456789ab/notes.txt", "rasters/mine"])
def test_overwrite_keeps_files_tiwm_did_not_write(tmp_path: Path, where: str) -> None:
    out = tmp_path / "ds"
    flag = tmp_path / "fail"
    flag.touch()
    with pytest.raises(RuntimeError):  # an interrupted build: _build/ is there
        build_dataset(FakeSource(fail_part=2, fail_flag=str(flag)), out, executor="sequential", progress=False)
    foreign = out / where
    foreign.parent.mkdir(parents=True, exist_ok=True)
    foreign.write_text("precious")
    with pytest.raises(OutputDirError, match=f"holds {where}, which tiwm did not write"):
        build_dataset(FakeSource(seed=4), out, executor="sequential", progress=False, overwrite=True)
    assert foreign.read_text() == "precious"


def test_raster_overwrite_keeps_files_tiwm_did_not_write(built: Path) -> None:
    build_raster_cache(built, RasterConfig(), executor="sequential", progress=False)
    foreign = cache_path(built, RasterConfig()) / "notes.txt"
    foreign.write_text("precious")
    with pytest.raises(OutputDirError, match="holds notes.txt, which tiwm did not write"):
        build_raster_cache(built, RasterConfig(), executor="sequential", progress=False, overwrite=True)
    assert foreign.read_text() == "precious"


def test_raster_cache_is_never_written_through_a_symlink(built: Path, tmp_path: Path) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (built / "rasters").symlink_to(elsewhere)
    with pytest.raises(OutputDirError, match="rasters: is a symbolic link"):
        build_raster_cache(built, RasterConfig(), executor="sequential", progress=False)
    assert not any(elsewhere.iterdir())
    with pytest.raises(DatasetError, match="rasters: is a symbolic link"):
        open_raster_cache(open_dataset(built), RasterConfig())

"""The tiwm-data command line: happy path and every bad input, each a one-line error."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from factories import FakeSource, assert_one_line_error, run_cli

from tiwm_data import cli


@pytest.fixture
def fake_source(monkeypatch: pytest.MonkeyPatch) -> None:
    """`--source synthetic` builds FakeSource scenarios (the generator is tested on its own)."""
    monkeypatch.setattr(cli, "make_source", lambda args: FakeSource(seed=args.seed))


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    return run_cli(cli.main, capsys, *argv)


def _assert_one_line_error(code: int, err: str, expected: str) -> None:
    assert_one_line_error(code, err, "tiwm-data", expected)


@pytest.fixture
def built(fake_source: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    out = tmp_path / "ds"
    code, stdout, _ = _run(capsys, "build", "--source", "synthetic", "--out", str(out), "--no-progress",
                           "--executor", "sequential")
    assert code == 0 and "built 6 scenarios in 3 parts" in stdout
    return out


def test_build_validate_and_rebuild(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "validate", str(built))
    assert code == 0 and ": OK (15 files" in out
    code, out, _ = _run(capsys, "build", "--source", "synthetic", "--out", str(built), "--no-progress")
    assert code == 0 and "already complete, nothing to do" in out


def test_progress_bar_goes_to_stderr(fake_source: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "build", "--source", "synthetic", "--out", str(tmp_path / "ds"),
                          "--workers", "2")
    assert code == 0 and "3/3" in err and "3/3" not in out


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], "the following arguments are required: COMMAND"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["build", "--out", "X"], "the following arguments are required: --source"),
        (["build", "--source", "nuplan", "--out", "X"], "--source nuplan needs --db-root and --map-root"),
        (["build", "--source", "synthetic", "--out", "X", "--scenarios", "many"], "invalid int value: 'many'"),
        (["build", "--source", "synthetic", "--out", "X", "--bogus"], "unrecognized arguments: --bogus"),
        (["build", "--source", "synthetic", "--out", "X", "--scenarios", "0"], "num_scenarios: must be in [1, "),
        (["build", "--source", "synthetic", "--out", "X", "--scenarios", str(10**12)], "num_scenarios: must be in"),
        (["build", "--source", "synthetic", "--out", "X", "--seed", "-1"], "seed: must be in [0, "),
        (["build", "--source", "synthetic", "--out", "X", "--workers", "0"], "workers: must be in [1, "),
        (["build", "--source", "synthetic", "--out", "X", "--preset", "chaos"], "invalid choice: 'chaos'"),
    ],
    ids=["no-command", "bad-command", "no-source", "nuplan", "non-int", "unknown-option", "zero",
         "absurd", "negative-seed", "zero-workers", "bad-preset"],
)
def test_bad_options(argv: list[str], expected: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(capsys, *argv)
    _assert_one_line_error(code, err, expected)
    assert not (tmp_path / "X").exists(), "nothing may be written for a bad option"


def test_non_empty_and_unwritable_out(fake_source: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    code, _, err = _run(capsys, "build", "--source", "synthetic", "--out", str(busy), "--no-progress")
    _assert_one_line_error(code, err, "is not empty")
    code, _, err = _run(capsys, "build", "--source", "synthetic", "--out", str(busy), "--overwrite", "--no-progress")
    _assert_one_line_error(code, err, "refusing to delete")
    assert [p.name for p in busy.iterdir()] == ["notes.txt"]
    blocker = tmp_path / "plain-file"
    blocker.write_text("x")
    code, _, err = _run(capsys, "build", "--source", "synthetic", "--out", str(blocker / "ds"), "--no-progress")
    _assert_one_line_error(code, err, "cannot create")


def test_different_seed_is_refused_without_overwrite(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ("build", "--source", "synthetic", "--out", str(built), "--seed", "4", "--no-progress")
    code, _, err = _run(capsys, *args)
    _assert_one_line_error(code, err, "different config (build_config fields ['seed'] differ)")
    code, out, _ = _run(capsys, *args, "--overwrite")
    assert code == 0 and "built 6 scenarios" in out


@pytest.mark.parametrize("command", ["validate", "info"])
@pytest.mark.parametrize(
    ("damage", "expected"),
    [
        ("corrupted", "manifest.json: corrupted, not valid JSON"),
        ("foreign", "manifest.json: not a tiwm dataset manifest"),
        ("truncated", "agents/part-00002.parquet: size"),
        ("missing", "not a tiwm dataset (no manifest.json)"),
    ],
)
def test_damaged_dataset(built: Path, capsys: pytest.CaptureFixture[str], command: str, damage: str,
                         expected: str) -> None:
    manifest = built / "manifest.json"
    if damage == "corrupted":
        manifest.write_text(manifest.read_text()[:100])
    elif damage == "foreign":
        manifest.write_text(json.dumps({"format": "something-else", "files": []}))
    elif damage == "truncated":
        part = built / "agents" / "part-00002.parquet"
        part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    else:
        manifest.unlink()
    code, _, err = _run(capsys, command, str(built))
    if command == "validate" and damage == "truncated":  # a damaged part is a finding, not bad input
        assert code == cli.EXIT_INVALID and expected in err and "INVALID (1 problems)" in err
    else:
        _assert_one_line_error(code, err, expected)


def test_validate_failure_exit_code(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    file = built / "ego" / "part-00000.parquet"
    data = bytearray(file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    file.write_bytes(bytes(data))
    code, _, err = _run(capsys, "validate", str(built))
    assert code == cli.EXIT_INVALID
    assert "ego/part-00000.parquet: sha256 differs" in err and "INVALID (1 problems)" in err


def test_info(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "info", str(built), "--json")
    assert code == 0
    info = json.loads(out)
    assert info["counts"]["scenarios"] == 6 and info["counts"]["logs"] == 3
    assert info["counts"]["frames"] == 48 and info["splits"] == {"train": 6}
    assert info["schema_version"] == "2.0.0" and len(info["content_hash"]) == 64
    assert (info["statistics"]["num_scenarios"], info["statistics"]["num_frames"]) == (6, 48)
    code, out, _ = _run(capsys, "info", str(built))
    assert code == 0 and "content hash" in out and "samples" in out


def test_console_entry_point_reports_one_line(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "tiwm_data.cli", "build", "--source", "synthetic", "--out",
         str(tmp_path / "x"), "--scenarios", "0"],
        capture_output=True, text=True,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "tiwm-data: error: num_scenarios: must be in [1, 10000000], got 0"
    ]
    assert not (tmp_path / "x").exists()

"""Property-based fuzzing of the dataset manifest reader and of the part files it vouches for (issue 10).

A small valid dataset, built at test time, is corrupted at random: values of any type at any place of
manifest.json, deleted fields, part paths that try to leave the dataset ('../', absolute, a symlink out, a
symlink loop), raw byte damage to manifest.json, and flipped, truncated, extended, deleted or replaced part
files. Opening and reading the dataset (every table, every scenario) and validating it must give a TiwmError
or exactly the original data, never another exception; no file outside the dataset may be opened, and
nothing may be written anywhere. Examples are few and derandomized so CI is reproducible; raise
TIWM_FUZZ_EXAMPLES locally to search longer (and at random).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
from factories import FakeSource, fuzz_settings, tree_snapshot
from hypothesis import given
from hypothesis import strategies as st

from tiwm_data.build.builder import build_dataset
from tiwm_data.commands.validate import validate_dataset
from tiwm_data.core.errors import TiwmError
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.storage.integrity import forget_verified
from tiwm_data.storage.schema import TABLE_NAMES

_FUZZ = fuzz_settings(40)

_JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12)),
    lambda children: st.one_of(st.lists(children, max_size=3),
                               st.dictionaries(st.text(max_size=6), children, max_size=3)),
    max_leaves=6,
)
#: Part paths a crafted manifest may hold, for the part whose own path is {rel} ("ego/part-00000.parquet");
#: {outside} is the absolute path of outside/, which holds a valid copy of every part: reading one
#: instead of the dataset's would even give the right data.
_HOSTILE_PATHS = st.sampled_from([
    "../outside/{rel}", "{outside}/{rel}", "{table}/../../outside/{rel}", "{table}/../{rel}", "./{rel}",
    "{table}//{name}", "agents/part-00000.parquet", "{table}/part-00001.parquet", "{table}", "", "{rel}\x00",
    "{table}\\{name}", "~/{name}", "{rel}/",
])


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, pa.Table]]:
    """A 2-part dataset and its tables as read before any damage."""
    root = tmp_path_factory.mktemp("fuzz-manifest") / "ds"
    build_dataset(FakeSource(num_parts=2, scenarios_per_part=1, num_frames=4), root, executor="sequential",
                  progress=False)
    dataset = open_dataset(root)
    return root, {name: dataset.read_table(name) for name in TABLE_NAMES}


_opened: list[str] | None = None


def _audit(event: str, args: tuple[Any, ...]) -> None:
    if event == "open" and _opened is not None and isinstance(args[0], (str, bytes, os.PathLike)):
        _opened.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)  # cannot be removed; it records only inside `_recording_opens`


@contextmanager
def _recording_opens() -> Iterator[list[str]]:
    global _opened
    _opened = []
    try:
        yield _opened
    finally:
        _opened = None


@contextmanager
def _copy(root: Path) -> Iterator[tuple[Path, Path]]:
    """(a private copy of the dataset, the directory holding it and an `outside/` of valid parts)."""
    with tempfile.TemporaryDirectory(prefix="tiwm-fuzz-") as directory:
        base = Path(directory)
        shutil.copytree(root, base / "ds")
        shutil.copytree(root, base / "outside", ignore=shutil.ignore_patterns("manifest.json", ".*"))
        forget_verified()  # every example starts as a fresh process would
        yield base / "ds", base


def _walk(document: Any, choices: list[int]) -> tuple[Any, Any]:
    """A (container, key) inside `document`, found by following `choices` as indices."""
    container, key = None, None
    node = document
    for choice in choices:
        if isinstance(node, dict) and node:
            keys = sorted(node)
            container, key = node, keys[choice % len(keys)]
        elif isinstance(node, list) and node:
            container, key = node, choice % len(node)
        else:
            break
        node = container[key]
    return container, key


def _outcome(root: Path, expected: dict[str, pa.Table]) -> None:
    """Open, read everything and validate; only TiwmError or the original data are allowed."""
    try:
        dataset = open_dataset(root)
        tables = {name: dataset.read_table(name) for name in TABLE_NAMES}
        scenarios = list(dataset.iter_scenarios())
        scanned = dataset.scan("ego").collect()
    except TiwmError as exc:
        assert "\n" not in str(exc)
    else:
        for name in TABLE_NAMES:
            assert tables[name].equals(expected[name]), f"{name}: read other data without an error"
        assert len(scenarios) == expected["scenarios"].num_rows
        assert scanned.height == expected["ego"].num_rows
    try:
        report = validate_dataset(root)
    except TiwmError as exc:
        assert "\n" not in str(exc)
    else:
        if report.ok:  # a clean report vouches for the data
            dataset = open_dataset(root)
            assert all(dataset.read_table(name).equals(expected[name]) for name in TABLE_NAMES)


def _check(root: Path, base: Path, expected: dict[str, pa.Table]) -> None:
    """`_outcome`, opening nothing outside the dataset and writing nothing anywhere."""
    before = tree_snapshot(base)
    with _recording_opens() as opened:
        _outcome(root, expected)
    outside = [p for p in opened if Path(p).is_absolute() and Path(p).resolve().is_relative_to(base.resolve())
               and not Path(p).resolve().is_relative_to(root.resolve())]
    assert not outside, f"opened outside the dataset: {outside}"
    assert tree_snapshot(base) == before


_MANIFEST_EDITS = st.lists(
    st.tuples(st.sampled_from(["replace", "delete", "path", "duplicate"]),
              st.lists(st.integers(min_value=0, max_value=50), min_size=1, max_size=6), _JSON, _HOSTILE_PATHS),
    min_size=1, max_size=3,
)


def _edit(document: Any, edit: tuple[str, list[int], Any, str], base: Path) -> None:
    kind, choices, value, hostile = edit
    if kind == "path":  # straight at a part path
        table, part = TABLE_NAMES[choices[0] % len(TABLE_NAMES)], choices[-1] % 2
        container, key = document["tables"][table]["parts"][part], "path"
        name = f"part-{part:05d}.parquet"
        value = hostile.format(rel=f"{table}/{name}", table=table, name=name, outside=base / "outside")
    else:
        container, key = _walk(document, choices)
        if container is None:
            return
    if kind == "delete":
        del container[key]
    elif kind == "duplicate" and isinstance(container, list):
        container.insert(key, json.loads(json.dumps(container[key])))
    else:
        container[key] = value


@_FUZZ
@given(edits=_MANIFEST_EDITS)
def test_mutated_manifest(pristine: tuple[Path, dict[str, pa.Table]], edits: list[Any]) -> None:
    root, expected = pristine
    with _copy(root) as (copy, base):
        manifest_path = copy / "manifest.json"
        document = json.loads(manifest_path.read_text())
        for edit in edits:
            _edit(document, edit, base)
        manifest_path.write_text(json.dumps(document))
        _check(copy, base, expected)


@_FUZZ
@given(kind=st.sampled_from(["flip", "truncate", "insert"]), position=st.floats(0, 1), data=st.binary(max_size=8))
def test_damaged_manifest_bytes(pristine: tuple[Path, dict[str, pa.Table]], kind: str, position: float,
                                data: bytes) -> None:
    root, expected = pristine
    with _copy(root) as (copy, base):
        manifest_path = copy / "manifest.json"
        raw = bytearray(manifest_path.read_bytes())
        at = min(int(position * len(raw)), len(raw) - 1)
        if kind == "flip":
            raw[at] ^= (data[0] if data else 0) or 0x20
        elif kind == "truncate":
            del raw[at:]
        else:
            raw[at:at] = data
        manifest_path.write_bytes(bytes(raw))
        _check(copy, base, expected)


_PART_DAMAGE: dict[str, Callable[[Path, Path, float, bytes], None]] = {
    "flip": lambda file, base, at, data: file.write_bytes(_flipped(file.read_bytes(), at)),
    "truncate": lambda file, base, at, data: file.write_bytes(file.read_bytes()[: int(at * file.stat().st_size)]),
    "append": lambda file, base, at, data: file.write_bytes(file.read_bytes() + (data or b"\0")),
    "delete": lambda file, base, at, data: file.unlink(),
    "swap": lambda file, base, at, data: file.write_bytes(_other_part(file).read_bytes()),
    "symlink out": lambda file, base, at, data: _replace_by_link(file, base / "outside" / file.parent.name / file.name),
    "symlink loop": lambda file, base, at, data: _replace_by_link(file, file),
    "directory": lambda file, base, at, data: (file.unlink(), file.mkdir()),
}


def _flipped(data: bytes, at: float) -> bytes:
    damaged = bytearray(data)
    damaged[min(int(at * len(data)), len(data) - 1)] ^= 0xFF
    return bytes(damaged)


def _other_part(file: Path) -> Path:
    return file.with_name("part-00001.parquet" if file.name == "part-00000.parquet" else "part-00000.parquet")


def _replace_by_link(file: Path, target: Path) -> None:
    file.unlink()
    file.symlink_to(target)


@_FUZZ
@given(table=st.sampled_from(TABLE_NAMES), part=st.integers(0, 1), damage=st.sampled_from(sorted(_PART_DAMAGE)),
       at=st.floats(0, 1), data=st.binary(max_size=8))
def test_damaged_part_file(pristine: tuple[Path, dict[str, pa.Table]], table: str, part: int, damage: str,
                           at: float, data: bytes) -> None:
    root, expected = pristine
    with _copy(root) as (copy, base):
        _PART_DAMAGE[damage](copy / table / f"part-{part:05d}.parquet", base, at, data)
        _check(copy, base, expected)

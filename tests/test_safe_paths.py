"""Names from input files: the strict pattern, relative paths of safe names, and containment."""

from __future__ import annotations

import pytest

from tiwm_data.core.errors import DatasetError, SourceError
from tiwm_data.storage.safe_paths import check_name, check_relative_path, inside


@pytest.mark.parametrize("name", ["2021.05.12.22.00.38_veh-35_01008_01518", "9.12.1817", "us-nv-las-vegas-strip", "a"])
def test_real_names_pass(name):
    assert check_name(name, "log.db: log.logfile", SourceError) == name


@pytest.mark.parametrize("name", ["", ".", "..", "../x", "a/b", "/abs", ".hidden", "a\\b", "a b", "x\x00", None, 3,
                                  "a" * 201])
def test_unsafe_names_are_refused_naming_the_field(name):
    with pytest.raises(SourceError, match=r"^log\.db: log\.logfile: .* is not a safe name"):
        check_name(name, "log.db: log.logfile", SourceError)


def test_relative_paths():
    assert check_relative_path("ego/part-00000.parquet", "m", DatasetError) == "ego/part-00000.parquet"
    for bad in ["../x", "/abs/x", "ego/../../x", "", "ego//x/", "ego\\x", None]:
        with pytest.raises(DatasetError, match="^m: "):
            check_relative_path(bad, "m", DatasetError)


def test_inside_refuses_a_symlink_out_of_the_root(tmp_path):
    root = tmp_path / "root"
    (root / "ego").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    (root / "link").symlink_to(tmp_path / "outside")
    assert inside(root, "ego/p.parquet", "m", DatasetError) == root / "ego" / "p.parquet"
    with pytest.raises(DatasetError, match="outside"):
        inside(root, "link/p.parquet", "m", DatasetError)


def test_inside_refuses_a_symlink_loop(tmp_path):
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    with pytest.raises(DatasetError, match="cannot be resolved|outside"):
        inside(tmp_path, "loop/p.parquet", "m", DatasetError)

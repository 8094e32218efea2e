"""The per-directory lock: a second holder is refused with the first one's identity; a dead
holder's file does not block."""

from __future__ import annotations

import pytest
from factories import lock_held, start_lock_holder

from tiwm_data.core.errors import OutputDirError
from tiwm_data.storage.locking import LOCK_FILE, directory_entries, exclusive_lock


def test_second_process_is_refused_and_names_the_holder(tmp_path):
    out = tmp_path / "out"
    with lock_held(out) as pid:
        with pytest.raises(OutputDirError) as info, exclusive_lock(out):
            pass
        message = str(info.value)
        assert str(out) in message and f"pid {pid}" in message and "\n" not in message
    with exclusive_lock(out):  # released when the holder exited
        pass


def test_a_killed_holder_does_not_block(tmp_path):
    out = tmp_path / "out"
    holder = start_lock_holder(out)
    holder.kill()
    holder.wait(timeout=30)
    assert (out / LOCK_FILE).is_file()
    with exclusive_lock(out):
        pass


def test_lock_in_one_process_is_exclusive_and_listing_ignores_the_file(tmp_path):
    with exclusive_lock(tmp_path / "d") as directory:
        (directory / "a.txt").write_text("x")
        assert [p.name for p in directory_entries(directory)] == ["a.txt"]
        with pytest.raises(OutputDirError, match="in use by pid"), exclusive_lock(directory):
            pass
    assert directory_entries(tmp_path / "missing") == []


def test_unwritable_parent_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputDirError, match="cannot create the lock file"), exclusive_lock(blocker / "out"):
        pass


def test_a_lock_file_removed_by_its_holder_is_not_trusted(tmp_path, monkeypatch):
    """A process that opened the lock file before its holder deleted it (a failed run cleaning up)
    must not hold the orphaned inode: it locks the file now at the path instead."""
    import tiwm_data.storage.locking as locking

    directory = tmp_path / "d"
    directory.mkdir()
    real_flock = locking._flock
    calls = []

    def flock_then_holder_cleans_up(fd, d, lock_path):
        real_flock(fd, d, lock_path)
        if not calls:  # the first file we locked is deleted under us, as a finishing holder would
            lock_path.unlink()
        calls.append(fd)

    monkeypatch.setattr(locking, "_flock", flock_then_holder_cleans_up)
    with exclusive_lock(directory):
        assert len(calls) == 2 and (directory / LOCK_FILE).is_file()
        monkeypatch.setattr(locking, "_flock", real_flock)
        with pytest.raises(OutputDirError, match="in use"), exclusive_lock(directory):
            pass

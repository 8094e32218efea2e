"""The commit-message hook of CONTRIBUTING.md: a subject of at most 72 characters, then a blank line."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

HOOK = Path(__file__).resolve().parent.parent / ".githooks" / "commit-msg"


def _run(tmp_path: Path, message: str) -> subprocess.CompletedProcess[str]:
    path = tmp_path / "COMMIT_EDITMSG"
    path.write_text(message, encoding="utf-8")
    return subprocess.run(["bash", str(HOOK), str(path)], capture_output=True, text=True, check=False)


@pytest.mark.parametrize("message", ["Move modules\n", "x" * 72 + "\n\nWhy, and the figures.\n",
                                     "# git's help text\nSubject\n\nBody\n"],
                         ids=["subject only", "72 characters and a body", "comment lines skipped"])
def test_a_short_subject_is_accepted(tmp_path: Path, message: str) -> None:
    assert _run(tmp_path, message).returncode == 0


def test_a_long_subject_is_refused_with_its_length(tmp_path: Path) -> None:
    result = _run(tmp_path, "x" * 73 + "\n")
    assert result.returncode == 1 and "73 characters" in result.stderr


def test_a_body_without_a_blank_line_is_refused(tmp_path: Path) -> None:
    result = _run(tmp_path, "Subject\nbody straight after\n")
    assert result.returncode == 1 and "blank line" in result.stderr

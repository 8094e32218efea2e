"""Names read from input files that become paths: checked against one strict pattern and kept
inside their root, so a crafted log, map index or manifest cannot read or write elsewhere."""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath
from typing import Final

from tiwm_data.core.errors import TiwmError

#: A file or directory name: starts with a letter or digit, then letters, digits, '.', '_', '-'
#: (nuPlan log names such as 2021.05.12.22.00.38_veh-35_01008_01518, map versions such as 9.12.1817).
NAME_PATTERN: Final[str] = r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}"
_NAME: Final[re.Pattern[str]] = re.compile(NAME_PATTERN)


def check_name(value: object, where: str, error: type[TiwmError]) -> str:
    """`value` if it is a safe single path component, else `error` naming `where` (file and field)."""
    if not isinstance(value, str) or _NAME.fullmatch(value) is None:
        raise error(f"{where}: {value!r} is not a safe name (expected {NAME_PATTERN})")
    return value


def check_relative_path(value: object, where: str, error: type[TiwmError]) -> str:
    """`value` if it is a relative POSIX path of safe names ('ego/part-00000.parquet'), else `error`."""
    if not isinstance(value, str) or not value:
        raise error(f"{where}: {value!r} is not a relative path")
    path = PurePosixPath(value)
    if str(path) != value or path.is_absolute() or any(_NAME.fullmatch(p) is None for p in path.parts):
        raise error(f"{where}: {value!r} is not a relative path of safe names (each {NAME_PATTERN})")
    return value


def inside(root: Path, relative: str, where: str, error: type[TiwmError]) -> Path:
    """`root / relative` after `check_relative_path`, also refused if a symlink leads it out of `root`."""
    check_relative_path(relative, where, error)
    path = root / relative
    try:
        resolved_root = root.resolve()
        resolved = path.resolve()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop (Python < 3.13)
        raise error(f"{where}: {relative!r} cannot be resolved ({exc})") from None
    if resolved != resolved_root and resolved_root not in resolved.parents:
        raise error(f"{where}: {relative!r} resolves to {resolved}, outside {resolved_root}")
    return path

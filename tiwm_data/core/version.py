"""The package version, stamped into every manifest a build writes (`written_by`), and hashes of the
code itself, for checks that two processes run the same code.

Its own module so that the dataset layer can read it without importing the package `__init__`.
Keep `__version__` equal to pyproject.toml's `version`.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
from functools import lru_cache
from pathlib import Path
from typing import Final

__version__: Final[str] = "0.1.0"

#: The libraries whose versions can change a build's bytes (the Parquet writer, the simulation's and
#: the maps' float arithmetic and geometry), recorded in the manifest beside tiwm's own version.
WRITING_LIBRARIES: Final[tuple[str, ...]] = ("pyarrow", "numpy", "shapely", "pyproj")


def written_by() -> dict[str, str | None]:
    """{"tiwm": version, library: installed version or None}: what wrote a build (two builds of one
    config are byte-identical when these agree)."""
    versions: dict[str, str | None] = {"tiwm": __version__}
    for name in WRITING_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


@lru_cache(maxsize=8)
def code_sha256(directory: str, recursive: bool = False) -> str:
    """sha256 over the .py files of `directory` (and below it with `recursive`): each file's path
    relative to `directory`, a NUL, its bytes, in sorted order."""
    root = Path(directory)
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py") if recursive else root.glob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def package_code_sha256() -> str:
    """The hash of this installation's tiwm_data source (what a task on another node must match)."""
    return code_sha256(str(Path(__file__).resolve().parent.parent), recursive=True)

"""The package version, stamped into every manifest a build writes (`written_by`).

Its own module so that the dataset layer can read it without importing the package `__init__`.
Keep it equal to pyproject.toml's `version`.
"""

from typing import Final

__version__: Final[str] = "0.1.0"

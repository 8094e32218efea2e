"""Typed errors. Every message names the file, table, row or field at fault.

The CLI prints `TiwmError` messages on one line and exits non-zero; any other exception is a bug.
"""

from __future__ import annotations

#: Longest quote of a foreign exception's message inside one of our one-line errors.
_QUOTE_CHARS = 240


def one_line(exc: BaseException) -> str:
    """`exc`'s message on one line, at most `_QUOTE_CHARS` characters (its type name if empty)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= _QUOTE_CHARS else text[:_QUOTE_CHARS - 3] + "..."


class TiwmError(Exception):
    """Base class of every error a user can cause with bad input."""


class ConfigError(TiwmError, ValueError):
    """An option or config field has an invalid value."""


class ScenarioError(TiwmError, ValueError):
    """An in-memory scenario violates the data model (shapes, ranges, ordering)."""


class SchemaError(TiwmError):
    """A table does not match its schema, or a dataset has an incompatible schema version."""


class DatasetError(TiwmError):
    """A dataset directory is missing, incomplete, corrupted or not ours."""


class OutputDirError(TiwmError):
    """The output directory cannot be written, or holds something we must not overwrite."""


class SourceError(TiwmError):
    """A source file (nuPlan log, map) cannot be read."""


class WorkerDiedError(TiwmError):
    """A worker process died abruptly (a signal such as the OOM killer's SIGKILL), not by an error of ours."""

"""Named registries (variants, profiles): a lookup that rejects unknown names, listing the known ones."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

from tiwm_data.core.errors import ConfigError

T = TypeVar("T")


def lookup(registry: Mapping[str, T], name: str, kind: str) -> T:
    """`registry[name]`, or ConfigError("<kind>: unknown <kind> 'x'; known <kind>s are a, b").

    Raises:
        ConfigError: unknown name (the message lists the known ones).
    """
    try:
        return registry[name]
    except (KeyError, TypeError):
        raise ConfigError(f"{kind}: unknown {kind} {name!r}; known {kind}s are {', '.join(registry)}") from None

"""What a scenario source is, to the build: a deterministic list of parts, each a list of scenarios.

A part is the unit of work, of resumption and of output files (`part-NNNNN.parquet` in every table).
A source is rebuilt from its JSON config inside each worker process, so nothing large is pickled.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Protocol

from tiwm_data.core.errors import ConfigError
from tiwm_data.dataset.scenario import Scenario


class ScenarioSource(Protocol):
    """A deterministic producer of scenarios, split into parts."""

    #: "synthetic" or "nuplan".
    name: str

    def config_dict(self) -> dict[str, Any]:
        """The full build config, JSON-serialisable; equal configs produce equal datasets."""
        ...

    def fingerprint(self) -> dict[str, Any]:
        """What identifies the inputs beyond the config (generator version, input files)."""
        ...

    def num_parts(self) -> int:
        ...

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        """Scenarios of one part, in scenario_id order."""
        ...


def source_from_config(config: dict[str, Any]) -> ScenarioSource:
    """Rebuild a source from `config_dict()` output (used by worker processes and resume)."""
    kind = config.get("source")
    if kind == "synthetic":
        from tiwm_data.synthetic.source import SyntheticSource

        return SyntheticSource.from_config_dict(config)
    if kind == "nuplan":
        from tiwm_data.nuplan.source import NuPlanSource

        return NuPlanSource.from_config_dict(config)
    raise ConfigError(f"source: unknown source {kind!r}; known sources: synthetic, nuplan")

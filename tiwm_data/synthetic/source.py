"""The synthetic city as a `ScenarioSource`: parts of logs, logs of scenario windows."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tiwm_data.core.version import code_sha256
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.synthetic.config import GENERATOR_VERSION, SyntheticConfig


class SyntheticSource:
    """Deterministic scenarios from `SyntheticConfig`; part k holds logs k*logs_per_part...."""

    name = "synthetic"

    def __init__(self, config: SyntheticConfig) -> None:
        self.config = config

    @classmethod
    def from_config_dict(cls, data: dict[str, Any]) -> SyntheticSource:
        return cls(SyntheticConfig.from_dict(data))

    def config_dict(self) -> dict[str, Any]:
        return self.config.to_dict()

    def fingerprint(self) -> dict[str, Any]:
        return {"generator": "tiwm_data.synthetic", "generator_version": GENERATOR_VERSION,
                "generator_code_sha256": _generator_code_hash()}

    def num_parts(self) -> int:
        return self.config.num_parts

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        from tiwm_data.synthetic.log import generate_log

        for log_index in self.config.logs_in_part(part_index):
            yield from generate_log(self.config, log_index)


def _generator_code_hash() -> str:
    """Hash of the generator's source, so that a resumed build refuses parts made by other code."""
    return code_sha256(str(Path(__file__).parent))

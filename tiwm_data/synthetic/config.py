"""Frozen, validated configuration of the synthetic city source, with its two presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Final, Literal, TypeAlias

from tiwm_data.core.checks import require_int_in
from tiwm_data.core.constants import Split
from tiwm_data.core.errors import ConfigError

#: Bumped whenever a change to the generator changes its output for the same config.
GENERATOR_VERSION: Final[str] = "2.0.0"

MAX_SCENARIOS: Final[int] = 10_000_000
MAX_SEED: Final[int] = 2**63 - 1

#: The generator presets (`PRESETS`).
Preset: TypeAlias = Literal["nuplan-like", "eventful"]
#: Where a log's windows go: at random times, or around decision events.
WindowAnchor: TypeAlias = Literal["uniform", "event"]


@dataclass(frozen=True)
class BehaviourParams:
    """Knobs that distinguish the presets.

    Attributes:
        turn_probability: probability of a left (and, separately, a right) turn at a junction
            where both exist; the rest goes straight.
        lane_change_threshold_mps2: MOBIL acceleration-gain threshold (smaller = more changes).
        brake_event_rate_per_s: hazard of a background vehicle braking hard for no visible reason
            (a stand-in for pick-ups, parking manoeuvres, hesitation).
        pedestrian_rate_per_s: arrival rate of pedestrians at each crosswalk end.
        window_anchor: "uniform" (windows at random times) or "event" (windows placed so that
            decision events fall inside the samples' 3 s futures).
    """

    turn_probability: float
    lane_change_threshold_mps2: float
    brake_event_rate_per_s: float
    pedestrian_rate_per_s: float
    window_anchor: WindowAnchor


PRESETS: Final[dict[Preset, BehaviourParams]] = {
    "nuplan-like": BehaviourParams(
        turn_probability=0.15,
        lane_change_threshold_mps2=0.3,
        brake_event_rate_per_s=0.004,
        pedestrian_rate_per_s=0.02,
        window_anchor="uniform",
    ),
    "eventful": BehaviourParams(
        turn_probability=0.3,
        lane_change_threshold_mps2=0.1,
        brake_event_rate_per_s=0.012,
        pedestrian_rate_per_s=0.05,
        window_anchor="event",
    ),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """Configuration of a synthetic build.

    A dataset is `num_scenarios` scenarios cut from `num_logs` independent logs. Each log is one
    procedurally generated city simulated at 20 Hz; its scenarios are windows of several ego
    vehicles. Logs are grouped into parts, the unit of work and of output files.

    Attributes:
        num_scenarios: scenarios in the dataset (default 720, as the paper).
        seed: master seed; same seed and config give byte-identical shards.
        preset: one of PRESETS.
        scenario_duration_s: window length; 12 s gives 16 samples at stride 0.5 s with 1.5 s
            history and 3 s future.
        scenarios_per_log: windows cut from one simulated city.
        logs_per_part: logs written together as one part.
        val_every_n_logs: every n-th log (index % n == n - 1) is validation: a 9:1 split by log,
            so no city, and no scenario, is shared between train and val.
    """

    num_scenarios: int = 720
    seed: int = 0
    preset: Preset = "nuplan-like"
    scenario_duration_s: float = 12.0
    scenarios_per_log: int = 8
    logs_per_part: int = 4
    val_every_n_logs: int = 10
    generator_version: str = field(default=GENERATOR_VERSION)

    def __post_init__(self) -> None:
        for name, low, high in (("num_scenarios", 1, MAX_SCENARIOS), ("seed", 0, MAX_SEED),
                                ("scenarios_per_log", 1, 64), ("logs_per_part", 1, 1024),
                                ("val_every_n_logs", 2, 1000)):
            require_int_in(name, getattr(self, name), low, high)
        if self.preset not in PRESETS:
            raise ConfigError(f"preset: unknown preset {self.preset!r}; known presets: {', '.join(PRESETS)}")
        if not isinstance(self.scenario_duration_s, (int, float)) or not (
            4.5 <= self.scenario_duration_s <= 60.0
        ):
            raise ConfigError(
                f"scenario_duration_s: must be in [4.5, 60] s, got {self.scenario_duration_s!r}"
            )
        if not math.isclose((self.scenario_duration_s * 20) % 1.0, 0.0, abs_tol=1e-9):
            raise ConfigError("scenario_duration_s: must be a multiple of the 0.05 s frame interval")
        if self.generator_version != GENERATOR_VERSION:
            raise ConfigError(
                f"generator_version: this is generator {GENERATOR_VERSION}, config asks for "
                f"{self.generator_version}"
            )

    @property
    def behaviour(self) -> BehaviourParams:
        return PRESETS[self.preset]

    @property
    def num_logs(self) -> int:
        return -(-self.num_scenarios // self.scenarios_per_log)

    @property
    def num_parts(self) -> int:
        return -(-self.num_logs // self.logs_per_part)

    @property
    def frames_per_scenario(self) -> int:
        return round(self.scenario_duration_s * 20) + 1

    def scenarios_in_log(self, log_index: int) -> int:
        """The last log may be cut short so the dataset has exactly num_scenarios."""
        remaining = self.num_scenarios - log_index * self.scenarios_per_log
        return max(0, min(self.scenarios_per_log, remaining))

    def logs_in_part(self, part_index: int) -> range:
        start = part_index * self.logs_per_part
        return range(start, min(start + self.logs_per_part, self.num_logs))

    def split_of_log(self, log_index: int) -> Split:
        return "val" if log_index % self.val_every_n_logs == self.val_every_n_logs - 1 else "train"

    def to_dict(self) -> dict[str, Any]:
        return {"source": "synthetic", **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SyntheticConfig:
        data = dict(data)
        if data.pop("source", "synthetic") != "synthetic":
            raise ConfigError("source: not a synthetic config")
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"synthetic config: unknown fields {sorted(unknown)}")
        return cls(**data)

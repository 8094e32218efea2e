"""The TIWM ablation variants as frozen specs: the paper's four of Table I (§IV-C) and the labelled
ego-status shortcut row; docs/model.md says what each one reads and why the fifth is there."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Final

from tiwm_bench.core.registry import lookup
from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.losses import PAPER_INTENT_LOSS_WEIGHT
from tiwm_bench.model.tiwm import TIWM
from tiwm_data.core.checks import require_bool, require_number


@dataclass(frozen=True)
class VariantSpec:
    """One ablation variant.

    Attributes:
        name: registry key, e.g. "future-no-intent".
        uses_intent_in_decoder: the predictor reads [T_t; I_{t+1}] (True) or T_t only (False).
        intent_loss_weight: λ_intent; 0 means the intent loss is not computed at all.
        table_label: the row's label in the paper's Table I.
        uses_ego_status: the predictor also reads the ego's past poses (`ModelConfig.ego_status`;
            not in the paper).
    """

    name: str
    uses_intent_in_decoder: bool
    intent_loss_weight: float
    table_label: str
    uses_ego_status: bool = False

    def __post_init__(self) -> None:
        require_bool("VariantSpec.uses_intent_in_decoder", self.uses_intent_in_decoder)
        require_number("VariantSpec.intent_loss_weight", self.intent_loss_weight)
        require_bool("VariantSpec.uses_ego_status", self.uses_ego_status)

    @property
    def uses_intent_loss(self) -> bool:
        """Whether training needs T^gt_{t+1} (the token learner on the real frame t+1)."""
        return self.intent_loss_weight > 0.0


VARIANTS: Final[dict[str, VariantSpec]] = {
    spec.name: spec
    for spec in (
        VariantSpec("current-no-intent", False, 0.0, "Current token without intent loss"),
        VariantSpec("current-intent", False, PAPER_INTENT_LOSS_WEIGHT, "Current token with intent loss"),
        VariantSpec("future-no-intent", True, 0.0, "Future token without intent loss"),
        VariantSpec("future-intent", True, PAPER_INTENT_LOSS_WEIGHT, "Future token with intent loss"),
        VariantSpec("future-no-intent-ego-status", True, 0.0,
                    "Future token + ego status (not in the paper: ego-status shortcut)", uses_ego_status=True),
    )
}

#: Registry keys in Table I order, the labelled shortcut row last.
VARIANT_NAMES: Final[tuple[str, ...]] = tuple(VARIANTS)
#: The paper's four.
PAPER_VARIANT_NAMES: Final[tuple[str, ...]] = VARIANT_NAMES[:4]


def get_variant(name: str) -> VariantSpec:
    """The variant called `name`.

    Raises:
        ConfigError: unknown name (the message lists the known ones).
    """
    return lookup(VARIANTS, name, "variant")


def variant_model_config(config: ModelConfig, variant: VariantSpec) -> ModelConfig:
    """`config` as `variant` builds it (ego status switched on for the shortcut row)."""
    return replace(config, ego_status=True) if variant.uses_ego_status and not config.ego_status else config


def build_model(config: ModelConfig, variant: VariantSpec | str) -> TIWM:
    """A freshly initialised TIWM for `variant` (a spec or a registry name)."""
    spec = get_variant(variant) if isinstance(variant, str) else variant
    return TIWM(variant_model_config(config, spec), uses_intent_in_decoder=spec.uses_intent_in_decoder)

"""Named model + training profiles (`paper`, `cpu`, `smoke`) and the frozen configs they are made of:
optimisation (`TrainConfig`) and the use of a CUDA device (`PerformanceConfig`). What each profile is
for and how its sizes were chosen: docs/model.md."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Final, Literal, TypeAlias, get_args

from tiwm_bench.core.registry import lookup
from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.losses import INTENT_REDUCTIONS, IntentReduction, TrajectoryLossConfig
from tiwm_data.core.checks import require_bool, require_choice, require_fraction, require_int, require_number
from tiwm_data.core.errors import ConfigError
from tiwm_data.raster.config import HISTORY_FRAMES, HistoryFrame

#: Learning-rate schedules a `TrainConfig` may name. "cosine" decays from `learning_rate` to
#: `min_learning_rate` over the optimizer steps after the warmup (paper: "cosine decay").
LrSchedule: TypeAlias = Literal["cosine", "constant"]
LR_SCHEDULES: Final[tuple[LrSchedule, ...]] = get_args(LrSchedule)

#: Where the intent loss's target tokens T^gt_{t+1} come from: "ema", an exponential moving
#: average of the online tokenizer (BYOL / JEPA style), or "online", the online tokenizer itself;
#: both run in eval mode (BatchNorm running statistics, untouched) under no_grad.
IntentTargetKind: TypeAlias = Literal["ema", "online"]
INTENT_TARGETS: Final[tuple[IntentTargetKind, ...]] = get_args(IntentTargetKind)

#: Numerical precisions a `PerformanceConfig` may name: "fp32", or "bf16" autocast on CUDA.
Precision: TypeAlias = Literal["fp32", "bf16"]
PRECISIONS: Final[tuple[Precision, ...]] = get_args(Precision)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper §IV-A). Frozen; validated on construction.

    Attributes:
        epochs: passes over the training split.
        batch_size: samples per optimizer step (per process under DDP: the global batch is
            batch_size · world_size).
        anchors_per_group: G > 1 makes each batch of batch_size / G groups of G consecutive
            anchors of one scenario, shuffled per epoch, so that shared frames are encoded once
            (`tiwm_bench.training.batching`); 1 shuffles single samples (the paper's setting).
        mode_label_temperature_m: None trains the mode weights towards the winner-take-all
            mode (cross entropy with a hard label); τ > 0 towards softmax(−ADE_k / τ) instead.
        top1_loss_weight: weight of an extra SmoothL1 on the highest-weight mode (0: none).
        ego_motion_loss_weight: weight of the auxiliary term that reads the ego's past poses back
            from T_t (`tiwm_bench.model.losses.ego_motion_loss`; > 0 needs `ModelConfig.ego_motion_head`,
            which in turn needs a weight > 0).
        learning_rate: AdamW's peak learning rate.
        min_learning_rate: where the cosine schedule ends.
        lr_schedule: one of `LR_SCHEDULES`.
        weight_decay: AdamW's decoupled weight decay.
        adam_betas: AdamW (β₁, β₂).
        adam_eps: AdamW ε.
        warmup_fraction: share of the run's optimizer steps over which the learning rate rises
            linearly from 0 to `learning_rate` before the schedule (0: none, as the paper).
        trajectory_loss_weight: λ_traj of the trajectory loss.
        smooth_l1_beta_m: SmoothL1's quadratic-to-linear switch, metres (in units of the targets'
            spread when the model normalizes its targets).
        intent_loss_reduction: how eq. (6) is reduced (`tiwm_bench.model.losses.INTENT_REDUCTIONS`).
        intent_target: one of `INTENT_TARGETS`.
        intent_ema_decay: τ of the EMA target, θ_target ← τ·θ_target + (1 − τ)·θ_online after
            every optimizer step.
        grad_clip_norm: clip the global gradient norm to this (None: no clipping, as the paper).
        seed: seed of weights, shuffling and dropout.
        history_frame: the frame the history rasters are drawn in (`tiwm_data.raster.config.HistoryFrame`):
            "own" (each around its own ego pose) or "anchor" (all in the ego frame at t).
    """

    epochs: int = 100
    batch_size: int = 32
    learning_rate: float = 1e-4
    min_learning_rate: float = 0.0
    lr_schedule: LrSchedule = "cosine"
    weight_decay: float = 1e-4
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    warmup_fraction: float = 0.0
    trajectory_loss_weight: float = 1.0
    smooth_l1_beta_m: float = 1.0
    anchors_per_group: int = 1
    mode_label_temperature_m: float | None = None
    top1_loss_weight: float = 0.0
    ego_motion_loss_weight: float = 0.0
    intent_loss_reduction: IntentReduction = "element_mse"
    intent_target: IntentTargetKind = "ema"
    intent_ema_decay: float = 0.99
    grad_clip_norm: float | None = None
    seed: int = 0
    history_frame: HistoryFrame = "own"

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "anchors_per_group"):
            require_number(f"TrainConfig.{name}", getattr(self, name), inclusive=False, integer=True)
        for name in ("learning_rate", "adam_eps", "trajectory_loss_weight", "smooth_l1_beta_m"):
            require_number(f"TrainConfig.{name}", getattr(self, name), inclusive=False)
        for name in ("min_learning_rate", "weight_decay", "top1_loss_weight", "ego_motion_loss_weight"):
            require_number(f"TrainConfig.{name}", getattr(self, name))
        if self.min_learning_rate > self.learning_rate:
            raise ConfigError(
                f"TrainConfig.min_learning_rate: {self.min_learning_rate} exceeds learning_rate {self.learning_rate}"
            )
        require_choice("TrainConfig.lr_schedule", self.lr_schedule, LR_SCHEDULES, "schedule")
        betas = self.adam_betas
        if not isinstance(betas, tuple) or len(betas) != 2 or not all(
                isinstance(b, (int, float)) and not isinstance(b, bool) and 0.0 <= b < 1.0 for b in betas):
            raise ConfigError(f"TrainConfig.adam_betas: must be a tuple of two numbers in [0, 1), got {betas!r}")
        temperature = self.mode_label_temperature_m
        if temperature is not None:
            require_number("TrainConfig.mode_label_temperature_m", temperature, inclusive=False)
        if self.grad_clip_norm is not None:
            require_number("TrainConfig.grad_clip_norm", self.grad_clip_norm, inclusive=False)
        for name in ("warmup_fraction", "intent_ema_decay"):
            require_fraction(f"TrainConfig.{name}", getattr(self, name))
        require_choice("TrainConfig.intent_loss_reduction", self.intent_loss_reduction, INTENT_REDUCTIONS)
        require_choice("TrainConfig.intent_target", self.intent_target, INTENT_TARGETS)
        require_int("TrainConfig.seed", self.seed, 0)
        require_choice("TrainConfig.history_frame", self.history_frame, HISTORY_FRAMES)

    @property
    def trajectory_loss(self) -> TrajectoryLossConfig:
        """The trajectory loss's settings (λ_traj, SmoothL1's β, the mode labels, the top-1 term)."""
        return TrajectoryLossConfig(weight=self.trajectory_loss_weight, smooth_l1_beta_m=self.smooth_l1_beta_m,
                                    mode_label_temperature_m=self.mode_label_temperature_m,
                                    top1_weight=self.top1_loss_weight)


@dataclass(frozen=True)
class PerformanceConfig:
    """How a run uses a CUDA device. Frozen; validated on construction.

    A profile's settings apply on CUDA only: on any other device each one resolves to off (fp32,
    contiguous tensors, unpacked rasters, eager mode), so a CPU run gives the same metrics and
    weights bit for bit whatever these say (`tiwm_bench.model.inference.DeviceSettings.resolve`);
    a setting the user gives explicitly (`TrainOptions(performance=...)`, `tiwm-bench run
    --precision` etc.) applies on every device.

    Attributes:
        precision: one of `PRECISIONS`. "bf16" runs the forward passes (the training step, the
            intent target's encoder pass, validation) under
            `torch.autocast("cuda", dtype=torch.bfloat16)`; the weights, gradients and optimizer
            state stay float32 (fp32 master weights) and the losses are computed in float32 on
            the outputs cast back to it. bf16 has float32's exponent range, so no GradScaler.
            From a profile it is ignored (fp32) on CPU and on a GPU without native bf16 (compute
            capability < 8.0); given explicitly it applies there too. The one setting that
            changes results: run.json records it as run (a "precision" key, present only for
            bf16) and a resume with another precision is refused.
        channels_last: the model's convolution weights and the frames in channels-last (NHWC)
            memory, the layout tensor-core convolutions run in without transposes.
        packed_transfer: the loader ships tiwm6 rasters with their bits packed along W (uint8,
            8x fewer bytes through pinned memory, copied non-blocking) and they are unpacked on
            the device (`tiwm_data.raster.loader.unpack_rasters`: exactly the unpacked rasters, so
            results do not depend on it).
        compile: `torch.compile` the training step (model forward; its backward through
            AOTAutograd; the gradient-ratio probe's steps run eagerly, since a compiled backward
            cannot be differentiated three times). Off by default and untested on a GPU: the
            first steps compile (tens of seconds) and the number of distinct frames per batch
            changes, which recompiles once with dynamic shapes.
    """

    precision: Precision = "fp32"
    channels_last: bool = False
    packed_transfer: bool = False
    compile: bool = False

    def __post_init__(self) -> None:
        require_choice("PerformanceConfig.precision", self.precision, PRECISIONS, "precision")
        for name in ("channels_last", "packed_transfer", "compile"):
            require_bool(f"PerformanceConfig.{name}", getattr(self, name))


#: The `PerformanceConfig` fields, in order (the names `DeviceSettings.resolve` takes as explicit).
PERFORMANCE_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in fields(PerformanceConfig))


@dataclass(frozen=True)
class Profile:
    """A named model + training setup.

    Attributes:
        name: registry key.
        description: one line for `--help` and reports.
        model: architecture.
        train: optimisation settings.
        raster_size_px: size of the loader's rasters this profile expects (the tiwm6 raster
            config's size_px); `prepare_rasters(rasters, input_size_px)` max-pools them by
            `downsample_factor`.
        max_train_samples, max_val_samples: train / validate on this many samples of each split
            only, drawn with an even stride over the split so that every scenario contributes
            (None: all); `smoke` sets them so that a whole ablation takes a few minutes.
        performance: how the run uses a CUDA device (no effect on CPU).
    """

    name: str
    description: str
    model: ModelConfig
    train: TrainConfig = field(default_factory=TrainConfig)
    raster_size_px: int = 256
    max_train_samples: int | None = None
    max_val_samples: int | None = None
    performance: PerformanceConfig = field(default_factory=PerformanceConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.performance, PerformanceConfig):
            raise ConfigError(f"Profile {self.name!r}.performance: must be a PerformanceConfig, "
                              f"got {self.performance!r}")
        require_number(f"Profile {self.name!r}.raster_size_px", self.raster_size_px, inclusive=False, integer=True)
        for name in ("max_train_samples", "max_val_samples"):
            if getattr(self, name) is not None:
                require_number(f"Profile {self.name!r}.{name}", getattr(self, name), inclusive=False, integer=True)
        crop = self.model.input_crop_px
        if crop is not None and (crop > self.raster_size_px or (self.raster_size_px - crop) % 2):
            raise ConfigError(
                f"Profile {self.name!r}: the model's input_crop_px {crop} does not fit evenly around the centre "
                f"of raster_size_px {self.raster_size_px}"
            )
        if self.model.ego_motion_head != (self.train.ego_motion_loss_weight > 0):
            raise ConfigError(
                f"Profile {self.name!r}: the model's ego_motion_head ({self.model.ego_motion_head}) and the training's "
                f"ego_motion_loss_weight ({self.train.ego_motion_loss_weight}) must be on together or off together"
            )
        if self.raster_size_px % self.model.input_size_px:
            raise ConfigError(
                f"Profile {self.name!r}: raster_size_px {self.raster_size_px} is not a multiple of the model's "
                f"input_size_px {self.model.input_size_px}"
            )

    @property
    def input_size_px(self) -> int:
        """Height = width of the frames the encoder sees."""
        return self.model.input_size_px

    @property
    def downsample_factor(self) -> int:
        """Max-pool factor from the (cropped) loader rasters to encoder input."""
        return (self.model.input_crop_px or self.raster_size_px) // self.model.input_size_px


#: The model choices every profile makes that the paper does not fix (see `ModelConfig`).
RECIPE: Final[dict[str, Any]] = {"target_normalization": True, "feature_position_encoding": True,
                                    "mode_head": "query"}

PROFILES: Final[dict[str, Profile]] = {
    profile.name: profile
    for profile in (
        Profile(
            name="paper",
            description="the paper's model: 256² input, ResNet-18, D=256, ~14.3 M parameters (GPU job)",
            model=ModelConfig(**{**RECIPE, "mode_head": "pooled"}),  # W_m · pool(I_{t+1}), as eq. (7)
            train=TrainConfig(epochs=100),
            performance=PerformanceConfig(precision="bf16", channels_last=True, packed_transfer=True),
        ),
        Profile(
            name="cpu",
            description="reduced: the central 128² px (64 m at 0.5 m/px), quarter-width ResNet-18, D=128; "
                        "the four variants in about an hour on 2 CPU cores",
            model=ModelConfig(
                input_size_px=128, input_crop_px=128, encoder_widths=(16, 32, 64, 128), d_model=128,
                feedforward_dim=512, token_learner_hidden=32, predictor_hidden=64, dropout=0.0, **RECIPE,
            ),
            train=TrainConfig(epochs=6, learning_rate=3e-4, warmup_fraction=0.05, anchors_per_group=8,
                              top1_loss_weight=1.0),
        ),
        Profile(
            name="smoke",
            description="tiny: 64² input (max-pooled 4x), 3-stage ResNet, D=32, N=8; seconds, for tests",
            model=ModelConfig(
                input_size_px=64, encoder_widths=(8, 16, 32), encoder_blocks=(1, 1, 1), d_model=32,
                num_tokens=8, token_learner_hidden=16, num_heads=4, feedforward_dim=64, predictor_hidden=32,
                **RECIPE,
            ),
            train=TrainConfig(epochs=3, learning_rate=3e-3, warmup_fraction=0.1, top1_loss_weight=1.0),
            max_train_samples=1536,
            max_val_samples=512,
        ),
    )
}

#: Registry keys.
PROFILE_NAMES: Final[tuple[str, ...]] = tuple(PROFILES)


def get_profile(name: str) -> Profile:
    """The profile called `name`.

    Raises:
        ConfigError: unknown name (the message lists the known ones).
    """
    return lookup(PROFILES, name, "profile")

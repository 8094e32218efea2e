"""The TIWM architecture's frozen, validated configuration (`ModelConfig`) and its choices."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Final, Literal, TypeAlias, get_args

from tiwm_data.core.checks import (
    is_int,
    require_bool,
    require_choice,
    require_fraction,
    require_int,
    require_int_tuple,
    require_number,
)
from tiwm_data.core.errors import ConfigError

#: Mode-weight heads (see `ModelConfig.mode_head`).
ModeHead: TypeAlias = Literal["pooled", "query"]
MODE_HEADS: Final[tuple[ModeHead, ...]] = get_args(ModeHead)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one TIWM model. Frozen; validated on construction.

    Attributes:
        in_channels: raster channels (6: ego, agents, LANE, INTERSECTION, STOP_LINE, CROSSWALK).
        input_size_px: height = width of the frames the encoder sees (after `prepare_rasters`).
            Must be a multiple of the encoder stride (32 for four stages).
        input_crop_px: side, in the loader's pixels, of the window around the raster's centre (the
            ego) that is max-pooled to `input_size_px` (None: the whole raster). A crop keeps the
            raster's 0.5 m per pixel where pooling would coarsen it; the ego's motion between
            frames, which the encoder must read from the shift of the map, is then twice as many
            pixels.
        encoder_widths: ResNet stage widths; (64, 128, 256, 512) is ResNet-18.
        encoder_blocks: BasicBlocks per stage; (2, 2, 2, 2) is ResNet-18.
        d_model: token width D after the 1×1 projection.
        num_tokens: tokens N per frame and future queries N.
        token_learner_hidden: channels of Conv₁ in φ(X) = Conv₂(ReLU(Conv₁(X))).
        token_learner_kernel_px: kernel size of Conv₁ (odd; Conv₂ is always 1×1).
        num_heads: attention heads of the intent chain and of the predictor's cross attention.
        num_layers: TransformerEncoder layers of the intent chain.
        feedforward_dim: hidden width of each transformer layer's feed-forward block.
        dropout: dropout in the transformer layers and the predictor's cross attention.
        norm_first: pre-norm transformer layers (False: PyTorch's default post-norm).
        token_index_embedding: add a learned embedding per token index (why: docs/model.md).
        history_frames: history frames F (t-1.5, t-1.0, t-0.5, t).
        num_modes: trajectory modes K.
        future_steps: trajectory points per mode (t+0.5 … t+3.0 s).
        predictor_hidden: hidden width of the MLP that decodes a fused mode query into points.
        output_scale_m: metres per unit of the MLP's output (trajectories = scale · MLP(·)).
            Targets reach 10-15 m at 3 s, while an MLP head that starts near 0 moves its outputs
            by roughly lr · fan-in per AdamW step (~1e-2 m at lr 1e-4): unscaled, hundreds of
            steps go into merely reaching the targets' scale. A scale of a few metres puts the
            targets at O(1) units without changing what the network can express. Measured on the
            synthetic dataset (`cpu` profile, future-no-intent, 600 steps): training SmoothL1
            0.28 with 5 m against 1.25 with 1 m. Unused with `target_normalization`.
        target_normalization: trajectories = μ + σ · MLP(·) with μ, σ (future_steps, 2) the
            training targets' per-step mean and spread (buffers set by `TIWM.set_normalization`,
            saved in the state dict).
        feature_position_encoding: add a fixed 2-D sinusoidal encoding to X before the token learner.
        mode_head: one of `MODE_HEADS`: "pooled" (the paper's W_m on the pooled intent) or "query".
        ego_status: the predictor also reads the ego's past poses (not in the paper).
        motion_token: the predictor also reads a raster motion token (`RasterMotionEncoder`, not in
            the paper): a small CNN on the map channels of the frames at t - 0.5 s and t side by
            side and their difference. Raster-only, like the paper's variants.
        ego_motion_head: a training-only head reads the ego's past poses back from the belief
            T_t (`EgoMotionHead`, not in the paper); the planner never sees its output, so the
            model stays raster-only at inference.
    """

    in_channels: int = 6
    input_size_px: int = 256
    input_crop_px: int | None = None
    encoder_widths: tuple[int, ...] = (64, 128, 256, 512)
    encoder_blocks: tuple[int, ...] = (2, 2, 2, 2)
    d_model: int = 256
    num_tokens: int = 16
    token_learner_hidden: int = 64
    token_learner_kernel_px: int = 1
    num_heads: int = 8
    num_layers: int = 2
    feedforward_dim: int = 2048
    dropout: float = 0.1
    norm_first: bool = False
    token_index_embedding: bool = True
    history_frames: int = 4
    num_modes: int = 6
    future_steps: int = 6
    predictor_hidden: int = 128
    output_scale_m: float = 5.0
    target_normalization: bool = False
    feature_position_encoding: bool = False
    mode_head: ModeHead = "pooled"
    ego_status: bool = False
    ego_motion_head: bool = False
    motion_token: bool = False

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.type == "int":
                require_int(f"ModelConfig.{field.name}", value, 1)
            if field.type == "bool":
                require_bool(f"ModelConfig.{field.name}", value)
        for name in ("encoder_widths", "encoder_blocks"):
            require_int_tuple(f"ModelConfig.{name}", getattr(self, name))
        if len(self.encoder_widths) != len(self.encoder_blocks):
            raise ConfigError(
                f"ModelConfig: encoder_widths {self.encoder_widths} and encoder_blocks {self.encoder_blocks} "
                "need one entry per stage each"
            )
        if self.input_size_px % self.encoder_stride:
            raise ConfigError(
                f"ModelConfig.input_size_px: {self.input_size_px} is not a multiple of the encoder stride "
                f"{self.encoder_stride} ({len(self.encoder_widths)} stages); pick e.g. "
                f"{max(1, round(self.input_size_px / self.encoder_stride)) * self.encoder_stride}"
            )
        crop = self.input_crop_px
        if crop is not None and (not is_int(crop) or crop < self.input_size_px
                                 or crop % self.input_size_px):
            raise ConfigError(f"ModelConfig.input_crop_px: must be None or a multiple of input_size_px "
                              f"{self.input_size_px}, got {crop!r}")
        if self.d_model % self.num_heads:
            raise ConfigError(f"ModelConfig: d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if self.token_learner_kernel_px % 2 == 0:
            raise ConfigError(
                "ModelConfig.token_learner_kernel_px: must be odd (same-size padding), "
                f"got {self.token_learner_kernel_px}"
            )
        require_fraction("ModelConfig.dropout", self.dropout)
        require_number("ModelConfig.output_scale_m", self.output_scale_m, inclusive=False)
        require_choice("ModelConfig.mode_head", self.mode_head, MODE_HEADS)
        if self.motion_token and self.in_channels != 6:
            raise ConfigError(f"ModelConfig.motion_token: reads the tiwm6 map channels 2-5, needs in_channels 6, "
                              f"got {self.in_channels}")
        if self.feature_position_encoding and self.d_model % 4:
            raise ConfigError(f"ModelConfig: feature_position_encoding needs d_model divisible by 4, "
                              f"got {self.d_model}")

    @property
    def encoder_stride(self) -> int:
        """Input pixels per feature-map cell: 4 (stem conv + max-pool) · 2 per later stage."""
        return int(4 * 2 ** (len(self.encoder_widths) - 1))

    @property
    def feature_map_px(self) -> int:
        """Height = width of the encoder's feature map (8 for 256 px and four stages)."""
        return self.input_size_px // self.encoder_stride
